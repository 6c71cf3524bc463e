"""The guard's decisions (private): whether `run` keeps a candidate step, by the settings of ``TTAConfig.guard``
(a `Guard`: a step is kept only if it does not raise the photometric loss).

A rejected candidate is retried at a smaller step size (backtracking, `Guard.scales`). The guard decides; the loop
computes.
A change of the loss within `NOISE` of its magnitude is no change: the same step's loss can differ by a few
float32 units in the last place with the order of a reduction (another thread schedule, another process count),
so a decision there would follow the schedule, not the step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from ..config import Guard

#: the relative change of the loss the guard treats as no change (about 8 float32 units in the last place)
NOISE = 1e-6


def needed(guard: Guard, params: Mapping[str, Tensor], cand: Mapping[str, Tensor], grads: Sequence[Tensor]) -> float:
    """The decrease a candidate must reach under ``guard`` (0 without ``sufficient_decrease``)."""
    return guard.sufficient_decrease and guard.sufficient_decrease * predicted_decrease(params, cand, grads)


def judge(guard: Guard, value: float, cand_value: float, *, coverage: tuple[float | None, float | None],
          needed: float) -> tuple[bool, bool]:
    """``(kept, harmful)`` for a candidate with a finite loss ``cand_value`` from an iterate at ``value``;
    ``coverage`` the covered shares ``(at the iterate, at the candidate)`` where measured, ``needed`` the decrease
    it must reach (`needed`). Harmful: the loss rose by more than `NOISE` of its magnitude or the covered area
    shrank by more than ``guard.max_coverage_drop`` (not: the loss fell too little).

    Examples:
        >>> judge(Guard(), 1.0, 0.9, coverage=(0.8, 0.8), needed=0.0)
        (True, False)
        >>> judge(Guard(), 1.0, 1.1, coverage=(0.8, 0.8), needed=0.0)  # the loss rose: rejected, harmful
        (False, True)
        >>> judge(Guard(), 1.0, 1.0000005, coverage=(0.8, 0.8), needed=0.0)  # within NOISE: no change, kept
        (True, False)
        >>> judge(Guard(), 1.0, 0.9, coverage=(0.8, 0.7), needed=0.0)  # the covered share fell by 0.1 > 0.01
        (False, True)
    """
    before, after = coverage
    shrank = not (guard.max_coverage_drop is None or before is None or after is None
                  or after >= before - guard.max_coverage_drop)
    noise = NOISE * max(abs(value), abs(cand_value))
    harmful = cand_value > value + noise or shrank
    return cand_value <= value - needed + noise and not harmful, harmful


def predicted_decrease(params: Mapping[str, Tensor], cand: Mapping[str, Tensor], grads: Sequence[Tensor]) -> float:
    """``<g, params - cand>``: the decrease of the loss its first-order model predicts for the step (``lr |g|^2``
    for plain SGD, whatever the step rule or per-tensor step sizes)."""
    with torch.no_grad():
        return float(sum((g * (p - c)).sum() for p, c, g in zip(params.values(), cand.values(), grads)))
