"""A COLMAP model of known cameras converts to the folder layout with the true cameras, ranges that cover the true
depth and the public converters' pairs; bad models are refused in one line with nothing written."""

import json
import shutil

import numpy as np
import pycolmap
import pytest

from mvstta.colmap import ConversionOptions, convert_model, intrinsics, read_model
from mvstta.data import FolderDataset, read_cam, read_image, read_pair, read_pfm

from ..test_cli import run
from ._scenes import reconstruction_of, true_views, write_colmap_38_binary


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("colmap")
    assert run("synth", "--out", root / "data", "--presets", "lighting", "--scenes", "1", "--views", "5",
               "--size", "48", "64", "--seed", "40") == 0
    return root, root / "data" / "lighting_00040"


@pytest.fixture(scope="module")
def models(scene):
    """The scene's reconstruction written as binary (today's layout), text, and COLMAP 3.8's binary."""
    root, folder = scene
    rec = reconstruction_of(folder)
    binary, text, old = root / "sparse_bin", root / "sparse_txt", root / "sparse_38"
    binary.mkdir()
    text.mkdir()
    rec.write(str(binary))
    rec.write_text(str(text))
    write_colmap_38_binary(rec, old)
    assert (binary / "rigs.bin").is_file() and not (old / "rigs.bin").exists()
    return {"binary": binary, "text": text, "colmap-3.8": old}


@pytest.mark.parametrize("kind", ["binary", "text", "colmap-3.8"])
def test_a_model_of_known_cameras_comes_back_as_the_true_cameras(scene, models, tmp_path, kind):
    _, folder = scene
    record = convert_model(models[kind], folder / "images", tmp_path / "own" / "s")
    out = tmp_path / "own" / "s"
    truth = true_views(folder)
    assert [v["name"] for v in record["views"]] == [t["image"].name for t in truth]
    for t in truth:
        cam = read_cam(out / "cams" / f"{t['vid']:08d}_cam.txt")
        np.testing.assert_allclose(cam.intrinsic, t["cam"].intrinsic, rtol=0, atol=1e-6)
        np.testing.assert_allclose(cam.extrinsic, t["cam"].extrinsic, rtol=1e-9, atol=1e-6)
        gt = read_pfm(folder / "depths" / f"{t['vid']:08d}.pfm")
        lo, hi = np.percentile(gt[gt > 0], [1, 99])
        assert cam.depth_min <= lo and cam.depth_max >= hi  # the range covers the true depth
        assert cam.num_depth == 192
        assert cam.depth_min + 191 * cam.depth_interval == pytest.approx(cam.depth_max, rel=1e-9)
        assert (out / "images" / t["image"].name).read_bytes() == t["image"].read_bytes()
    assert all(v["range_from"] == "points" and v["points"] >= 20 for v in record["views"])
    pairs = read_pair(out / "pair.txt")
    assert sorted(pairs) == [0, 1, 2, 3, 4] and all(len(src) == 4 for src in pairs.values())
    assert all(ref not in [v for v, _ in src] for ref, src in pairs.items())
    assert json.loads((out / "colmap.json").read_text())["views"] == record["views"]
    assert read_model(out / "sparse").num_images() == 5
    ds = FolderDataset(out.parent, num_views=3)  # what eval reads
    assert len(ds) == 5 and not ds.has_ground_truth


