"""Adapters between mvstta and MVS model families."""

from .base import (
    CascadeAdapter,
    ModelAdapter,
    PhotoTarget,
    ProjectionAdapter,
    auto_adapter,
    cascade_proj_matrices,
    compose_projection,
    decompose_projection,
)
from .expectation import ExpectationDepth

__all__ = ["CascadeAdapter", "ExpectationDepth", "ModelAdapter", "PhotoTarget", "ProjectionAdapter", "auto_adapter",
           "cascade_proj_matrices", "compose_projection", "decompose_projection"]
