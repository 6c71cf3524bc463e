"""Vectorised meta-iterations: the per-sample inner loops of a meta-batch as one batched computation.

`MetaAuxTrainer` (``vectorize=True``) runs the same functional steps as its per-sample loop,
`InnerLoop`'s ``outputs``, ``loss`` and ``update``, inside ``torch.func.vmap`` over
the samples, so that the model runs once per step on the whole meta-batch with per-sample parameters. It needs
a model, adapter and losses without data-dependent Python control flow or in-place updates of unbatched buffers
(e.g. batch norm in training mode); where ``vmap`` refuses them the trainer falls back to the loop.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.func import vmap

from .._checks import input_checks
from .._nested import map_nested
from ..adapters.base import ModelAdapter, ModelSplit
from ..config import TTAConfig
from .modes import FROZEN_MODE_TYPES
from .parameters import theta_and_fixed
from .steps import InnerLoop
from .task import prepare, with_shared_prefix


def batched_tensors(batch: Mapping, size: int) -> dict[str, Any]:
    """The entries of ``batch`` that are tensors (or mappings of tensors) with leading dimension ``size``: what
    ``vmap`` maps over. Other entries (scene names, scalars) are left out."""

    def ok(x: Any) -> bool:
        if isinstance(x, Mapping):
            return bool(x) and all(ok(v) for v in x.values())
        return isinstance(x, Tensor) and x.dim() > 0 and x.shape[0] == size

    return {k: v for k, v in batch.items() if ok(v)}


def shared_split(adapter: ModelAdapter, model: nn.Module, adapted: Sequence[str]) -> ModelSplit | None:
    """The split (`split`) whose prefix meta-training may compute once per sample and
    share between the inner and the outer forward passes, or ``None``. Not while a normalisation or dropout layer
    is in training mode: each forward pass would update running statistics or draw a mask, and sharing would
    change how many."""
    if any(m.training for m in model.modules() if isinstance(m, FROZEN_MODE_TYPES)):
        return None
    return adapter.split(model, list(adapted))


def meta_losses(model: nn.Module, photo_loss: nn.Module, primary_loss: Callable[[Mapping, Mapping], Tensor],
                adapter: ModelAdapter, batch: Mapping, inner: TTAConfig, param_names: list[str],
                step_sizes: Mapping[str, Any] | None, first_order: bool, at_start: bool = False
                ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per sample of ``batch``: the primary loss after the inner steps ``(B,)``, the photometric loss before each
    step ``(B, steps)``, whether that step was taken ``(B, steps)``, and the primary loss at ``theta`` ``(B,)``
    with ``at_start`` (zeros without it). A non-finite loss or gradient leaves the sample's parameters where
    they were, as the loop stops there; but its graph then holds NaN, which a backward pass would carry into
    ``theta``'s gradient: the trainer reruns such a meta-batch in the loop.
    Differentiable back to ``theta`` (the model's parameters), through the inner steps unless ``first_order``.
    """
    theta, fixed = theta_and_fixed(model, param_names, detached=False)
    B = batch["imgs"].shape[0]
    split = shared_split(adapter, model, param_names)

    def per_sample(theta: dict[str, Tensor], data: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        sample = map_nested(lambda t: t[None], data)  # the batch dimension vmap took away, of size 1
        with input_checks(False):  # the trainer validated the whole batch; checks would branch on data
            task = prepare(adapter, sample["imgs"], sample["proj_matrices"], sample["depth_values"],
                           sample.get("model_kwargs"), inner.model_views)
            task = with_shared_prefix(task, split)
        # no data-dependent finiteness check: non-finite steps are masked below instead
        loop = InnerLoop.from_config(model, photo_loss, task, inner, guarded=False, step_sizes=step_sizes,
                                     fixed=fixed, check_finite=False)

        phi, values, taken = loop.run_masked(theta, inner.steps_at(task.imgs.shape[-2]), first_order=first_order)
        primary = primary_loss(loop.outputs(phi), sample)
        start = primary_loss(loop.outputs(theta), sample) if at_start else primary.new_zeros(())
        empty = primary.new_zeros(0)
        return (primary, torch.stack(values) if values else empty,
                torch.stack(taken) if taken else empty.bool(), start)

    return vmap(per_sample, in_dims=(None, 0), randomness="error")(theta, batched_tensors(batch, B))
