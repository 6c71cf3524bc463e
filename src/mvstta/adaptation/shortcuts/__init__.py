"""The steps' shortcuts for a model that offers none (private): what the reference models' ``adaptation_split``,
``adaptation_stop`` and ``adaptation_resume`` give, for code that cannot be changed, through its modules' calls.

A `Route` is found once per model and input layout (`offer`), from the model's own calls in one recorded forward
pass, and is kept only where it reproduces the model's outputs:

* **cached**: the outermost calls that finish before the first call of a module owning an adapted parameter (the
  public models' feature extractors, and the module-level functions their ``forward`` methods call by name, such
  as stage 1's ``homo_warping``) run once per sample; every step gets their outputs back for the same inputs (the
  same tensors, or equal values) instead of running them;
* **stops**: where a scored stage's output dict comes from (the module call that returns it, e.g. the public
  CasMVSNet's ``DepthNet``'s first call, GeoMVSNet's ``StageNet``, MVSFormer++'s ``fusions[0]``): the steps end
  the forward pass there, once every scored stage exists;
* **resume**: the prediction gets the kept candidate's stage outputs back from those calls instead of computing
  them again.

Each module's ``forward`` (each function's name in its module) is replaced while a call needs it (also a
``module.forward(...)`` that bypasses hooks), only for the thread that adapts, and restored afterwards, also on
error.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from torch import nn

from ...adapters.base import ModelAdapter, ModelSplit
from ...geometry.cameras import stage_keys
from ..parameters import SHORTCUTS, STOP
from ..stages import scored_stages
from .calls import Route, prefix
from .search import find_plan

__all__ = ["Offer", "Route", "offer", "routes"]


class Offer(NamedTuple):
    """What the steps may use: the split (computed once per sample), the keyword arguments that stop the steps'
    forward passes after the scored stages, and the resume (prefix, outputs) -> prefix of the prediction."""

    split: ModelSplit | None
    stop: Mapping[str, Any] | None
    resume: Callable[[Any, Mapping], Any]


def offer(adapter: ModelAdapter, model: nn.Module, adapted: Sequence[str], task: Any, modes: Any) -> Offer:
    """The adapter's own split, truncation and resume where it offers a split or the model has its own
    (``adaptation_split``, as the reference models); else, where the adapter allows it
    (``ModelAdapter.shortcuts``), the `Route` found for this model and layout."""
    split = adapter.split(model, adapted)
    own = split is not None or callable(getattr(model, "adaptation_split", None))
    if own or not getattr(adapter, "shortcuts", False):
        return Offer(split, adapter.truncation(model), lambda cache, out: adapter.resume(model, cache, out))
    plan = _plan(model, adapter, list(adapted), task, modes)
    if plan is None:
        return Offer(None, adapter.truncation(model), lambda cache, out: None)
    return Offer(ModelSplit(lambda imgs, proj, dv: prefix(plan, model, adapter, imgs, proj, dv, task.kwargs),
                            SHORTCUTS), {STOP: True} if plan.stops else None,
                 lambda cache, out: cache.resumed(out) if plan.resume else None)


#: per model, the `Route` (or ``None``) of each input layout: it follows the model's structure, found once
_PLANS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def routes(model: nn.Module) -> list[Route | None]:
    """The routes found for ``model`` so far, one per input layout (``None`` where none was kept): what the steps
    compute once and where they stop."""
    return list(_PLANS.get(model, {}).values())


def _plan(model: nn.Module, adapter: ModelAdapter, adapted: list[str], task: Any, modes: Any) -> Route | None:
    stages = scored_stages(adapter)
    key = (type(adapter), type(getattr(adapter, "inner", None)), repr(stages), bool(adapter.adapt_in_own_mode),
           tuple(adapted),
           tuple(task.model_imgs.shape), task.model_imgs.dtype, str(task.model_imgs.device),
           tuple(task.depth_values.shape), tuple(stage_keys(task.model_proj)) if isinstance(task.model_proj, Mapping)
           else (), tuple(sorted(task.kwargs)))
    plans = _PLANS.setdefault(model, {})
    if key not in plans:  # nothing to look for where every parameter adapts and the final depth is scored
        fixed = any(n not in set(adapted) for n, _ in model.named_parameters())
        plans[key] = find_plan(model, adapter, adapted, task, modes, stages) if fixed or stages else None
    return plans[key]
