"""Differentiable inverse warping of a source view into the reference view through a depth map."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.depth import depth_to_3d_v2
from kornia.geometry.linalg import transform_points
from torch import Tensor

from .. import _checks

__all__ = ["covered_share", "inverse_warp", "relative_pose", "pixel_coordinates_in_source"]


def relative_pose(extrinsics_ref: Tensor, extrinsics_src: Tensor) -> Tensor:
    """Rigid motion taking reference-camera coordinates to source-camera coordinates.

    Args:
        extrinsics_ref: world-to-camera of the reference view, ``(B, 4, 4)``.
        extrinsics_src: world-to-camera of the source view, ``(B, 4, 4)``.

    Returns:
        ``src_from_ref = E_src @ E_ref^-1``, ``(B, 4, 4)``.

    Example:
        >>> E = torch.eye(4)[None]
        >>> relative_pose(E, E).shape
        torch.Size([1, 4, 4])
    """
    return extrinsics_src @ torch.linalg.inv(extrinsics_ref)


def pixel_coordinates_in_source(
    depth: Tensor, intrinsics_ref: Tensor, intrinsics_src: Tensor, src_from_ref: Tensor, eps: float = 1e-6,
    rays: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Where each reference pixel lands in the source image.

    Reference pixel ``(u, v)`` (integer pixel centres) is back-projected with ``K_ref^-1`` at its depth, moved
    by ``src_from_ref`` and projected with ``K_src``.

    Args:
        depth: reference depth ``(B, 1, h, w)``.
        intrinsics_ref: ``(B, 3, 3)`` at the depth map's resolution.
        intrinsics_src: ``(B, 3, 3)`` at the source image's resolution.
        src_from_ref: ``(B, 4, 4)``, see :func:`relative_pose`.
        eps: points with source-camera depth at or below ``eps`` are behind the camera.
        rays: ``(B, h, w, 3)`` the reference pixels' rays ``K_ref^-1 (u, v, 1)`` (their points at depth 1,
            :func:`kornia.geometry.depth.depth_to_3d_v2` of ones), when computed once for several depth maps.

    Returns:
        ``(u, v, z)``, each ``(B, h, w)``: source pixel coordinates and the point's depth in the source camera.
        ``u`` and ``v`` are finite everywhere (points behind the camera get a placeholder divisor of 1), so
        masking them never produces NaN gradients.
    """
    B, _, h, w = depth.shape
    if rays is None:
        points_ref = depth_to_3d_v2(depth[:, 0], intrinsics_ref)  # (B, h, w, 3)
    else:  # what depth_to_3d_v2 computes from its rays
        points_ref = rays * depth[:, 0, :, :, None]
    points_src = transform_points(src_from_ref, points_ref.reshape(B, h * w, 3))  # (B, h*w, 3)
    cam = points_src @ intrinsics_src.transpose(-1, -2)
    z = points_src[..., 2]
    in_front = z > eps
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    u = cam[..., 0] / z_safe
    v = cam[..., 1] / z_safe
    return u.reshape(B, h, w), v.reshape(B, h, w), z.reshape(B, h, w)


def inverse_warp(
    src_image: Tensor,
    depth: Tensor,
    intrinsics_ref: Tensor,
    intrinsics_src: Tensor,
    src_from_ref: Tensor,
    eps: float = 1e-6,
) -> tuple[Tensor, Tensor]:
    """Warp a source image into the reference view with the reference depth map.

    For every reference pixel the 3D point at its depth is projected into the source view and the source
    image is sampled there bilinearly (pixel centres at integer coordinates, i.e. ``align_corners=True``).
    The result is differentiable to second order with respect to ``depth`` (and the images and cameras).

    Args:
        src_image: ``(B, C, Hs, Ws)`` source image, any resolution matching ``intrinsics_src``.
        depth: ``(B, 1, h, w)`` depth of the reference view (z in the reference camera).
        intrinsics_ref: ``(B, 3, 3)`` reference K at the depth map's resolution.
        intrinsics_src: ``(B, 3, 3)`` source K at ``src_image``'s resolution (it may differ from the reference's).
        src_from_ref: ``(B, 4, 4)`` reference-camera to source-camera motion, see :func:`relative_pose`.
        eps: minimum source-camera depth of a visible point.

    Returns:
        ``(warped, valid)``: ``warped`` ``(B, C, h, w)`` is the source image seen from the reference;
        ``valid`` ``(B, 1, h, w)`` (same dtype, 0 or 1) marks pixels whose point lies in front of the source
        camera, inside the source image and at a finite, positive depth.

    Raises:
        ValueError: a tensor with the wrong rank, shape or batch size.

    Example:
        >>> img = torch.rand(1, 3, 8, 10)
        >>> K = torch.tensor([[[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]]])
        >>> warped, valid = inverse_warp(img, torch.ones(1, 1, 8, 10), K, K, torch.eye(4)[None])
        >>> torch.allclose(warped, img, atol=1e-5), bool(valid.all())
        (True, True)
    """
    if _checks.checks_enabled():
        _check_warp_inputs(src_image, depth, intrinsics_ref, intrinsics_src, src_from_ref)
    return _inverse_warp(src_image, depth, intrinsics_ref, intrinsics_src, src_from_ref, eps)


