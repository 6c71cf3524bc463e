"""TinyMVSNet: a small plane-sweep MVS network with the public call and output contract.

It follows the MVSNet / CasMVSNet recipe at toy size: a small feature pyramid with batch norm, homography
warping of source features onto fronto-parallel planes (sampling grid computed without gradient, as the
public code does), a variance cost volume, a small 3D CNN per stage, softmax over hypotheses and expectation
(or winner-take-all) depth. Like the public CasMVSNet, its eval-mode path builds the cost volume in place
(``+=``, ``pow_``, ``div_``), which breaks autograd: the hazard adapters and the wrapper must survive.
It is meant for tests, examples and CPU experiments, not for accuracy.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry.cameras import compose_projection, split_cascade
from ._common import ConvBnReLU, check_head, homography_warp, regress_depth, variance_volume

__all__ = ["TinyMVSNet"]


class _Features(nn.Module):
    """Three-level feature pyramid (full, 1/2, 1/4 resolution) with top-down fusion."""

    def __init__(self, base: int, out_channels: Sequence[int]) -> None:
        super().__init__()
        self.conv0 = ConvBnReLU(3, base)
        self.conv1 = ConvBnReLU(base, base * 2, stride=2)
        self.conv2 = ConvBnReLU(base * 2, base * 2, stride=2)
        self.lat1 = nn.Conv2d(base * 2, base * 2, 1)
        self.lat0 = nn.Conv2d(base, base * 2, 1)
        self.out = nn.ModuleList(nn.Conv2d(base * 2, c, 3, padding=1) for c in out_channels)

    def forward(self, img: Tensor) -> list[Tensor]:
        c0 = self.conv0(img)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        f2 = c2
        f1 = F.interpolate(f2, size=c1.shape[-2:], mode="bilinear", align_corners=False) + self.lat1(c1)
        f0 = F.interpolate(f1, size=c0.shape[-2:], mode="bilinear", align_corners=False) + self.lat0(c0)
        levels = [f2, f1, f0]  # coarse to fine
        return [head(level) for head, level in zip(self.out, levels[: len(self.out)])]


class _CostRegularizer(nn.Module):
    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv3d(channels, hidden, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
                                 nn.Conv3d(hidden, hidden, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
                                 nn.Conv3d(hidden, 1, 3, padding=1))

    def forward(self, cost: Tensor) -> Tensor:
        return self.net(cost).squeeze(1)


class TinyMVSNet(nn.Module):
    """Small cascade or single-stage plane-sweep MVS model.

    Args:
        layout: ``"cascade"``: ``proj_matrices`` is ``{"stage1", "stage2", "stage3"}`` of ``(B, V, 2, 4, 4)``
            at 1/4, 1/2 and full resolution (CasMVSNet). ``"projection"``: one stage, ``(B, V, 4, 4)``
            combined ``K @ E`` at 1/4 resolution, depth at 1/4 resolution (MVSNet).
        head: ``"expectation"`` (soft-argmax depth) or ``"argmax"`` (winner-take-all, no depth gradient).
        ndepths: hypotheses per stage (cascade: three values; projection: the first one is used).
        interval_ratios: hypothesis spacing of each stage relative to the finest, CasMVSNet style.
        base_channels: width of the feature network.
        inplace_eval: build the eval-mode cost volume in place, as the public CasMVSNet does.

    Call:
        ``model(imgs, proj_matrices, depth_values)`` with ``imgs`` ``(B, V, 3, H, W)`` in [0, 1] (H and W
        divisible by 4) and ``depth_values`` ``(B, D)``. Returns ``{"depth", "photometric_confidence",
        "prob_volume", "depth_values"}`` and, for the cascade, ``"stageK"`` dicts with the same keys.

    Examples:
        >>> model = TinyMVSNet()
        >>> sum(p.numel() for p in model.parameters()) < 20000
        True
    """

    size_multiple = 4  #: H and W must be multiples of this (1/4-resolution features); the wrapper checks it first

    def __init__(
        self,
        layout: str = "cascade",
        head: str = "expectation",
        ndepths: Sequence[int] = (16, 8, 4),
        interval_ratios: Sequence[float] = (4.0, 2.0, 1.0),
        base_channels: int = 4,
        inplace_eval: bool = True,
    ) -> None:
        super().__init__()
        if layout not in ("cascade", "projection"):
            raise ValueError(f"layout must be 'cascade' or 'projection', got {layout!r}")
        self.layout, self.head, self.inplace_eval = layout, check_head(head), inplace_eval
        self.num_stages = 3 if layout == "cascade" else 1
        if len(ndepths) < self.num_stages or len(interval_ratios) < self.num_stages:
            raise ValueError(f"ndepths {ndepths} and interval_ratios {interval_ratios} need {self.num_stages} values")
        self.ndepths = [int(d) for d in ndepths[: self.num_stages]]
        self.interval_ratios = [float(r) for r in interval_ratios[: self.num_stages]]
        chans = [base_channels * 2, base_channels, base_channels][: self.num_stages]
        self.features = _Features(base_channels, chans)
        self.regularizers = nn.ModuleList(_CostRegularizer(c, max(4, c)) for c in chans)

    def _stage(self, stage: int, feats: list[Tensor], projs: Tensor, depth_hyp: Tensor) -> dict[str, Tensor]:
        ref, srcs = feats[0], feats[1:]
        warped = [homography_warp(f, projs[:, v + 1], projs[:, 0], depth_hyp) for v, f in enumerate(srcs)]
        cost = variance_volume(ref, warped, inplace=self.inplace_eval and not self.training)
        prob = torch.softmax(self.regularizers[stage](cost), dim=1)
        depth = regress_depth(prob, depth_hyp, self.head)
        conf = prob.max(1).values
        return {"depth": depth, "photometric_confidence": conf, "prob_volume": prob, "depth_values": depth_hyp}

    # -- forward -----------------------------------------------------------------------------
    def forward(self, imgs: Tensor, proj_matrices: Any, depth_values: Tensor) -> dict[str, Any]:
        B, V, _, H, W = imgs.shape
        if H % 4 or W % 4:
            raise ValueError(f"TinyMVSNet needs image sizes divisible by 4, got imgs {tuple(imgs.shape)}")
        per_view = [self.features(imgs[:, v]) for v in range(V)]  # per view: coarse to fine
        dmin, dmax = depth_values[:, 0], depth_values[:, -1]
        base_interval = (dmax - dmin) / ((self.ndepths[0] - 1) * self.interval_ratios[0])
        outputs: dict[str, Any] = {}
        prev_depth = None
        for s in range(self.num_stages):
            feats = [f[s] for f in per_view]
            h, w = feats[0].shape[-2:]
            if self.layout == "cascade":
                if not isinstance(proj_matrices, Mapping):
                    raise ValueError("TinyMVSNet(layout='cascade') needs proj_matrices as a dict of stages")
                P = proj_matrices[f"stage{s + 1}"]
                projs = torch.stack([compose_projection(*split_cascade(P[:, v])) for v in range(V)], 1)
            else:
                projs = proj_matrices
            D = self.ndepths[s]
            steps = torch.arange(D, dtype=imgs.dtype, device=imgs.device).view(1, D, 1, 1)
            if prev_depth is None:
                hyp = dmin.view(B, 1, 1, 1) + steps * (dmax - dmin).view(B, 1, 1, 1) / (D - 1)
                hyp = hyp.expand(B, D, h, w)
            else:
                centre = F.interpolate(prev_depth[:, None], size=(h, w), mode="bilinear", align_corners=False)
                interval = (base_interval * self.interval_ratios[s]).view(B, 1, 1, 1)
                start = (centre - (D / 2) * interval).clamp_min(1e-3)
                hyp = start + steps * interval
            out = self._stage(s, feats, projs, hyp)
            if self.layout == "cascade":
                outputs[f"stage{s + 1}"] = out
            prev_depth = out["depth"].detach()
        outputs.update(out)
        return outputs
