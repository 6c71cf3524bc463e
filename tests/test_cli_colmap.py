"""mvstta colmap end to end: a model of known cameras through eval gives what the same scene laid out by hand gives;
structure from motion on procedural photos recovers the cameras and depths, resumes after a stop, and refuses photos
that do not register; the command's refusals."""

import importlib.util
import json
import shutil
import warnings

import numpy as np
import pycolmap
import pytest

from mvstta.colmap import read_model
from mvstta.data.io import Camera, read_cam, read_pfm, write_cam

from .colmap._scenes import reconstruction_of, true_views
from .test_cli import run


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli_colmap")
    assert run("synth", "--out", root / "data", "--presets", "lighting", "--scenes", "1", "--views", "5",
               "--size", "64", "96", "--seed", "41") == 0
    return root, root / "data" / "lighting_00041"


def test_eval_on_a_converted_model_matches_eval_on_the_scene_laid_out_by_hand(scene, tmp_path, capsys):
    root, folder = scene
    model = tmp_path / "sparse"
    model.mkdir()
    reconstruction_of(folder).write(str(model))
    low, high = 300.0, 1000.0
    assert run("colmap", "--model", model, "--images", folder / "images", "--out", tmp_path / "own", "--scene", "s",
               "--depth-range", low, high) == 0
    assert "wrote " in capsys.readouterr().out
    # the same scene by hand: its own files, without ground truth, with the same range and pairs
    hand = tmp_path / "hand" / "s"
    shutil.copytree(folder, hand)
    shutil.rmtree(hand / "depths")
    shutil.copyfile(tmp_path / "own" / "s" / "pair.txt", hand / "pair.txt")
    for t in true_views(folder):
        write_cam(hand / "cams" / f"{t['vid']:08d}_cam.txt",
                  Camera(t["cam"].extrinsic, t["cam"].intrinsic, low, (high - low) / 191, 192, high))
    common = ["--checkpoint", "casmvsnet-cpu-baseline", "--views", "3", "--photo-views", "1", "--no-pictures"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a rejected step is not what this test is about
        assert run("eval", "--data", tmp_path / "own", "--out", tmp_path / "ev_own", *common) == 0
        assert run("eval", "--data", tmp_path / "hand", "--out", tmp_path / "ev_hand", *common) == 0
    for v in range(5):
        a = read_pfm(tmp_path / "ev_own" / "s" / "depth_est" / f"{v:08d}.pfm")
        b = read_pfm(tmp_path / "ev_hand" / "s" / "depth_est" / f"{v:08d}.pfm")
        np.testing.assert_allclose(a, b, rtol=1e-4)
    # and back into COLMAP: a dense workspace per scene, fused by COLMAP's own fusion
    capsys.readouterr()
    assert run("colmap", "--export", tmp_path / "ev_own", "--out", tmp_path / "dense", "--fuse") == 0
    assert "COLMAP's fusion: " in capsys.readouterr().out and (tmp_path / "dense" / "s" / "fused.ply").is_file()
    assert sorted(p.name for p in (tmp_path / "dense" / "s" / "stereo" / "depth_maps").iterdir()) == [
        f"{v:08d}.jpg.geometric.bin" for v in range(5)]
    assert run("colmap", "--export", tmp_path / "ev_own", "--out", tmp_path / "dense") == 2
    assert "exist(s); give --overwrite" in capsys.readouterr().err


def _rotation_angle(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Eight procedural photos of an in-domain scene (this seed registers every one)."""
    root = tmp_path_factory.mktemp("photos")
    assert run("synth", "--out", root / "data", "--presets", "train", "--scenes", "1", "--views", "8",
               "--size", "192", "256", "--seed", "60") == 0
    return root / "data" / "train_00060"


def test_structure_from_motion_recovers_the_cameras_and_depths_and_resumes(photos, tmp_path, monkeypatch, capsys):
    out = tmp_path / "own"
    real_mapping, stops = pycolmap.incremental_mapping, []

    def stopped(*a, **k):  # a stop during mapping, after features and matches are kept
        stops.append(True)
        raise KeyboardInterrupt

    monkeypatch.setattr(pycolmap, "incremental_mapping", stopped)
    assert run("colmap", "--photos", photos / "images", "--out", out) == 2
    assert stops and not (out / "train_00060").exists() and (out / ".train_00060.sfm" / "features.db").is_file()
    monkeypatch.setattr(pycolmap, "incremental_mapping", real_mapping)

    def again(*a, **k):
        raise AssertionError("a finished stage ran again")

    monkeypatch.setattr(pycolmap, "extract_features", again)
    monkeypatch.setattr(pycolmap, "match_exhaustive", again)
    assert run("colmap", "--photos", photos / "images", "--out", out) == 0
    err = capsys.readouterr().err
    assert "colmap: mapping" in err and "colmap: features" not in err.split("interrupted")[-1]
    assert not (out / ".train_00060.sfm").exists() and (out / "train_00060" / "sfm" / "sparse").is_dir()
    # with estimated intrinsics (COLMAP's SIMPLE_RADIAL, its principal point at the image centre, 1.2 and 1.4 px
    # from the true one here) the depths are within a few percent
    assert _recovery(out / "train_00060", photos) < 0.03


def test_known_intrinsics_are_kept_as_given(photos, tmp_path):
    K = true_views(photos)[0]["cam"].intrinsic  # each view of a procedural scene has its own K, within 2 % of view 0's
    params = f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}"  # COLMAP's pixel convention
    assert run("colmap", "--photos", photos / "images", "--out", tmp_path / "own", "--camera-model", "PINHOLE",
               "--camera-params", params) == 0
    scene = tmp_path / "own" / "train_00060"
    for path in (scene / "cams").glob("*_cam.txt"):  # kept as given through mapping, in the cams' convention
        np.testing.assert_allclose(read_cam(path).intrinsic, K, atol=1e-6)
    assert _recovery(scene, photos) < 0.03


def _recovery(scene, photos) -> float:
    """Asserts that the scene's relative rotations are within 1 degree of the truth and returns the median relative
    error of its sparse points' depths against the true depth maps, after scaling by a similarity between the
    recovered and the true camera centres."""
    record = json.loads((scene / "colmap.json").read_text())
    assert len(record["views"]) == 8
    truth = {t["image"].name: t for t in true_views(photos)}
    cams = [(read_cam(scene / "cams" / f"{v['view']:08d}_cam.txt"), truth[v["name"]]) for v in record["views"]]
    for cam_i, t_i in cams:
        for cam_j, t_j in cams:
            got = cam_j.extrinsic[:3, :3] @ cam_i.extrinsic[:3, :3].T
            true = t_j["cam"].extrinsic[:3, :3] @ t_i["cam"].extrinsic[:3, :3].T
            assert _rotation_angle(got @ true.T) < 1.0
    centre = lambda E: -E[:3, :3].T @ E[:3, 3]  # noqa: E731
    got = np.stack([centre(c.extrinsic) for c, _ in cams])
    true = np.stack([centre(t["cam"].extrinsic) for _, t in cams])
    scale = np.linalg.norm(true - true.mean(0)) / np.linalg.norm(got - got.mean(0))
    rec = read_model(scene / "sparse")
    errors = []
    for (cam, t), v in zip(cams, record["views"]):
        for p in rec.images[v["image_id"]].points2D:
            if p.has_point3D():
                x = cam.intrinsic @ (cam.extrinsic[:3, :3] @ rec.points3D[p.point3D_id].xyz + cam.extrinsic[:3, 3])
                u, w = np.round(x[:2] / x[2]).astype(int)
                gt = t["depth"][w, u] if 0 <= w < t["depth"].shape[0] and 0 <= u < t["depth"].shape[1] else 0
                if gt > 0:
                    errors.append(abs(x[2] * scale - gt) / gt)
    assert len(errors) > 500
    for cam, t in cams:  # the ranges, scaled, cover the true depths
        lo, hi = np.percentile(t["depth"][t["depth"] > 0], [2, 98])
        assert cam.depth_min * scale <= lo and cam.depth_max * scale >= hi
    return float(np.median(errors))


def test_photos_that_do_not_register_are_refused_in_one_line(tmp_path, capsys):
    from PIL import Image

    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(3):
        Image.new("RGB", (96, 64), (120, 120, 120)).save(blank / f"{k}.png")
    assert run("colmap", "--photos", blank, "--out", tmp_path / "own") == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("mvstta: error:") and "registered no pair of photos" in err
    assert not (tmp_path / "own" / "blank").exists()


@pytest.mark.parametrize("argv, message", [
    (["--model", "{tmp}/nope", "--images", "{tmp}/empty"], "COLMAP model folder not found"),
    (["--model", "{tmp}"], "--model needs --images"),
    (["--photos", "{tmp}/empty"], "0 photo(s) found"),
    (["--photos", "{tmp}/empty", "--camera-model", "PINHOLE", "--camera-params", "500,500,32"],
     "--camera-params: camera model PINHOLE takes 4 parameters (fx, fy, cx, cy), got 3"),
    (["--photos", "{tmp}/empty", "--camera-model", "NOPE"], "--camera-model: unknown COLMAP camera model 'NOPE'"),
    (["--photos", "{tmp}/empty", "--depth-range", "5", "1"], "--depth-range must be (low, high) with 0 < low < high"),
    (["--photos", "{tmp}", "--images", "{tmp}", "--fuse"], "--fuse, --images do(es) nothing with --photos"),
    (["--export", "{tmp}", "--num-depth", "48"], "--num-depth do(es) nothing with --export"),
])
def test_the_commands_refusals_are_one_line(tmp_path, capsys, argv, message):
    (tmp_path / "empty").mkdir()  # --out is tmp_path / "out", beside it
    filled = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert run("colmap", *filled, "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("mvstta: error:") and err.count("\n") == 1, err


def test_without_pycolmap_the_command_says_which_install_brings_it(tmp_path, monkeypatch, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pycolmap" else real(name, *a))
    assert run("colmap", "--photos", tmp_path, "--out", tmp_path / "out") == 2
    assert 'mvstta colmap needs pycolmap, not installed here: pip install "mvstta[colmap]"' in capsys.readouterr().err


def test_a_scene_folder_over_its_photos_or_an_export_into_its_input_is_refused(tmp_path, capsys):
    photos = tmp_path / "proj" / "images"
    photos.mkdir(parents=True)
    # the default scene name of proj/images is "proj": --out tmp_path would write proj/ over the photos' folder
    assert run("colmap", "--photos", photos, "--out", tmp_path) == 2
    assert "holds --photos" in capsys.readouterr().err
    assert run("colmap", "--export", tmp_path, "--out", tmp_path / "dense") == 2
    assert "lies inside --export" in capsys.readouterr().err
