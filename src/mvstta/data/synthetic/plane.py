"""A textured plane seen by a ring of cameras, in memory and in the batch-dict contract (for tests and examples)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..._nested import map_nested
from ...geometry.cameras import proj_matrices_for, stage_factors
from ._primitives import Plane, camera_rays, cast

__all__ = ["look_at", "textured_plane_scene"]


def look_at(eye: Tensor, target: Tensor, up: Tensor) -> Tensor:
    """World-to-camera extrinsic ``(4, 4)`` of a camera at ``eye`` looking at ``target`` (OpenCV axes:
    x right, y down, z forward)."""
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack((x, y, z))
    E = torch.eye(4, dtype=eye.dtype)
    E[:3, :3] = R
    E[:3, 3] = -R @ eye
    return E


def _render_plane(K: Tensor, E: Tensor, h: int, w: int, normal: Tensor, offset: float,
                  freqs: Tensor, phases: Tensor) -> tuple[Tensor, Tensor]:
    """Ray-cast the plane ``normal . X = offset`` textured by sinusoids; returns ((3, h, w) image, (h, w) depth).

    ``freqs`` ``(3, J, 2)`` and ``phases`` ``(3, J)``: per channel ``J`` sinusoids of the in-plane position
    ``X[:2]``. Depth is 0 where the plane is not in front of the camera.
    """
    C, rays = camera_rays(K, E, h, w)  # rays (h, w, 3) with camera-z 1: the ray parameter is the z-depth
    s, _, idx = cast([Plane(normal, offset)], C, rays.reshape(-1, 3))
    s = torch.where(idx >= 0, s, torch.zeros_like(s)).reshape(h, w)
    X = C + s[..., None] * rays  # (h, w, 3) world points
    arg = torch.einsum("hwk,cjk->chwj", X[..., :2], freqs) + phases[:, None, None, :]
    img = 0.5 + 0.5 * torch.sin(arg).mean(-1) * 0.9
    return img.clamp(0, 1), s


def textured_plane_scene(
    views: int = 3,
    height: int = 32,
    width: int = 40,
    batch: int = 1,
    seed: int = 0,
    stages: int = 3,
    num_depth: int = 32,
    layout: str = "cascade",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> dict:
    """A tilted, sinusoidally textured plane seen by a ring of cameras with different intrinsics.

    The plane fills every view, so ground truth is valid everywhere; the texture is smooth at pixel scale,
    so bilinear warping through the true depth reproduces the reference closely.

    Args:
        views: cameras per sample (view 0 is the reference, in the middle of the arc).
        height, width: full image size (divisible by ``2 ** (stages - 1)``).
        batch: samples; each gets its own plane tilt and texture.
        seed: generator seed (same seed, same scene).
        stages: cascade stages (the last at full resolution).
        num_depth: number of ``depth_values`` hypotheses.
        layout: ``"cascade"`` (per-stage dict) or ``"projection"`` (``(B, V, 4, 4)`` ``K @ E`` at 1/4 size).
        dtype, device: of every returned tensor.

    Returns:
        ``imgs`` ``(B, V, 3, H, W)``; ``proj_matrices`` in ``layout``; ``depth_values`` ``(B, num_depth)``;
        ``depth`` and ``mask``: per-stage dicts ``{"stageK": (B, h_K, w_K)}`` (cascade) or ``(B, H/4, W/4)``
        tensors (projection); ``intrinsics`` ``(B, V, 3, 3)`` (full resolution) and ``extrinsics``
        ``(B, V, 4, 4)``.

    Examples:
        >>> scene = textured_plane_scene(views=2, height=16, width=20)
        >>> scene["imgs"].shape, scene["depth"]["stage3"].shape
        (torch.Size([1, 2, 3, 16, 20]), torch.Size([1, 16, 20]))
    """
    if layout not in ("cascade", "projection"):
        raise ValueError(f"layout must be 'cascade' or 'projection', got {layout!r}")
    if views < 2:
        raise ValueError(f"views must be >= 2, got {views}")
    div = max(2 ** (stages - 1), 4 if layout == "projection" else 1)
    if height % div or width % div:
        raise ValueError(f"height and width must be divisible by {div}, got {height}x{width}")
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    imgs = torch.zeros(batch, views, 3, height, width, dtype=f64)
    Ks = torch.zeros(batch, views, 3, 3, dtype=f64)
    Es = torch.zeros(batch, views, 4, 4, dtype=f64)
    planes = []
    for b in range(batch):
        tilt = (torch.rand(2, generator=g, dtype=f64) - 0.5) * 0.6
        normal = torch.tensor([tilt[0], tilt[1], 1.0], dtype=f64)
        normal = normal / normal.norm()
        freqs = (torch.rand(3, 4, 2, generator=g, dtype=f64) - 0.5) * 2 * 9.0  # rad per world unit
        phases = torch.rand(3, 4, generator=g, dtype=f64) * 2 * math.pi
        planes.append((normal, 0.0, freqs, phases))
        for v in range(views):
            ang = math.radians(10.0) * (v - (views - 1) / 2) * (1 if v % 2 else -1)
            eye = torch.tensor([3.0 * math.sin(ang), 0.4 * math.cos(3 * ang) - 0.2, -3.0 * math.cos(ang)], dtype=f64)
            E = look_at(eye, torch.zeros(3, dtype=f64), torch.tensor([0.0, -1.0, 0.0], dtype=f64))
            f = 1.1 * width * (1.0 + 0.06 * v)
            K = torch.tensor([[f, 0.0, (width - 1) / 2 + 0.7 * v], [0.0, f * 1.02, (height - 1) / 2 - 0.5 * v],
                              [0.0, 0.0, 1.0]], dtype=f64)
            img, _ = _render_plane(K, E, height, width, normal, 0.0, freqs, phases)
            imgs[b, v], Ks[b, v], Es[b, v] = img, K, E

    def gt_at(scale: float) -> Tensor:
        h, w = int(height * scale), int(width * scale)
        out = torch.zeros(batch, h, w, dtype=f64)
        for b, (normal, off, freqs, phases) in enumerate(planes):
            K = Ks[b, 0].clone()
            K[:2] *= scale
            out[b] = _render_plane(K, Es[b, 0], h, w, normal, off, freqs, phases)[1]
        return out

    full = gt_at(1.0)
    lo, hi = float(full.min()), float(full.max())
    margin = 0.25 * (hi - lo) + 0.1
    depth_values = torch.linspace(lo - margin, hi + margin, num_depth, dtype=f64).expand(batch, num_depth).clone()
    result: dict = {"imgs": imgs, "depth_values": depth_values, "intrinsics": Ks, "extrinsics": Es}
    result["proj_matrices"] = proj_matrices_for(layout, Ks, Es, stages)
    if layout == "cascade":
        depth = {k: gt_at(1.0 / f) for k, f in stage_factors(stages).items()}
        result["depth"] = depth
        result["mask"] = {k: (v > 0).to(f64) for k, v in depth.items()}
    else:
        result["depth"] = gt_at(0.25)
        result["mask"] = (result["depth"] > 0).to(f64)
    return map_nested(lambda t: t.to(dtype=dtype, device=device), result)
