"""Guarded adaptation steps (private): a step is kept only if it does not raise the photometric loss.

A rejected candidate is retried at a smaller step size (backtracking); the last candidate is evaluated in the
model's own mode without a graph, so that when it is kept its output is the prediction. Used by
:class:`~mvstta.TTAWrapper` (``TTAConfig.guard``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._functional import Modes
from ._inner_loop import NONFINITE, OK, InnerLoop, Steps, leaves
from .config import TTAConfig


def guarded_steps(loop: InnerLoop, modes: Modes, config: TTAConfig, start: dict[str, Tensor]) -> Steps:
    """Up to ``config.steps`` steps from ``start`` that never raise the photometric loss (nor shrink the covered
    area by more than ``config.max_coverage_drop``, nor lower it by less than ``config.sufficient_decrease`` times
    the decrease the gradient predicts); a candidate's loss is computed anyway, for the next step's gradient, and
    its backward pass only when it is kept. A step rejected with all its backtracks ends the run at the best
    iterate (the next step would start from the same point with the same gradient).

    Returns the kept iterates with the loss before each step (``Steps``): ``final`` the loss of the last iterate
    (``None`` when the first gradient failed, ``status`` then says why), ``prediction`` the last candidate's
    output (in the model's own modes) when it was kept. The coverage check needs ``loop`` built with
    ``track_coverage`` where ``config.max_coverage_drop`` is set.
    """
    c, res = config, Steps([start])
    value, grads, res.status = loop.gradient(leaves(start))
    coverage = loop.coverage
    if res.status != OK:
        res.losses.append(value)
        res.nonfinite = res.status == NONFINITE
        return res
    for k in range(c.steps):
        last = k == c.steps - 1  # the last candidate needs its loss, not its gradient
        scale = 1.0
        for _ in range(c.backtracks + 1):
            cand = {n: t.detach() for n, t in loop.update(res.params[-1], grads, scale).items()}
            if last:
                c_out, c_value = evaluate(loop, modes, cand)
                c_grads, c_status = None, (OK if math.isfinite(c_value) else NONFINITE)
            else:
                cand = leaves(cand)
                c_loss, c_value, c_status = loop.evaluate(cand)
            needed = c.sufficient_decrease and c.sufficient_decrease * predicted_decrease(res.params[-1], cand,
                                                                                          grads)
            harmful = c_value > value or not (
                coverage is None or loop.coverage is None or loop.coverage >= coverage - c.max_coverage_drop)
            accepted = c_status == OK and c_value <= value - needed and not harmful
            if accepted and not last:  # the backward only for a candidate that is kept
                c_grads, c_status = loop.backward(c_loss, cand)
                accepted = c_status == OK
            if accepted:
                break
            res.nonfinite |= c_status == NONFINITE
            res.rejected += 1
            res.harmful |= c_status == OK and harmful  # the loss rose, or the area shrank (not: fell too little)
            scale *= c.backtrack_factor
        else:  # every retry was rejected: stay at the best iterate
            break
        res.losses.append(value)
        res.params.append({n: t.detach() for n, t in cand.items()})
        res.scales.append(scale)
        value, grads, coverage = c_value, c_grads, loop.coverage
        res.prediction = c_out if last else None
    res.final = value
    return res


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
