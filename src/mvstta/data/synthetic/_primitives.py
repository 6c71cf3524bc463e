"""Camera rays and their analytic intersection with the scene primitives (private).

Rays are ``origins + t * dirs`` with ``origins`` ``(3,)`` (one camera) or ``(N, 3)`` (one per ray, e.g.
shadow rays) and ``dirs`` ``(N, 3)``. `intersect` returns ``(t (N,), normal (N, 3))`` with ``t = inf``
where the ray misses (or only hits behind ``eps``); `cast` the nearest hit among several primitives.
`camera_rays` makes the per-pixel rays of a camera, scaled so that ``t`` is the z-depth of the hit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

INF = math.inf


@dataclass
class Plane:
    normal: Tensor  # (3,), unit
    offset: float  # normal . X = offset


@dataclass
class Sphere:
    center: Tensor  # (3,)
    radius: float


@dataclass
class Box:
    center: Tensor  # (3,)
    half: Tensor  # (3,) half extents in the box frame
    yaw: float  # rotation about the world z axis


@dataclass
class Cylinder:
    center: Tensor  # (3,) centre of the bottom cap
    radius: float
    height: float  # along world z


def _inf_where(ok: Tensor, t: Tensor) -> Tensor:
    return torch.where(ok, t, torch.full_like(t, INF))


def _safe(x: Tensor) -> Tensor:
    return torch.where(x.abs() > 1e-12, x, torch.full_like(x, 1e-12))


def camera_rays(K: Tensor, E: Tensor, height: int, width: int, ss: int = 1) -> tuple[Tensor, Tensor]:
    """Rays of a camera through ``ss x ss`` evenly spaced points of every pixel (its centre for ``ss = 1``).

    Args:
        K: ``(3, 3)`` intrinsics; E: ``(4, 4)`` world-to-camera extrinsic.
        height, width: image size; ss: rays per pixel along each axis.

    Returns:
        the camera centre ``(3,)`` and world directions ``(height * ss, width * ss, 3)`` with camera-z
        component 1 (so the ray parameter of a hit is its z-depth).

    Examples:
        >>> K = torch.tensor([[50.0, 0.0, 9.5], [0.0, 50.0, 7.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> centre, dirs = camera_rays(K, torch.eye(4, dtype=torch.float64), 16, 20, ss=2)
        >>> centre.tolist(), dirs.shape, dirs[..., 2].unique().tolist()
        ([0.0, 0.0, 0.0], torch.Size([32, 40, 3]), [1.0])
    """
    offs = (torch.arange(ss, dtype=K.dtype) + 0.5) / ss - 0.5
    ys = (torch.arange(height, dtype=K.dtype)[:, None] + offs[None]).reshape(-1)
    xs = (torch.arange(width, dtype=K.dtype)[:, None] + offs[None]).reshape(-1)
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    pix = torch.stack((x, y, torch.ones_like(x)), -1)
    cam = pix @ torch.linalg.inv(K).T
    R, t = E[:3, :3], E[:3, 3]
    return -R.T @ t, cam @ R


def cast(prims: list, origin: Tensor, dirs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Nearest hit of each ray among ``prims``: ``t (N,)`` (inf for none), ``normal (N, 3)`` and the index
    ``(N,)`` of the primitive hit, -1 for none."""
    ts, ns = zip(*(intersect(p, origin, dirs) for p in prims))
    T = torch.stack(ts)  # (P, N)
    t, idx = T.min(0)
    n = torch.stack(ns)[idx, torch.arange(dirs.shape[0])]
    idx = torch.where(torch.isfinite(t), idx, torch.full_like(idx, -1))
    return t, n, idx


def intersect(prim: object, origins: Tensor, dirs: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Nearest intersection in front of ``eps`` of each ray with ``prim``."""
    o = origins.expand_as(dirs)
    if isinstance(prim, Plane):
        denom = dirs @ prim.normal
        t = (prim.offset - o @ prim.normal) / _safe(denom)
        return _inf_where(t > eps, t), prim.normal.expand_as(dirs)
    if isinstance(prim, Sphere):
        oc = o - prim.center
        a = (dirs * dirs).sum(1)
        b = 2.0 * (dirs * oc).sum(1)
        c = (oc * oc).sum(1) - prim.radius**2
        disc = b * b - 4 * a * c
        sq = torch.sqrt(disc.clamp_min(0))
        t0, t1 = (-b - sq) / (2 * a), (-b + sq) / (2 * a)
        t = torch.where(t0 > eps, t0, t1)
        t = _inf_where((disc >= 0) & (t > eps), t)
        hit = o + torch.nan_to_num(t, posinf=0.0)[:, None] * dirs
        return t, (hit - prim.center) / prim.radius
    if isinstance(prim, Box):
        c, s = math.cos(prim.yaw), math.sin(prim.yaw)
        R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dirs.dtype, device=dirs.device)
        ol = (o - prim.center) @ R  # world-to-box: R^T x
        dl = dirs @ R
        t1 = (-prim.half - ol) / _safe(dl)
        t2 = (prim.half - ol) / _safe(dl)
        t_near, axis = torch.minimum(t1, t2).max(1)
        t_far = torch.maximum(t1, t2).min(1).values
        t = torch.where(t_near > eps, t_near, t_far)
        t = _inf_where((t_near < t_far) & (t_far > eps), t)
        n_local = torch.zeros_like(dirs)
        n_local.scatter_(1, axis[:, None], -torch.sign(torch.gather(dl, 1, axis[:, None])))
        return t, n_local @ R.T
    if isinstance(prim, Cylinder):
        ol = o - prim.center
        a = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
        b = 2 * (ol[:, 0] * dirs[:, 0] + ol[:, 1] * dirs[:, 1])
        c = ol[:, 0] ** 2 + ol[:, 1] ** 2 - prim.radius**2
        disc = b * b - 4 * a * c
        t_side = (-b - torch.sqrt(disc.clamp_min(0))) / (2 * torch.where(a > 1e-12, a, torch.ones_like(a)))
        z = ol[:, 2] + t_side * dirs[:, 2]
        t_side = _inf_where((disc >= 0) & (a > 1e-12) & (t_side > eps) & (z >= 0) & (z <= prim.height), t_side)
        t_cap = torch.full_like(t_side, INF)
        for zc in (0.0, prim.height):
            tc = (zc - ol[:, 2]) / _safe(dirs[:, 2])
            x, y = ol[:, 0] + tc * dirs[:, 0], ol[:, 1] + tc * dirs[:, 1]
            t_cap = torch.minimum(t_cap, _inf_where((tc > eps) & (x * x + y * y <= prim.radius**2), tc))
        t = torch.minimum(t_side, t_cap)
        hit = ol + torch.nan_to_num(t, posinf=0.0)[:, None] * dirs
        n_side = torch.stack((hit[:, 0], hit[:, 1], torch.zeros_like(t)), 1) / prim.radius
        n_cap = torch.zeros_like(dirs)
        n_cap[:, 2] = torch.where(hit[:, 2] > prim.height / 2, 1.0, -1.0)
        return t, torch.where((t_side <= t_cap)[:, None], n_side, n_cap)
    raise TypeError(f"unknown primitive {type(prim).__name__}")
