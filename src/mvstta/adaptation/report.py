"""What a wrapper says about its calls: each warning of `ADAPTATION_WARNINGS` at most once, and the guard's tally
over the calls (its warning once most steps asked were rejected)."""

from __future__ import annotations

import warnings

from .._checks import ADAPTATION_WARNINGS, UNMOVED_WHY
from .call import Adapted
from .steps import NO_CHANGE, NO_GRADIENT

__all__ = ["Warnings"]


class Warnings:
    """The warnings of one wrapper: what it has said, and the guard's tally (calls, steps asked, steps kept)."""

    def __init__(self) -> None:
        self.said: set[str] = set()
        self.tally = (0, 0, 0)

    def once(self, key: str, **numbers: int) -> None:
        """The warning ``key`` (with ``numbers`` filled in), unless this wrapper said it before."""
        if key not in self.said:
            self.said.add(key)
            warnings.warn(ADAPTATION_WARNINGS[key].format(**numbers), stacklevel=5)

    def say(self, result: Adapted) -> None:
        """The warnings a call's result calls for."""
        res, report = result.steps, result.output["tta"]
        if res is not None:
            if not (res.nonfinite or res.status in (NO_GRADIENT, NO_CHANGE)):  # the steps the guard let through
                calls, steps, kept = self.tally
                self.tally = (calls + 1, steps + res.asked, kept + res.taken)
                if res.harmful and 2 * self.tally[2] < self.tally[1]:
                    self.once("rejected", **dict(zip(("calls", "asked", "kept"), self.tally)))
            if res.status == NO_GRADIENT:
                self.once("no_gradient")
            if res.status == NO_CHANGE:
                self.once("no_change", why=UNMOVED_WHY[res.unmoved])
        if report["nonfinite"]:  # in the steps, or only in the prediction, which fell back a step
            self.once("nonfinite")
        if report["nonpositive_depth"] > 0:
            self.once("nonpositive_depth")