def _check_warp_inputs(src_image: Tensor, depth: Tensor, intrinsics_ref: Tensor, intrinsics_src: Tensor,
                       src_from_ref: Tensor) -> None:
    _checks.check_rank(src_image, "src_image", 4, "(B, C, Hs, Ws)")
    _checks.check_rank(depth, "depth", 4, "(B, 1, h, w)")
    if depth.shape[1] != 1:
        raise ValueError(f"depth must have shape (B, 1, h, w), got {tuple(depth.shape)}")
    _checks.check_rank(intrinsics_ref, "intrinsics_ref", 3, "(B, 3, 3)")
    _checks.check_rank(intrinsics_src, "intrinsics_src", 3, "(B, 3, 3)")
    _checks.check_rank(src_from_ref, "src_from_ref", 3, "(B, 4, 4)")
    _checks.check_trailing(intrinsics_ref, "intrinsics_ref", (3, 3), "(B, 3, 3)")
    _checks.check_trailing(intrinsics_src, "intrinsics_src", (3, 3), "(B, 3, 3)")
    _checks.check_trailing(src_from_ref, "src_from_ref", (4, 4), "(B, 4, 4)")
    for t, n in ((depth, "depth"), (intrinsics_ref, "intrinsics_ref"), (intrinsics_src, "intrinsics_src"),
                 (src_from_ref, "src_from_ref")):
        _checks.check_dim_equal(src_image, "src_image", 0, t, n, 0, "batch size")
    if src_image.shape[-1] < 2 or src_image.shape[-2] < 2:
        raise ValueError(f"src_image must be at least 2x2 pixels, got {tuple(src_image.shape)}")


def visible_in_source(u: Tensor, v: Tensor, z: Tensor, depth: Tensor, size: tuple[int, int], eps: float = 1e-6,
                      finite: Tensor | None = None) -> Tensor:
    """Which reference pixels a source view sees: in front of its camera, inside its ``size = (Hs, Ws)`` image,
    at a finite, positive reference depth. ``u, v, z`` ``(B, h, w)`` from :func:`pixel_coordinates_in_source`,
    ``depth`` ``(B, 1, h, w)``; ``finite``: the finiteness of ``u``, ``v`` and depth where already computed.
    Returns a bool ``(B, h, w)``."""
    Hs, Ws = size
    if finite is None:
        finite = torch.isfinite(u) & torch.isfinite(v) & torch.isfinite(depth[:, 0])
    return (z > eps) & (depth[:, 0] > 0) & finite & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)


def covered_share(depth: Tensor, intrinsics: Tensor, extrinsics: Tensor) -> float:
    """The share of the reference pixels of ``depth`` ``(B, h, w)`` that land in front of and inside at least one
    source view (``intrinsics`` ``(B, V, 3, 3)`` at ``(h, w)``, ``extrinsics`` ``(B, V, 4, 4)``, view 0 the
    reference): what the masked photometric loss scores.

    Example:
        >>> from mvstta.data.synthetic import textured_plane_scene
        >>> s = textured_plane_scene(views=3, height=32, width=40)
        >>> 0.5 < covered_share(s["depth"]["stage3"], s["intrinsics"], s["extrinsics"]) <= 1.0
        True
    """
    with torch.no_grad():
        depth, K, E = depth.detach(), intrinsics, extrinsics
        B, h, w = depth.shape
        M = K.shape[1] - 1
        d = depth[:, None, None].expand(B, M, 1, h, w).reshape(B * M, 1, h, w)
        rel = relative_pose(E[:, :1].expand(B, M, 4, 4).reshape(-1, 4, 4), E[:, 1:].reshape(-1, 4, 4))
        u, v, z = pixel_coordinates_in_source(d, K[:, :1].expand(B, M, 3, 3).reshape(-1, 3, 3),
                                              K[:, 1:].reshape(-1, 3, 3), rel)
        seen = visible_in_source(u, v, z, d, (h, w))  # the loss's visibility, sources resized to (h, w)
        return float(seen.view(B, M, h, w).any(1).to(depth.dtype).mean())


def _inverse_warp(
    src_image: Tensor, depth: Tensor, intrinsics_ref: Tensor, intrinsics_src: Tensor, src_from_ref: Tensor,
    eps: float = 1e-6, rays: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """:func:`inverse_warp` without the input checks (for the loss, which checks once); ``rays`` as
    :func:`pixel_coordinates_in_source`'s."""
    Hs, Ws = src_image.shape[-2:]
    u, v, z = pixel_coordinates_in_source(depth, intrinsics_ref, intrinsics_src, src_from_ref, eps, rays)
    finite = torch.isfinite(u) & torch.isfinite(v) & torch.isfinite(depth[:, 0])
    valid = visible_in_source(u, v, z, depth, (Hs, Ws), eps, finite)
    gx = 2.0 * u / (Ws - 1) - 1.0
    gy = 2.0 * v / (Hs - 1) - 1.0
    grid = torch.stack((gx, gy), dim=-1)
    # Non-finite coordinates would poison grid_sample (and its gradient); park them outside the image.
    grid = torch.where(finite[..., None], grid, torch.full_like(grid, -2.0))
    warped = F.grid_sample(src_image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped, valid[:, None].to(src_image.dtype)
