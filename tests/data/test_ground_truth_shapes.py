"""Ground truth of the wrong shape is refused by name; a map smaller by a whole factor is brought to the image."""

import numpy as np
import pytest

from mvstta.data import FolderDataset, MVSFormatError, read_pfm, write_pfm
from mvstta.data.synthetic import render_scene, write_scene


@pytest.fixture()
def scene(tmp_path):
    write_scene(render_scene("train", seed=2, views=3, height=32, width=40), tmp_path / "data", "s")
    return tmp_path / "data"


@pytest.mark.parametrize("shape, message", [((1, 1), "is 1x1 \\(WxH\\) but its image is 40x32"),
                                            ((32, 20), "is 20x32 \\(WxH\\)"),
                                            ((2, 3), "is 3x2"),
                                            ((32, 40, 3), "must have one channel, got 3")])
def test_a_depth_map_of_another_shape_is_refused_naming_the_file(scene, shape, message):
    path = scene / "s" / "depths" / "00000000.pfm"
    write_pfm(path, np.ones(shape, np.float32))
    ds = FolderDataset(scene, num_views=2)
    with pytest.raises(MVSFormatError, match=f"{path}: .*{message}"):
        ds[0]


def test_a_quarter_size_depth_map_is_brought_to_the_image_size(scene):
    path = scene / "s" / "depths" / "00000000.pfm"
    full = read_pfm(path)
    write_pfm(path, full[1::4, 1::4])  # (8, 10)
    item = FolderDataset(scene, num_views=2)[0]
    depth = item["depth"]["stage3"].numpy()  # 40 wide, centre-cropped to 32 (a multiple of 32): columns 4..35
    assert depth.shape == (32, 32) and np.array_equal(depth[::4, ::4], full[1::4, 1::4][:, 1:9])


def test_eval_warns_about_samples_without_valid_ground_truth(scene, tmp_path):
    from mvstta.cli import main

    path = scene / "s" / "depths" / "00000000.pfm"
    write_pfm(path, np.full((32, 40), np.nan, np.float32))
    with pytest.warns(UserWarning, match=r"1 sample\(s\) have no valid ground-truth pixel .* s view 0"):
        assert main(["eval", "--data", str(scene), "--checkpoint", "casmvsnet-cpu-baseline", "--out",
                     str(tmp_path / "e"), "--tta-steps", "0", "--views", "2", "--photo-views", "0",
                     "--num-depth", "48", "--no-files"]) == 0
