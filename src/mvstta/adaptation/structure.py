"""The coarsest stage's cost regulariser of a model, found from its structure: the modules that receive that
stage's cost volumes and hold parameters its depth reaches (one forward pass with a graph and one backward pass,
once per model and input layout, kept beside the model).
"""

from __future__ import annotations

import weakref
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ..adapters.base import ModelAdapter
from ..geometry.cameras import stage_keys
from .modes import adaptation_mode
from .parameters import call_with
from .stages import scored_stages


def coarsest_regularizer(model: nn.Module, adapter: ModelAdapter, imgs: Tensor, proj_matrices: Any,
                         depth_values: Tensor, kwargs: Mapping[str, Any]) -> tuple[list[str], str | None]:
    """The module prefixes of the coarsest stage's cost regulariser, and that stage's key in the outputs
    (``None`` for a model without ``"stageK"`` outputs): the outermost submodules that receive 5-D
    tensors ``(B, C, D, h, w)`` at the coarsest depth map's ``(h, w)`` only (cost volumes of that stage; not the
    image stack, nor a module that every stage calls) and hold parameters that the coarsest stage's depth reaches.
    No prefix when there is none, e.g. a regulariser shared by every stage.

    Found by running the model once through ``adapter`` in adaptation mode (training mode, normalisation layers in
    eval mode) with every parameter replaced by a fresh leaf, so the module is not written to and parameters with
    ``requires_grad=False`` count too; one backward pass from the coarsest depth. Once per model and input layout:
    the answer follows the model's structure, so later calls (another wrapper around the model) return it without
    running the model.
    """
    key = _layout(adapter, imgs, proj_matrices, depth_values)
    found = _FOUND.setdefault(model, {})
    if key not in found:
        found[key] = _find_coarsest_regularizer(model, adapter, imgs, proj_matrices, depth_values, kwargs)
    prefixes, stage = found[key]
    return list(prefixes), stage


#: per model, `coarsest_regularizer`'s answer for each input layout (`_layout`): it follows the model's structure,
#: not its weights, so it is found once (a model that is garbage collected drops its entry)
_FOUND: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _layout(adapter: ModelAdapter, imgs: Tensor, proj_matrices: Any, depth_values: Tensor) -> tuple:
    """What `coarsest_regularizer`'s answer can depend on besides the model: the adapter (its class and the stages it
    scores), the inputs' shapes, dtype and device, and the camera layout's stages."""
    stages = tuple(stage_keys(proj_matrices)) if isinstance(proj_matrices, Mapping) else ()
    return (type(adapter), repr(scored_stages(adapter)), tuple(imgs.shape), imgs.dtype, str(imgs.device),
            tuple(depth_values.shape), stages)


def _find_coarsest_regularizer(model: nn.Module, adapter: ModelAdapter, imgs: Tensor, proj_matrices: Any,
                               depth_values: Tensor, kwargs: Mapping[str, Any]) -> tuple[list[str], str | None]:
    """`coarsest_regularizer`'s search, every time."""
    seen: dict[str, set[tuple[int, ...]]] = {}
    names = {m: n for n, m in model.named_modules() if n}

    def record(module: nn.Module, args: tuple, kw: dict) -> None:
        first = next((a for a in (*args, *kw.values()) if isinstance(a, Tensor)), None)
        if first is not None and first.dim() == 5 and module in names:
            seen.setdefault(names[module], set()).add(tuple(first.shape))

    leaves = {n: p.detach().requires_grad_(True) for n, p in model.named_parameters()}
    hooks = [m.register_forward_pre_hook(record, with_kwargs=True) for m in names]
    try:
        with torch.enable_grad():  # also inside the caller's no_grad
            with adaptation_mode(model, adapter.adapt_in_own_mode):
                out = call_with(model, adapter, leaves, imgs, proj_matrices, depth_values, kwargs)
            depths, key = _stage_depths(out)
            if not depths or not depths[0].requires_grad:
                return [], None
            reached = _reached(depths[0], leaves)
    finally:
        for h in hooks:
            h.remove()
    size = tuple(depths[0].shape[-2:])
    found = [n for n, shapes in seen.items()
             if all(s[-2:] == size and s != tuple(imgs.shape) for s in shapes)
             and any(p == n or p.startswith(n + ".") for p in reached)]
    found = [n for n in found if not any(n.startswith(o + ".") for o in found)]
    return found, key if found else None


def _stage_depths(out: Mapping) -> tuple[list[Tensor], str | None]:
    """Each stage's depth, coarse to fine (``out["stageK"]["depth"]``), and the coarsest stage's key; or the one
    ``out["depth"]`` and ``None``."""
    keys = [k for k in stage_keys(out) if isinstance(out[k], Mapping) and isinstance(out[k].get("depth"), Tensor)]
    if keys:
        return [out[k]["depth"] for k in keys], keys[0]
    return ([out["depth"]] if isinstance(out.get("depth"), Tensor) else []), None


def _reached(value: Tensor, leaves: Mapping[str, Tensor]) -> set[str]:
    """The names of the ``leaves`` that ``value`` depends on (through its graph)."""
    grads: Sequence[Tensor | None] = torch.autograd.grad(value.sum(), list(leaves.values()), allow_unused=True)
    return {n for n, g in zip(leaves, grads) if g is not None}
