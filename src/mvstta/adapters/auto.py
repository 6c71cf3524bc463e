"""The adapter a camera input's layout implies, for a model given without one."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor

from .base import ModelAdapter
from .cascade import CascadeAdapter
from .projection import ProjectionAdapter

__all__ = ["auto_adapter"]


def auto_adapter(proj_matrices: Any) -> ModelAdapter:
    """Choose the adapter from the camera input's layout.

    * dict of per-stage ``(B, V, 2, 4, 4)``, or one ``(B, V, 2, 4, 4)`` tensor: `CascadeAdapter`;
    * ``(B, V, 4, 4)`` tensor: `ProjectionAdapter`.

    Raises:
        ValueError: for any other layout, with what was found.
    """
    if isinstance(proj_matrices, Mapping):
        return CascadeAdapter()
    if isinstance(proj_matrices, Tensor):
        if proj_matrices.dim() == 5 and tuple(proj_matrices.shape[2:]) == (2, 4, 4):
            return CascadeAdapter()
        if proj_matrices.dim() == 4 and tuple(proj_matrices.shape[2:]) == (4, 4):
            return ProjectionAdapter()
        raise ValueError(
            f"proj_matrices {tuple(proj_matrices.shape)} is in no known layout: expected (B, V, 4, 4) "
            "(single) or (B, V, 2, 4, 4) / a dict of them per stage (cascade); pass adapter= for other models"
        )
    raise ValueError(
        f"proj_matrices of type {type(proj_matrices).__name__} is in no known layout; pass adapter= for this model"
    )
