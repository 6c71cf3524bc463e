"""Cameras: the two projection layouts of public MVS code, stage names, and image resizing that matches K.

Every piece of camera bookkeeping lives here, so that readers, adapters and backbones agree on it:

* the **single layout** (MVSNet): ``(B, V, 4, 4)`` holding ``K @ [R | t]``, K at 1/4 of the image
  (`compose_projection`, `decompose_projection`, `single_proj_matrices`);
* the **cascade layout** (CasMVSNet family): ``{"stage1": P1, ...}``, each ``(B, V, 2, 4, 4)`` with
  ``P[..., 0, :, :]`` the world-to-camera extrinsic and ``P[..., 1, :3, :3]`` that stage's K
  (`cascade_proj_matrices`, `split_cascade`);
* stage names ``"stage1"``, ``"stage2"``, ... ordered coarse to fine (`stage_keys`, `finest_stage`,
  `stage_factors`);
* K scaled with the image (`scale_intrinsics`) and images resampled exactly where scaled K says
  (`resize_images`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Any

import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d
from torch import Tensor

__all__ = [
    "cascade_proj_matrices",
    "compose_projection",
    "decompose_projection",
    "finest_stage",
    "proj_matrices_for",
    "resize_images",
    "scale_intrinsics",
    "single_proj_matrices",
    "split_cascade",
    "stage_factors",
    "stage_keys",
]

_STAGE = re.compile(r"stage(\d+)")

#: Downsampling of the single layout's depth map (and its K) relative to the image, as in MVSNet.
SINGLE_LAYOUT_SCALE = 0.25


# ---------------------------------------------------------------------------------------------- stage names
def stage_keys(keys: Iterable[Any] | Mapping) -> list[str]:
    """The ``"stageN"`` keys among ``keys`` (or a mapping's keys), ordered by ``N``: coarse to fine.

    Other keys are left out, so a model's output dict can be passed whole.

    Examples:
        >>> stage_keys({"stage10": 0, "depth": 1, "stage2": 2, "stage1": 3})
        ['stage1', 'stage2', 'stage10']
    """
    found = [k for k in keys if isinstance(k, str) and _STAGE.fullmatch(k)]
    return sorted(found, key=lambda k: int(k[5:]))


def finest_stage(keys: Iterable[Any] | Mapping) -> str:
    """The last (full-resolution) ``"stageN"`` key.

    Raises:
        ValueError: when there is none, listing the keys found.

    Examples:
        >>> finest_stage({"stage1": 0, "stage3": 0, "stage2": 0})
        'stage3'
    """
    keys = list(keys)
    stages = stage_keys(keys)
    if not stages:
        raise ValueError(f"no 'stageN' key among {sorted(map(str, keys))}")
    return stages[-1]


def stage_factors(stages: int = 3) -> dict[str, int]:
    """Each stage's downsampling factor relative to the image: the last is 1, each earlier one twice the next.

    Examples:
        >>> stage_factors(3)
        {'stage1': 4, 'stage2': 2, 'stage3': 1}
    """
    if not isinstance(stages, int) or stages < 1:
        raise ValueError(f"stages must be an int >= 1, got {stages!r}")
    return {f"stage{s + 1}": 2 ** (stages - 1 - s) for s in range(stages)}


# ------------------------------------------------------------------------------------------------ intrinsics
def scale_intrinsics(intrinsics: Tensor, sx: float, sy: float | None = None) -> Tensor:
    """K for an image resized by ``sx`` horizontally and ``sy`` vertically (MVSNet convention: K's first row
    times ``sx``, second row times ``sy``; pixel ``x`` maps to ``x * sx``, see `resize_images`).

    Args:
        intrinsics: ``(..., 3, 3)``.
        sx: horizontal scale ``w / W``.
        sy: vertical scale ``h / H`` (default ``sx``).

    Returns:
        ``(..., 3, 3)``, a new tensor.

    Examples:
        >>> scale_intrinsics(torch.eye(3) * 8, 0.25)[..., :2, :].diagonal().tolist()
        [2.0, 2.0]
    """
    K = intrinsics.clone()
    K[..., 0, :] *= sx
    K[..., 1, :] *= sx if sy is None else sy
    return K


#: reductions by more than this factor (on both axes) first average k x k blocks (k = half the factor), so that the
#: low-pass filter runs on an image near the output's size instead of the input's
AREA_FIRST_ABOVE = 4.0


def resize_images(imgs: Tensor, size: tuple[int, int]) -> Tensor:
    """Resize images consistently with the MVSNet convention for scaling intrinsics.

    MVS code scales K's first two rows by ``w / W`` (and ``h / H``) for a lower resolution, which maps full-res
    pixel ``x`` to ``x * w / W``. This function samples the image exactly there (bilinear, after a Gaussian
    low-pass when downsampling), so the resized image and the scaled K describe the same camera. A reduction by
    more than `AREA_FIRST_ABOVE` first averages blocks of pixels (the same sampling positions), so that its
    memory stays near the output's.

    Args:
        imgs: ``(N, C, H, W)``.
        size: ``(h, w)``.

    Returns:
        ``(N, C, h, w)``.

    Examples:
        >>> resize_images(torch.rand(2, 3, 16, 20), (8, 10)).shape
        torch.Size([2, 3, 8, 10])
    """
    H, W = imgs.shape[-2:]
    h, w = size
    if (H, W) == (h, w):
        return imgs
    sy, sx = H / h, W / w
    ys = torch.arange(h, dtype=imgs.dtype, device=imgs.device) * sy  # where each output pixel samples the input
    xs = torch.arange(w, dtype=imgs.dtype, device=imgs.device) * sx
    k = int(min(sy, sx) // 2) if min(sy, sx) > AREA_FIRST_ABOVE else 1
    if k > 1:  # a large reduction: k x k block means first, so that the low-pass runs on a small image
        imgs = F.avg_pool2d(imgs, k)
        H, W = imgs.shape[-2:]
        ys, xs = (ys - (k - 1) / 2) / k, (xs - (k - 1) / 2) / k  # block j's centre is input pixel j k + (k - 1) / 2
        sy, sx = sy / k, sx / k
    if sy > 1 or sx > 1:
        sig = (max(0.5 * (sy - 1), 1e-3), max(0.5 * (sx - 1), 1e-3))
        ks = (2 * int(round(2 * sig[0])) + 1, 2 * int(round(2 * sig[1])) + 1)
        imgs = gaussian_blur2d(imgs, ks, sig, border_type="replicate")
    gy = (2 * ys / (H - 1) - 1).clamp(-1, 1)
    gx = (2 * xs / (W - 1) - 1).clamp(-1, 1)
    grid = torch.stack(torch.meshgrid(gx, gy, indexing="xy"), dim=-1)  # (h, w, 2)
    grid = grid[None].expand(imgs.shape[0], h, w, 2)
    return F.grid_sample(imgs, grid, mode="bilinear", padding_mode="border", align_corners=True)


# ------------------------------------------------------------------------------------------- single layout
def compose_projection(intrinsics: Tensor, extrinsics: Tensor) -> Tensor:
    """The single-layout projection ``P = [[K @ E[:3, :4]], [0, 0, 0, 1]]`` (MVSNet).

    Args:
        intrinsics: ``(..., 3, 3)``.
        extrinsics: ``(..., 4, 4)`` world-to-camera.

    Returns:
        ``(..., 4, 4)``.
    """
    P = extrinsics.clone()
    P[..., :3, :4] = intrinsics @ extrinsics[..., :3, :4]
    return P


def decompose_projection(P: Tensor) -> tuple[Tensor, Tensor]:
    """Split ``P = K @ [R | t]`` (4x4, last row ``[0, 0, 0, 1]``) into K and the world-to-camera extrinsic.

    RQ decomposition of ``P[:3, :3]`` with K's diagonal made positive and ``K[2, 2] = 1``; inverse of
    `compose_projection`.

    Args:
        P: ``(..., 4, 4)``.

    Returns:
        ``(K (..., 3, 3), E (..., 4, 4))``.

    Examples:
        >>> K = torch.tensor([[50.0, 0, 20], [0, 40.0, 15], [0, 0, 1]])
        >>> E = torch.eye(4); E[:3, 3] = torch.tensor([0.1, -0.2, 2.0])
        >>> K2, E2 = decompose_projection(compose_projection(K, E))
        >>> torch.allclose(K2, K, atol=1e-4) and torch.allclose(E2, E, atol=1e-5)
        True
    """
    A = P[..., :3, :3]
    J = torch.flip(torch.eye(3, dtype=P.dtype, device=P.device), dims=(0,))
    Q, U = torch.linalg.qr((J @ A).transpose(-1, -2))
    K = J @ U.transpose(-1, -2) @ J
    R = J @ Q.transpose(-1, -2)
    D = torch.diag_embed(torch.sign(torch.diagonal(K, dim1=-2, dim2=-1)))
    K = K @ D
    R = D @ R
    K = K / K[..., 2:3, 2:3]
    t = torch.linalg.solve(K, P[..., :3, 3:4])
    E = torch.zeros_like(P)
    E[..., :3, :3] = R
    E[..., :3, 3:4] = t
    E[..., 3, 3] = 1.0
    return K, E


def single_proj_matrices(intrinsics: Tensor, extrinsics: Tensor) -> Tensor:
    """The single layout from full-resolution cameras: ``K`` scaled to the 1/4-resolution depth map, times ``E``.

    Args:
        intrinsics: ``(..., V, 3, 3)`` K at full resolution.
        extrinsics: ``(..., V, 4, 4)`` world-to-camera.

    Returns:
        ``(..., V, 4, 4)``.
    """
    return compose_projection(scale_intrinsics(intrinsics, SINGLE_LAYOUT_SCALE), extrinsics)


# ------------------------------------------------------------------------------------------ cascade layout
def split_cascade(P: Tensor) -> tuple[Tensor, Tensor]:
    """``(K (..., 3, 3), E (..., 4, 4))`` of cascade-layout cameras ``(..., 2, 4, 4)`` (extrinsic, intrinsic).

    ``compose_projection(*split_cascade(P))`` is the combined ``K @ E`` the plane sweep of cascade models uses.
    """
    return P[..., 1, :3, :3], P[..., 0, :, :]


def cascade_proj_matrices(intrinsics: Tensor, extrinsics: Tensor, stages: int = 3) -> dict[str, Tensor]:
    """The cascade layout from full-resolution cameras.

    Args:
        intrinsics: ``(..., V, 3, 3)`` K at full resolution.
        extrinsics: ``(..., V, 4, 4)`` world-to-camera.
        stages: number of stages; the last is at full resolution, each earlier one at half the next (K's first
            two rows halved, see `stage_factors`), as CasMVSNet's stage 1 at 1/4 for three stages.

    Returns:
        ``{"stage1": (..., V, 2, 4, 4), ...}``: ``P[..., 0]`` the extrinsic, ``P[..., 1, :3, :3]`` the stage's K.

    Examples:
        >>> P = cascade_proj_matrices(torch.eye(3).expand(1, 2, 3, 3), torch.eye(4).expand(1, 2, 4, 4))
        >>> sorted(P), P["stage1"].shape, float(P["stage1"][0, 0, 1, 0, 0])
        (['stage1', 'stage2', 'stage3'], torch.Size([1, 2, 2, 4, 4]), 0.25)
    """
    out = {}
    for name, factor in stage_factors(stages).items():
        P = torch.zeros(*extrinsics.shape[:-2], 2, 4, 4, dtype=extrinsics.dtype, device=extrinsics.device)
        P[..., 0, :, :] = extrinsics
        P[..., 1, :3, :3] = scale_intrinsics(intrinsics, 1.0 / factor)
        P[..., 1, 3, 3] = 1.0
        out[name] = P
    return out


def proj_matrices_for(layout: str, intrinsics: Tensor, extrinsics: Tensor, stages: int = 3) -> Any:
    """The cameras in a model family's layout: ``"cascade"`` (`cascade_proj_matrices`) or ``"projection"``
    (`single_proj_matrices`), from full-resolution K ``(..., V, 3, 3)`` and E ``(..., V, 4, 4)``."""
    if layout == "cascade":
        return cascade_proj_matrices(intrinsics, extrinsics, stages)
    if layout == "projection":
        return single_proj_matrices(intrinsics, extrinsics)
    raise ValueError(f"layout must be 'cascade' or 'projection', got {layout!r}")
