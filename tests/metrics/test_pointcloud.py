"""Point-cloud metrics on hand-worked clouds."""

import math

import numpy as np
import pytest

from mvstta.metrics.pointcloud import cloud_metrics, downsample


def _plane(n=20, step=1.0, z=0.0):
    g = np.arange(n) * step
    return np.stack(np.meshgrid(g, g, [z]), -1).reshape(-1, 3)


def test_a_plane_shifted_by_d_has_accuracy_and_completeness_d():
    gt = _plane()
    m = cloud_metrics(gt + [0, 0, 0.3], gt, threshold=0.5)
    assert m["accuracy"] == pytest.approx(0.3) and m["completeness"] == pytest.approx(0.3)
    assert m["overall"] == pytest.approx(0.3) and m["fscore"] == 100.0
    far = cloud_metrics(gt + [0, 0, 0.3], gt, threshold=0.2)  # beyond the threshold: nothing counts
    assert far["precision"] == far["recall"] == far["fscore"] == 0.0


def test_a_half_covered_surface_has_the_expected_completeness_and_fscore():
    gt = _plane(20)
    pred = gt[gt[:, 0] < 10]  # the left half, exactly
    m = cloud_metrics(pred, gt, threshold=0.5)
    assert m["accuracy"] == 0.0 and m["precision"] == 100.0 and m["recall"] == 50.0
    assert m["fscore"] == pytest.approx(2 * 100 * 50 / 150)
    # the uncovered half's distances: column k of 10..19 is k - 9 away from the covered edge at 9
    expected = np.mean([0.0] * 200 + [k - 9.0 for k in range(10, 20) for _ in range(20)])
    assert m["completeness"] == pytest.approx(expected)
    cut = cloud_metrics(pred, gt, threshold=0.5, max_dist=5.0)  # DTU: distances >= 5 left out
    kept = [0.0] * 200 + [k - 9.0 for k in range(10, 14) for _ in range(20)]
    assert cut["completeness"] == pytest.approx(np.mean(kept))


def test_masks_and_downsampling():
    gt = _plane(10)
    outlier = np.array([[100.0, 100.0, 100.0]])
    pred = np.concatenate([gt, outlier])
    mask = np.ones(len(pred), bool)
    mask[-1] = False
    assert cloud_metrics(pred, gt, 0.5, pred_mask=mask)["accuracy"] == 0.0
    assert cloud_metrics(pred, gt, 0.5)["precision"] == pytest.approx(100 * 100 / 101)
    dense = _plane(20, step=0.5)  # 4x the points of the unit grid, same extent
    idx = downsample(dense, 0.9)
    d = dense[idx]
    gaps = np.linalg.norm(d[:, None] - d[None], axis=-1) + np.eye(len(d)) * 9
    assert gaps.min() > 0.9 and len(idx) < len(dense)
    with pytest.raises(ValueError, match="pred must be"):
        cloud_metrics(np.zeros((3, 2)), gt, 0.5)
    with pytest.raises(ValueError, match="points on both sides"):
        cloud_metrics(pred, gt, 0.5, pred_mask=np.zeros(len(pred), bool))
    assert math.isnan(cloud_metrics(gt + [0, 0, 10], gt, 0.5, max_dist=1.0)["accuracy"])
