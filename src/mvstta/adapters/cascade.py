"""The adapter of the cascade layout (CasMVSNet, TransMVSNet, UniMVSNet, MVSFormer++, ...): per-stage cameras."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from torch import Tensor

from .. import _checks
from ..config import COARSEST_REGULARIZER
from ..geometry.cameras import scale_intrinsics, split_cascade, stage_keys
from .base import ModelAdapter, PhotoTarget, training_size

__all__ = ["CascadeAdapter"]


def _split_cascade(P: Tensor, name: str) -> tuple[Tensor, Tensor]:
    _checks.check_tensor(P, name)
    if P.dim() != 5 or tuple(P.shape[2:]) != (2, 4, 4):
        raise ValueError(f"{name} must have shape (B, V, 2, 4, 4) (extrinsic, intrinsic), got {tuple(P.shape)}")
    return split_cascade(P)


class CascadeAdapter(ModelAdapter):
    """Adapter for the cascade layout (CasMVSNet, TransMVSNet, UniMVSNet, MVSFormer++, ...).

    ``proj_matrices`` is ``{"stage1": P1, "stage2": P2, ...}``, each ``(B, V, 2, 4, 4)`` with
    ``P[:, :, 0]`` the world-to-camera extrinsic and ``P[:, :, 1, :3, :3]`` the K of that stage's resolution.
    A bare ``(B, V, 2, 4, 4)`` tensor is accepted as a single stage. Outputs hold ``out["stageK"]["depth"]``
    and the final depth at ``out["depth"]``.

    Args:
        stages: stages whose depth the photometric loss scores, each with its own K and the images resized
            to its resolution. ``None`` (default) scores only the final depth ``out["depth"]`` with the last
            stage's cameras. Scoring every stage lets all stage regularisers adapt (the public CasMVSNet
            detaches each stage's depth before the next).
        stage_weights: per-stage multipliers of the loss, same length as ``stages``.

    Examples:
        >>> adapter = CascadeAdapter()
        >>> P = torch.eye(4).expand(1, 3, 2, 4, 4).clone()
        >>> adapter.select_views({"stage1": P}, 2)["stage1"].shape
        torch.Size([1, 2, 2, 4, 4])
    """

    def __init__(self, stages: Sequence[str] | None = None, stage_weights: Sequence[float] | None = None) -> None:
        self.stages = list(stages) if stages is not None else None
        if stage_weights is not None and (self.stages is None or len(stage_weights) != len(self.stages)):
            raise ValueError(f"stage_weights {stage_weights} needs one weight per entry of stages {stages}")
        self.stage_weights = [float(w) for w in stage_weights] if stage_weights is not None else None

    @staticmethod
    def _as_dict(proj_matrices: Any) -> dict[str, Tensor]:
        if isinstance(proj_matrices, Tensor):
            return {"stage1": proj_matrices}
        if not isinstance(proj_matrices, Mapping) or not proj_matrices:
            raise ValueError(
                "proj_matrices for the cascade layout must be a non-empty dict {'stage1': (B, V, 2, 4, 4), ...}, "
                f"got {type(proj_matrices).__name__}"
            )
        stages = stage_keys(proj_matrices)
        if len(stages) != len(proj_matrices):
            other = sorted(str(k) for k in proj_matrices if k not in stages)
            raise ValueError(f"proj_matrices for the cascade layout must be keyed 'stage1', 'stage2', ...; got {other}")
        return {k: proj_matrices[k] for k in stages}


    def select_views(self, proj_matrices: Any, n: int) -> Any:
        if isinstance(proj_matrices, Tensor):
            return proj_matrices[:, :n]
        return {k: v[:, :n] for k, v in proj_matrices.items()}

    def recipe(self, model: Any, proj_matrices: Any) -> dict[str, Any]:
        """The coarsest stage's cost regulariser, on the photometric loss of that stage's depth (or of the stages
        set on the adapter); for a model that declares the image size it was trained at (``model.training_size =
        (H, W)``), the step bound scaled with the image height from twice the training height
        (``max_step_rows = 2 H``: on the shipped models, trained at 96 rows, ``0.006 sqrt(H / 192)``) and twice
        the steps from four times it (``steps_rows = 4 H``: 6 steps from 384 rows on the shipped models)."""
        size = training_size(model)
        return {"params": COARSEST_REGULARIZER,
                **({"max_step_rows": 2 * size[0], "steps_rows": 4 * size[0]} if size else {})}

    def truncation(self, model: Any) -> Mapping[str, Any] | None:
        """With ``stages`` set, the model's own ``adaptation_stop(stages)`` (the reference CasMVSNet stops after
        the last scored stage when that is not its last), else ``None``."""
        offer = getattr(model, "adaptation_stop", None)
        return offer(list(self.stages)) if self.stages is not None and callable(offer) else None

    def rescale(self, proj_matrices: Any, sx: float, sy: float) -> Any:
        def one(P: Tensor) -> Tensor:
            P = P.clone()
            P[..., 1, :3, :3] = scale_intrinsics(P[..., 1, :3, :3], sx, sy)
            return P

        if isinstance(proj_matrices, Tensor):
            return one(proj_matrices)
        return {k: one(v) for k, v in proj_matrices.items()}

    def camera_sets(self, proj_matrices: Any) -> list[tuple[str, Tensor, Tensor]]:
        out = []
        views = None
        for k, P in self._as_dict(proj_matrices).items():
            K, E = _split_cascade(P, f"proj_matrices[{k!r}]")
            if views is not None and P.shape[1] != views:
                raise ValueError(f"proj_matrices[{k!r}] {tuple(P.shape)} has {P.shape[1]} views, other stages {views}")
            views = P.shape[1]
            out.append((f"proj_matrices[{k!r}]", K, E))
        return out

    def photo_targets(self, outputs: Mapping, proj_matrices: Any) -> list[PhotoTarget]:
        projs = self._as_dict(proj_matrices)
        last = list(projs)[-1]
        if self.stages is None:
            if "depth" not in outputs:
                raise ValueError(f"model outputs lack 'depth', got keys {sorted(outputs)}")
            K, E = _split_cascade(projs[last], f"proj_matrices[{last!r}]")
            return [PhotoTarget(outputs["depth"], K, E)]
        targets = []
        weights = self.stage_weights or [1.0] * len(self.stages)
        for s, w in zip(self.stages, weights):
            if s not in projs:
                raise ValueError(f"stage {s!r} is not in proj_matrices (stages {list(projs)})")
            if s in outputs and isinstance(outputs[s], Mapping) and "depth" in outputs[s]:
                depth = outputs[s]["depth"]
            elif s == last and "depth" in outputs:
                depth = outputs["depth"]
            else:
                raise ValueError(f"model outputs lack {s!r}['depth'], got keys {sorted(outputs)}")
            K, E = _split_cascade(projs[s], f"proj_matrices[{s!r}]")
            targets.append(PhotoTarget(depth, K, E, w))
        return targets
