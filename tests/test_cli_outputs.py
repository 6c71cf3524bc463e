"""What eval writes per sample: the confidence of the returned prediction (the model's own, else the public
MVSNet's probability mass around the expected hypothesis), and the cloud picture's projection."""

import numpy as np
import pytest
import torch

from mvstta.cli._figures import cloud_rgb
from mvstta.cli._outputs import confidence_of


def test_confidence_is_the_models_own_else_the_mass_of_four_hypotheses_around_the_expected_one():
    own = torch.rand(1, 4, 5)
    assert confidence_of({"photometric_confidence": own, "depth": own}, (4, 5)) is not None
    assert torch.equal(confidence_of({"photometric_confidence": own}, (4, 5)), own)
    prob = torch.zeros(1, 8, 1, 3)
    prob[0, :, 0, 0] = torch.tensor([0, 0, 0.1, 0.6, 0.2, 0.1, 0, 0])  # expected index 3.3 -> 3: P2..P5
    prob[0, :, 0, 1] = 1 / 8  # expected index 3.5 -> 3: half the mass
    prob[0, :, 0, 2] = torch.tensor([0.7, 0.2, 0.05, 0.05, 0, 0, 0, 0])  # index 0.45 -> 0: P0..P2 (no P-1)
    conf = confidence_of({"prob_volume": prob}, (1, 3))
    assert conf[0, 0].tolist() == pytest.approx([1.0, 0.5, 0.95])
    assert confidence_of({"prob_volume": prob}, (2, 6)).shape == (1, 2, 6)  # brought to the depth map's size
    assert confidence_of({"depth": own}, (4, 5)) is None


def test_the_cloud_picture_shows_the_nearest_point_of_each_pixel():
    K = np.array([[10.0, 0, 4.0], [0, 10.0, 4.0], [0, 0, 1]])
    pts = np.array([[0.0, 0, 2.0], [0.0, 0, 1.0], [0.2, 0, 2.0]])  # two on the centre ray, the nearer one red
    cols = np.array([[0.0, 0, 1], [1.0, 0, 0], [0, 1.0, 0]])
    img = cloud_rgb(pts, cols, K, np.eye(4), (8, 10))
    assert img[4, 4].tolist() == [1.0, 0, 0] and img[4, 5].tolist() == [0, 1.0, 0]
    assert (img.sum(-1) == 3).sum() == 8 * 10 - 2  # white elsewhere
