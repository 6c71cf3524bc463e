"""MVSNet (Yao et al., ECCV 2018) in the architecture and call contract of the public PyTorch code."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..adapters.base import ModelSplit
from ._common import (
    ConvBnReLU,
    CostRegNet,
    check_head,
    homography_warp,
    photometric_confidence,
    regress_depth,
    variance_volume,
)

__all__ = ["MVSNet"]


class _MVSNetFeatures(nn.Module):
    """Eight 2D convolutions, two of stride 2: 32 channels at 1/4 resolution."""

    def __init__(self, base: int = 8) -> None:
        super().__init__()
        b = base
        self.net = nn.Sequential(
            ConvBnReLU(3, b), ConvBnReLU(b, b),
            ConvBnReLU(b, 2 * b, 5, 2, 2), ConvBnReLU(2 * b, 2 * b), ConvBnReLU(2 * b, 2 * b),
            ConvBnReLU(2 * b, 4 * b, 5, 2, 2), ConvBnReLU(4 * b, 4 * b),
            nn.Conv2d(4 * b, 4 * b, 3, 1, 1),
        )
        self.out_channels = 4 * b

    def forward(self, img: Tensor) -> Tensor:
        return self.net(img)


class _RefineNet(nn.Module):
    """Depth residual from the reference image and the initial depth (MVSNet's refinement).

    The public code ends the residual branch with a ReLU, which makes every residual non-negative; here it
    ends with conv + batch norm (the same parameters) so the residual can take either sign.
    """

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = ConvBnReLU(4, 32)
        self.conv2 = ConvBnReLU(32, 32)
        self.conv3 = ConvBnReLU(32, 32)
        self.res = nn.Sequential(nn.Conv2d(32, 1, 3, 1, 1, bias=False), nn.BatchNorm2d(1))

    def forward(self, img: Tensor, depth: Tensor) -> Tensor:
        x = self.conv3(self.conv2(self.conv1(torch.cat((img, depth[:, None]), 1))))
        return depth + self.res(x).squeeze(1)


class MVSNet(nn.Module):
    """Single-stage plane-sweep MVS network with the ``(B, V, 4, 4)`` projection layout.

    Features at 1/4 resolution, homography warping onto the ``D`` planes of ``depth_values``, variance cost
    volume, 3D U-Net, softmax and expectation (or winner-take-all) depth at 1/4 resolution, MVSNet's
    photometric confidence, optional depth refinement. With default arguments it has the public model's
    338,129 parameters (358,195 with ``refine=True``). Its eval path is autograd-safe.

    Args:
        refine: add the refinement network (its output is ``"refined_depth"``; ``"depth"`` stays the initial
            depth, as the public code).
        base_channels: feature width (8).
        cr_base_channels: regulariser width (8).
        head: ``"expectation"`` or ``"argmax"``.
        warp_align_corners: the feature warp's ``grid_sample`` convention (as `CasMVSNet`).

    Call:
        ``model(imgs, proj_matrices, depth_values)``: ``imgs`` ``(B, V, 3, H, W)`` (H, W divisible by 32),
        ``proj_matrices`` ``(B, V, 4, 4)`` = ``K @ [R|t]`` with K at 1/4 resolution, ``depth_values`` ``(B, D)``
        with D divisible by 8. Returns ``{"depth" (B, H/4, W/4), "photometric_confidence", "prob_volume"
        (B, D, H/4, W/4), "depth_values" (B, D, H/4, W/4)}`` (+ ``"refined_depth"``).

    Examples:
        >>> sum(p.numel() for p in MVSNet().parameters()), sum(p.numel() for p in MVSNet(refine=True).parameters())
        (338129, 358195)
    """

    size_multiple = 32  #: H and W must be multiples of this (features and 3-D U-Net); the wrapper checks it first

    def __init__(self, refine: bool = False, base_channels: int = 8, cr_base_channels: int = 8,
                 head: str = "expectation", warp_align_corners: bool = True) -> None:
        super().__init__()
        self.warp_align_corners = bool(warp_align_corners)
        self.head = check_head(head)
        self.refine = bool(refine)
        self.feature = _MVSNetFeatures(base_channels)
        self.cost_regularization = CostRegNet(self.feature.out_channels, cr_base_channels, prob_bias=True)
        if self.refine:
            self.refine_network = _RefineNet()

    def forward(self, imgs: Tensor, proj_matrices: Tensor, depth_values: Tensor,
                prefix: dict[str, Any] | None = None) -> dict[str, Any]:
        """See the class docstring; ``prefix`` (from `compute_prefix` on the same inputs) skips what it holds:
        the features of every view, and with them the cost volume and the regulariser's first layers."""
        B, V, _, H, W = imgs.shape
        if H % 32 or W % 32:
            raise ValueError(f"MVSNet needs H and W divisible by 32, got imgs {tuple(imgs.shape)}")
        if proj_matrices.dim() != 4 or tuple(proj_matrices.shape[2:]) != (4, 4):
            raise ValueError(f"MVSNet needs proj_matrices (B, V, 4, 4), got {tuple(proj_matrices.shape)}")
        if depth_values.shape[1] % 8:
            raise ValueError(f"MVSNet needs a number of depth hypotheses divisible by 8, got {depth_values.shape[1]}")
        prefix = prefix if prefix is not None else self.compute_prefix(imgs)
        feats = prefix["features"]
        hyp, cost = prefix["cost"] if "cost" in prefix else self._cost_volume(feats, proj_matrices, depth_values)
        prob = F.softmax(self.cost_regularization(cost, prefix.get("regulariser")), dim=1)
        depth = regress_depth(prob, hyp, self.head)
        out = {"depth": depth, "photometric_confidence": photometric_confidence(prob), "prob_volume": prob,
               "depth_values": hyp}
        if self.refine:
            h, w = feats[0].shape[-2:]
            ref = F.interpolate(imgs[:, 0], size=(h, w), mode="bilinear", align_corners=False)
            out["refined_depth"] = self.refine_network(ref, depth)
        return out

    def _cost_volume(self, feats: list[Tensor], proj_matrices: Tensor, depth_values: Tensor) -> tuple[Tensor, Tensor]:
        """The hypotheses ``(B, D, h, w)`` and the variance cost volume of the warped features."""
        B, D = depth_values.shape
        h, w = feats[0].shape[-2:]
        hyp = depth_values[:, :, None, None].expand(B, D, h, w)
        warped = [homography_warp(f, proj_matrices[:, v], proj_matrices[:, 0], hyp, self.warp_align_corners)
                  for v, f in enumerate(feats[1:], 1)]
        return hyp, variance_volume(feats[0], warped)

    def compute_prefix(self, imgs: Tensor, proj_matrices: Tensor | None = None, depth_values: Tensor | None = None,
                       layers: int | None = None) -> dict[str, Any]:
        """The features of every view, for ``forward(..., prefix=)``; with ``layers`` (and the cameras), also the
        hypotheses and cost volume (``prefix["cost"]``) and the outputs of the regulariser's first ``layers``
        layers (``CostRegNet.LAYERS``; ``prefix["regulariser"]``)."""
        prefix: dict[str, Any] = {"features": [self.feature(imgs[:, v]) for v in range(imgs.shape[1])]}
        if layers is not None:
            prefix["cost"] = self._cost_volume(prefix["features"], proj_matrices, depth_values)
            if layers:
                prefix["regulariser"] = self.cost_regularization.state(prefix["cost"][1], layers)
        return prefix

    def adaptation_split(self, adapted: Sequence[str]) -> ModelSplit | None:
        """What adaptation may compute once per sample (`split`): the features, the cost volume and the
        regulariser's layers before the first that adapts, when no feature parameter adapts (all of the
        regulariser where only the refinement network does)."""
        if any(not n.startswith(("cost_regularization.", "refine_network.")) for n in adapted):
            return None
        regs = [n.split(".")[1] for n in adapted if n.startswith("cost_regularization.")]
        layers = len(CostRegNet.LAYERS) if not regs else min(
            (CostRegNet.LAYERS.index(r) for r in regs if r in CostRegNet.LAYERS), default=0)
        if any(r not in CostRegNet.LAYERS for r in regs):
            layers = 0  # a regulariser parameter this split does not know: its layers are run every step
        return ModelSplit(lambda imgs, proj, dv: self.compute_prefix(imgs, proj, dv, layers=layers))
