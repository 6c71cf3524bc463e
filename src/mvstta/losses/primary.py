"""Supervised primary losses (paper Eq. 5): the backbone's own depth loss."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry.cameras import stage_keys

__all__ = ["CascadeDepthLoss", "ExpectationDepthLoss", "HypothesisCrossEntropyLoss", "expectation_depth"]


def _pairs(
    outputs: Mapping, batch: Mapping, weights: Sequence[float] | None
) -> list[tuple[Mapping, Tensor, Tensor, float]]:
    """(stage outputs, gt depth, gt mask, weight) for every supervised stage."""
    if "depth" not in batch or "mask" not in batch:
        raise ValueError(f"batch must hold 'depth' and 'mask' ground truth, got keys {sorted(batch)}")
    gt, mask = batch["depth"], batch["mask"]
    if isinstance(gt, Mapping):
        if not isinstance(mask, Mapping):
            raise ValueError("batch['depth'] is per stage (a dict) but batch['mask'] is not")
        stages = stage_keys(gt)
        missing = [s for s in stages if s not in outputs or s not in mask]
        if missing:
            raise ValueError(f"ground truth has stages {stages} but outputs/mask lack {missing}")
        w = list(weights) if weights is not None else [1.0] * len(stages)
        if len(w) < len(stages):
            raise ValueError(f"{len(stages)} supervised stages {stages} but only {len(w)} stage weights {w}")
        w = w[len(w) - len(stages):]  # the last weights go with the last stages
        return [(outputs[s], gt[s], mask[s], float(wi)) for s, wi in zip(stages, w)]
    return [(outputs, gt, mask, 1.0)]


def _check_pair(est: Tensor, gt: Tensor, mask: Tensor, where: str) -> None:
    if est.shape != gt.shape or gt.shape != mask.shape:
        raise ValueError(
            f"{where}: predicted depth {tuple(est.shape)}, ground-truth depth {tuple(gt.shape)} and mask "
            f"{tuple(mask.shape)} must have the same shape (B, h, w)"
        )


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """The mean of ``values`` where the boolean ``mask`` is set (0, with the graph kept, where it is nowhere
    set). Without indexing or a data-dependent branch, so that it runs under ``torch.func.vmap`` (vectorised
    meta-training); values outside the mask, finite or not, do not enter the result or its gradient.

    Examples:
        >>> masked_mean(torch.tensor([1.0, 2.0, float("nan")]), torch.tensor([True, True, False]))
        tensor(1.5000)
    """
    return torch.where(mask, values, 0.0).sum() / mask.sum().clamp_min(1)


class _StagewiseDepthLoss(nn.Module):
    """Sum over supervised stages of ``weight * term(stage outputs, gt, mask)``."""

    def __init__(self, stage_weights: Sequence[float] = (0.5, 1.0, 2.0)) -> None:
        super().__init__()
        ok = isinstance(stage_weights, Sequence) and not isinstance(stage_weights, str) and len(stage_weights) > 0
        try:
            weights = tuple(float(w) for w in stage_weights) if ok else ()
        except (TypeError, ValueError):
            weights = ()
        if not weights or not all(math.isfinite(w) and w >= 0 for w in weights):
            raise ValueError(f"stage_weights must be a non-empty sequence of finite numbers >= 0 (first stage to "
                             f"last), got {stage_weights!r}")
        self.stage_weights = weights

    def _term(self, out: Mapping, gt: Tensor, mask: Tensor, where: str) -> Tensor:
        raise NotImplementedError

    def forward(self, outputs: Mapping, batch: Mapping) -> Tensor:
        total = None
        for i, (out, gt, mask, w) in enumerate(_pairs(outputs, batch, self.stage_weights)):
            term = w * self._term(out, gt, mask, f"stage {i + 1}")
            total = term if total is None else total + term
        return total


class CascadeDepthLoss(_StagewiseDepthLoss):
    """CasMVSNet's supervised loss: smooth-L1 on ``mask > 0.5`` pixels, summed over stages with weights.

    For single-stage models (``batch["depth"]`` a tensor) it is the MVSNet loss: smooth-L1 on the final depth.

    Args:
        stage_weights: weight of each stage, first to last (CasMVSNet: ``(0.5, 1.0, 2.0)``). With fewer
            supervised stages than weights, the last weights are used.

    Call:
        ``loss(outputs, batch)``: ``outputs["stageK"]["depth"]`` ``(B, h_K, w_K)`` (or ``outputs["depth"]``),
        ``batch["depth"]`` and ``batch["mask"]``: dicts ``{"stageK": (B, h_K, w_K)}`` (or tensors). Returns a
        scalar.

    Examples:
        >>> gt = {"stage1": torch.ones(1, 4, 4)}
        >>> CascadeDepthLoss()({"stage1": {"depth": torch.ones(1, 4, 4)}}, {"depth": gt, "mask": gt})
        tensor(0.)
    """

    def _term(self, out: Mapping, gt: Tensor, mask: Tensor, where: str) -> Tensor:
        est = out["depth"]
        _check_pair(est, gt, mask, where)
        return masked_mean(F.smooth_l1_loss(est, gt, reduction="none"), mask > 0.5)


def expectation_depth(prob_volume: Tensor, depth_values: Tensor) -> Tensor:
    """Soft-argmax depth ``sum_d prob(d) * d``.

    Args:
        prob_volume: ``(B, D, h, w)`` probabilities over hypotheses.
        depth_values: ``(B, D)`` or per-pixel ``(B, D, h, w)`` hypotheses.

    Returns:
        ``(B, h, w)``.
    """
    if prob_volume.dim() != 4:
        raise ValueError(f"prob_volume must have shape (B, D, h, w), got {tuple(prob_volume.shape)}")
    if depth_values.dim() == 2:
        depth_values = depth_values[:, :, None, None]
    if depth_values.dim() != 4 or depth_values.shape[:2] != prob_volume.shape[:2]:
        raise ValueError(
            f"depth_values {tuple(depth_values.shape)} does not match prob_volume {tuple(prob_volume.shape)}: "
            "expected (B, D) or (B, D, h, w) with the same B and D"
        )
    return (prob_volume * depth_values).sum(1)


class ExpectationDepthLoss(_StagewiseDepthLoss):
    """L1 loss on the expectation depth, for classification (winner-take-all) backbones (paper Sec. 3.1).

    Per supervised stage, the depth is ``sum(prob_volume * depth_values, 1)`` from that stage's outputs, and
    the loss is the mean absolute error over ``mask > 0.5``, weighted as in `CascadeDepthLoss`.

    Args:
        stage_weights: weight of each stage, first to last.

    Call:
        ``loss(outputs, batch)``: outputs per stage (or at the top level) hold ``prob_volume`` ``(B, D, h, w)``
        and ``depth_values`` ``(B, D, h, w)`` or ``(B, D)``; ground truth as in `CascadeDepthLoss`.
    """

    def _term(self, out: Mapping, gt: Tensor, mask: Tensor, where: str) -> Tensor:
        if "prob_volume" not in out or "depth_values" not in out:
            raise ValueError(f"{where} outputs lack 'prob_volume'/'depth_values', got {sorted(out)}")
        est = expectation_depth(out["prob_volume"], out["depth_values"])
        _check_pair(est, gt, mask, where)
        return masked_mean((est - gt).abs(), mask > 0.5)


class HypothesisCrossEntropyLoss(_StagewiseDepthLoss):
    """Cross-entropy over depth hypotheses, for winner-take-all backbones (TransMVSNet-style training).

    Per supervised stage the target is the hypothesis nearest to the ground truth at each pixel; pixels with
    ``mask > 0.5`` whose ground truth lies inside the stage's hypothesis range are used.

    Args:
        stage_weights: weight of each stage, first to last.

    Call:
        ``loss(outputs, batch)``: outputs per stage hold ``prob_volume`` ``(B, D, h, w)`` and ``depth_values``
        ``(B, D, h, w)`` or ``(B, D)``; ground truth as in `CascadeDepthLoss`.

    Examples:
        >>> prob = torch.tensor([0.1, 0.7, 0.2]).view(1, 3, 1, 1)
        >>> out = {"prob_volume": prob, "depth_values": torch.tensor([[1.0, 2.0, 3.0]])}
        >>> gt = torch.full((1, 1, 1), 2.2)
        >>> round(float(HypothesisCrossEntropyLoss()(out, {"depth": gt, "mask": torch.ones(1, 1, 1)})), 4)
        0.3567
    """

    def _term(self, out: Mapping, gt: Tensor, mask: Tensor, where: str) -> Tensor:
        if "prob_volume" not in out or "depth_values" not in out:
            raise ValueError(f"{where} outputs lack 'prob_volume'/'depth_values', got {sorted(out)}")
        prob, hyp = out["prob_volume"], out["depth_values"]
        if hyp.dim() == 2:
            hyp = hyp[:, :, None, None].expand_as(prob)
        _check_pair(prob[:, 0], gt, mask, where)
        target = (hyp - gt[:, None]).abs().argmin(1)  # (B, h, w)
        inside = (gt >= hyp[:, 0]) & (gt <= hyp[:, -1])
        logp = torch.log(prob.clamp_min(1e-12))
        picked = torch.gather(logp, 1, target[:, None])[:, 0]
        return -masked_mean(picked, (mask > 0.5) & inside)
