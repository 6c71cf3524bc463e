"""Guarded adaptation steps (private): a step is kept only if it does not raise the photometric loss.

A rejected candidate is retried at a smaller step size (backtracking); the last candidate is evaluated in the
model's own mode without a graph, so that when it is kept its output is the prediction. Used by
:class:`~mvstta.TTAWrapper` (``TTAConfig.guard``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from ._functional import Modes
from ._inner_loop import NONFINITE, OK, InnerLoop
from .config import TTAConfig


def guarded_steps(loop: InnerLoop, modes: Modes, config: TTAConfig, history: list[dict[str, Tensor]],
                  losses: list[float], report: dict, step_ok: Callable[[str, dict], bool],
                  warn: Callable[[str], None]) -> tuple[dict | None, float | None]:
    """Up to ``config.steps`` steps from ``history[-1]`` that never raise the photometric loss (nor shrink the
    covered area by more than ``config.max_coverage_drop``, nor lower it by less than ``config.sufficient_decrease``
    times the decrease the gradient predicts); a candidate's loss is computed anyway, for the
    next step's gradient, and its backward pass only when it is kept.

    Appends each kept iterate to ``history`` and the loss before it to ``losses``; counts rejections and step
    scales in ``report``; ``step_ok(status, report)`` judges the first gradient, ``warn("rejected")`` is called
    when a step was rejected because the loss rose or the covered area shrank (a step that lowered the loss too
    little is routine backtracking). Returns ``(the last candidate's output, when kept, or
    None; the loss of the last iterate, or None when the first gradient failed)``.
    """
    c = config
    loop.track_coverage = c.max_coverage_drop is not None
    value, grads, status = loop.gradient(leaves(history[-1]))
    coverage = loop.coverage
    if not step_ok(status, report):
        losses.append(value)
        return None, None
    out = None
    for k in range(c.steps):
        last = k == c.steps - 1  # the last candidate needs its loss, not its gradient
        scale = 1.0
        for _ in range(c.backtracks + 1):
            cand = {n: t.detach() for n, t in loop.update(history[-1], grads, scale).items()}
            if last:
                c_out, c_value = evaluate(loop, modes, cand)
                c_grads, c_status = None, (OK if math.isfinite(c_value) else NONFINITE)
            else:
                cand = leaves(cand)
                c_loss, c_value, c_status = loop.evaluate(cand)
            needed = c.sufficient_decrease and c.sufficient_decrease * predicted_decrease(history[-1], cand, grads)
            harmful = c_value > value or not (
                coverage is None or loop.coverage is None or loop.coverage >= coverage - c.max_coverage_drop)
            accepted = c_status == OK and c_value <= value - needed and not harmful
            if accepted and not last:  # the backward only for a candidate that is kept
                c_grads, c_status = loop.backward(c_loss, cand)
                accepted = c_status == OK
            if accepted:
                break
            report["nonfinite"] |= c_status == NONFINITE
            report["rejected"] += 1
            if c_status == OK and harmful:  # the loss rose, or the covered area shrank (not: fell too little)
                warn("rejected")
            scale *= c.backtrack_factor
        else:  # every retry was rejected: stay at the best iterate
            break
        losses.append(value)
        history.append({n: t.detach() for n, t in cand.items()})
        report["step_scales"].append(scale)
        value, grads, coverage = c_value, c_grads, loop.coverage
        out = c_out if last else None
    return out, value


def predicted_decrease(params: dict[str, Tensor], cand: dict[str, Tensor], grads: list[Tensor]) -> float:
    """``<g, params - cand>``: the decrease of the loss its first-order model predicts for the step (``lr |g|^2``
    for plain SGD, whatever the step rule or per-tensor step sizes)."""
    with torch.no_grad():
        return float(sum((g * (p - c)).sum() for p, c, g in zip(params.values(), cand.values(), grads)))


def evaluate(loop: InnerLoop, modes: Modes, params: dict[str, Tensor]) -> tuple[dict, float]:
    """``(output, loss)`` at ``params`` with the model in its own modes and no graph: a candidate prediction."""
    with modes.own(), torch.no_grad():
        out = loop.outputs(params)
        loss = loop.loss(out)
    return out, (math.nan if loss is None or not bool(torch.isfinite(loss)) else float(loss))


def leaves(params: dict[str, Tensor]) -> dict[str, Tensor]:
    """Detached copies that require grad: the leaves of one step's graph."""
    return {k: v.detach().requires_grad_(True) for k, v in params.items()}
