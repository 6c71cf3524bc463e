"""One settings object for test-time adaptation, shared by the wrapper, the meta-trainer, checkpoints and the CLI."""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from .runtime import RUNTIME_FIELDS, runtime_not_a_field

__all__ = ["AUTO", "COARSEST_REGULARIZER", "Guard", "TTAConfig"]

#: ``params`` / ``photo_stages`` / ``max_step_rows`` / ``steps_rows``: the adapter's choice for the model
#: (`recipe`), resolved at the wrapper's first call
AUTO = "auto"
#: the fields that name an image height at which the recipe changes with the size (``"auto"`` or an int of rows)
ROWS_FIELDS = ("max_step_rows", "steps_rows")
#: ``params``: the modules that turn the coarsest stage's cost volume into its probability volume (the only stage's,
#: for single-stage models), found at the first call from the model's outputs and gradients
COARSEST_REGULARIZER = "coarsest-regularizer"
#: the value each field added to TTAConfig after its first version had before it existed: a stored config without
#: the field adapts as it did when it was saved (`TTAConfig.from_dict`, the one migration); the guard's fields as
#: they were stored before they were nested in ``guard`` (`GUARD_FIELDS`)
BEFORE_THE_FIELD: dict[str, Any] = {
    "guard": False, "backtracks": 3, "backtrack_factor": 0.5, "max_coverage_drop": None, "sufficient_decrease": 0.0,
    "step_rule": "sgd", "max_step": None, "step_sizes": None, "photo_stages": None, "adapt_scale": 1.0,
    "scene_samples": None, "adapt_depths": 1.0, "adapt_crop": 1.0, "max_step_rows": None,
    "steps_rows": None,
}


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@dataclass(frozen=True)
class Guard:
    """Which steps `TTAConfig`'s ``guard`` keeps: a step is kept only if it does not raise the photometric loss; a
    rejected step is retried at ``backtrack_factor`` times the step size, at most ``backtracks`` times, after which
    adaptation stops (`mvstta.adaptation.guard` judges with these settings; test-time only: meta-training's inner
    loop is plain).

    Attributes:
        backtracks: retries of a rejected step (>= 1).
        backtrack_factor: step-size factor per retry, in (0, 1).
        max_coverage_drop: a step is also rejected when the share of reference pixels that some source view sees
            drops by more than this (absolute, per step): the masked photometric loss can fall by pushing depth out
            of the other images, which the loss alone does not catch. ``None``: the loss alone decides.
        sufficient_decrease: a step must also lower the loss by at least this share of the decrease its gradient
            predicts (Armijo's condition, ``L(phi') <= L(phi) - c <g, phi - phi'>``). ``0``: any step that does
            not raise the loss is kept.

    Examples:
        >>> Guard(), list(Guard(backtracks=2, backtrack_factor=0.3).scales())
        (Guard(backtracks=3, backtrack_factor=0.5, max_coverage_drop=0.01, sufficient_decrease=0.0), [1.0, 0.3, 0.09])
        >>> Guard(backtracks=0)
        Traceback (most recent call last):
        ...
        ValueError: backtracks must be an int >= 1, got 0
    """

    backtracks: int = 3
    backtrack_factor: float = 0.5
    max_coverage_drop: float | None = 0.01
    sufficient_decrease: float = 0.0

    def __post_init__(self) -> None:
        if not _is_int(self.backtracks) or self.backtracks < 1:
            raise ValueError(f"backtracks must be an int >= 1, got {self.backtracks!r}")
        if not (_is_number(self.backtrack_factor) and 0 < self.backtrack_factor < 1):
            raise ValueError(f"backtrack_factor must be a float in (0, 1), got {self.backtrack_factor!r}")
        if self.max_coverage_drop is not None and not (_is_number(self.max_coverage_drop)
                                                       and 0 <= self.max_coverage_drop <= 1):
            raise ValueError(f"max_coverage_drop must be None or a float in [0, 1], got {self.max_coverage_drop!r}")
        if not (_is_number(self.sufficient_decrease) and 0 <= self.sufficient_decrease < 1):
            raise ValueError(f"sufficient_decrease must be a float in [0, 1), got {self.sufficient_decrease!r}")
        for name in ("backtrack_factor", "max_coverage_drop", "sufficient_decrease"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))

    def scales(self) -> Iterator[float]:
        """The step-size factor of each try of one step: 1, then each backtrack's."""
        scale = 1.0
        for _ in range(self.backtracks + 1):
            yield scale
            scale *= self.backtrack_factor


