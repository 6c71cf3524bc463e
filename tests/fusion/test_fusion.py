"""Fusion: the ground-truth depth maps of a procedural scene fuse onto its analytic surfaces; a wrong view is
filtered out; the PLY is the public code's, written atomically."""

import warnings

import numpy as np
import pytest
import torch

from mvstta.data.io import Camera
from mvstta.data.outputs import ViewOutput, view_paths, write_scene_pairs, write_view
from mvstta.data.synthetic._primitives import cast
from mvstta.data.synthetic._scenes import object_scene
from mvstta.data.synthetic.presets import get_preset
from mvstta.data.synthetic.render import GENERATOR_VERSION, render_scene
from mvstta.fusion import FusionOptions, fuse_scene, read_ply, warn_if_empty, write_ply

SEED, VIEWS, H, W = 3, 8, 48, 64


@pytest.fixture(scope="module")
def scene():
    return render_scene("train", seed=SEED, views=VIEWS, height=H, width=W)


def _write(root, sc, depths=None, confidence=None):
    for v in range(VIEWS):
        lo, hi = sc.depth_ranges[v]
        d = sc.depths[v] if depths is None else depths[v]
        conf = np.ones_like(d) if confidence is None else confidence[v]
        write_view(root, ViewOutput(v, d, conf, Camera(sc.extrinsics[v], sc.intrinsics[v], lo, (hi - lo) / 63, 64,
                                                       hi), sc.images[v]))
    write_scene_pairs(root, sc.pairs)
    return root


def _surface_error(sc, cloud):
    """Each fused point's relative distance along its reference camera's ray from the scene's analytic surface
    (the primitives the renderer cast its depth maps against)."""
    preset = get_preset("train")
    rng = np.random.default_rng([SEED, GENERATOR_VERSION, sum(map(ord, preset.name))])  # the renderer's draws
    objs, _ = object_scene(rng, preset)
    E = sc.extrinsics[cloud.view_of]
    centres = -np.einsum("nji,nj->ni", E[:, :3, :3], E[:, :3, 3])
    rays = cloud.points.astype(np.float64) - centres
    dist = np.linalg.norm(rays, axis=1)
    hit, _, _ = cast([o.prim for o in objs], torch.tensor(centres), torch.tensor(rays / dist[:, None]))
    return np.abs(hit.numpy() - dist) / dist


@pytest.mark.parametrize("method", ["standard", "dynamic"])
def test_fusing_the_ground_truth_depths_recovers_the_scenes_surfaces(scene, tmp_path, method):
    root = _write(tmp_path / "s", scene)
    cloud = fuse_scene(root, FusionOptions(method=method, min_views=3))
    assert len(cloud.points) > 0.4 * VIEWS * H * W  # most pixels of most views agree with 3 others
    err = _surface_error(scene, cloud)
    assert np.percentile(err, 99) < 5e-3 and err.max() < 2e-2  # on the surface (stated tolerance)
    assert set(np.unique(cloud.view_of)) == set(range(VIEWS))
    for v, stats in cloud.views.items():
        assert stats["kept"] == int((cloud.view_of == v).sum()) <= stats["confident"] == H * W