def test_the_pixel_convention_moves_the_principal_point_by_half_a_pixel():
    camera = pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[50.0, 52.0, 32.0, 24.0], camera_id=1)
    K = intrinsics(camera)
    points = np.array([[0.3, -0.2, 2.0], [-1.0, 0.5, 4.0], [0.0, 0.0, 1.0]])
    colmap_uv = camera.img_from_cam(points)  # COLMAP's image coordinates: the first pixel's centre at (0.5, 0.5)
    ours = points @ K.T
    np.testing.assert_allclose(ours[:, :2] / ours[:, 2:], colmap_uv - 0.5, atol=1e-12)
    simple = pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48, params=[50.0, 32.0, 24.0], camera_id=2)
    np.testing.assert_allclose(intrinsics(simple), [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    with pytest.raises(ValueError, match=r"camera 3 is OPENCV with distortion \[0.1, 0.0, 0.0, 0.0\], not a pinhole"):
        intrinsics(pycolmap.Camera(model="OPENCV", width=64, height=48, params=[50, 50, 32, 24, 0.1, 0, 0, 0],
                                   camera_id=3))


def _radial(folder, tmp_path, k):
    """The scene's model with SIMPLE_RADIAL cameras of distortion ``k``, converted to ``tmp_path/own/s``: the
    model's folder, the record and the lines logged."""
    sparse = tmp_path / "radial"
    sparse.mkdir()
    reconstruction_of(folder, model="SIMPLE_RADIAL", k=k).write(str(sparse))
    logged = []
    return sparse, convert_model(sparse, folder / "images", tmp_path / "own" / "s", log=logged.append), logged


def test_a_camera_model_with_zero_distortion_converts_directly(scene, tmp_path):
    _, folder = scene
    sparse, record, logged = _radial(folder, tmp_path, k=0.0)
    assert not record["undistorted"] and not any("undistorting" in line for line in logged)
    for t in true_views(folder):
        cam = read_cam(tmp_path / "own" / "s" / "cams" / f"{t['vid']:08d}_cam.txt")
        K = t["cam"].intrinsic
        f = (K[0, 0] + K[1, 1]) / 2
        np.testing.assert_allclose(cam.intrinsic, [[f, 0, K[0, 2]], [0, f, K[1, 2]], [0, 0, 1]], atol=1e-6)


def test_a_distorted_camera_model_is_undistorted_through_pycolmap(scene, tmp_path):
    _, folder = scene
    sparse, record, logged = _radial(folder, tmp_path, k=0.05)
    out = tmp_path / "own" / "s"
    assert record["undistorted"] and any("undistorting 5 images of SIMPLE_RADIAL" in line for line in logged)
    assert not (out / "undistorted").exists()
    undistorted = read_model(out / "sparse")
    assert {c.model.name for c in undistorted.cameras.values()} == {"PINHOLE"}
    # every sparse point lands, through the written cam, where the undistorted model observes it (less half a pixel)
    names = {v["name"]: v["view"] for v in record["views"]}
    checked = 0
    for image in undistorted.images.values():
        cam = read_cam(out / "cams" / f"{names[image.name]:08d}_cam.txt")
        h, w = read_image(next((out / "images").glob(f"{names[image.name]:08d}.*"))).shape[:2]
        assert (w, h) == (undistorted.cameras[image.camera_id].width, undistorted.cameras[image.camera_id].height)
        for p in image.points2D:
            if p.has_point3D():
                X = undistorted.points3D[p.point3D_id].xyz
                x = cam.intrinsic @ (cam.extrinsic[:3, :3] @ X + cam.extrinsic[:3, 3])
                np.testing.assert_allclose(x[:2] / x[2], np.asarray(p.xy) - 0.5, atol=1e-3)
                checked += 1
    assert checked > 100
    refused = tmp_path / "refused" / "s"
    with pytest.raises(ValueError, match="SIMPLE_RADIAL have lens distortion; undistort them first"):
        convert_model(sparse, folder / "images", refused, ConversionOptions(undistort=False))
    assert not refused.parent.exists() or list(refused.parent.iterdir()) == []


def test_a_given_range_and_the_fallback_for_views_with_few_points(scene, models, tmp_path):
    _, folder = scene
    out = tmp_path / "given" / "s"
    convert_model(models["binary"], folder / "images", out, ConversionOptions(depth_range=(100.0, 900.0),
                                                                                num_depth=64))
    cam = read_cam(out / "cams" / "00000002_cam.txt")
    assert (cam.depth_min, cam.depth_max, cam.num_depth) == (100.0, 900.0, 64)
    assert cam.depth_interval == pytest.approx(800.0 / 63)
    # a view that sees too few points takes the widest range of the others
    rec = read_model(models["binary"])
    sparse = tmp_path / "few"
    sparse.mkdir()
    image = rec.images[3]
    for pid in [p.point3D_id for p in image.points2D if p.has_point3D()][:-5]:
        rec.delete_observation(3, next(i for i, p in enumerate(rec.images[3].points2D) if p.point3D_id == pid))
    rec.write(str(sparse))
    record = convert_model(sparse, folder / "images", tmp_path / "few_out" / "s")
    views = record["views"]
    assert views[2]["range_from"] == "fallback" and views[2]["points"] == 0
    others = [v["depth_range"] for v in views if v["range_from"] == "points"]
    assert views[2]["depth_range"] == [min(r[0] for r in others), max(r[1] for r in others)]


def test_bad_models_are_refused_by_name_with_nothing_written(scene, models, tmp_path):
    _, folder = scene
    out = tmp_path / "out" / "s"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="holds no COLMAP sparse model"):
        convert_model(empty, folder / "images", out)
    broken = tmp_path / "broken"
    shutil.copytree(models["binary"], broken)
    (broken / "images.bin").write_bytes((broken / "images.bin").read_bytes()[:30])
    with pytest.raises(ValueError, match="not a readable COLMAP sparse model"):
        convert_model(broken, folder / "images", out)
    no_points = tmp_path / "lone"
    rec = pycolmap.Reconstruction()
    rec.write(str(no_points.mkdir() or no_points))
    with pytest.raises(ValueError, match="the model has no registered image"):
        convert_model(no_points, folder / "images", out)
    images = tmp_path / "images"
    shutil.copytree(folder / "images", images)
    (images / "00000003.png").unlink()
    with pytest.raises(FileNotFoundError, match="00000003.png'.* is missing from"):
        convert_model(models["binary"], images, out)
    shutil.copyfile(folder / "images" / "00000000.png", images / "00000003.png")
    from PIL import Image

    Image.new("RGB", (10, 10)).save(images / "00000001.png")
    with pytest.raises(ValueError, match=r"00000001.png is 10x10 \(WxH\) but its COLMAP camera 2 is 64x48"):
        convert_model(models["binary"], images, out)
    assert not out.parent.exists() or list(out.parent.iterdir()) == []  # nothing half written
    convert_model(models["binary"], folder / "images", out)
    with pytest.raises(FileExistsError, match="exists"):
        convert_model(models["binary"], folder / "images", out)
