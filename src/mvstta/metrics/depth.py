"""Depth-map metrics of the paper's protocol (MVSAnywhere): rel, tau(1.03), tau(1.10)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from .. import _checks

__all__ = ["DepthMetricAccumulator", "depth_metrics"]

METRIC_NAMES = ("rel", "tau_1.03", "tau_1.10")


def depth_metrics(
    pred: Tensor, gt: Tensor, mask: Tensor | None = None, depth_range: tuple[float, float] | None = None
) -> dict[str, Tensor]:
    """Per-sample depth metrics.

    Over the pixels with valid ground truth (``gt > 0``, finite, ``mask`` where given, inside
    ``depth_range`` where given):

    * ``rel = 100 * mean(|pred - gt| / gt)``;
    * ``tau_t = 100 * mean(max(pred / gt, gt / pred) < t)`` for ``t = 1.03, 1.10``.

    Non-finite or non-positive predictions count as outliers for ``tau``; for ``rel`` a non-finite prediction
    counts as 0 (an error of 100 %). The prediction is resized to the ground truth's size by nearest neighbour.

    Args:
        pred: ``(B, h, w)`` or ``(h, w)`` predicted depth.
        gt: ``(B, H, W)`` or ``(H, W)`` ground-truth depth (0 where unknown).
        mask: optional ``(B, H, W)`` (or ``(H, W)``) validity, nonzero = valid.
        depth_range: optional ``(min, max)``; ground truth outside it is ignored.

    Returns:
        ``{"rel", "tau_1.03", "tau_1.10"}``, each ``(B,)``; NaN for a sample without any valid pixel.

    Examples:
        >>> gt = torch.tensor([[[1.0, 2.0], [4.0, 0.0]]])
        >>> pred = torch.tensor([[[1.0, 2.1], [2.0, 5.0]]])
        >>> {k: round(float(v), 3) for k, v in depth_metrics(pred, gt).items()}
        {'rel': 18.333, 'tau_1.03': 33.333, 'tau_1.10': 66.667}
    """
    _checks.check_tensor(pred, "pred")
    _checks.check_tensor(gt, "gt")
    pred, gt = pred.detach(), gt.detach()
    if pred.dim() == 2:
        pred = pred[None]
    if gt.dim() == 2:
        gt = gt[None]
    if pred.dim() != 3 or gt.dim() != 3:
        raise ValueError(f"pred and gt must have shape (B, h, w), got {tuple(pred.shape)} and {tuple(gt.shape)}")
    _checks.check_dim_equal(pred, "pred", 0, gt, "gt", 0, "batch size")
    valid = torch.isfinite(gt) & (gt > 0)
    if mask is not None:
        if mask.dim() == 2:
            mask = mask[None]
        if mask.shape != gt.shape:
            raise ValueError(f"mask {tuple(mask.shape)} must have the shape of gt {tuple(gt.shape)}")
        valid &= mask.bool() if mask.dtype == torch.bool else mask > 0.5
    if depth_range is not None:
        lo, hi = depth_range
        valid &= (gt >= lo) & (gt <= hi)
    if pred.shape[-2:] != gt.shape[-2:]:
        pred = F.interpolate(pred[:, None], size=gt.shape[-2:], mode="nearest")[:, 0]
    gt_safe = torch.where(valid, gt, torch.ones_like(gt))
    pred_ok = torch.isfinite(pred) & (pred > 0)
    pred_rel = torch.where(torch.isfinite(pred), pred, torch.zeros_like(pred))
    rel_err = (pred_rel - gt_safe).abs() / gt_safe
    pred_safe = torch.where(pred_ok, pred, torch.ones_like(pred))
    ratio = torch.maximum(pred_safe / gt_safe, gt_safe / pred_safe)
    n = valid.flatten(1).sum(1).to(pred.dtype)
    nan = torch.full_like(n, math.nan)

    def _mean(x: Tensor) -> Tensor:
        s = torch.where(valid, x.to(pred.dtype), torch.zeros_like(pred)).flatten(1).sum(1)
        return torch.where(n > 0, 100.0 * s / n.clamp_min(1), nan)

    return {
        "rel": _mean(rel_err),
        "tau_1.03": _mean((ratio < 1.03) & pred_ok),
        "tau_1.10": _mean((ratio < 1.10) & pred_ok),
    }


class DepthMetricAccumulator:
    """Averages `depth_metrics` per sample, then over samples.

    Samples without a valid pixel are counted in ``skipped`` and left out of the averages.

    Examples:
        >>> acc = DepthMetricAccumulator()
        >>> _ = acc.update(torch.ones(2, 4, 4), torch.ones(2, 4, 4))
        >>> acc.compute()["rel"], acc.count
        (0.0, 2)
    """

    def __init__(self) -> None:
        self.samples: list[dict[str, float]] = []
        self.skipped = 0

    def update(self, pred: Tensor, gt: Tensor, mask: Tensor | None = None,
               depth_range: tuple[float, float] | None = None) -> dict[str, Tensor]:
        """Add a batch; returns its per-sample metrics."""
        m = depth_metrics(pred, gt, mask, depth_range)
        for b in range(m["rel"].shape[0]):
            row = {k: float(v[b]) for k, v in m.items()}
            if math.isnan(row["rel"]):
                self.skipped += 1
            else:
                self.samples.append(row)
        return m

    @property
    def count(self) -> int:
        return len(self.samples)

    def compute(self) -> dict[str, float]:
        """Mean over samples of each metric (NaN when there is none)."""
        if not self.samples:
            return {k: math.nan for k in METRIC_NAMES}
        return {k: sum(s[k] for s in self.samples) / len(self.samples) for k in METRIC_NAMES}

    def std(self) -> dict[str, float]:
        """Sample standard deviation over samples of each metric (NaN with fewer than two)."""
        n = len(self.samples)
        if n < 2:
            return {k: math.nan for k in METRIC_NAMES}
        mean = self.compute()
        return {k: math.sqrt(sum((s[k] - mean[k]) ** 2 for s in self.samples) / (n - 1)) for k in METRIC_NAMES}

    def reset(self) -> None:
        self.samples.clear()
        self.skipped = 0
