"""Differentiable inverse warping of a source view into the reference view through a depth map."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.depth import depth_to_3d_v2
from kornia.geometry.linalg import transform_points
from torch import Tensor

from .. import _checks

__all__ = ["covered_share", "inverse_warp", "relative_pose", "pixel_coordinates_in_source", "reproject_with_depth"]


def relative_pose(extrinsics_ref: Tensor, extrinsics_src: Tensor) -> Tensor:
    """Rigid motion taking reference-camera coordinates to source-camera coordinates.

    Args:
        extrinsics_ref: world-to-camera of the reference view, ``(B, 4, 4)``.
        extrinsics_src: world-to-camera of the source view, ``(B, 4, 4)``.

    Returns:
        ``src_from_ref = E_src @ E_ref^-1``, ``(B, 4, 4)``.

    Examples:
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
        src_from_ref: ``(B, 4, 4)``, see `relative_pose`.
        eps: points with source-camera depth at or below ``eps`` are behind the camera.
        rays: ``(B, h, w, 3)`` the reference pixels' rays ``K_ref^-1 (u, v, 1)`` (their points at depth 1,
            `kornia.geometry.depth.depth_to_3d_v2` of ones), when computed once for several depth maps.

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
        src_from_ref: ``(B, 4, 4)`` reference-camera to source-camera motion, see `relative_pose`.
        eps: minimum source-camera depth of a visible point.

    Returns:
        ``(warped, valid)``: ``warped`` ``(B, C, h, w)`` is the source image seen from the reference;
        ``valid`` ``(B, 1, h, w)`` (same dtype, 0 or 1) marks pixels whose point lies in front of the source
        camera, inside the source image and at a finite, positive depth.

    Raises:
        ValueError: a tensor with the wrong rank, shape or batch size.

    Examples:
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
    at a finite, positive reference depth. ``u, v, z`` ``(B, h, w)`` from `pixel_coordinates_in_source`,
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

    Examples:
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


def reproject_with_depth(depth_ref: Tensor, depth_src: Tensor, intrinsics_ref: Tensor, intrinsics_src: Tensor,
                         src_from_ref: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor, Tensor]:
    """Each reference pixel taken to the source view at its depth, and back at the source's depth there: the
    round trip by which geometric consistency is checked (the public MVSNet fusion's ``reproject_with_depth``).

    Reference pixel ``(u, v)`` lands at ``(u_s, v_s)`` in the source (`pixel_coordinates_in_source`);
    ``depth_src`` is sampled there bilinearly (0 outside the image, as the public code's ``cv2.remap``); that point
    of the source is projected back into the reference.

    Args:
        depth_ref: ``(B, h, w)`` reference depth.
        depth_src: ``(B, hs, ws)`` source depth.
        intrinsics_ref: ``(B, 3, 3)`` K at ``(h, w)``; ``intrinsics_src`` ``(B, 3, 3)`` K at ``(hs, ws)``.
        src_from_ref: ``(B, 4, 4)``, see `relative_pose`.
        eps: points at or behind a camera's depth ``eps`` come back with depth 0.

    Returns:
        ``(depth, u, v)``, each ``(B, h, w)``: the round trip's depth in the reference camera and where it lands
        in the reference image (0 depth and non-finite coordinates where the source has no depth there).

    Examples:
        >>> K = torch.tensor([[[20.0, 0, 9.5], [0, 20.0, 7.5], [0, 0, 1]]])
        >>> pose = torch.eye(4)[None].clone()
        >>> pose[0, 0, 3] = 0.1  # the source camera 0.1 to the side
        >>> d = torch.full((1, 16, 20), 2.0)  # a fronto-parallel plane seen by both
        >>> back, u, v = reproject_with_depth(d, d, K, K, pose)
        >>> bool(torch.allclose(back[0, 4:12, 4:12], d[0, 4:12, 4:12]))
        True
        >>> float((u[0, 8, 8] - 8).abs()) < 1e-4
        True
    """
    B, h, w = depth_ref.shape
    u, v, z = pixel_coordinates_in_source(depth_ref[:, None], intrinsics_ref, intrinsics_src, src_from_ref, eps)
    finite = torch.isfinite(u) & torch.isfinite(v) & torch.isfinite(depth_ref) & (z > eps)
    sampled = _sample(depth_src[:, None], u, v, finite)[:, 0]  # (B, h, w)
    ones = torch.ones_like(u)
    rays = torch.stack((u, v, ones), -1).reshape(B, h * w, 3) @ torch.linalg.inv(intrinsics_src).transpose(-1, -2)
    points_src = rays * sampled.reshape(B, h * w, 1)
    points_ref = transform_points(torch.linalg.inv(src_from_ref), points_src)
    cam = points_ref @ intrinsics_ref.transpose(-1, -2)
    depth = points_ref[..., 2].reshape(B, h, w)
    depth = torch.where(sampled > 0, depth, torch.zeros_like(depth))
    u_back = (cam[..., 0] / cam[..., 2]).reshape(B, h, w)
    v_back = (cam[..., 1] / cam[..., 2]).reshape(B, h, w)
    return depth, u_back, v_back


def _sample(image: Tensor, u: Tensor, v: Tensor, finite: Tensor) -> Tensor:
    """``image`` ``(B, C, Hs, Ws)`` sampled bilinearly at pixel coordinates ``u, v`` ``(B, h, w)`` (pixel centres
    at integers; 0 outside the image and where ``finite`` is False)."""
    Hs, Ws = image.shape[-2:]
    grid = torch.stack((2.0 * u / (Ws - 1) - 1.0, 2.0 * v / (Hs - 1) - 1.0), dim=-1)
    # Non-finite coordinates would poison grid_sample (and its gradient); park them outside the image.
    grid = torch.where(finite[..., None], grid, torch.full_like(grid, -2.0))
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def _inverse_warp(
    src_image: Tensor, depth: Tensor, intrinsics_ref: Tensor, intrinsics_src: Tensor, src_from_ref: Tensor,
    eps: float = 1e-6, rays: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """`inverse_warp` without the input checks (for the loss, which checks once); ``rays`` as
    `pixel_coordinates_in_source`'s."""
    Hs, Ws = src_image.shape[-2:]
    u, v, z = pixel_coordinates_in_source(depth, intrinsics_ref, intrinsics_src, src_from_ref, eps, rays)
    finite = torch.isfinite(u) & torch.isfinite(v) & torch.isfinite(depth[:, 0])
    valid = visible_in_source(u, v, z, depth, (Hs, Ws), eps, finite)
    return _sample(src_image, u, v, finite), valid[:, None].to(src_image.dtype)
