"""Point-cloud metrics: DTU's accuracy, completeness and overall; Tanks and Temples' precision, recall and F-score.

Nearest neighbours come from `scipy.spatial.cKDTree` (``pip install "mvstta[fusion]"``).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["cloud_metrics", "downsample"]


def _kdtree(points: np.ndarray):
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # pragma: no cover - scipy is in the fusion extra
        raise ImportError('point-cloud metrics need scipy: pip install "mvstta[fusion]"') from None
    return cKDTree(points)


def _points(name: str, points: np.ndarray) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) points, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has {int((~np.isfinite(arr)).any(1).sum())} non-finite point(s)")
    return arr


def downsample(points: np.ndarray, density: float, seed: int = 0) -> np.ndarray:
    """The indices of a subset of ``points`` ``(N, 3)`` in which no two points are closer than ``density``: in a
    random order fixed by ``seed``, each point not yet removed removes its neighbours within ``density`` (the DTU
    evaluation's reduction to a fixed density).

    Examples:
        >>> pts = np.array([[0, 0, 0], [0.05, 0, 0], [1, 0, 0]], dtype=float)
        >>> len(downsample(pts, 0.1))
        2
    """
    pts = _points("points", points)
    order = np.random.default_rng(seed).permutation(len(pts))
    neighbours = _kdtree(pts).query_ball_point(pts, density)  # every point's, at once
    keep = np.ones(len(pts), bool)
    for i in order:
        if keep[i]:
            keep[neighbours[i]] = False
            keep[i] = True
    return np.sort(np.flatnonzero(keep))


def cloud_metrics(pred: np.ndarray, gt: np.ndarray, threshold: float, *, max_dist: float = math.inf,
                  density: float | None = None, pred_mask: np.ndarray | None = None,
                  gt_mask: np.ndarray | None = None, seed: int = 0) -> dict[str, float]:
    """Accuracy, completeness and overall (DTU), precision, recall and F-score (Tanks and Temples).

    * ``accuracy``: the mean distance from each predicted point to the nearest ground-truth point, over the
      distances below ``max_dist`` (DTU ignores larger ones); ``completeness`` the same from ground truth to
      prediction; ``overall`` their mean.
    * ``precision``: the share of predicted points within ``threshold`` of the ground truth; ``recall`` the share
      of ground-truth points within ``threshold`` of the prediction; ``fscore`` ``2 P R / (P + R)`` (0 where both
      are 0). Shares in percent.

    Args:
        pred: ``(N, 3)`` predicted points; ``gt``: ``(M, 3)`` ground-truth points (same units).
        threshold: the distance of precision and recall.
        max_dist: distances at or above this are left out of accuracy and completeness.
        density: where given, both clouds are first reduced so that no two points are closer than this
            (`downsample`).
        pred_mask, gt_mask: bool ``(N,)`` / ``(M,)``, where given the points that count (an observation mask:
            the points the ground truth could have seen).
        seed: the order of the downsampling.

    Examples:
        >>> g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
        >>> m = cloud_metrics(g + [0, 0, 0.5], g, threshold=1.0)  # the plane shifted by 0.5
        >>> m["accuracy"], m["completeness"], m["fscore"]
        (0.5, 0.5, 100.0)
    """
    p, g = _points("pred", pred), _points("gt", gt)
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0, got {threshold!r}")
    for name, mask, pts in (("pred_mask", pred_mask, p), ("gt_mask", gt_mask, g)):
        if mask is not None and np.shape(mask) != (len(pts),):
            raise ValueError(f"{name} must be ({len(pts)},) booleans, got shape {np.shape(mask)}")
    p = p if pred_mask is None else p[np.asarray(pred_mask, bool)]
    g = g if gt_mask is None else g[np.asarray(gt_mask, bool)]
    if density is not None:
        p, g = p[downsample(p, density, seed)], g[downsample(g, density, seed)]
    if not len(p) or not len(g):
        raise ValueError(f"cloud_metrics needs points on both sides, got {len(p)} predicted and {len(g)} "
                         "ground-truth point(s)")
    to_gt, _ = _kdtree(g).query(p)
    to_pred, _ = _kdtree(p).query(g)
    acc = _mean_below(to_gt, max_dist)
    comp = _mean_below(to_pred, max_dist)
    precision = 100.0 * float(np.mean(to_gt < threshold))
    recall = 100.0 * float(np.mean(to_pred < threshold))
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"accuracy": acc, "completeness": comp, "overall": (acc + comp) / 2, "precision": precision,
            "recall": recall, "fscore": fscore, "points": float(len(p)), "gt_points": float(len(g))}


def _mean_below(d: np.ndarray, cut: float) -> float:
    d = d[d < cut]
    return float(d.mean()) if len(d) else math.nan
