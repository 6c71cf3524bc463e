"""The step of the adaptation steps: ``phi <- phi - alpha * g`` (or relative to each tensor's norm), each tensor's
step bounded relative to the tensor."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["UNMOVED", "StepRule", "plain"]

#: why a step moved nothing (`StepRule.why_unmoved`): every adapted tensor's gradient is zero; some tensors with a
#: gradient have zero norm, which the relative bound ``max_step * |p|`` gives no step (and the others' steps are
#: below their floating-point resolution); every step is below its tensor's floating-point resolution
UNMOVED = ("zero_gradient", "zero_norm", "below_resolution")


def plain(tensors: Sequence[Tensor]) -> bool:
    """Tensors of one dtype on one device, none ``vmap``-batched nor needing a graph: what ``torch._foreach`` ops
    take at once (they have no batching rule, and their results are stacked)."""
    return len({(t.dtype, t.device) for t in tensors}) == 1 and not any(
        t.requires_grad or torch._C._functorch.is_batchedtensor(t) for t in tensors)


class StepRule:
    """How one step moves the adapted parameters.

    Args:
        model: the user's module (its parameters give the weight scale of a zero-norm tensor's bound).
        lr: the step size ``alpha``.
        step_sizes: per-tensor step sizes (floats, or tensors that meta-training differentiates) in place of
            ``lr`` for the names they hold.
        rule: ``"sgd"`` (``p - a g``) or ``"relative"`` (``p - a |p| g / |g|``, norms per tensor).
        max_step: each tensor's step is shortened to at most ``max_step * |p|`` (``None``: not shortened); for a
            tensor of zero norm, relative to its module's weight scale (`bound_norms`).
    """

    def __init__(self, model: nn.Module, lr: float, step_sizes: Mapping[str, Any] | None = None, rule: str = "sgd",
                 max_step: float | None = None) -> None:
        self.model, self.lr, self.rule, self.max_step = model, float(lr), rule, max_step
        self.step_sizes = dict(step_sizes or {})
        self._siblings: dict[str, list[str]] = {}  # per adapted tensor, the other parameters of its module

    def update(self, params: Mapping[str, Tensor], grads: Sequence[Tensor], scale: float = 1.0
               ) -> dict[str, Tensor]:
        """``params`` moved against ``grads`` by the rule (each step at most ``max_step`` of its tensor's norm),
        times ``scale``."""
        if self.rule == "sgd" and not self.step_sizes and plain([*params.values(), *grads]):
            return self._update_foreach(params, grads, scale)
        new = {}
        refs = (self.bound_norms(params, [p.norm() for p in params.values()], list(params))
                if self.max_step is not None else [])
        for i, ((name, p), g) in enumerate(zip(params.items(), grads)):
            tiny = torch.finfo(g.dtype).tiny
            if self.rule == "relative":
                g_norm = g.norm()
                g = torch.where(g_norm > 0, g * (p.norm() / g_norm.clamp_min(tiny)), g)
            step = self.step_sizes.get(name, self.lr) * g
            if self.max_step is not None:  # a trust region relative to the tensor: differentiable, no branch
                step = step * (self.max_step * refs[i] / step.norm().clamp_min(tiny)).clamp(max=1.0)
            new[name] = p - scale * step
        return new

    def bound_norms(self, params: Mapping[str, Tensor], norms: list[Tensor], names: Sequence[str]
                     ) -> list[Tensor]:
        """The norms the bound ``max_step`` is relative to: each tensor's own, or where that is zero (a
        zero-initialised bias) its module's weight scale, the RMS of the module's other parameters times the
        square root of the tensor's size (zero where they are zero too). Tensor operations only (no branch on a
        value), so it runs under ``vmap`` and keeps the graph of a nonzero norm."""
        own, out = dict(self.model.named_parameters()), list(norms)
        for name in set(names) - set(self._siblings):
            self._siblings[name] = [k for k in own if k != name and k.rpartition(".")[0] == name.rpartition(".")[0]]
        for i, (name, norm) in enumerate(zip(names, norms)):
            if values := [params[k] if k in params else own[k] for k in self._siblings[name]]:
                rms = torch.sqrt(sum((v.detach() ** 2).sum() for v in values) / sum(v.numel() for v in values))
                out[i] = torch.where(norm > 0, norm, (rms * params[name].numel() ** 0.5).to(norm.dtype))
        return out

    def _update_foreach(self, params: Mapping[str, Tensor], grads: Sequence[Tensor], scale: float
                        ) -> dict[str, Tensor]:
        """`update`'s plain steps as the same operations on every tensor at once (equal to the last bit):
        for test-time steps, where nothing needs a graph."""
        p, step = list(params.values()), torch._foreach_mul(list(grads), self.lr)
        if self.max_step is not None:
            tiny = torch.finfo(step[0].dtype).tiny
            own = list(torch._foreach_norm(p))
            if bool(torch.stack(own).eq(0).any()):  # a zero-initialised tensor: its module's weight scale
                own = self.bound_norms(params, own, list(params))
            norms = torch.stack(own), torch.stack(torch._foreach_norm(step))
            step = torch._foreach_mul(step, (self.max_step * norms[0] / norms[1].clamp_min(tiny)).clamp(max=1.0)
                                      .tolist())
        return dict(zip(params, torch._foreach_sub(p, torch._foreach_mul(step, scale))))

    def why_unmoved(self, params: Mapping[str, Tensor], grads: Sequence[Tensor]) -> str:
        """Which of `UNMOVED` explains a step from ``params`` along ``grads`` that moves nothing."""
        with torch.no_grad():
            moving = [n for (n, p), g in zip(params.items(), grads) if bool(g.abs().max() > 0)]
            if not moving:
                return "zero_gradient"
            if self.max_step is not None and any(
                    bool(self.bound_norms(params, [params[n].norm()], [n])[0] == 0) for n in moving):
                return "zero_norm"
        return "below_resolution"
