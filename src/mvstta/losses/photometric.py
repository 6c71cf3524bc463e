"""Cross-view photometric consistency loss (paper Eq. 8-10)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from kornia.geometry.depth import depth_to_3d_v2
from kornia.metrics import ssim as kornia_ssim
from torch import Tensor, nn

from .. import _checks
from ..geometry.cameras import resize_images
from ..geometry.warp import _inverse_warp, relative_pose
from .stencils import central_differences, first_moments, ssim_map

__all__ = ["PhotometricConsistencyLoss", "PhotometricMaps"]


@dataclass
class PhotometricMaps:
    """Per-pixel pieces of `PhotometricConsistencyLoss`, for pictures and debugging.

    Attributes:
        per_pixel: ``(B, h, w)`` weighted per-pixel loss: reprojection summed over the chosen top-K views
            plus the SSIM term averaged over views (plus smoothness when enabled).
        reprojection: ``(B, M, h, w)`` ``L_reproj^m`` of every source view (0 where not visible).
        visibility: ``(B, M, h, w)`` 0/1 visibility ``V_1^m`` of every source view.
        selected: ``(B, M, h, w)`` 0/1 mask of the views chosen by top-K at each pixel.
        warped: ``(B, M, 3, h, w)`` the source views warped into the reference.
        reference: ``(B, 3, h, w)`` the reference image at the depth map's resolution.
        terms: the weighted scalar terms (``reprojection``, ``ssim``, ``smoothness``) as floats.
    """

    per_pixel: Tensor
    reprojection: Tensor
    visibility: Tensor
    selected: Tensor
    warped: Tensor
    reference: Tensor
    terms: dict[str, float]


def _erode(mask: Tensor, radius: int) -> Tensor:
    """Binary erosion of a (N, 1, h, w) 0/1 mask with a square window."""
    if radius <= 0:
        return mask
    k = 2 * radius + 1
    return -F.max_pool2d(-mask, k, stride=1, padding=radius)


class PhotometricConsistencyLoss(nn.Module):
    r"""Self-supervised cross-view photometric consistency, paper Eq. 8-10.

    Each of the ``M = V - 1`` source views is warped into the reference with the predicted depth
    (`inverse_warp`). Per pixel and source view

    .. math::
        L^m_{reproj}(u) = \mathrm{huber}_\delta(I_1(u) - \hat I^m_1(u)) V^m(u)
                          + |\nabla I_1(u) - \nabla \hat I^m_1(u)|_1 V^m(u),

    (each averaged over colour channels, the gradient term also over x and y); per pixel, the sum over the
    ``top_k`` visible source views with the lowest ``L^m_{reproj}`` (fewer where fewer are visible, nothing
    where none is); ``L_reproj`` is its mean over pixels. ``L_SSIM`` is ``(1 - SSIM) / 2`` on the visible
    area of every warped view, averaged over pixels and views. The loss is
    ``reproj_weight * L_reproj + ssim_weight * L_SSIM + smooth_weight * L_smooth``, where the optional
    ``L_smooth`` is the edge-aware first-order smoothness of the mean-normalised depth.

    Images are used raw, in [0, 1], at the depth map's resolution (resized inside with
    `resize_images`).
    Gradient and SSIM terms use the visibility mask eroded by their stencil's radius so that the zero padding
    outside a warped view never enters them.

    Args:
        top_k: number of source views summed per pixel (``K`` in Eq. 9); capped at ``M``.
        huber_delta: Huber threshold ``delta`` on intensity differences (0.6 as public self-supervised MVS code).
        reproj_weight: weight of ``L_reproj`` (12, as public self-supervised MVS code).
        ssim_weight: weight of ``L_SSIM`` (6, as public self-supervised MVS code).
        smooth_weight: weight of the edge-aware depth smoothness (0 = off, as in the paper).
        grad_weight: weight of the image-gradient term inside ``L_reproj^m`` (1 in Eq. 8).
        ssim_window: SSIM window size (odd).

    Call:
        ``loss(depth, imgs, intrinsics, extrinsics, return_maps=False)``

        * ``depth``: ``(B, h, w)`` depth of view 0.
        * ``imgs``: ``(B, V, 3, H, W)`` in [0, 1], view 0 the reference.
        * ``intrinsics``: ``(B, V, 3, 3)`` at the depth's resolution ``(h, w)``; views may differ.
        * ``extrinsics``: ``(B, V, 4, 4)`` world-to-camera.

        Returns a scalar tensor, or ``(loss, PhotometricMaps)`` with ``return_maps=True``.

    Examples:
        >>> loss_fn = PhotometricConsistencyLoss(top_k=1)
        >>> imgs = torch.rand(1, 2, 3, 8, 8)
        >>> K = torch.tensor([[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]]).expand(1, 2, 3, 3)
        >>> E = torch.eye(4).expand(1, 2, 4, 4)
        >>> loss_fn(torch.ones(1, 8, 8), imgs, K, E).shape
        torch.Size([])
    """

    def __init__(
        self,
        top_k: int = 3,
        huber_delta: float = 0.6,
        reproj_weight: float = 12.0,
        ssim_weight: float = 6.0,
        smooth_weight: float = 0.0,
        grad_weight: float = 1.0,
        ssim_window: int = 3,
    ) -> None:
        super().__init__()
        if not isinstance(top_k, int) or top_k < 1:
            raise ValueError(f"top_k must be a positive int, got {top_k!r}")
        if huber_delta <= 0:
            raise ValueError(f"huber_delta must be > 0, got {huber_delta}")
        for n, v in (("reproj_weight", reproj_weight), ("ssim_weight", ssim_weight),
                     ("smooth_weight", smooth_weight), ("grad_weight", grad_weight)):
            if v < 0:
                raise ValueError(f"{n} must be >= 0, got {v}")
        if ssim_window < 1 or ssim_window % 2 == 0:
            raise ValueError(f"ssim_window must be a positive odd int, got {ssim_window}")
        self.top_k = top_k
        self.huber_delta = float(huber_delta)
        self.reproj_weight = float(reproj_weight)
        self.ssim_weight = float(ssim_weight)
        self.smooth_weight = float(smooth_weight)
        self.grad_weight = float(grad_weight)
        self.ssim_window = int(ssim_window)

    #: whether `fixed_parts` / `evaluate_parts` compute this class's loss: true for the library's
    #: loss and for subclasses that keep its ``forward`` and ``compute`` or define both methods themselves; for
    #: others the adaptation calls the loss as a module at every evaluation (and warps once more for coverage)
    parts_protocol: bool = True

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        owner = {n: next(i for i, k in enumerate(cls.__mro__) if n in vars(k))  # 0: this class, 1: its parent, ...
                 for n in ("forward", "compute", "fixed_parts", "evaluate_parts")}
        cls.parts_protocol = max(owner["fixed_parts"], owner["evaluate_parts"]) <= min(owner["forward"],
                                                                                       owner["compute"])

    def extra_repr(self) -> str:
        return (f"top_k={self.top_k}, huber_delta={self.huber_delta}, reproj_weight={self.reproj_weight}, "
                f"ssim_weight={self.ssim_weight}, smooth_weight={self.smooth_weight}")

    @staticmethod
    def check_inputs(depth: Tensor, imgs: Tensor, intrinsics: Tensor, extrinsics: Tensor) -> None:
        """Raise ``ValueError`` for inputs that break the call contract (see the class docstring)."""
        _checks.check_depth_map(depth, "depth")
        _checks.check_images(imgs, "imgs")
        _checks.check_rank(intrinsics, "intrinsics", 4, "(B, V, 3, 3)")
        _checks.check_trailing(intrinsics, "intrinsics", (3, 3), "(B, V, 3, 3)")
        _checks.check_rank(extrinsics, "extrinsics", 4, "(B, V, 4, 4)")
        _checks.check_trailing(extrinsics, "extrinsics", (4, 4), "(B, V, 4, 4)")
        for t, n in ((depth, "depth"), (intrinsics, "intrinsics"), (extrinsics, "extrinsics")):
            _checks.check_dim_equal(imgs, "imgs", 0, t, n, 0, "batch size")
        _checks.check_dim_equal(imgs, "imgs", 1, intrinsics, "intrinsics", 1, "number of views")
        _checks.check_dim_equal(imgs, "imgs", 1, extrinsics, "extrinsics", 1, "number of views")
        if min(depth.shape[-2:]) < 2:
            raise ValueError(f"depth {tuple(depth.shape)} is smaller than 2x2 pixels")
        _checks.check_intrinsics(intrinsics, "intrinsics")
        _checks.check_extrinsics(extrinsics, "extrinsics")

    def forward(
        self, depth: Tensor, imgs: Tensor, intrinsics: Tensor, extrinsics: Tensor, return_maps: bool = False
    ) -> Tensor | tuple[Tensor, PhotometricMaps]:
        if _checks.checks_enabled():
            self.check_inputs(depth, imgs, intrinsics, extrinsics)
        return self.compute(depth, imgs, intrinsics, extrinsics, return_maps=return_maps)

    def compute(
        self, depth: Tensor, imgs: Tensor, intrinsics: Tensor, extrinsics: Tensor, return_maps: bool = False
    ) -> Tensor | tuple[Tensor, PhotometricMaps]:
        """The loss without input checks (`forward` runs them first unless turned off, see
        `input_checks`). Subclasses that change the loss override this method."""
        loss, _, maps = self.evaluate_parts(depth, self.fixed_parts(depth, imgs, intrinsics, extrinsics), return_maps)
        return (loss, maps) if return_maps else loss

    def fixed_parts(self, depth: Tensor, imgs: Tensor, intrinsics: Tensor, extrinsics: Tensor) -> LossParts:
        """What the loss of a ``(B, h, w)`` depth of this dtype and device uses that the depth's values cannot
        change (the images at the depth's size, the views folded into the batch, the cameras and relative poses,
        the pixel rays, the reference's SSIM moments): computed once where several depths are scored against the
        same views (the adaptation steps), then `evaluate_parts`. The same numbers as `compute`."""
        B, V = imgs.shape[:2]
        h, w = depth.shape[-2:]
        M = V - 1
        small = resize_images(imgs.flatten(0, 1), (h, w)).view(B, V, 3, h, w)
        ref = small[:, 0]
        # Every source view at once: the views folded into the batch.
        ref_rep = ref[:, None].expand(B, M, 3, h, w).reshape(B * M, 3, h, w)
        K_ref = intrinsics[:, :1].expand(B, M, 3, 3).reshape(B * M, 3, 3)
        K_src = intrinsics[:, 1:].reshape(B * M, 3, 3)
        E_ref = extrinsics[:, :1].expand(B, M, 4, 4).reshape(B * M, 4, 4)
        E_src = extrinsics[:, 1:].reshape(B * M, 4, 4)
        rays = depth_to_3d_v2(depth.new_ones(B * M, h, w), K_ref)  # the pixels' rays: their points at depth 1
        moments = None
        if self.ssim_weight > 0 and self.ssim_window // 2 < min(h, w):
            moments = first_moments(ref_rep, self.ssim_window)
        return LossParts(ref, ref_rep, small[:, 1:].reshape(B * M, 3, h, w), K_ref, K_src,
                       relative_pose(E_ref, E_src), rays, moments)

    def evaluate_parts(self, depth: Tensor, static: LossParts, return_maps: bool = False
                       ) -> tuple[Tensor, Tensor, PhotometricMaps | None]:
        """``(loss, visibility (B, M, h, w), maps or None)`` of ``depth`` ``(B, h, w)`` with `fixed_parts`'
        parts. ``visibility.amax(1).mean()`` is the share of the reference pixels some source view sees."""
        B, h, w = depth.shape
        st = static
        M = st.ref_rep.shape[0] // B
        d = depth[:, None]
        d_rep = d[:, None].expand(B, M, 1, h, w).reshape(B * M, 1, h, w)
        warped, valid = _inverse_warp(st.src, d_rep, st.K_ref, st.K_src, st.rel, rays=st.rays)

        pixel = F.huber_loss(warped, st.ref_rep, reduction="none", delta=self.huber_delta).mean(1, keepdim=True)
        valid_grad = _erode(valid, 1)
        grad = central_differences(st.ref_rep - warped).abs().mean(dim=(1, 2))[:, None]  # linear: one stencil
        reproj = (pixel * valid + self.grad_weight * grad * valid_grad).view(B, M, h, w)
        vis = valid.view(B, M, h, w)

        # Top-K lowest reprojection errors among visible views, per pixel.
        k = min(self.top_k, M)
        masked = torch.where(vis > 0, reproj, torch.finfo(reproj.dtype).max)
        vals, idx = torch.topk(masked, k, dim=1, largest=False, sorted=False)
        chosen = torch.gather(vis, 1, idx) > 0
        per_pixel_reproj = torch.where(chosen, vals, 0.0).sum(1)  # (B, h, w)
        l_reproj = per_pixel_reproj.mean()

        per_pixel = self.reproj_weight * per_pixel_reproj
        l_ssim = depth.new_zeros(())
        if self.ssim_weight > 0:
            radius = self.ssim_window // 2
            valid_ssim = valid_grad if radius == 1 else _erode(valid, radius)
            if st.moments is not None:
                similarity = ssim_map(st.ref_rep, warped, self.ssim_window, first=st.moments)
            else:  # a window wider than the image: kornia reflects across it
                similarity = kornia_ssim(st.ref_rep, warped, self.ssim_window, max_val=1.0)
            dssim = ((1.0 - similarity) / 2.0).mean(1, keepdim=True) * valid_ssim  # (B*M, 1, h, w)
            dssim = dssim.view(B, M, h, w).mean(1)
            l_ssim = dssim.mean()
            per_pixel = per_pixel + self.ssim_weight * dssim
        l_smooth = depth.new_zeros(())
        if self.smooth_weight > 0:
            smooth_map = _edge_aware_smoothness(depth, st.ref)
            l_smooth = smooth_map.mean()
            per_pixel = per_pixel + self.smooth_weight * smooth_map
        loss = self.reproj_weight * l_reproj + self.ssim_weight * l_ssim + self.smooth_weight * l_smooth
        if not return_maps:
            return loss, vis, None
        selected = torch.zeros_like(vis).scatter(1, idx, chosen.to(vis.dtype))
        maps = PhotometricMaps(
            per_pixel=per_pixel.detach(),
            reprojection=reproj.detach(),
            visibility=vis.detach(),
            selected=selected.detach(),
            warped=warped.detach().view(B, M, 3, h, w),
            reference=st.ref.detach(),
            terms={"reprojection": float(self.reproj_weight * l_reproj.detach()),
                   "ssim": float(self.ssim_weight * l_ssim.detach()),
                   "smoothness": float(self.smooth_weight * l_smooth.detach())},
        )
        return loss, vis, maps


@dataclass
class LossParts:
    """The parts of the loss of one depth map that its values cannot change (made by
    `PhotometricConsistencyLoss.fixed_parts`, read by its ``evaluate_parts``): the reference ``(B, 3, h, w)``
    and, with the ``M`` source views folded into the batch, the reference repeated and the source views
    ``(B*M, 3, h, w)``, the cameras ``(B*M, 3, 3)`` and ``src_from_ref`` ``(B*M, 4, 4)``, the pixel rays
    ``(B*M, h, w, 3)`` and the reference's SSIM moments (``None`` without the stencils' SSIM)."""

    ref: Tensor
    ref_rep: Tensor
    src: Tensor
    K_ref: Tensor
    K_src: Tensor
    rel: Tensor
    rays: Tensor
    moments: tuple[Tensor, Tensor] | None


def _edge_aware_smoothness(depth: Tensor, ref: Tensor) -> Tensor:
    """Edge-aware first-order smoothness of mean-normalised depth, per pixel ``(B, h, w)``."""
    d = depth / depth.mean(dim=(-2, -1), keepdim=True).clamp_min(1e-12)
    dd = central_differences(d[:, None])[:, 0].abs()  # (B, 2, h, w)
    di = central_differences(ref).abs().mean(1)  # (B, 2, h, w)
    return (dd * torch.exp(-di)).sum(1)
