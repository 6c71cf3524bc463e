"""The depth filter of the public MVSNet-family fusion: a depth survives where the model is confident and where
enough source views agree with it geometrically; the agreeing depths are averaged.

Geometric agreement of a reference pixel with one source view is the round trip of
`reproject_with_depth`: the pixel, taken into the source at its depth and back at the
source's depth there, must land within ``max_pixel_error`` pixels of itself at a depth within
``max_depth_error`` (relative) of its own. ``"standard"`` is CasMVSNet's ``filter_depth`` (one threshold pair, at
least ``min_views`` agreeing sources); ``"dynamic"`` the dynamic consistency of later public code (level ``i`` of
2..10 allows ``i * dist_base`` pixels and ``i * rel_diff_base`` relative depth and needs ``i`` agreeing sources;
a pixel passing any level survives, its depth averaged over the loosest level's agreeing sources).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from ..geometry.warp import relative_pose, reproject_with_depth

__all__ = ["FusionOptions", "consistency", "filter_view", "points_of"]

METHODS = ("standard", "dynamic")
DYNAMIC_LEVELS = range(2, 11)


@dataclass(frozen=True)
class FusionOptions:
    """How depth maps are filtered into a point cloud; the defaults are the public code's.

    Attributes:
        method: ``"standard"`` (CasMVSNet's ``filter_depth``) or ``"dynamic"`` (dynamic consistency).
        min_confidence: a pixel needs confidence above this (CasMVSNet: 0.9); 0 keeps every pixel (no
            confidence is then read).
        min_views: ``"standard"``: agreeing source views needed (CasMVSNet: 5).
        max_pixel_error: ``"standard"``: the round trip's reprojection error in pixels must be below this (1).
        max_depth_error: ``"standard"``: its relative depth error must be below this (0.01).
        dist_base: ``"dynamic"``: the pixel threshold per level (1/4).
        rel_diff_base: ``"dynamic"``: the relative depth threshold per level (1/1300).

    Examples:
        >>> FusionOptions().describe()
        'standard: confidence > 0.9, >= 5 source views within 1 px and 0.01 relative depth'
    """

    method: str = "standard"
    min_confidence: float = 0.9
    min_views: int = 5
    max_pixel_error: float = 1.0
    max_depth_error: float = 0.01
    dist_base: float = 0.25
    rel_diff_base: float = 1 / 1300

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if not 0 <= self.min_confidence < 1:
            raise ValueError(f"min_confidence must be in [0, 1), got {self.min_confidence!r}")
        if not (isinstance(self.min_views, int) and self.min_views >= 1):
            raise ValueError(f"min_views must be an int >= 1, got {self.min_views!r}")
        for name in ("max_pixel_error", "max_depth_error", "dist_base", "rel_diff_base"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")

    def describe(self) -> str:
        """The options in words."""
        if self.method == "standard":
            return (f"standard: confidence > {self.min_confidence:g}, >= {self.min_views} source views within "
                    f"{self.max_pixel_error:g} px and {self.max_depth_error:g} relative depth")
        return (f"dynamic: confidence > {self.min_confidence:g}, level i of 2..10 with i source views within "
                f"i * {self.dist_base:g} px and i * {self.rel_diff_base:.6g} relative depth")

    def to_dict(self) -> dict:
        return asdict(self)


def consistency(depth_ref: Tensor, K_ref: Tensor, E_ref: Tensor, depth_src: Tensor, K_src: Tensor, E_src: Tensor
                ) -> tuple[Tensor, Tensor, Tensor]:
    """The round trip of every reference pixel through each source view.

    Args:
        depth_ref: ``(h, w)``; ``K_ref`` ``(3, 3)`` at ``(h, w)``; ``E_ref`` ``(4, 4)`` world-to-camera.
        depth_src: ``(S, hs, ws)``; ``K_src`` ``(S, 3, 3)``; ``E_src`` ``(S, 4, 4)``.

    Returns:
        ``(pixel_error, depth_error, depth)``, each ``(S, h, w)``: the round trip's distance from the pixel (NaN
        where the source has no depth there), its depth's relative difference from the reference depth, and
        that depth.
    """
    S = depth_src.shape[0]
    h, w = depth_ref.shape
    d = depth_ref.expand(S, h, w)
    back, u, v = reproject_with_depth(d, depth_src, K_ref.expand(S, 3, 3), K_src,
                                      relative_pose(E_ref.expand(S, 4, 4), E_src))
    ys, xs = torch.meshgrid(torch.arange(h, dtype=d.dtype, device=d.device),
                            torch.arange(w, dtype=d.dtype, device=d.device), indexing="ij")
    pixel_error = torch.sqrt((u - xs) ** 2 + (v - ys) ** 2)
    return pixel_error, (back - d).abs() / d, back


def filter_view(depth_ref: Tensor, confidence: Tensor | None, K_ref: Tensor, E_ref: Tensor, depth_src: Tensor,
                K_src: Tensor, E_src: Tensor, options: FusionOptions | None = None) -> tuple[Tensor, Tensor]:
    """Which reference pixels survive the filter, and their fused depth.

    Args:
        depth_ref, K_ref, E_ref, depth_src, K_src, E_src: as `consistency`.
        confidence: ``(h, w)``, or ``None`` with ``options.min_confidence == 0``.
        options: the thresholds (``None``: the public code's defaults).

    Returns:
        ``(mask, depth)``: bool ``(h, w)``; ``(h, w)`` the mean of the reference depth and the agreeing sources'
        round-trip depths.

    Examples:
        >>> K = torch.tensor([[20.0, 0, 9.5], [0, 20.0, 7.5], [0, 0, 1]])
        >>> E = torch.eye(4).expand(5, 4, 4).clone()
        >>> E[:, 0, 3] = torch.linspace(-0.2, 0.2, 5)  # five source cameras beside the reference
        >>> d = torch.full((16, 20), 2.0)
        >>> mask, fused = filter_view(d, torch.ones(16, 20), K, torch.eye(4), d.expand(5, 16, 20), K.expand(5, 3, 3), E)
        >>> bool(mask[6:10, 6:14].all()), bool(torch.allclose(fused[mask], d[mask]))
        (True, True)
    """
    options = options or FusionOptions()
    if confidence is None and options.min_confidence > 0:
        raise ValueError(f"a confidence map is needed for min_confidence={options.min_confidence:g}")
    photo = confidence > options.min_confidence if confidence is not None else torch.ones_like(depth_ref, dtype=bool)
    pixel_error, depth_error, back = consistency(depth_ref, K_ref, E_ref, depth_src, K_src, E_src)
    if options.method == "standard":
        agree = (pixel_error < options.max_pixel_error) & (depth_error < options.max_depth_error)
        geometric = agree.sum(0) >= options.min_views
    else:
        levels = torch.tensor(list(DYNAMIC_LEVELS), dtype=depth_ref.dtype, device=depth_ref.device)[:, None, None,
                                                                                                     None]
        agree_at = (pixel_error < levels * options.dist_base) & (depth_error < levels * options.rel_diff_base)
        counts = agree_at.sum(1)  # (levels, h, w)
        geometric = (counts >= levels[:, 0]).any(0)
        agree = agree_at[-1]
    count = agree.sum(0)
    fused = (torch.where(agree, back, torch.zeros_like(back)).sum(0) + depth_ref) / (count + 1)
    return photo & geometric & (depth_ref > 0), fused


def points_of(depth: Tensor, mask: Tensor, K: Tensor, E: Tensor) -> Tensor:
    """The world points ``(N, 3)`` of the pixels in ``mask`` ``(h, w)`` at ``depth`` ``(h, w)``, row by row (the
    pixel ``(x, y)`` back-projected with ``K^-1`` and taken to the world with ``E^-1``)."""
    ys, xs = torch.nonzero(mask, as_tuple=True)
    d = depth[ys, xs]
    pix = torch.stack((xs.to(d.dtype), ys.to(d.dtype), torch.ones_like(d)), 0)  # (3, N)
    cam = (torch.linalg.inv(K.to(d.dtype)) @ pix) * d
    world = torch.linalg.inv(E.to(d.dtype)) @ torch.cat((cam, torch.ones_like(d)[None]), 0)
    return world[:3].T.contiguous()
