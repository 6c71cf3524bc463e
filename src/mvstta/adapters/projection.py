"""The adapter of the single projection layout (MVSNet, R-MVSNet-style models): one ``K @ [R | t]`` per view."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor

from .. import _checks
from ..config import COARSEST_REGULARIZER
from ..geometry.cameras import decompose_projection
from .base import ModelAdapter, PhotoTarget

__all__ = ["ProjectionAdapter"]


class ProjectionAdapter(ModelAdapter):
    """Adapter for the single projection layout (MVSNet, R-MVSNet-style models).

    ``proj_matrices`` is ``(B, V, 4, 4)`` holding ``K @ [R | t]`` with K at the depth map's resolution (1/4 of
    the image in MVSNet); the final depth is ``out["depth"]``.

    Examples:
        >>> ProjectionAdapter().select_views(torch.eye(4).expand(2, 5, 4, 4), 3).shape
        torch.Size([2, 3, 4, 4])
    """

    @staticmethod
    def _check(proj_matrices: Any) -> Tensor:
        _checks.check_tensor(proj_matrices, "proj_matrices")
        if proj_matrices.dim() != 4 or tuple(proj_matrices.shape[2:]) != (4, 4):
            raise ValueError(
                f"proj_matrices for the single layout must have shape (B, V, 4, 4), got {tuple(proj_matrices.shape)}"
            )
        return proj_matrices


    def select_views(self, proj_matrices: Any, n: int) -> Any:
        return proj_matrices[:, :n]

    def recipe(self, model: Any, proj_matrices: Any) -> dict[str, Any]:
        """The cost regulariser of the model's one stage, on the loss of the final depth."""
        return {"params": COARSEST_REGULARIZER}

    def rescale(self, proj_matrices: Any, sx: float, sy: float) -> Any:
        P = self._check(proj_matrices).clone()  # K @ [R | t]: K's rows scale with the projection's rows
        P[..., 0, :] *= sx
        P[..., 1, :] *= sy
        return P

    def camera_sets(self, proj_matrices: Any) -> list[tuple[str, Tensor, Tensor]]:
        P = self._check(proj_matrices)
        _checks.check_finite(P, "proj_matrices")
        _checks.check_intrinsics(P[..., :3, :3], "proj_matrices[..., :3, :3] (K @ R)")
        K, E = decompose_projection(P)
        return [("proj_matrices", K, E)]

    def photo_targets(self, outputs: Mapping, proj_matrices: Any) -> list[PhotoTarget]:
        if "depth" not in outputs:
            raise ValueError(f"model outputs lack 'depth', got keys {sorted(outputs)}")
        K, E = decompose_projection(self._check(proj_matrices))
        return [PhotoTarget(outputs["depth"], K, E)]
