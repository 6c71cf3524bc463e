"""The guard (private): the policy by which `run` keeps a step only if it does
not raise the photometric loss (``TTAConfig.guard``).

A rejected candidate is retried at a smaller step size (backtracking). The guard decides; the loop computes.
A change of the loss within `NOISE` of its magnitude is no change: the same step's loss can differ by a few
float32 units in the last place with the order of a reduction (another thread schedule, another process count),
so a decision there would follow the schedule, not the step.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import TTAConfig

#: the relative change of the loss the guard treats as no change (about 8 float32 units in the last place)
NOISE = 1e-6


@dataclass(frozen=True)
class Guard:
    """When a candidate step is kept, and at which step sizes it is tried.

    Attributes:
        backtracks: retries of a rejected candidate, each at ``backtrack_factor`` times the last step size.
        backtrack_factor: the step-size factor per retry, in (0, 1).
        max_coverage_drop: a candidate is also rejected when the share of scored reference pixels that some
            source view sees falls by more than this (``None``: not checked).
        sufficient_decrease: a candidate must also lower the loss by at least this share of the decrease the
            gradient predicts (`predicted_decrease`).

    Examples:
        >>> guard = Guard.of(TTAConfig())
        >>> list(guard.scales())
        [1.0, 0.5, 0.25, 0.125]
        >>> guard.judge(1.0, 0.9, coverage=(0.8, 0.8), needed=0.0)
        (True, False)
        >>> guard.judge(1.0, 1.1, coverage=(0.8, 0.8), needed=0.0)  # the loss rose: rejected, harmful
        (False, True)
        >>> guard.judge(1.0, 1.0000005, coverage=(0.8, 0.8), needed=0.0)  # within NOISE: no change, kept
        (True, False)
    """

    backtracks: int
    backtrack_factor: float
    max_coverage_drop: float | None
    sufficient_decrease: float

    @classmethod
    def of(cls, config: TTAConfig) -> Guard | None:
        """The guard ``config`` asks for, or ``None`` for plain steps."""
        if not config.guard:
            return None
        return cls(config.backtracks, config.backtrack_factor, config.max_coverage_drop, config.sufficient_decrease)

    @property
    def needs_coverage(self) -> bool:
        """Whether `judge` reads the covered share (the loop must then measure it)."""
        return self.max_coverage_drop is not None

    def scales(self) -> Iterator[float]:
        """The step-size factor of each try of one step: 1, then each backtrack's."""
        scale = 1.0
        for _ in range(self.backtracks + 1):
            yield scale
            scale *= self.backtrack_factor

    def needed(self, params: Mapping[str, Tensor], cand: Mapping[str, Tensor], grads: Sequence[Tensor]) -> float:
        """The decrease a candidate must reach (0 without ``sufficient_decrease``)."""
        return self.sufficient_decrease and self.sufficient_decrease * predicted_decrease(params, cand, grads)

    def judge(self, value: float, cand_value: float, *, coverage: tuple[float | None, float | None],
              needed: float) -> tuple[bool, bool]:
        """``(kept, harmful)`` for a candidate with a finite loss ``cand_value`` from an iterate at ``value``;
        ``coverage`` the covered shares ``(at the iterate, at the candidate)`` where measured. Harmful: the loss
        rose by more than `NOISE` of its magnitude or the covered area shrank (not: the loss fell too little)."""
        before, after = coverage
        shrank = not (self.max_coverage_drop is None or before is None or after is None
                      or after >= before - self.max_coverage_drop)
        noise = NOISE * max(abs(value), abs(cand_value))
        harmful = cand_value > value + noise or shrank
        return cand_value <= value - needed + noise and not harmful, harmful


def predicted_decrease(params: Mapping[str, Tensor], cand: Mapping[str, Tensor], grads: Sequence[Tensor]) -> float:
    """``<g, params - cand>``: the decrease of the loss its first-order model predicts for the step (``lr |g|^2``
    for plain SGD, whatever the step rule or per-tensor step sizes)."""
    with torch.no_grad():
        return float(sum((g * (p - c)).sum() for p, c, g in zip(params.values(), cand.values(), grads)))
