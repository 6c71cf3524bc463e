"""Functional-parameter helpers shared by TTAWrapper and MetaAuxTrainer (private)."""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn
from torch.func import functional_call

from .adapters.base import ModelAdapter

ParamSpec = str | Sequence[str] | None

# Modules that must keep their inference behaviour while the rest of the model runs in training mode:
# normalisation layers use (and never update) their running statistics, dropout stays off.
_FROZEN_MODE_TYPES: tuple[type, ...] = (
    nn.modules.batchnorm._BatchNorm,
    nn.modules.instancenorm._InstanceNorm,
    nn.modules.dropout._DropoutNd,
    nn.AlphaDropout,
    nn.FeatureAlphaDropout,
)


def select_parameter_names(model: nn.Module, params: ParamSpec) -> list[str]:
    """Names of the parameters that adapt.

    * ``None``: every parameter with ``requires_grad`` (all of them for a freshly built model);
    * a string: a regular expression, matched with :func:`re.search` against each parameter's full name;
    * a sequence of strings: each is a parameter name or a module prefix (``"reg.stage3"`` selects
      ``reg.stage3.*``), as peft's ``target_modules``.

    Raises:
        ValueError: a pattern or name that selects nothing, listing some available names.
    """
    named = dict(model.named_parameters())
    if not named:
        raise ValueError(f"{type(model).__name__} has no parameters to adapt")
    if params is None:
        names = [n for n, p in named.items() if p.requires_grad]
        if not names:
            raise ValueError(f"every parameter of {type(model).__name__} has requires_grad=False; pass params=")
        return names
    hint = ", ".join(list(named)[:8]) + (", ..." if len(named) > 8 else "")
    if isinstance(params, str):
        try:
            rx = re.compile(params)
        except re.error as e:
            raise ValueError(f"params={params!r} is not a valid regular expression: {e}") from None
        names = [n for n in named if rx.search(n)]
        if not names:
            raise ValueError(f"params={params!r} matches no parameter of {type(model).__name__} (names: {hint})")
        return names
    names: list[str] = []
    for entry in params:
        if not isinstance(entry, str):
            raise ValueError(f"params entries must be strings (names or module prefixes), got {entry!r}")
        hits = [n for n in named if n == entry or n.startswith(entry + ".")]
        if not hits:
            raise ValueError(f"params entry {entry!r} names no parameter or module of {type(model).__name__} "
                             f"(names: {hint})")
        names.extend(h for h in hits if h not in names)
    return names


@contextmanager
def adaptation_mode(model: nn.Module) -> Iterator[None]:
    """Run ``model`` in training mode with normalisation and dropout layers in eval mode; restore every
    module's ``training`` flag afterwards, also on error.

    Training mode avoids the in-place eval-mode paths of public MVS code that break autograd; normalisation
    layers keep their running statistics (used, never updated), as at inference.
    """
    flags = [(m, m.training) for m in model.modules()]
    try:
        model.train()
        for m in model.modules():
            if isinstance(m, _FROZEN_MODE_TYPES):
                m.eval()
        yield
    finally:
        for m, flag in flags:
            m.training = flag


def call_with(
    model: nn.Module,
    adapter: ModelAdapter,
    tensors: dict[str, Tensor],
    imgs: Tensor,
    proj_matrices: Any,
    depth_values: Tensor,
    kwargs: dict[str, Any],
) -> dict:
    """Run the model through the adapter with ``tensors`` (parameters and buffers) substituted."""

    def model_fn(*args: Any, **kw: Any) -> Any:
        return functional_call(model, tensors, args, kw, strict=False)

    return adapter.call(model_fn, imgs, proj_matrices, depth_values, **kwargs)


def check_step_settings(steps_name: str, steps: object, lr_name: str, lr: object, model_views: object) -> None:
    """Constructor checks shared by TTAWrapper and MetaAuxTrainer."""
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
        raise ValueError(f"{steps_name} must be an int >= 0, got {steps!r}")
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"{lr_name} must be a finite float > 0, got {lr!r}")
    if model_views is not None and (not isinstance(model_views, int) or model_views < 2):
        raise ValueError(f"model_views must be an int >= 2 (reference + sources) or None, got {model_views!r}")


def all_finite(tensors: Sequence[Tensor]) -> bool:
    if not tensors:
        return True
    return bool(torch.stack([torch.isfinite(t).all() for t in tensors]).all())
