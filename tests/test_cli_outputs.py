"""What eval writes per sample: the confidence of the returned prediction (the model's own, else the public
MVSNet's probability mass around the expected hypothesis), and the cloud picture's projection."""

import numpy as np
import pytest
import torch

from mvstta.cli._figures import cloud_image, cloud_rgb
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
    img = cloud_image(pts, cols, K, np.eye(4), (8, 10))
    assert img[4, 4].tolist() == [1.0, 0, 0] and img[4, 5].tolist() == [0, 1.0, 0]
    assert np.isnan(img[..., 0]).sum() == 8 * 10 - 2  # no point elsewhere
    rgb = cloud_rgb(pts, cols, K, np.eye(4), (8, 10))
    assert rgb[4, 4].tolist() == [1.0, 0, 0] and np.isfinite(rgb).all()
    assert (rgb == rgb[0, 0]).all(-1).sum() == 8 * 10 - 2  # the no-data grey elsewhere
    behind = cloud_image(np.array([[0.0, 0, -1.0]]), np.array([5.0]), K, np.eye(4), (8, 10))
    assert np.isnan(behind).all()  # a point behind the camera is not drawn


def test_pixels_without_ground_truth_are_grey_and_zero_error_black_in_a_readable_picture(tmp_path):
    import imageio.v3 as iio
    from matplotlib.colors import to_rgba

    from mvstta.cli import _figures as fig_
    from mvstta.cli._outputs import _write_pictures
    from mvstta.data.outputs import ViewOutput

    gt = np.full((6, 8), 2.0)
    valid = np.ones((6, 8), bool)
    valid[0, 0] = False
    pred = gt.copy()
    pred[1, 1] = 2.2  # 10 % off
    err = fig_.relative_error(pred, gt, valid)
    assert np.isnan(err[0, 0]) and err[2, 2] == 0 and err[1, 1] == pytest.approx(10.0)
    cmap = fig_._cmap(fig_.ERROR_MAP)
    colours = cmap(np.ma.masked_invalid(np.array([err[0, 0], err[2, 2]])) / 10.0)
    assert tuple(colours[0]) == pytest.approx(to_rgba(fig_.NO_DATA)) and colours[1][:3] == pytest.approx(
        [0, 0, 0], abs=0.02)  # "no ground truth" is not "no error"
    view = ViewOutput(3, pred.astype(np.float32), None, None, np.full((6, 8, 3), 0.5), None)
    path = _write_pictures(tmp_path, {"scene": "s", "ref_view": 3, "rel": 1.25, "tau_1.03": 97.9}, view, gt, valid)
    assert path == tmp_path / "s" / "vis" / "00000003.png"
    assert iio.imread(path).shape[1] >= 1000  # four panels a person can read, not 8 pixels wide
