"""The adapter of GeoMVSNet (Zhang et al., CVPR 2023), so that its public model adapts unmodified."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ..geometry.cameras import finest_stage, scale_intrinsics, split_cascade, stage_keys
from .base import ModelFn, PhotoTarget
from .cascade import CascadeAdapter

__all__ = ["GeoMVSNetAdapter"]

#: GeoMVSNet's four stages, at 1/8, 1/4, 1/2 and full resolution
GEO_STAGES = {"stage1": 8, "stage2": 4, "stage3": 2, "stage4": 1}


class GeoMVSNetAdapter(CascadeAdapter):
    """Calls a GeoMVSNet-style model from the library's standard inputs.

    GeoMVSNet is called as ``model(imgs, proj_matrices, intrinsics_matrices, depth_values)`` with ``imgs`` a
    list of ``V`` tensors ``(B, 3, H, W)``, ``proj_matrices["stageK"]`` ``(B, V, 2, 4, 4)`` (extrinsic; K at
    that stage's resolution) for its four stages at 1/8, 1/4, 1/2 and full resolution,
    ``intrinsics_matrices["stageK"]`` ``(B, 3, 3)`` and ``depth_values`` the range ``(B, 2)``; its hypotheses
    are spaced in inverse depth, and its 2D regularisers need H and W divisible by 64. Each stage returns
    ``depth`` (argmax and gather: no gradient), ``prob_volume`` ``(B, D, h, w)`` and ``depth_hypo``
    ``(B, D, h, w)``; the top level holds the last stage's.

    This adapter takes the library's inputs (``imgs`` ``(B, V, 3, H, W)``, cascade cameras with any number of
    stages, ``depth_values`` ``(B, D)``), builds the four stages' cameras from the finest stage's (K scaled by
    1/8 … 1, as the public loader scales its cameras), the reference view's K per stage (the public loader
    passes the last view's; for DTU they are equal), the range ``(min, max)`` and the list of images, and
    copies each level's ``depth_hypo`` to ``depth_values``, so that `ExpectationDepth` can
    replace the argmax depth by ``sum(prob_volume * depth_hypo)``: the expectation over the hypotheses'
    depths (bounded by them and differentiable; over inverse depth it would follow GeoMVSNet's spacing, but
    the loss scores depth). The photometric loss scores the final depth with the finest stage's cameras.

    Examples:
        >>> from mvstta import ExpectationDepth
        >>> adapter = ExpectationDepth(GeoMVSNetAdapter())  # TTAWrapper(geomvsnet, loss, adapter=adapter)
    """

    size_multiple = 64

    def call(self, model: ModelFn, imgs: Tensor, proj_matrices: Any, depth_values: Tensor, **kwargs: Any) -> dict:
        H, W = imgs.shape[-2:]
        if H % 64 or W % 64:
            raise ValueError(f"GeoMVSNet needs H and W divisible by 64 (its 2D regularisers), got imgs "
                             f"{tuple(imgs.shape)}; resize or crop the images (the readers' divisible_by=64)")
        projs, intrinsics = geomvsnet_cameras(proj_matrices)
        depth_range = torch.stack([depth_values[:, 0], depth_values[:, -1]], dim=1)
        out = model(list(imgs.unbind(1)), projs, intrinsics, depth_range, **kwargs)
        if not isinstance(out, Mapping):
            raise ValueError(f"the model must return a dict of outputs, got {type(out).__name__}")
        out = _with_depth_values(out)
        for key in stage_keys(out):
            out[key] = _with_depth_values(out[key])
        return out

    def photo_targets(self, outputs: Mapping, proj_matrices: Any) -> list[PhotoTarget]:
        """The scored depths with the cameras of GeoMVSNet's own four stages (`four_stage_cameras`): its
        ``stage1`` is at 1/8 of the image, whatever stages the given cameras hold."""
        return super().photo_targets(outputs, four_stage_cameras(proj_matrices))


def _with_depth_values(level: Any) -> Any:
    """A copy of an output level with ``depth_hypo`` also under ``depth_values`` (what ExpectationDepth reads)."""
    if isinstance(level, Mapping) and "depth_hypo" in level and "depth_values" not in level:
        return {**level, "depth_values": level["depth_hypo"]}
    return dict(level) if isinstance(level, Mapping) else level


def four_stage_cameras(proj_matrices: Any) -> dict[str, Tensor]:
    """``{"stage1": ..., "stage4": ...}`` cascade cameras at 1/8, 1/4, 1/2 and full resolution from the finest
    stage of ``proj_matrices`` (any number of stages; its K is the full-resolution one): K's first two rows
    divided by 8, 4, 2 and 1, as the public GeoMVSNet and MVSFormer++ loaders scale theirs."""
    cams = CascadeAdapter._as_dict(proj_matrices)
    P = cams[finest_stage(cams)]
    K, _ = split_cascade(P)
    out = {}
    for name, factor in GEO_STAGES.items():
        Pk = P.clone()
        Pk[..., 1, :3, :3] = scale_intrinsics(K, 1.0 / factor)
        out[name] = Pk
    return out


def geomvsnet_cameras(proj_matrices: Any) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """GeoMVSNet's ``(proj_matrices, intrinsics_matrices)`` from cascade cameras: `four_stage_cameras`,
    and the reference view's K of each stage.

    Examples:
        >>> P = torch.zeros(1, 2, 2, 4, 4); P[:, :, 0] = torch.eye(4); P[:, :, 1, :3, :3] = torch.eye(3) * 8
        >>> projs, K = geomvsnet_cameras({"stage3": P})
        >>> float(projs["stage1"][0, 0, 1, 0, 0]), float(K["stage3"][0, 0, 0])
        (1.0, 4.0)
    """
    projs = four_stage_cameras(proj_matrices)
    return projs, {name: P[:, 0, 1, :3, :3] for name, P in projs.items()}
