"""Expectation depth in place of winner-take-all depth, so that photometric gradients reach the model."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

from ..geometry.cameras import stage_keys
from ..losses.primary import expectation_depth
from .auto import auto_adapter
from .base import ModelAdapter, ModelFn

__all__ = ["ExpectationDepth"]


def _inner_call(name: str, at: int) -> Callable[..., Any]:
    """The contract's call ``name`` of the wrapped adapter (the one the camera layout picks where none was given;
    ``at``: where ``proj_matrices`` is among the call's arguments)."""

    def call(self: ExpectationDepth, *args: Any, **kwargs: Any) -> Any:
        return getattr(self._inner(args[at]), name)(*args, **kwargs)

    call.__name__, call.__doc__ = name, f"The wrapped adapter's `{name}` (`ModelAdapter.{name}`)."
    return call


def _inner_attribute(name: str) -> property:
    """The contract's attribute ``name`` of the wrapped adapter (the base class's where none was given)."""
    return property(lambda self: getattr(self.inner if self.inner is not None else ModelAdapter, name),
                    doc=f"The wrapped adapter's ``{name}`` (`ModelAdapter`'s where none was given).")


class ExpectationDepth(ModelAdapter):
    """Wrap an adapter and replace winner-take-all depth by ``sum(prob_volume * depth_values, 1)``.

    Classification heads (TransMVSNet, GeoMVSNet, MVSFormer++ in train mode) compute depth by argmax and
    gather, which has no gradient; the photometric loss then cannot adapt anything. After the model runs,
    every output level that holds ``prob_volume`` ``(B, D, h, w)`` and ``depth_values`` (``(B, D, h, w)`` or
    ``(B, D)``), the top level and each ``stageK`` dict, gets ``depth`` replaced by the expectation; the
    original is kept as ``depth_argmax``. When the top level has no probability volume its ``depth`` becomes
    the last stage's new depth. The model's internals (e.g. hypotheses of the next stage) are unchanged.
    Where the inner adapter says the model sharpens a stage's distribution by a temperature ``t`` before its
    expectation (``stage_temperatures``, e.g. MVSFormer++'s ``tmp``), that stage's depth is the expectation
    under ``softmax(t * logits)`` (the logits ``prob_volume_pre`` where the model returns them, else
    ``log(prob_volume)``), as the model's own eval-mode depth.

    Args:
        adapter: the adapter of the model's layout; ``None`` chooses it from the inputs (`auto_adapter`).

    Examples:
        >>> from mvstta import CascadeAdapter
        >>> adapter = ExpectationDepth()          # layout chosen at the first call
        >>> adapter = ExpectationDepth(CascadeAdapter(stages=["stage1", "stage2"]))
    """

    def __init__(self, adapter: ModelAdapter | None = None) -> None:
        self.inner = adapter

    def _inner(self, proj_matrices: Any) -> ModelAdapter:
        return self.inner if self.inner is not None else auto_adapter(proj_matrices)

    def call(self, model: ModelFn, imgs: Tensor, proj_matrices: Any, depth_values: Tensor, **kwargs: Any) -> dict:
        inner = self._inner(proj_matrices)
        out = dict(inner.call(model, imgs, proj_matrices, depth_values, **kwargs))
        temperatures = getattr(inner, "stage_temperatures", None) or {}
        last_stage, last_key = None, None
        for key in stage_keys(out):
            level = out[key]
            if isinstance(level, Mapping) and "prob_volume" in level and "depth_values" in level:
                level = dict(level)
                level["depth_argmax"] = level.get("depth")
                level["depth"] = _expectation(level, temperatures.get(key, 1.0))
                out[key] = level
                last_stage, last_key = level, key
        if "prob_volume" in out and "depth_values" in out:
            out["depth_argmax"] = out.get("depth")
            out["depth"] = _expectation(out, temperatures.get(last_key, 1.0))
        elif last_stage is not None:
            out["depth_argmax"] = out.get("depth")
            out["depth"] = last_stage["depth"]
        else:
            raise ValueError(
                "ExpectationDepth found no 'prob_volume' with 'depth_values' in the model outputs "
                f"(keys {sorted(out)}); the model must return them at the top level or per stage"
            )
        return out

    # the contract's calls that follow the camera layout, and its attributes: the inner adapter's
    select_views = _inner_call("select_views", 0)
    camera_sets = _inner_call("camera_sets", 0)
    photo_targets = _inner_call("photo_targets", 1)
    validate = _inner_call("validate", 1)
    rescale = _inner_call("rescale", 0)
    recipe = _inner_call("recipe", 1)
    size_multiple = _inner_attribute("size_multiple")
    adapt_in_own_mode = _inner_attribute("adapt_in_own_mode")
    shortcuts = _inner_attribute("shortcuts")

    def split(self, model: Any, adapted: Any) -> Any:
        return self.inner.split(model, adapted) if self.inner is not None else super().split(model, adapted)

    def truncation(self, model: Any) -> Any:
        return self.inner.truncation(model) if self.inner is not None else None

    def resume(self, model: Any, prefix: Any, outputs: Mapping) -> Any:
        """The inner adapter's resume with the model's own depths put back (``depth_argmax``): the model's
        later stages centre their hypotheses on those, not on the expectation."""
        if self.inner is None:
            return None
        raw = {k: ({**{n: t for n, t in v.items() if n != "depth_argmax"}, "depth": v["depth_argmax"]}
                   if isinstance(v, Mapping) and "depth_argmax" in v else v) for k, v in outputs.items()}
        return self.inner.resume(model, prefix, raw)


def _expectation(level: Mapping, temperature: float) -> Tensor:
    """``sum(softmax(t * logits) * depth_values, 1)`` of an output level (``t = 1``: its ``prob_volume``)."""
    prob = level["prob_volume"]
    if temperature != 1.0:
        logits = level.get("prob_volume_pre")
        logits = torch.log(prob.clamp_min(torch.finfo(prob.dtype).tiny)) if logits is None else logits
        prob = torch.softmax(logits * temperature, dim=1)
    return expectation_depth(prob, level["depth_values"])
