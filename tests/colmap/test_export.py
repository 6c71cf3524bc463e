"""Depth maps back into COLMAP: the array format against COLMAP's own reader, normals against a plane's, and
COLMAP's fusion on an exported scene puts its points on the true surface."""

import numpy as np
import pycolmap
import pytest
from scipy.spatial import cKDTree

from mvstta.colmap import export_workspace, normals_from_depth, read_colmap_array, write_colmap_array
from mvstta.data.io import read_image
from mvstta.data.outputs import ViewOutput, write_scene_pairs, write_view
from mvstta.fusion import ground_truth_cloud

from ..test_cli import run
from ._scenes import true_views


def _colmap_read(kind, path):
    """A dense map read by COLMAP's own reader, as an array."""
    m = kind()
    m.read(str(path))
    return m.to_array()


def test_the_array_format_is_colmaps(tmp_path):
    depth = np.arange(12, dtype=np.float32).reshape(3, 4) + 0.5
    write_colmap_array(tmp_path / "d.bin", depth)
    assert (tmp_path / "d.bin").read_bytes().startswith(b"4&3&1&")
    np.testing.assert_array_equal(_colmap_read(pycolmap.DepthMap, tmp_path / "d.bin"), depth)
    normals = np.random.default_rng(0).normal(size=(3, 4, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", normals)
    # COLMAP's Mat keeps value (row, col, slice) at slice * width * height + row * width + col: channel by channel
    # (pycolmap's NormalMap.to_array shows that buffer as (H, W, 3) without reordering it, so it is not the oracle)
    data = (tmp_path / "n.bin").read_bytes()
    assert data == b"4&3&3&" + np.ascontiguousarray(normals.transpose(2, 0, 1)).astype("<f4").tobytes()
    assert _colmap_read(pycolmap.NormalMap, tmp_path / "n.bin").shape == (3, 4, 3)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "n.bin"), normals)
    (tmp_path / "bad.bin").write_bytes(b"4&3&1&" + b"\0" * 8)
    with pytest.raises(ValueError, match="the header says 4x3x1 values, the file holds 2"):
        read_colmap_array(tmp_path / "bad.bin")


def test_normals_of_a_tilted_plane_are_its_normal_facing_the_camera():
    K = np.array([[60.0, 0, 15.5], [0, 60.0, 11.5], [0, 0, 1]])
    n_true = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])  # plane n . X = -4
    u, v = np.meshgrid(np.arange(32.0), np.arange(24.0))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    depth = -4.0 / (rays @ n_true)  # the ray's z is 1, so its length along the ray is the depth
    depth[0, 0] = 0.0  # no depth: no normal
    n = normals_from_depth(depth, K)
    np.testing.assert_allclose(n[5:, 5:], np.broadcast_to(n_true, n[5:, 5:].shape), atol=1e-5)
    assert np.all(n[0, 0] == 0) and np.all(n[1, 0] == 0)  # a neighbour it needs has no depth


def test_colmaps_fusion_of_an_exported_scene_lies_on_the_true_surface(tmp_path):
    assert run("synth", "--out", tmp_path / "data", "--presets", "train", "--scenes", "1", "--views", "5",
               "--size", "64", "80", "--seed", "42") == 0
    folder = tmp_path / "data" / "train_00042"
    scene = tmp_path / "ev" / "train_00042"  # eval's layout, the true depth as the prediction
    truth = true_views(folder)
    for t in truth:
        write_view(scene, ViewOutput(t["vid"], t["depth"], np.ones_like(t["depth"]), t["cam"],
                                     read_image(t["image"]), t["depth"]))
    pairs = {t["vid"]: [(s["vid"], 1.0) for s in truth if s is not t] for t in truth}
    write_scene_pairs(scene, pairs)
    record = export_workspace(scene, tmp_path / "dense")
    assert record["views"] == 5
    dense = tmp_path / "dense"
    assert (dense / "stereo" / "fusion.cfg").read_text().splitlines() == [f"{v:08d}.jpg" for v in range(5)]
    fused = pycolmap.stereo_fusion(str(dense / "fused.ply"), str(dense), input_type="geometric", output_type="ply")
    points = np.array([p.xyz for p in fused.points3D.values()])
    assert len(points) > 500  # each fused point merges at least 5 pixels (min_num_pixels) of 5 views of 64x80
    truth_cloud = ground_truth_cloud(scene)
    distance, _ = cKDTree(truth_cloud).query(points)
    median_depth = float(np.median(np.concatenate([t["depth"][t["depth"] > 0] for t in truth])))
    assert np.percentile(distance, 95) < 0.005 * median_depth
    with pytest.raises(FileExistsError):
        export_workspace(scene, dense)
