import math

import pytest
import torch

from mvstta import DepthMetricAccumulator, depth_metrics


def test_hand_worked_example():
    gt = torch.tensor([[[1.0, 2.0, 4.0], [10.0, 0.0, 5.0]]])
    pred = torch.tensor([[[1.02, 2.1, 2.0], [10.0, 7.0, float("nan")]]])
    # valid: 1, 2, 4, 10, 5 (gt 0 ignored). |pred-gt|/gt: 0.02, 0.05, 0.5, 0, 1 (NaN counts as 0 -> 100 %)
    # ratios: 1.02, 1.05, 2, 1, outlier
    m = depth_metrics(pred, gt)
    assert float(m["rel"]) == pytest.approx(100 * (0.02 + 0.05 + 0.5 + 0 + 1) / 5)
    assert float(m["tau_1.03"]) == pytest.approx(100 * 2 / 5)
    assert float(m["tau_1.10"]) == pytest.approx(100 * 3 / 5)


def test_negative_prediction_is_outlier_and_mask_and_range():
    gt = torch.tensor([[[1.0, 2.0], [3.0, 50.0]]])
    pred = torch.tensor([[[-1.0, 2.0], [3.0, 50.0]]])
    m = depth_metrics(pred, gt)
    assert float(m["tau_1.03"]) == pytest.approx(75.0)
    assert float(m["rel"]) == pytest.approx(100 * 2.0 / 4)
    m = depth_metrics(pred, gt, mask=torch.tensor([[[0, 1], [1, 1]]]))
    assert float(m["tau_1.03"]) == pytest.approx(100.0)
    m = depth_metrics(pred, gt, depth_range=(0.5, 10.0))
    assert float(m["tau_1.03"]) == pytest.approx(100 * 2 / 3)


def test_prediction_resized_by_nearest_to_gt():
    pred = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    gt = torch.tensor([[[1.0, 1.0, 2.0, 2.0]] * 2 + [[3.0, 3.0, 4.0, 4.0]] * 2])
    m = depth_metrics(pred, gt)
    assert float(m["rel"]) == 0.0 and float(m["tau_1.03"]) == 100.0


def test_batch_is_per_sample_and_empty_sample_is_nan():
    gt = torch.ones(2, 2, 2)
    gt[1] = 0
    m = depth_metrics(torch.ones(2, 2, 2) * 1.05, gt)
    assert m["rel"].shape == (2,)
    assert float(m["rel"][0]) == pytest.approx(5.0) and math.isnan(float(m["rel"][1]))


def test_accumulator_averages_per_sample_then_over_samples():
    acc = DepthMetricAccumulator()
    # Sample 1: 4 px with rel 10 %; sample 2: 1 px exact. Per-sample average: 5 %, not 8 % (pixel average).
    acc.update(torch.full((1, 2, 2), 1.1), torch.ones(1, 2, 2))
    gt2 = torch.zeros(1, 2, 2)
    gt2[0, 0, 0] = 1.0
    acc.update(torch.ones(1, 2, 2), gt2)
    acc.update(torch.ones(1, 2, 2), torch.zeros(1, 2, 2))  # no valid pixel: skipped
    assert acc.count == 2 and acc.skipped == 1
    assert acc.compute()["rel"] == pytest.approx(5.0)
    assert acc.std()["rel"] == pytest.approx(math.sqrt(2 * 25.0))
    acc.reset()
    assert acc.count == 0 and math.isnan(acc.compute()["rel"])


def test_bad_input():
    with pytest.raises(ValueError, match="batch size"):
        depth_metrics(torch.ones(2, 2, 2), torch.ones(3, 2, 2))
    with pytest.raises(ValueError, match="mask"):
        depth_metrics(torch.ones(1, 2, 2), torch.ones(1, 2, 2), mask=torch.ones(1, 3, 2))
