"""One settings object for test-time adaptation, shared by the wrapper, the meta-trainer, checkpoints and the CLI."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

__all__ = ["TTAConfig"]


@dataclass
class TTAConfig:
    """How a model adapts to a test sample, in the manner of peft's ``LoraConfig``: saved with the weights and
    read back (:meth:`to_dict` / :meth:`from_dict`).

    :class:`~mvstta.TTAWrapper` adapts with it (``TTAWrapper.from_config``), :class:`~mvstta.MetaAuxTrainer`
    runs its inner loop with it (``episodic`` aside: every meta-training sample starts from ``theta``), a
    checkpoint stores the settings it was made for under ``"tta"``, and ``mvstta eval`` / ``mvstta demo`` read
    them from there.

    Attributes:
        steps: adaptation steps per sample (0: the plain model).
        lr: step size ``alpha`` of ``phi <- phi - alpha * grad L_photo(phi)``.
        params: which parameters adapt: ``None`` (all with ``requires_grad``), a regular expression, or a list
            of parameter names / module prefixes (see ``docs/api.md``).
        model_views: ``N``, the views the model sees (the first ``N``); the loss sees all given. ``None``: all.
        episodic: ``True`` (the paper): every sample starts from ``theta``; ``False``: adaptation carries over
            from sample to sample (continual) until ``reset()``.
        top_k: source views summed per pixel by the photometric loss built from this config.
        photo_views: source views beyond ``model_views`` that readers load for the loss only (the wrapper
            itself scores every view it is given).

    Example:
        >>> cfg = TTAConfig(steps=2, lr=0.03, params="^cost_regularization\\\\.2\\\\.", model_views=3)
        >>> TTAConfig.from_dict(cfg.to_dict()) == cfg
        True
        >>> TTAConfig(steps=-1)
        Traceback (most recent call last):
        ...
        ValueError: steps must be an int >= 0, got -1
    """

    steps: int = 2
    lr: float = 1e-4
    params: str | list[str] | None = None
    model_views: int | None = None
    episodic: bool = True
    top_k: int = 3
    photo_views: int = 0

    def __post_init__(self) -> None:
        if not _is_int(self.steps) or self.steps < 0:
            raise ValueError(f"steps must be an int >= 0, got {self.steps!r}")
        if isinstance(self.lr, bool) or not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr)
                                             and self.lr > 0):
            raise ValueError(f"lr must be a finite float > 0, got {self.lr!r}")
        self.lr = float(self.lr)
        if self.params is not None and not isinstance(self.params, str):
            if not all(isinstance(p, str) for p in self.params):
                raise ValueError(f"params must be None, a regex or a list of names, got {self.params!r}")
            self.params = list(self.params)
        if self.model_views is not None and (not _is_int(self.model_views) or self.model_views < 2):
            raise ValueError(
                f"model_views must be an int >= 2 (reference + sources) or None, got {self.model_views!r}")
        if not isinstance(self.episodic, bool):
            raise ValueError(f"episodic must be True or False, got {self.episodic!r}")
        if not _is_int(self.top_k) or self.top_k < 1:
            raise ValueError(f"top_k must be a positive int, got {self.top_k!r}")
        if not _is_int(self.photo_views) or self.photo_views < 0:
            raise ValueError(f"photo_views must be an int >= 0, got {self.photo_views!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (``torch.load(weights_only=True)`` and JSON read them back)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], **overrides: Any) -> TTAConfig:
        """The config saved by :meth:`to_dict`, with ``overrides`` applied.

        Raises:
            ValueError: an unknown key (naming it and the known ones) or an invalid value.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"a TTA config must be a dict, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known) + sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown TTA config key(s) {unknown}; known: {sorted(known)}")
        return cls(**{**dict(data), **overrides})


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)
