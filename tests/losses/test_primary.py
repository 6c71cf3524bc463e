import pytest
import torch

from mvstta import CascadeDepthLoss, ExpectationDepthLoss
from mvstta.losses.primary import expectation_depth


def _smooth_l1(x):
    x = abs(x)
    return 0.5 * x * x if x < 1 else x - 0.5


def test_cascade_loss_hand_value_with_stage_weights_and_mask():
    gt = {f"stage{i}": torch.full((1, 2, 2), 5.0) for i in (1, 2, 3)}
    mask = {k: torch.ones(1, 2, 2) for k in gt}
    mask["stage3"][0, 0, 0] = 0.0  # ignored pixel with a huge error
    est = {"stage1": {"depth": torch.full((1, 2, 2), 5.5)}, "stage2": {"depth": torch.full((1, 2, 2), 7.0)},
           "stage3": {"depth": torch.full((1, 2, 2), 5.0)}}
    est["stage3"]["depth"][0, 0, 0] = 100.0
    est["stage3"]["depth"][0, 1, 1] = 4.0
    expected = 0.5 * _smooth_l1(0.5) + 1.0 * _smooth_l1(2.0) + 2.0 * (_smooth_l1(1.0) / 3)
    value = CascadeDepthLoss()(est, {"depth": gt, "mask": mask})
    assert float(value) == pytest.approx(expected)


def test_single_stage_loss_and_gradient():
    est = torch.tensor([[[1.0, 2.0]]], requires_grad=True)
    loss = CascadeDepthLoss()({"depth": est}, {"depth": torch.tensor([[[1.5, 2.0]]]), "mask": torch.ones(1, 1, 2)})
    assert float(loss.detach()) == pytest.approx(_smooth_l1(0.5) / 2)
    loss.backward()
    torch.testing.assert_close(est.grad, torch.tensor([[[-0.25, 0.0]]]))


def test_expectation_loss_hand_value():
    prob = torch.zeros(1, 3, 1, 2)
    prob[0, 0, 0, 0] = 1.0  # depth 1
    prob[0, 1, 0, 1] = prob[0, 2, 0, 1] = 0.5  # depth 2.5
    hyp = torch.tensor([[1.0, 2.0, 3.0]])
    torch.testing.assert_close(expectation_depth(prob, hyp), torch.tensor([[[1.0, 2.5]]]))
    out = {"stage1": {"prob_volume": prob, "depth_values": hyp}}
    batch = {"depth": {"stage1": torch.tensor([[[2.0, 2.0]]])}, "mask": {"stage1": torch.ones(1, 1, 2)}}
    assert float(ExpectationDepthLoss(stage_weights=(3.0,))(out, batch)) == pytest.approx(3.0 * (1.0 + 0.5) / 2)


def test_bad_input():
    with pytest.raises(ValueError, match="'depth' and 'mask'"):
        CascadeDepthLoss()({"depth": torch.ones(1, 2, 2)}, {"depth": torch.ones(1, 2, 2)})
    with pytest.raises(ValueError, match="same shape"):
        CascadeDepthLoss()({"depth": torch.ones(1, 2, 2)}, {"depth": torch.ones(1, 3, 2), "mask": torch.ones(1, 3, 2)})
    with pytest.raises(ValueError, match="lack"):
        CascadeDepthLoss()({"depth": torch.ones(1, 2, 2)},
                           {"depth": {"stage1": torch.ones(1, 2, 2)}, "mask": {"stage1": torch.ones(1, 2, 2)}})
    with pytest.raises(ValueError, match="prob_volume"):
        ExpectationDepthLoss()({"depth": torch.ones(1, 2, 2)},
                               {"depth": torch.ones(1, 2, 2), "mask": torch.ones(1, 2, 2)})
