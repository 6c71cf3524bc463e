"""CasMVSNet (Gu et al., CVPR 2020), reimplemented with the public code's architecture and call contract."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..adapters.base import ModelSplit
from ..geometry.cameras import compose_projection, split_cascade
from ._common import (
    ConvBnReLU,
    CostRegNet,
    check_head,
    homography_warp,
    photometric_confidence,
    regress_depth,
    variance_volume,
)

__all__ = ["CasMVSNet", "FeaturePyramid"]


class FeaturePyramid(nn.Module):
    """CasMVSNet's FPN feature extractor: three outputs at 1/4, 1/2 and full resolution with
    ``4b``, ``2b`` and ``b`` channels (``b = base_channels``)."""

    def __init__(self, base_channels: int = 8) -> None:
        super().__init__()
        b = base_channels
        self.conv0 = nn.Sequential(ConvBnReLU(3, b), ConvBnReLU(b, b))
        self.conv1 = nn.Sequential(ConvBnReLU(b, 2 * b, 5, 2, 2), ConvBnReLU(2 * b, 2 * b), ConvBnReLU(2 * b, 2 * b))
        self.conv2 = nn.Sequential(ConvBnReLU(2 * b, 4 * b, 5, 2, 2), ConvBnReLU(4 * b, 4 * b),
                                   ConvBnReLU(4 * b, 4 * b))
        self.out1 = nn.Conv2d(4 * b, 4 * b, 1, bias=False)
        self.inner1 = nn.Conv2d(2 * b, 4 * b, 1, bias=True)
        self.inner2 = nn.Conv2d(b, 4 * b, 1, bias=True)
        self.out2 = nn.Conv2d(4 * b, 2 * b, 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(4 * b, b, 3, padding=1, bias=False)
        self.out_channels = [4 * b, 2 * b, b]

    def forward(self, img: Tensor) -> dict[str, Tensor]:
        conv0 = self.conv0(img)
        conv1 = self.conv1(conv0)
        conv2 = self.conv2(conv1)
        intra = conv2
        out = {"stage1": self.out1(intra)}
        intra = F.interpolate(intra, scale_factor=2.0, mode="nearest") + self.inner1(conv1)
        out["stage2"] = self.out2(intra)
        intra = F.interpolate(intra, scale_factor=2.0, mode="nearest") + self.inner2(conv0)
        out["stage3"] = self.out3(intra)
        return out


class CasMVSNet(nn.Module):
    """Cascade cost-volume MVS network.

    Three stages at 1/4, 1/2 and full resolution with ``ndepths`` hypotheses spaced ``interval_ratios`` times
    the input interval ``(depth_max - depth_min) / D``; stage 1 spans ``[depth_min, depth_max]``, later stages
    centre their hypotheses on the previous stage's depth (detached, upsampled). Variance cost volume, one
    3D U-Net per stage, softmax over hypotheses, expectation depth and MVSNet's photometric confidence.
    With default arguments it has the public model's 934,304 parameters (48,920 in the features, 885,384 in
    the three regularisers). Unlike the public code, its eval path builds the cost volume out of place, so it
    is autograd-safe in both modes.

    Args:
        ndepths: hypotheses per stage (each divisible by 8).
        interval_ratios: hypothesis spacing per stage relative to the input interval.
        base_channels: feature-network width (8 in the public model).
        cr_base_channels: regulariser widths per stage (8, 8, 8).
        head: ``"expectation"`` (soft-argmax) or ``"argmax"`` (winner-take-all, like TransMVSNet/GeoMVSNet:
            no depth gradient; train it with `ExpectationDepthLoss` or
            `HypothesisCrossEntropyLoss`, adapt it through `ExpectationDepth`).
        warp_align_corners: the feature warp's ``grid_sample`` convention (``True``: the one the public
            checkpoints were trained with; ``False``: the public code as it runs unchanged under torch >= 1.3;
            see ``docs/public_models.md``).

    Call:
        ``model(imgs, proj_matrices, depth_values)``: ``imgs`` ``(B, V, 3, H, W)`` in [0, 1] (H, W divisible by
        32), ``proj_matrices`` ``{"stage1", "stage2", "stage3"}`` each ``(B, V, 2, 4, 4)``, ``depth_values``
        ``(B, D)``. Returns ``{"stageK": {"depth" (B, h_K, w_K), "photometric_confidence", "prob_volume"
        (B, D_K, h_K, w_K), "depth_values" (B, D_K, h_K, w_K)}}`` and the last stage's keys at the top level.

    Examples:
        >>> sum(p.numel() for p in CasMVSNet().parameters())
        934304
    """

    size_multiple = 32  #: H and W must be multiples of this (FPN and 3-D U-Net); the wrapper checks it first

    def __init__(
        self,
        ndepths: Sequence[int] = (48, 32, 8),
        interval_ratios: Sequence[float] = (4.0, 2.0, 1.0),
        base_channels: int = 8,
        cr_base_channels: Sequence[int] = (8, 8, 8),
        head: str = "expectation",
        warp_align_corners: bool = True,
    ) -> None:
        super().__init__()
        self.warp_align_corners = bool(warp_align_corners)
        if not (len(ndepths) == len(interval_ratios) == len(cr_base_channels) == 3):
            raise ValueError(f"CasMVSNet has 3 stages: got ndepths={ndepths}, interval_ratios={interval_ratios}, "
                             f"cr_base_channels={cr_base_channels}")
        bad = [d for d in ndepths if d % 8 or d <= 0]
        if bad:
            raise ValueError(f"every entry of ndepths must be a positive multiple of 8 (3D U-Net), got {ndepths}")
        self.ndepths = [int(d) for d in ndepths]
        self.interval_ratios = [float(r) for r in interval_ratios]
        self.head = check_head(head)
        self.feature = FeaturePyramid(base_channels)
        self.cost_regularization = nn.ModuleList(
            CostRegNet(c, b) for c, b in zip(self.feature.out_channels, cr_base_channels))

    def forward(self, imgs: Tensor, proj_matrices: Mapping[str, Tensor], depth_values: Tensor,
                prefix: Mapping[str, Any] | None = None, last_stage: int = 3) -> dict[str, Any]:
        """See the class docstring; ``prefix`` (from `compute_prefix` on the same inputs) skips the
        features and the stages it holds; ``last_stage`` < 3 stops after that stage (the outputs then hold
        ``"stage1"`` .. ``f"stage{last_stage}"`` only, without the top-level final keys)."""
        B, V, _, H, W = imgs.shape
        if H % 32 or W % 32:
            raise ValueError(f"CasMVSNet needs H and W divisible by 32, got imgs {tuple(imgs.shape)}")
        missing = [k for k in ("stage1", "stage2", "stage3") if k not in proj_matrices]
        if missing:
            raise ValueError(f"CasMVSNet needs proj_matrices stages stage1..stage3; missing {missing}")
        if prefix is None:
            prefix = {"features": [self.feature(imgs[:, v]) for v in range(V)], "stages": {}}
        if last_stage not in (1, 2, 3):
            raise ValueError(f"last_stage must be 1, 2 or 3, got {last_stage!r}")
        outputs = self._stages(imgs, proj_matrices, depth_values, prefix, last_stage)
        if last_stage == 3:
            outputs.update(outputs["stage3"])
        return outputs

    def compute_prefix(self, imgs: Tensor, proj_matrices: Mapping[str, Tensor], depth_values: Tensor,
                       stages: int, cost: bool = False, layers: int = 0) -> dict[str, Any]:
        """The features of every view and the outputs of the first ``stages`` stages, for ``forward(...,
        prefix=)``; with ``cost``, also the next stage's hypotheses and cost volume (``prefix["cost"]``: they
        depend only on the features and the earlier stages, not on that stage's regulariser) and the outputs of
        its regulariser's first ``layers`` layers (``CostRegNet.LAYERS``; ``prefix["regulariser"]``)."""
        prefix: dict[str, Any] = {"features": [self.feature(imgs[:, v]) for v in range(imgs.shape[1])],
                                  "stages": {}}
        prefix["stages"] = self._stages(imgs, proj_matrices, depth_values, prefix, stages)
        if cost and stages < 3:
            key = f"stage{stages + 1}"
            prefix["cost"] = {key: self._cost_volume(imgs, proj_matrices, depth_values, prefix, stages)}
            if layers:
                prefix["regulariser"] = {key: self.cost_regularization[stages].state(prefix["cost"][key][1], layers)}
        return prefix

    def adaptation_split(self, adapted: Sequence[str]) -> ModelSplit | None:
        """What adaptation may compute once per sample (`split`): the features, the
        stages before the first whose regulariser adapts, that stage's cost volume and its regulariser's layers
        before the first that adapts, when no feature parameter adapts (later stages see the earlier depth
        detached, so it does not change while only later parameters do)."""
        regs = [n.split(".") for n in adapted if n.startswith("cost_regularization.")]
        if len(regs) != len(adapted) or any(len(r) < 4 or r[2] not in CostRegNet.LAYERS for r in regs):
            return None  # a feature parameter, or one this split does not know, adapts
        first = min(int(r[1]) for r in regs)
        layers = min(CostRegNet.LAYERS.index(r[2]) for r in regs if int(r[1]) == first)
        return ModelSplit(lambda imgs, proj, dv: self.compute_prefix(imgs, proj, dv, first, cost=True,
                                                                     layers=layers))

    def adaptation_resume(self, prefix: Mapping[str, Any], outputs: Mapping[str, Any]) -> dict[str, Any]:
        """The prefix that continues after the stages in ``outputs`` (a forward pass stopped by
        `adaptation_stop`, with the parameters the prediction uses): the prediction then runs only the
        later stages (`resume`)."""
        done = {k: v for k, v in outputs.items() if k in ("stage1", "stage2")}
        return {"features": prefix["features"], "stages": done}

    def adaptation_stop(self, scored: Sequence[str]) -> dict[str, int] | None:
        """What adaptation steps whose loss scores only the stages named in ``scored`` may skip
        (`truncation`): the stages after the last scored one (no scored depth
        depends on them)."""
        known = {f"stage{k}": k for k in (1, 2, 3)}
        if not scored or any(s not in known for s in scored):
            return None
        last = max(known[s] for s in scored)
        return {"last_stage": last} if last < 3 else None

    def _stages(self, imgs: Tensor, proj_matrices: Mapping[str, Tensor], depth_values: Tensor,
                prefix: Mapping[str, Any], stop: int) -> dict[str, Any]:
        """Stage outputs up to ``stop``, continuing after the ones in ``prefix["stages"]`` (with the cost volume
        in ``prefix["cost"]`` where it holds the stage's)."""
        outputs: dict[str, Any] = dict(prefix["stages"])
        for s in range(len(outputs), stop):
            key = f"stage{s + 1}"
            cached = prefix.get("cost", {}).get(key)
            hyp, cost = cached if cached is not None else self._cost_volume(imgs, proj_matrices, depth_values,
                                                                              {**prefix, "stages": outputs}, s)
            state = prefix.get("regulariser", {}).get(key)
            prob = torch.softmax(self.cost_regularization[s](cost, state), dim=1)
            depth = regress_depth(prob, hyp, self.head)
            outputs[key] = {"depth": depth, "photometric_confidence": photometric_confidence(prob),
                            "prob_volume": prob, "depth_values": hyp}
        return outputs

    def _cost_volume(self, imgs: Tensor, proj_matrices: Mapping[str, Tensor], depth_values: Tensor,
                     prefix: Mapping[str, Any], s: int) -> tuple[Tensor, Tensor]:
        """``(hypotheses (B, D, h, w), variance cost volume (B, C, D, h, w))`` of stage ``s + 1`` (0-based
        ``s``), after the stages in ``prefix["stages"]`` (stage ``s``'s depth, detached, centres them)."""
        B = imgs.shape[0]
        depth_min, depth_max = depth_values[:, 0], depth_values[:, -1]
        key = f"stage{s + 1}"
        feats = [f[key] for f in prefix["features"]]
        h, w = feats[0].shape[-2:]
        D = self.ndepths[s]
        steps = torch.arange(D, dtype=imgs.dtype, device=imgs.device).view(1, D, 1, 1)
        if s == 0:
            step = ((depth_max - depth_min) / (D - 1)).view(B, 1, 1, 1)
            hyp = (depth_min.view(B, 1, 1, 1) + steps * step).expand(B, D, h, w)
        else:
            depth = prefix["stages"][f"stage{s}"]["depth"]
            centre = F.interpolate(depth.detach()[:, None], size=(h, w), mode="bilinear", align_corners=False)
            depth_interval = (depth_max - depth_min) / depth_values.shape[1]
            interval = (self.interval_ratios[s] * depth_interval).view(B, 1, 1, 1)
            start = (centre - (D / 2) * interval).clamp_min(1e-6)
            hyp = start + steps * interval * (D / (D - 1))  # D/2 intervals either side, as the public code
        projs = proj_matrices[key]
        ref_proj = compose_projection(*split_cascade(projs[:, 0]))
        warped = [homography_warp(f, compose_projection(*split_cascade(projs[:, v])), ref_proj, hyp,
                                  self.warp_align_corners)
                  for v, f in enumerate(feats[1:], start=1)]
        return hyp, variance_volume(feats[0], warped)
