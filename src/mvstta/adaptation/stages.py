"""The adapter that scores a config's ``photo_stages``."""

from __future__ import annotations

import copy

from ..adapters import CascadeAdapter, ModelAdapter
from ..adapters.expectation import ExpectationDepth

__all__ = ["scored_stages", "with_photo_stages"]


def with_photo_stages(adapter: ModelAdapter | None, stages: list[str] | None) -> ModelAdapter | None:
    """The adapter that scores ``stages`` (a config's ``photo_stages``): a `CascadeAdapter` (a copy of the
    given one, e.g. `GeoMVSNetAdapter`, with those stages), inside `ExpectationDepth` where
    the backbone needs one."""
    if stages is None:
        return adapter
    if adapter is None:
        return CascadeAdapter(stages=stages)
    if isinstance(adapter, ExpectationDepth):
        return ExpectationDepth(with_photo_stages(adapter.inner, stages))
    if isinstance(adapter, CascadeAdapter) and (adapter.stages is None or adapter.stages == list(stages)):
        staged = copy.copy(adapter)
        staged.stages, staged.stage_weights = list(stages), None
        return staged
    have = f"scores {adapter.stages}" if getattr(adapter, "stages", None) else "has no stages"
    raise ValueError(f"photo_stages={stages}: the adapter ({type(adapter).__name__}) {have}; set the stages on it "
                     "and leave photo_stages None")


def scored_stages(adapter: ModelAdapter) -> list[str] | None:
    """The stages an adapter (or the one an `ExpectationDepth` wraps) scores; ``None``: the final depth."""
    inner = getattr(adapter, "inner", None)
    return getattr(adapter, "stages", None) or (getattr(inner, "stages", None) if inner is not None else None)
