"""eval's per-scene output layout (the public CasMVSNet test script's) and mvstta fuse, end to end on a scene whose
100x100 images eval crops to 96x96."""

import json
import warnings

import numpy as np
import pytest

from mvstta.data import FolderDataset
from mvstta.data.io import read_cam, read_image, read_pfm

from .test_cli import run


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuse")
    assert run("synth", "--out", root / "data", "--presets", "lighting", "--scenes", "1", "--views", "5",
               "--size", "100", "100", "--seed", "30") == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert run("eval", "--data", root / "data", "--checkpoint", "casmvsnet-cpu-meta", "--out", root / "ev",
                   "--tta-steps", "0", "--views", "3", "--photo-views", "0", "--num-depth", "48", "--fuse",
                   "--min-views", "2", "--min-confidence", "0.5") == 0
    return root, "lighting_00030"


def test_eval_writes_the_public_layout_with_the_cameras_of_the_cropped_depth(evaluated):
    root, scene = evaluated
    out, data = root / "ev" / scene, root / "data" / scene
    for v in range(5):
        depth = read_pfm(out / "depth_est" / f"{v:08d}.pfm")
        assert depth.shape == (96, 96) and read_pfm(out / "confidence" / f"{v:08d}.pfm").shape == (96, 96)
        assert (out / "depth_est" / f"{v:08d}.pfm").read_bytes().startswith(b"Pf\n96 96\n-1")
        lines = [line.rstrip() for line in (out / "cams" / f"{v:08d}_cam.txt").read_text().splitlines()]
        # the public fusion's read_camera_parameters: extrinsic on lines 1-4, intrinsic on lines 7-9
        E = np.fromstring(" ".join(lines[1:5]), sep=" ").reshape(4, 4)
        K = np.fromstring(" ".join(lines[7:10]), sep=" ").reshape(3, 3)
        original = read_cam(data / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_allclose(E, original.extrinsic, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(K[:2, 2], original.intrinsic[:2, 2] - 2, atol=1e-4)  # the centre crop of 2 px
        # the written ground truth, taken to the world with the written camera and into the original view,
        # lands 2 px down and right, on the original ground truth
        gt = read_pfm(out / "depth_gt" / f"{v:08d}.pfm")
        ys, xs = np.nonzero(gt > 0)
        cam = np.linalg.inv(K) @ np.stack([xs, ys, np.ones_like(xs)]) * gt[ys, xs]
        world = np.linalg.inv(E) @ np.vstack([cam, np.ones_like(xs)])
        seen = original.intrinsic @ (original.extrinsic @ world)[:3]
        u, w = seen[0] / seen[2], seen[1] / seen[2]
        np.testing.assert_allclose(u, xs + 2, atol=1e-3)
        np.testing.assert_allclose(w, ys + 2, atol=1e-3)
        np.testing.assert_allclose(read_pfm(data / "depths" / f"{v:08d}.pfm")[ys + 2, xs + 2], gt[ys, xs],
                                   rtol=1e-5)
        image = read_image(out / "images" / f"{v:08d}.jpg")
        crop = read_image(data / "images" / f"{v:08d}.png")[2:98, 2:98]
        assert image.shape == (96, 96, 3) and np.abs(image - crop).mean() < 0.02  # JPEG of the cropped image
    pair = (out / "pair.txt").read_text().split("\n")
    assert int(pair[0]) == 5 and all(int(x) < 5 for x in pair[2].split()[1::2])  # the public read_pair_file
    assert len(FolderDataset(root / "ev", num_views=3)) == 5  # a scene folder is a dataset scene


def test_eval_fuse_writes_a_ply_per_scene_and_scores_it(evaluated):
    root, scene = evaluated
    res = json.loads((root / "ev" / "fusion.json").read_text())
    row = res["scenes"][scene]
    assert row["ply"] == f"{scene}.ply" and (root / "ev" / row["ply"]).is_file() and row["points"] > 1000
    m = row["metrics"]
    assert 0 < m["accuracy"] < m["threshold"] and 0 < m["fscore"] <= 100 and m["max_dist"] > m["threshold"]
    assert res["options"]["min_views"] == 2


def test_fuse_names_bad_input_and_never_writes_an_empty_cloud(evaluated, tmp_path, capsys):
    import shutil

    root, scene = evaluated
    out = tmp_path / "ev"
    shutil.copytree(root / "ev" / scene, out / scene)
    assert run("fuse", tmp_path / "nothing") == 2
    assert "not found" in capsys.readouterr().err
    with pytest.warns(UserWarning, match=f"scene '{scene}' kept no point"):
        assert run("fuse", out, "--min-views", "9") == 0
    assert not list(out.glob("*.ply")) and json.loads((out / "fusion.json").read_text())["scenes"][scene][
        "points"] == 0
    (out / scene / "confidence" / "00000002.pfm").unlink()
    assert run("fuse", out) == 2
    assert "confidence/00000002.pfm" in capsys.readouterr().err
    assert run("fuse", out, "--min-confidence", "0", "--min-views", "2") == 0 and (out / f"{scene}.ply").is_file()
    assert run("fuse", out, "--min-confidence", "1.5") == 2
    assert "--min-confidence must be in [0, 1), got 1.5" in capsys.readouterr().err


def test_fuse_retracts_its_summary_when_it_starts_and_takes_the_folders_lock(evaluated, tmp_path, monkeypatch):
    import os
    import shutil
    import socket

    import mvstta.cli.fuse as fuse_module

    root, scene = evaluated
    out = tmp_path / "ev"
    shutil.copytree(root / "ev", out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        assert run("fuse", out, "--min-views", "1", "--min-confidence", "0.5") == 0
    assert json.loads((out / "fusion.json").read_text())["options"]["min_views"] == 1

    def stopped(*a, **k):  # killed while it writes its first PLY
        raise KeyboardInterrupt

    monkeypatch.setattr(fuse_module, "write_ply", stopped)
    assert run("fuse", out, "--min-views", "2", "--min-confidence", "0.5") == 2
    assert not (out / "fusion.json").exists()  # never the first run's summary beside the second run's files
    (out / ".mvstta.lock").write_text(f"{os.getpid()} {socket.gethostname()}")  # another run holds the folder
    assert run("fuse", out) == 2
    assert (out / ".mvstta.lock").exists() and not (out / "fusion.json").exists()