def test_a_view_that_disagrees_with_the_others_loses_its_points_and_confidence_masks_pixels(scene, tmp_path):
    depths = scene.depths.copy()
    depths[0] = depths[0] * 1.1  # 10 % too far: no source agrees
    conf = np.ones_like(scene.depths)
    conf[1, :, : W // 2] = 0.5  # the left half of view 1 is not confident
    cloud = fuse_scene(_write(tmp_path / "s", scene, depths, conf), FusionOptions(min_views=3))
    # (a pixel pushed 10 % along its ray can land on another surface that agrees: a handful)
    assert cloud.views[0]["kept"] < 0.01 * H * W < 0.3 * H * W < cloud.views[2]["kept"]
    assert cloud.views[1]["confident"] == H * W - H * (W // 2)
    kept_one = cloud.points[cloud.view_of == 1]
    E, K = scene.extrinsics[1], scene.intrinsics[1]
    cam = kept_one @ E[:3, :3].T + E[:3, 3]
    u = (cam @ K.T)[:, 0] / cam[:, 2]
    assert (u > W // 2 - 1).all()  # only the confident half made points


def test_the_ply_is_binary_xyz_float_and_rgb_bytes_and_round_trips(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    cols = np.random.default_rng(1).integers(0, 256, size=(50, 3)).astype(np.uint8)
    path = tmp_path / "cloud.ply"
    write_ply(path, pts, cols)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header and "element vertex 50" in header
    for line in ("property float x", "property float y", "property float z", "property uchar red",
                 "property uchar green", "property uchar blue"):
        assert line in header
    p, c = read_ply(path)
    assert np.array_equal(p, pts) and np.array_equal(c, cols)


def test_an_interrupted_write_leaves_no_file_and_an_empty_cloud_is_refused(tmp_path, monkeypatch):
    import plyfile

    def broken(self, stream):
        stream.write(b"ply\nformat binary_little_endian 1.0\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(plyfile.PlyData, "write", broken)
    with pytest.raises(KeyboardInterrupt):
        write_ply(tmp_path / "c.ply", np.zeros((3, 3)), np.zeros((3, 3)))
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    with pytest.raises(ValueError, match="no points"):
        write_ply(tmp_path / "c.ply", np.zeros((0, 3)), np.zeros((0, 3)))
    from mvstta.fusion import FusedCloud

    with pytest.warns(UserWarning, match=r"scene 'scan9' kept no point \(standard: confidence > 0.9.*no "
                                         r"reference view with source views"):  # nothing to fuse at all
        assert not warn_if_empty(FusedCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)), "scan9",
                                 FusionOptions())
    counts = {0: {"pixels": 20, "confident": 0, "kept": 0}}
    with pytest.warns(UserWarning, match=r"kept no point .*Lower --min-confidence or --min-views"):
        assert not warn_if_empty(FusedCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), counts), "scan9",
                                 FusionOptions())


def test_missing_and_mismatched_files_are_named(scene, tmp_path):
    root = _write(tmp_path / "s", scene)
    view_paths(root, 3)["confidence"].unlink()
    with pytest.raises(FileNotFoundError, match=r"confidence/00000003\.pfm"):
        fuse_scene(root)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(fuse_scene(root, FusionOptions(min_confidence=0.0, min_views=3)).points)  # not read
    from mvstta.data.io import write_pfm

    write_pfm(view_paths(root, 3)["confidence"], np.ones((H, W + 1), np.float32))
    with pytest.raises(ValueError, match=r"confidence is 65x48 but the depth map .*00000003\.pfm is 64x48"):
        fuse_scene(root)
    view_paths(root, 5)["depth"].unlink()
    with pytest.raises(FileNotFoundError, match=r"depth_est/00000005\.pfm \(source view 5 of reference view \d"):
        fuse_scene(root, FusionOptions(min_confidence=0.0))


def test_a_camera_for_another_size_than_its_depth_map_is_named(scene, tmp_path):
    """A cam whose K is for 4x the depth map's size (its principal point far outside the map) is refused naming the
    cam file, before any pixel is fused with the wrong geometry."""
    from mvstta.data.io import read_cam, write_cam

    root = _write(tmp_path / "s", scene)
    path = view_paths(root, 2)["cam"]
    cam = read_cam(path)
    K = cam.intrinsic.copy()
    K[:2] *= 4
    write_cam(path, Camera(cam.extrinsic, K, cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max))
    with pytest.raises(ValueError, match=r"00000002_cam\.txt.*principal point .* lies outside the 64x48 depth map"):
        fuse_scene(root, FusionOptions(min_confidence=0.0))