#: the fields of `Guard`, each a field of TTAConfig of its own before they were nested in ``guard``
GUARD_FIELDS = tuple(f.name for f in fields(Guard))


@dataclass
class TTAConfig:
    """How a model adapts to a test sample, in the manner of peft's ``LoraConfig``: saved with the weights and
    read back (`to_dict` / `from_dict`).

    The defaults are the recipe validated on the shifted domains (``docs/settings.md``): 3 guarded steps (twice as
    many on large images where the adapter says, ``steps_rows``), each at most 0.006 of each adapted tensor's norm
    (scaled with the image height where the adapter says, ``max_step_rows``), of
    the parameters the model's adapter chooses (``params="auto"``: for the cascade and MVSNet families the cost
    regulariser of the coarsest stage) on the photometric loss of the stage the adapter chooses
    (``photo_stages="auto"``: the coarsest). `TTAWrapper` adapts with it, `MetaAuxTrainer` runs its inner loop with
    it (``episodic`` aside), a checkpoint stores the settings it was made for under ``"tta"``, and ``mvstta eval``
    / ``mvstta demo`` read them from there.

    Attributes:
        steps: adaptation steps per sample (0: the plain model).
        lr: step size ``alpha`` of ``phi <- phi - alpha * grad L_photo(phi)`` (with ``max_step``, a large ``lr``
            makes every step the bound's length along the gradient).
        params: which parameters adapt: ``"auto"`` (the adapter's choice, `recipe`),
            ``"coarsest-regularizer"`` (the modules that turn the coarsest stage's cost volume into its probability
            volume, found at the first call), ``None`` (all with ``requires_grad``), a regular expression, or a list
            of parameter names / module prefixes (see ``docs/api.md``). The wrapper replaces the first two by the
            module prefixes they select.
        model_views: ``N``, the views the model sees (the first ``N``); the loss sees all given. ``None``: all.
        episodic: ``True`` (the paper): every sample starts from ``theta``; ``False``: adaptation carries over
            from sample to sample (continual) until ``reset()``.
        top_k: source views summed per pixel by the photometric loss built from this config.
        photo_views: source views beyond ``model_views`` that readers load for the loss only (the wrapper
            itself scores every view it is given).
        guard: which steps are kept (a `Guard`: one that does not raise the photometric loss, with backtracking,
            a coverage check and a sufficient-decrease condition); ``None``: every step is taken, the paper's
            plain steps. Also given as a dict of `Guard`'s fields, ``True`` (``Guard()``) or ``False``
            (``None``); read back as a `Guard` or ``None``.
        step_rule: ``"sgd"``: ``phi <- phi - alpha * g``; ``"relative"``: ``phi <- phi - alpha * |phi| g / |g|``
            per parameter tensor (norms over the tensor), so that ``alpha`` is the relative change of each
            tensor, whatever the loss's scale (image content, resolution, pixel mean or sum) or the model's.
        max_step: a trust region relative to each adapted tensor: a step longer than ``max_step * |phi|``
            (norms per tensor) is shortened to that length (the guard's backtracking then shortens it further).
            ``None``: steps are not shortened. For a tensor of zero norm (a zero-initialised bias) the bound is
            relative to its module's weight scale: ``max_step`` times the RMS of the module's other parameters
            times the square root of the tensor's size (no step where those are zero too).
        max_step_rows: the image height at which ``max_step`` is the bound: on images of ``H`` rows (those the
            steps score) each step is at most ``max_step * sqrt(H / max_step_rows)`` of its tensor's norm
            (`bound`). ``None``: ``max_step`` at every size; ``"auto"``: the adapter's choice (`recipe`): for the
            cascade family twice the height a model declares it was trained at (``model.training_size``, set by
            `mvstta.models.load_checkpoint`), else ``None``.
        steps_rows: the image height from which the steps double: on images of at least ``steps_rows`` rows (those
            the steps score) a call takes ``2 * steps`` (`steps_at`). ``None``: ``steps`` at every size;
            ``"auto"``: the adapter's choice (`recipe`): for the cascade family four times the height a model
            declares it was trained at (``model.training_size``), else ``None``.
        step_sizes: per-tensor step sizes (e.g. learned by meta-training, ``MetaAuxTrainer(learn_step_sizes=
            True)``) in place of ``lr`` for the tensors they name; every name must be an adapted parameter.
        photo_stages: cascade models: the stages whose depth the photometric loss scores, each with its own
            cameras (``["stage1", "stage2", "stage3"]``: every stage's regulariser adapts, as
            `CascadeAdapter` ``(stages=...)``); ``"auto"``: the adapter's choice (the coarsest
            stage for cascades; for an adapter whose ``stages`` are set, those); ``None``: the final depth only.
        adapt_scale: the adaptation steps run on the images resized by about this factor (each side rounded to
            a multiple of the adapter's ``size_multiple``, cameras scaled to match), the prediction at full
            resolution with the adapted parameters: convolution weights do not depend on the image size, and a
            step at half resolution costs about a quarter. The losses in ``out["tta"]`` are then those at the
            adaptation resolution. ``1.0``: adapt at full resolution. (Test-time only.)
        adapt_depths: the adaptation steps use about this share of the depth hypotheses ``depth_values``
            (evenly spaced by index, the first and the last kept: the same depth range, coarser), the prediction
            all of them: a step of a model whose cost volume has one slice per given hypothesis (the MVSNet family)
            costs about this share; a cascade, which places its own hypotheses within the given range, gains
            nothing from it. ``1.0``: every hypothesis. (Test-time only.)
        adapt_crop: the adaptation steps run on the images' top-left window of about this share of each side
            (rounded to a multiple of the adapter's ``size_multiple``; a window that starts at pixel (0, 0)
            needs no change of the cameras), the prediction on the whole images with the adapted parameters: the
            model sees the scene at its own scale, and a window of half of each side costs about a quarter.
            The losses in ``out["tta"]`` are then those of the window. ``1.0``: the whole images. (Test-time
            only.)
        scene_samples: per-scene adaptation (needs ``episodic=False``): each call names its scene
            (``tta(..., scene=id)``); only a scene's first ``scene_samples`` calls take steps, each continuing
            from the parameters the previous one left; its later calls predict with those parameters at the
            cost of plain inference (no step, no loss); a new scene starts again from ``theta``. ``None``:
            every call adapts. (Test-time only.)

    How the steps run on this machine (oneDNN convolutions on the CPU) is not part of the recipe: see
    `Runtime`.

    Examples:
        >>> cfg = TTAConfig(steps=2, params="^cost_regularization\\\\.2\\\\.", model_views=3)
        >>> TTAConfig.from_dict(cfg.to_dict()) == cfg
        True
        >>> TTAConfig().steps, TTAConfig().max_step, TTAConfig().params, TTAConfig().guard.backtracks
        (3, 0.006, 'auto', 3)
        >>> TTAConfig(guard={"backtracks": 6}).guard == Guard(backtracks=6), TTAConfig(guard=False).guard
        (True, None)
        >>> TTAConfig(steps=-1)
        Traceback (most recent call last):
        ...
        ValueError: steps must be an int >= 0, got -1
    """

    steps: int = 3
    lr: float = 1.0
    params: str | list[str] | None = AUTO
    model_views: int | None = None
    episodic: bool = True
    top_k: int = 3
    photo_views: int = 0
    guard: Guard | None = Guard()
    step_rule: str = "sgd"
    max_step: float | None = 0.006
    step_sizes: dict[str, float] | None = None
    photo_stages: str | list[str] | None = AUTO
    adapt_scale: float = 1.0
    scene_samples: int | None = None
    adapt_depths: float = 1.0
    adapt_crop: float = 1.0
    max_step_rows: int | str | None = AUTO
    steps_rows: int | str | None = AUTO

    def __post_init__(self) -> None:
        if not _is_int(self.steps) or self.steps < 0:
            raise ValueError(f"steps must be an int >= 0, got {self.steps!r}")
        if not (_is_number(self.lr) and self.lr > 0):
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
        self.guard = _guard(self.guard)
        if self.step_rule not in ("sgd", "relative"):
            raise ValueError(f"step_rule must be 'sgd' or 'relative', got {self.step_rule!r}")
        if self.max_step is not None:
            if not (_is_number(self.max_step) and self.max_step > 0):
                raise ValueError(f"max_step must be None or a finite float > 0, got {self.max_step!r}")
            self.max_step = float(self.max_step)
        for name in ROWS_FIELDS:
            rows = getattr(self, name)
            if rows not in (None, AUTO) and not (_is_int(rows) and rows >= 1):
                raise ValueError(f"{name} must be None, 'auto' or an int >= 1 (image rows), got {rows!r}")
        if self.step_sizes is not None:
            if not isinstance(self.step_sizes, Mapping) or not all(isinstance(k, str) for k in self.step_sizes):
                raise ValueError(f"step_sizes must be a dict of parameter name -> step size, got {self.step_sizes!r}")
            bad = {k: v for k, v in self.step_sizes.items() if not (_is_number(v) and v > 0)}
            if bad:
                raise ValueError(f"step_sizes must be finite and > 0; got {bad}")
            self.step_sizes = {k: float(v) for k, v in self.step_sizes.items()}
        if self.photo_stages is not None and self.photo_stages != AUTO:
            if isinstance(self.photo_stages, str) or not self.photo_stages or not all(
                    isinstance(s, str) and s.startswith("stage") and s[5:].isdigit() for s in self.photo_stages):
                raise ValueError(f"photo_stages must be 'auto', None or a non-empty list like ['stage1', 'stage2', "
                                 "'stage3'], "
                                 f"got {self.photo_stages!r}")
            self.photo_stages = list(self.photo_stages)

        if not (_is_number(self.adapt_scale) and 0 < self.adapt_scale <= 1):
            raise ValueError(f"adapt_scale must be a float in (0, 1], got {self.adapt_scale!r}")
        self.adapt_scale = float(self.adapt_scale)
        if not (_is_number(self.adapt_depths) and 0 < self.adapt_depths <= 1):
            raise ValueError(f"adapt_depths must be a float in (0, 1], got {self.adapt_depths!r}")
        self.adapt_depths = float(self.adapt_depths)
        if not (_is_number(self.adapt_crop) and 0 < self.adapt_crop <= 1):
            raise ValueError(f"adapt_crop must be a float in (0, 1], got {self.adapt_crop!r}")
        self.adapt_crop = float(self.adapt_crop)
        if self.scene_samples is not None:
            if not _is_int(self.scene_samples) or self.scene_samples < 1:
                raise ValueError(f"scene_samples must be None or an int >= 1, got {self.scene_samples!r}")
            if self.episodic:
                raise ValueError(f"scene_samples={self.scene_samples} carries the adaptation of a scene's first "
                                 "samples to the rest: it needs episodic=False")

    def bound(self, height: int) -> float | None:
        """The step bound on images of ``height`` rows, ``max_step * sqrt(height / max_step_rows)`` (``max_step``
        where ``max_step_rows`` is ``None``; a ``ValueError`` where it is ``"auto"``, which the plan resolves).

        Examples:
            >>> TTAConfig(max_step_rows=192).bound(96), TTAConfig(max_step_rows=None).bound(576)
            (0.004242640687119286, 0.006)
        """
        if self.max_step is None or self._rows("max_step_rows", "the bound") is None:
            return self.max_step
        return self.max_step * math.sqrt(height / self.max_step_rows)

    def steps_at(self, height: int) -> int:
        """The steps a call takes on images of ``height`` rows: ``2 * steps`` from ``steps_rows`` rows, else
        ``steps`` (also where ``steps_rows`` is ``None``; a ``ValueError`` where it is ``"auto"``, which the plan
        resolves).

        Examples:
            >>> TTAConfig(steps_rows=384).steps_at(192), TTAConfig(steps_rows=384).steps_at(384)
            (3, 6)
        """
        rows = self._rows("steps_rows", "the steps")
        return 2 * self.steps if rows is not None and height >= rows else self.steps

    def _rows(self, name: str, what: str) -> int | None:
        """The rows field ``name`` (of `ROWS_FIELDS`), refused where it is still ``"auto"``."""
        rows = getattr(self, name)
        if rows == AUTO:
            raise ValueError(f"{name}='auto' is the adapter's choice, made at the wrapper's first call: take {what} "
                             "from the plan's config (tta.plan.config)")
        return rows

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (``torch.load(weights_only=True)`` and JSON read them back)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], **overrides: Any) -> TTAConfig:
        """The config saved by `to_dict`, with ``overrides`` applied. A field that ``data`` lacks because it
        was saved before the field existed takes the value it had then (`BEFORE_THE_FIELD`: e.g. no
        ``max_step`` means steps that were not shortened), any other missing field today's default; the runtime
        options a config saved while they were fields holds (`Runtime`'s) are not read, and the guard's fields
        stored each on its own (``guard`` a bool, `GUARD_FIELDS` beside it) are nested in its `Guard`.

        Raises:
            ValueError: an unknown key (naming it and the known ones), a runtime option among ``overrides``, or an
                invalid value.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"a TTA config must be a dict, got {type(data).__name__}")
        runtime = sorted(set(overrides) & RUNTIME_FIELDS)
        if runtime:
            raise ValueError(runtime_not_a_field(runtime))
        flat = sorted(set(overrides) & set(GUARD_FIELDS))
        if flat:
            raise ValueError(f"{', '.join(flat)}: a field of the guard; give guard=Guard({flat[0]}=...)")
        known = {f.name for f in fields(cls)}
        data = _nested_guard({k: v for k, v in data.items() if k not in RUNTIME_FIELDS})
        unknown = sorted(set(data) - known) + sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown TTA config key(s) {unknown}; known: {sorted(known)}")
        before = {k: v for k, v in BEFORE_THE_FIELD.items() if k not in GUARD_FIELDS}
        return cls(**{**before, **data, **overrides})


def _guard(guard: Any) -> Guard | None:
    """``TTAConfig.guard`` as given (a `Guard`, its fields as a dict, a bool or ``None``) as a `Guard` or ``None``."""
    if guard is None or isinstance(guard, Guard):
        return guard
    if isinstance(guard, bool):
        return Guard() if guard else None
    if isinstance(guard, Mapping):
        unknown = sorted(set(guard) - set(GUARD_FIELDS))
        if unknown:
            raise ValueError(f"guard: unknown field(s) {unknown}; known: {list(GUARD_FIELDS)}")
        return Guard(**guard)
    raise ValueError(f"guard must be a Guard (or a dict of its fields), True (Guard()) or None / False (plain "
                     f"steps), got {guard!r}")


def _nested_guard(data: dict[str, Any]) -> dict[str, Any]:
    """A stored config's guard as one setting: where it was stored flat (``guard`` a bool or missing, the fields of
    `GUARD_FIELDS` beside it), those fields (each as before it existed where missing) in a `Guard`, or ``None``
    for plain steps; a nested one as it is."""
    if not (isinstance(data.get("guard"), bool) or "guard" not in data or set(data) & set(GUARD_FIELDS)):
        return data
    if not isinstance(data.get("guard", False), bool):
        raise ValueError(f"a TTA config holds its guard either as one setting or as its fields "
                         f"{list(GUARD_FIELDS)} beside guard=True/False, not both: {data}")
    flat = {k: data.get(k, BEFORE_THE_FIELD[k]) for k in GUARD_FIELDS}
    rest = {k: v for k, v in data.items() if k not in GUARD_FIELDS}
    return {**rest, "guard": Guard(**flat) if data.get("guard", BEFORE_THE_FIELD["guard"]) else None}


def loss_top_k(photo_loss: object) -> int | None:
    """The ``top_k`` of a photometric loss (an int attribute), or ``None`` when it has none: what a config built
    around the loss takes for its own ``top_k``."""
    top_k = getattr(photo_loss, "top_k", None)
    return top_k if _is_int(top_k) else None
