"""MVS datasets (mvstta.data.datasets) on small trees built on the fly in each real layout."""

import math
import warnings

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from mvstta.data import (
    BlendedMVSDataset,
    Camera,
    DTUTestDataset,
    DTUTrainDataset,
    FolderDataset,
    MVSFormatError,
    detect_layout,
    open_dataset,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
)
from mvstta.geometry import resize_images

# the DTU training fixtures here carry Depths/ only; the test of Depths_raw asserts this warning
pytestmark = pytest.mark.filterwarnings("ignore:.* no full-resolution ground truth:UserWarning")

H, W = 32, 40


# ----------------------------------------------------------------------------------------------- fixtures
def _K(v, h=H, w=W):
    """A known K for view v of an h x w image (views differ)."""
    return np.array([[1.2 * w + 2 * v, 0.0, (w - 1) / 2 + 0.5 * v],
                     [0.0, 1.25 * w + v, (h - 1) / 2 - 0.25 * v],
                     [0.0, 0.0, 1.0]])


def _E(v):
    a = math.radians(4.0 * v)
    E = np.eye(4)
    E[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    E[:3, 3] = [0.1 * v, -0.05 * v, 0.3]
    return E


def _random_image(seed, h=H, w=W):
    """8-bit exact colours (PNG keeps them)."""
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3)) / 255.0


def _smooth_image(seed, h=H, w=W):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([0.2 + 0.6 * x / w, 0.2 + 0.6 * y / h, np.full((h, w), 0.3 + 0.05 * (seed % 8))], -1)


def _depth(h, w, base):
    """Distinct values (so nearest-neighbour indices can be read back), one zero and one NaN."""
    d = (base + 0.25 * np.arange(h * w).reshape(h, w)).astype(np.float32)
    d[0, 0] = 0.0
    d[1, 2] = np.nan
    return d


def _pairs(n):
    """Each reference's sources in a non-sorted order: ref r -> r-1, r-2, ... (mod n)."""
    return {r: [((r + k) % n, 10.0 * k) for k in range(n - 1, 0, -1)] for r in range(n)}


def _cam(v, h=H, w=W, dmin=425.0, dint=2.5, nd=None, dmax=None):
    return Camera(_E(v), _K(v, h, w), dmin, dint, nd, dmax)


def make_folder(root, scenes=("scene_a", "scene_b"), n=5, ext="png", depth=True, size=(H, W)):
    truth = {"img": {}, "depth": {}}
    for si, scene in enumerate(scenes):
        d = root / scene
        for sub in ("images", "cams") + (("depths",) if depth else ()):
            (d / sub).mkdir(parents=True)
        for v in range(n):
            img = _random_image(100 * si + v, *size) if ext == "png" else _smooth_image(v, *size)
            write_image(d / "images" / f"{v:08d}.{ext}", img)
            write_cam(d / "cams" / f"{v:08d}_cam.txt", _cam(v, *size))
            truth["img"][scene, v] = img
            if depth:
                gt = _depth(*size, base=500.0 + 1000 * si + 100 * v)
                write_pfm(d / "depths" / f"{v:08d}.pfm", gt)
                truth["depth"][scene, v] = gt
        write_pair(d / "pair.txt", _pairs(n))
    return truth


DTU_H, DTU_W = 64, 80  # images; cams and depth maps at 16 x 20


def make_dtu_train(root, scans=("scan1", "scan3"), n=4, lights=(0, 2)):
    truth = {"img": {}, "depth": {}}
    (root / "Cameras" / "train").mkdir(parents=True)
    for v in range(n):
        write_cam(root / "Cameras" / "train" / f"{v:08d}_cam.txt", _cam(v, DTU_H // 4, DTU_W // 4))
    write_pair(root / "Cameras" / "pair.txt", _pairs(n))
    for si, scan in enumerate(scans):
        rect, dep = root / "Rectified" / f"{scan}_train", root / "Depths" / f"{scan}_train"
        rect.mkdir(parents=True)
        dep.mkdir(parents=True)
        for v in range(n):
            for light in lights:
                img = _random_image(1000 * si + 10 * v + light, DTU_H, DTU_W)
                write_image(rect / f"rect_{v + 1:03d}_{light}_r5000.png", img)
                truth["img"][scan, light, v] = img
            gt = _depth(DTU_H // 4, DTU_W // 4, base=400.0 + 100 * v)
            write_pfm(dep / f"depth_map_{v:04d}.pfm", gt)
            vis = np.ones((DTU_H // 4, DTU_W // 4, 3))
            vis[:4] = 0.0  # the top 4 rows are outside the mask
            vis[4] = 11.0 / 255  # row 4 just above the public threshold (> 10 of 255): inside
            vis[:4, 0] = 10.0 / 255  # at the threshold: outside
            write_image(dep / f"depth_visual_{v:04d}.png", vis)
            truth["depth"][scan, v] = gt
    return truth


def make_blended(root, scenes=("5a3ca9cb270f0e3f14d0eddb", "5b08286b2775267d5b0634ba"), n=4, dmax=6.0):
    truth = {"img": {}, "depth": {}}
    for scene in scenes:
        d = root / scene
        for sub in ("blended_images", "cams", "rendered_depth_maps"):
            (d / sub).mkdir(parents=True)
        for v in range(n):
            img = _smooth_image(v)
            write_image(d / "blended_images" / f"{v:08d}.jpg", img)
            write_image(d / "blended_images" / f"{v:08d}_masked.jpg", np.zeros((8, 8, 3)))  # must be ignored
            write_cam(d / "cams" / f"{v:08d}_cam.txt", _cam(v, dmin=2.0, dint=0.05, nd=128, dmax=dmax))
            y, x = np.mgrid[0:H, 0:W]
            gt = (1.0 + 6.0 * (y * W + x) / (H * W)).astype(np.float32)  # 1 .. 7, crosses [2, 6]
            gt[5, 5] = 0.0
            write_pfm(d / "rendered_depth_maps" / f"{v:08d}.pfm", gt)
            truth["img"][scene, v] = img
            truth["depth"][scene, v] = gt
        write_pair(d / "cams" / "pair.txt", _pairs(n))
    return truth


def _np(t):
    return t.detach().cpu().numpy()


def _quarter(K, f):
    K = K.copy()
    K[:2] *= f
    return K


# ----------------------------------------------------------------------------------------------- folder
def test_folder_cascade_item_keys_shapes_and_values(tmp_path):
    truth = make_folder(tmp_path)
    ds = FolderDataset(tmp_path, num_views=3, num_depth=8, divisible_by=8)
    assert ds.scenes == ["scene_a", "scene_b"] and len(ds) == 10
    item = ds[0]
    assert item["scene"] == "scene_a" and item["ref_view"] == 0
    assert item["view_ids"].dtype == torch.long and item["view_ids"].tolist() == [0, 4, 3]
    assert item["imgs"].shape == (3, 3, H, W) and item["imgs"].dtype == torch.float32
    assert set(item["proj_matrices"]) == {"stage1", "stage2", "stage3"}
    assert {k: tuple(v.shape) for k, v in item["depth"].items()} == {
        "stage1": (8, 10), "stage2": (16, 20), "stage3": (32, 40)}
    assert {k: tuple(v.shape) for k, v in item["mask"].items()} == {
        "stage1": (8, 10), "stage2": (16, 20), "stage3": (32, 40)}
    assert item["depth_values"].shape == (8,) and item["depth_values"].dtype == torch.float32
    assert item["intrinsics"].shape == (3, 3, 3) and item["extrinsics"].shape == (3, 4, 4)
    for i, v in enumerate([0, 4, 3]):
        np.testing.assert_allclose(_np(item["imgs"][i]).transpose(1, 2, 0), truth["img"]["scene_a", v], atol=1e-6)
        np.testing.assert_allclose(_np(item["intrinsics"][i]), _K(v), rtol=1e-6)
        np.testing.assert_allclose(_np(item["extrinsics"][i]), _E(v), atol=1e-6)
        for s, f in (("stage1", 0.25), ("stage2", 0.5), ("stage3", 1.0)):
            P = _np(item["proj_matrices"][s][i])
            assert P.shape == (2, 4, 4)
            np.testing.assert_allclose(P[0], _E(v), atol=1e-6)
            np.testing.assert_allclose(P[1, :3, :3], _quarter(_K(v), f), rtol=1e-6)
            np.testing.assert_array_equal(P[1, 3], [0, 0, 0, 1])
            np.testing.assert_array_equal(P[1, :3, 3], [0, 0, 0])
    # stage1 K of view 0 by hand: fx = 48 / 4, cx = 19.5 / 4, fy = 50 / 4, cy = 15.5 / 4
    np.testing.assert_allclose(_np(item["proj_matrices"]["stage1"][0, 1, :3, :3]),
                               [[12, 0, 4.875], [0, 12.5, 3.875], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(_np(item["depth_values"]), 425.0 + 2.5 * np.arange(8), rtol=1e-7)
    gt = np.nan_to_num(truth["depth"]["scene_a", 0], nan=0.0)
    np.testing.assert_array_equal(_np(item["depth"]["stage3"]), gt)
    np.testing.assert_array_equal(_np(item["depth"]["stage2"]), gt[::2, ::2])
    np.testing.assert_array_equal(_np(item["depth"]["stage1"]), gt[::4, ::4])
    m3 = _np(item["mask"]["stage3"])
    assert m3[0, 0] == 0 and m3[1, 2] == 0 and m3.sum() == H * W - 2  # zero and NaN are invalid
    assert _np(item["mask"]["stage1"])[0, 0] == 0 and _np(item["mask"]["stage1"]).sum() == 8 * 10 - 1
    assert ds[5]["scene"] == "scene_b" and ds[5]["ref_view"] == 0


def test_projection_layout_is_quarter_K_times_E(tmp_path):
    truth = make_folder(tmp_path, scenes=("s",), n=3)
    item = FolderDataset(tmp_path, num_views=3, layout="projection", divisible_by=8)[1]
    assert item["view_ids"].tolist() == [1, 0, 2]
    P = _np(item["proj_matrices"])
    assert P.shape == (3, 4, 4)
    for i, v in enumerate([1, 0, 2]):
        want = np.eye(4)
        want[:3, :4] = _quarter(_K(v), 0.25) @ _E(v)[:3, :4]
        np.testing.assert_allclose(P[i], want, rtol=1e-5, atol=1e-6)
    # view 0 has E = [I | (0, 0, 0.3)]: first row (12, 0, 4.875, 4.875 * 0.3) by hand
    np.testing.assert_allclose(P[1, 0], [12.0, 0.0, 4.875, 1.4625], rtol=1e-6)
    np.testing.assert_allclose(_np(item["intrinsics"][0]), _K(1), rtol=1e-6)
    gt = np.nan_to_num(truth["depth"]["s", 1])
    assert item["depth"].shape == (8, 10) and item["mask"].shape == (8, 10)
    np.testing.assert_array_equal(_np(item["depth"]), gt[::4, ::4])
    assert _np(item["mask"]).sum() == 79


def test_depth_values_use_reference_cam_and_interval_scale(tmp_path):
    make_folder(tmp_path, scenes=("s",), n=3, depth=False)
    write_cam(tmp_path / "s" / "cams" / "00000002_cam.txt", _cam(2, dmin=2.0, dint=0.1))
    ds = FolderDataset(tmp_path, num_views=2, num_depth=4, interval_scale=1.5, divisible_by=8)
    np.testing.assert_allclose(_np(ds[0]["depth_values"]), [425.0, 428.75, 432.5, 436.25], rtol=1e-7)
    np.testing.assert_allclose(_np(ds[2]["depth_values"]), [2.0, 2.15, 2.3, 2.45], rtol=1e-6)
    assert "depth" not in ds[0] and "mask" not in ds[0]


def test_image_size_scales_K_rows_and_resizes(tmp_path):
    truth = make_folder(tmp_path, scenes=("s",), n=3)
    item = FolderDataset(tmp_path, num_views=2, image_size=(16, 40), divisible_by=1)[0]
    assert item["imgs"].shape == (2, 3, 16, 40)
    # K of view 0: fx 48, cx 19.5 unchanged (W/W0 = 1); fy 50 -> 25, cy 15.5 -> 7.75 (H/H0 = 1/2)
    np.testing.assert_allclose(_np(item["intrinsics"][0]), [[48, 0, 19.5], [0, 25, 7.75], [0, 0, 1]], rtol=1e-6)
    orig = torch.from_numpy(np.stack([truth["img"]["s", v] for v in (0, 2)])).permute(0, 3, 1, 2).float()
    torch.testing.assert_close(item["imgs"], resize_images(orig, (16, 40)).clamp(0, 1))
    gt = np.nan_to_num(truth["depth"]["s", 0])
    np.testing.assert_array_equal(_np(item["depth"]["stage3"]), gt[::2])  # row round(y * 32 / 16) = 2y
    np.testing.assert_array_equal(_np(item["depth"]["stage1"]), gt[::2][::4, ::4])


def test_image_size_non_integer_ratio_nearest_depth(tmp_path):
    truth = make_folder(tmp_path, scenes=("s",), n=3)
    item = FolderDataset(tmp_path, num_views=2, image_size=(24, 28), divisible_by=1)[0]
    K = _np(item["intrinsics"][0])
    np.testing.assert_allclose(K, [[48 * 0.7, 0, 19.5 * 0.7], [0, 50 * 0.75, 15.5 * 0.75], [0, 0, 1]], rtol=1e-6)
    gt = truth["depth"]["s", 0]
    iy = [0, 1, 3, 4, 5, 7, 8]  # round(y * 32 / 24)
    ix = [0, 1, 3, 4, 6, 7, 9, 10]  # round(x * 40 / 28)
    d = _np(item["depth"]["stage3"])
    assert d.shape == (24, 28)
    np.testing.assert_array_equal(d[:7, :8], np.nan_to_num(gt[np.ix_(iy, ix)]))
    assert d[-1, -1] == gt[31, 39]  # round(23 * 32 / 24) = 31, round(27 * 40 / 28) = 39 (in range)


def test_divisible_by_centre_crop_shifts_principal_point(tmp_path):
    truth = make_folder(tmp_path, scenes=("s",), n=3)
    item = FolderDataset(tmp_path, num_views=2)[0]  # divisible_by=32: 32 x 40 -> 32 x 32, 4 columns off the left
    assert item["imgs"].shape == (2, 3, 32, 32)
    np.testing.assert_allclose(_np(item["intrinsics"][0]), [[48, 0, 15.5], [0, 50, 15.5], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(_np(item["proj_matrices"]["stage1"][0, 1, 0, 2]), 15.5 / 4, rtol=1e-6)
    np.testing.assert_allclose(_np(item["imgs"][0]).transpose(1, 2, 0), truth["img"]["s", 0][:, 4:36], atol=1e-6)
    np.testing.assert_array_equal(_np(item["depth"]["stage3"]), np.nan_to_num(truth["depth"]["s", 0][:, 4:36]))

    # resize to 36 x 44 then crop to 32 x 32: 2 rows off the top, 6 columns off the left
    item = FolderDataset(tmp_path, num_views=2, image_size=(36, 44), divisible_by=16)[0]
    assert item["imgs"].shape == (2, 3, 32, 32)
    want = [[48 * 1.1, 0, 19.5 * 1.1 - 6], [0, 50 * 1.125, 15.5 * 1.125 - 2], [0, 0, 1]]
    np.testing.assert_allclose(_np(item["intrinsics"][0]), want, rtol=1e-6)
    orig = torch.from_numpy(np.stack([truth["img"]["s", v] for v in (0, 2)])).permute(0, 3, 1, 2).float()
    torch.testing.assert_close(item["imgs"], resize_images(orig, (36, 44)).clamp(0, 1)[..., 2:34, 6:38])


def test_pair_order_and_extra_views(tmp_path):
    truth = make_folder(tmp_path, scenes=("s",), n=5)
    ds = FolderDataset(tmp_path, num_views=3, extra_views=2, divisible_by=8)
    assert [ds[i]["ref_view"] for i in range(len(ds))] == [0, 1, 2, 3, 4]
    item = ds[2]
    assert item["view_ids"].tolist() == [2, 1, 0, 4, 3]  # reference, then pair.txt order
    assert item["imgs"].shape[0] == 5 and item["proj_matrices"]["stage3"].shape == (5, 2, 4, 4)
    assert item["intrinsics"].shape == (5, 3, 3) and item["extrinsics"].shape == (5, 4, 4)
    np.testing.assert_allclose(_np(item["imgs"][3]).transpose(1, 2, 0), truth["img"]["s", 4], atol=1e-6)
    np.testing.assert_allclose(_np(item["extrinsics"][4]), _E(3), atol=1e-6)


def test_pair_file_order_not_sorted(tmp_path):
    make_folder(tmp_path, scenes=("s",), n=4, depth=False)
    (tmp_path / "s" / "pair.txt").write_text("4\n3\n3 1 9 0 8 2 7\n1\n3 2 1 3 1 0 1\n0\n3 1 1 2 1 3 1\n"
                                             "2\n3 0 1 1 1 3 1\n")
    ds = FolderDataset(tmp_path, num_views=3, divisible_by=8)
    assert [ds[i]["ref_view"] for i in range(4)] == [3, 1, 0, 2]
    assert ds[0]["view_ids"].tolist() == [3, 1, 0]


def test_dataloader_batches_two_items(tmp_path):
    make_folder(tmp_path)
    ds = FolderDataset(tmp_path, num_views=3, extra_views=1, num_depth=16, divisible_by=8)
    batch = next(iter(DataLoader(ds, batch_size=2, shuffle=False)))
    assert batch["imgs"].shape == (2, 4, 3, H, W)
    assert batch["proj_matrices"]["stage1"].shape == (2, 4, 2, 4, 4)
    assert batch["depth"]["stage1"].shape == (2, 8, 10) and batch["mask"]["stage3"].shape == (2, H, W)
    assert batch["depth_values"].shape == (2, 16)
    assert batch["scene"] == ["scene_a", "scene_a"] and batch["ref_view"].tolist() == [0, 1]
    assert batch["view_ids"].tolist() == [[0, 4, 3, 2], [1, 0, 4, 3]]


def test_batch_runs_through_the_core(tmp_path):
    from mvstta import CascadeDepthLoss, PhotometricConsistencyLoss, TTAWrapper
    from mvstta.models import TinyMVSNet

    make_folder(tmp_path, scenes=("s",), n=3)
    ds = FolderDataset(tmp_path, num_views=3, num_depth=16, divisible_by=8)
    batch = next(iter(DataLoader(ds, batch_size=2)))
    # this fixture's scene is not consistent with its cameras; only the contract is checked here
    batch["depth_values"] = torch.linspace(0.2, 2.0, 16).expand(2, 16).clone()
    torch.manual_seed(0)
    with warnings.catch_warnings():  # the fixture's images do not fit its cameras: the step may well be rejected
        warnings.filterwarnings("ignore", "test-time adaptation kept", UserWarning)
        with pytest.warns(UserWarning, match="adapts a batch of 2 samples as one"):  # said for a batch
            out = TTAWrapper(TinyMVSNet().eval(), PhotometricConsistencyLoss(), steps=1, lr=1e-3)(
                batch["imgs"], batch["proj_matrices"], batch["depth_values"])
    assert out["depth"].shape == (2, H, W) and bool(torch.isfinite(out["depth"]).all())
    assert torch.isfinite(CascadeDepthLoss()(out, batch))


def test_mixed_ground_truth_warns_and_drops_it(tmp_path):
    make_folder(tmp_path, scenes=("a",), n=3)
    make_folder(tmp_path, scenes=("b",), n=3, depth=False)
    with pytest.warns(UserWarning, match=r"\['b'\] have no 'depths' folder"):
        ds = FolderDataset(tmp_path, num_views=2, divisible_by=8)
    assert "depth" not in ds[0] and "depth" not in ds[3]


def test_hidden_folders_are_not_scenes(tmp_path):
    """A work folder a conversion left (``.scene.partial``, holding images) is not read as a scene."""
    make_folder(tmp_path, scenes=("a", ".a.partial"), n=3)
    assert FolderDataset(tmp_path, num_views=2, divisible_by=8).scenes == ["a"]


# ----------------------------------------------------------------------------------------------- DTU
def test_dtu_train_cameras_depth_mask_and_lights(tmp_path):
    truth = make_dtu_train(tmp_path)
    ds = DTUTrainDataset(tmp_path, lights=[0, 2], num_views=3, divisible_by=16)
    assert ds.scenes == ["scan1", "scan3"] and len(ds) == 2 * 2 * 4
    order = [(ds._samples[i].scene, ds._samples[i].light, ds._samples[i].ref) for i in (0, 1, 4, 8)]
    assert order == [("scan1", 0, 0), ("scan1", 0, 1), ("scan1", 2, 0), ("scan3", 0, 0)]
    item = ds[5]  # scan1, light 2, reference 1
    assert (item["scene"], item["light"], item["ref_view"]) == ("scan1", 2, 1)
    assert item["view_ids"].tolist() == [1, 0, 3]
    assert item["imgs"].shape == (3, 3, DTU_H, DTU_W)
    np.testing.assert_allclose(_np(item["imgs"][2]).transpose(1, 2, 0), truth["img"]["scan1", 2, 3], atol=1e-6)
    # K in the cam file is for 16 x 20; full-resolution K has its first two rows times 4
    Kq = _K(1, DTU_H // 4, DTU_W // 4)
    np.testing.assert_allclose(Kq[:2], [[26, 0, 10], [0, 26, 7.25]])
    np.testing.assert_allclose(_np(item["intrinsics"][0]), [[104, 0, 40], [0, 104, 29], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(_np(item["proj_matrices"]["stage1"][0, 1, :3, :3]), Kq, rtol=1e-6)
    np.testing.assert_allclose(_np(item["proj_matrices"]["stage3"][0, 1, :3, :3]), _quarter(Kq, 4), rtol=1e-6)
    # 16 x 20 depth brought to 64 x 80 by nearest neighbour: row round(y / 4) (halves up), clipped
    gt = np.nan_to_num(truth["depth"]["scan1", 1])
    d3 = _np(item["depth"]["stage3"])
    assert d3.shape == (DTU_H, DTU_W)
    assert d3[1, 0] == gt[0, 0] and d3[2, 0] == gt[1, 0] and d3[6, 9] == gt[2, 2] and d3[63, 79] == gt[15, 19]
    np.testing.assert_array_equal(_np(item["depth"]["stage1"]), gt)
    m1 = _np(item["mask"]["stage1"])
    assert (m1[:4] == 0).all() and m1[4:].sum() == 12 * 20  # depth_visual masks the top 4 rows
    assert m1.shape == (16, 20) and _np(item["mask"]["stage3"]).sum() == (64 - 14) * 80
    assert len(DTUTrainDataset(tmp_path, num_views=3)) == 2 * 7 * 4  # default lights 0..6


def test_dtu_train_without_mask_image_and_scene_choice(tmp_path):
    make_dtu_train(tmp_path)
    (tmp_path / "Depths" / "scan3_train" / "depth_visual_0000.png").unlink()
    ds = DTUTrainDataset(tmp_path, lights=[0], num_views=2, scenes=["scan3"], layout="projection",
                         divisible_by=16)
    assert len(ds) == 4 and ds[0]["scene"] == "scan3"
    assert _np(ds[0]["mask"]).sum() == 16 * 20 - 2  # only the zero and the NaN
    np.testing.assert_allclose(_np(ds[0]["proj_matrices"][0, :3, :3]), _K(0, 16, 20) @ _E(0)[:3, :3], rtol=1e-5)


def test_dtu_test_tree_is_a_folder_of_scans(tmp_path):
    truth = make_folder(tmp_path, scenes=("scan10", "scan4", "scan9"), n=3, ext="jpg", depth=False)
    make_folder(tmp_path, scenes=("other",), n=3, depth=False)
    ds = DTUTestDataset(tmp_path, num_views=3, divisible_by=8)
    assert ds.scenes == ["scan4", "scan9", "scan10"] and len(ds) == 9
    item = ds[0]
    assert item["scene"] == "scan4" and "depth" not in item and "mask" not in item
    assert np.abs(_np(item["imgs"][0]).transpose(1, 2, 0) - truth["img"]["scan4", 0]).max() < 0.05  # JPEG
    assert FolderDataset(tmp_path, num_views=3).scenes == ["other", "scan4", "scan9", "scan10"]


# ----------------------------------------------------------------------------------------------- BlendedMVS
def test_blendedmvs_mask_uses_depth_range(tmp_path):
    truth = make_blended(tmp_path)
    ds = BlendedMVSDataset(tmp_path, num_views=3, num_depth=4, divisible_by=8)
    assert ds.scenes == sorted(ds.scenes) and len(ds) == 8
    item = ds[0]
    assert item["imgs"].shape == (3, 3, H, W)
    assert np.abs(_np(item["imgs"][1]).transpose(1, 2, 0) - truth["img"][ds.scenes[0], 3]).max() < 0.05
    # the planes span the cam's own [depth_min, depth_max) = [2, 6) whatever D is (the cam's interval, 0.05,
    # would cover only 2.0 .. 2.15 with D = 4: the hypotheses would miss most of the scene)
    np.testing.assert_allclose(_np(item["depth_values"]), [2.0, 3.0, 4.0, 5.0], rtol=1e-6)
    d8 = BlendedMVSDataset(tmp_path, num_views=3, num_depth=8, divisible_by=8)[0]["depth_values"]
    np.testing.assert_allclose(_np(d8), 2.0 + 0.5 * np.arange(8), rtol=1e-6)
    gt = truth["depth"][ds.scenes[0], 0]
    np.testing.assert_array_equal(_np(item["depth"]["stage3"]), gt)
    want = ((gt > 0) & (gt >= 2.0) & (gt <= 6.0)).astype(np.float32)
    assert 0 < want.sum() < H * W - 100 and want[5, 5] == 0
    np.testing.assert_array_equal(_np(item["mask"]["stage3"]), want)
    np.testing.assert_array_equal(_np(item["mask"]["stage1"]), want[::4, ::4])


def test_blendedmvs_without_depth_max_masks_only_positive(tmp_path):
    make_blended(tmp_path, scenes=("s",), n=3, dmax=None)
    m = _np(BlendedMVSDataset(tmp_path, num_views=2, divisible_by=8)[0]["mask"]["stage3"])
    assert m.sum() == H * W - 1 and m[5, 5] == 0


# ----------------------------------------------------------------------------------------------- detection
def test_detect_layout_and_open_dataset(tmp_path):
    cases = [("dtu_train", make_dtu_train, DTUTrainDataset), ("blendedmvs", make_blended, BlendedMVSDataset),
             ("folder", make_folder, FolderDataset)]
    for name, make, cls in cases:
        root = tmp_path / name
        root.mkdir()
        make(root)
        assert detect_layout(root) == name
        ds = open_dataset(root, num_views=2, layout="projection", divisible_by=8)
        assert type(ds) is cls and ds.layout == "projection" and ds[0]["proj_matrices"].shape[-2:] == (4, 4)
    dtu_test = tmp_path / "dtu_test"
    dtu_test.mkdir()
    make_folder(dtu_test, scenes=("scan1", "scan4"), n=3, ext="jpg", depth=False)
    ds = open_dataset(dtu_test, num_views=2)
    assert detect_layout(dtu_test) == "dtu_test" and type(ds) is DTUTestDataset
    # the public DTU protocol's interval scale unless one is given; 1.0 for other folders
    assert ds.interval_scale == 1.06 and open_dataset(dtu_test, num_views=2, interval_scale=1.0).interval_scale == 1
    dv = ds[0]["depth_values"].numpy()
    np.testing.assert_allclose(np.diff(dv), 1.06 * 2.5, rtol=1e-4)  # the cam files' interval times 1.06
    (dtu_test / "other").mkdir()
    (dtu_test / "other" / "images").mkdir()
    assert detect_layout(dtu_test) == "folder"  # not every scene is a DTU scan: a plain folder
    assert len(open_dataset(tmp_path / "dtu_train", lights=[1], num_views=2)) == 2 * 4


def test_unknown_layout_lists_what_each_expects(tmp_path):
    (tmp_path / "stuff").mkdir()
    (tmp_path / "readme.txt").write_text("hi")
    with pytest.raises(ValueError, match="unknown MVS dataset layout") as e:
        detect_layout(tmp_path)
    msg = str(e.value)
    assert str(tmp_path) in msg and "readme.txt" in msg
    for word in ("dtu_train", "Rectified", "blendedmvs", "blended_images", "folder", "images", "pair.txt"):
        assert word in msg
    with pytest.raises(ValueError, match="unknown MVS dataset layout"):
        open_dataset(tmp_path)
    scene = tmp_path / "one"
    make_folder(scene, scenes=("s",), n=2, depth=False)
    with pytest.raises(ValueError, match=r"looks like a single scene.*scenes=\['s'\]"):
        detect_layout(scene / "s")
    with pytest.raises(FileNotFoundError, match="missing_root"):
        detect_layout(tmp_path / "missing_root")


# ----------------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize("victim", ["images/00000004.png", "cams/00000003_cam.txt", "depths/00000000.pfm"])
def test_missing_file_names_the_path(tmp_path, victim):
    make_folder(tmp_path, scenes=("s",), n=5)
    (tmp_path / "s" / victim).unlink()
    stem = str(tmp_path / "s" / victim).rsplit(".", 1)[0]
    if victim.startswith("images"):  # a view pair.txt lists without its image: refused when the dataset opens
        with pytest.raises(MVSFormatError, match="view 4 .* has no image|view 4 .*missing image") as e:
            FolderDataset(tmp_path, num_views=3, divisible_by=8)
        assert stem in str(e.value) and "pair.txt" in str(e.value)
        return
    ds = FolderDataset(tmp_path, num_views=3, divisible_by=8)  # item 0: views 0, 4, 3
    with pytest.raises(FileNotFoundError, match="missing") as e:
        ds[0]
    assert stem in str(e.value)


def test_dtu_train_missing_files_name_the_path(tmp_path):
    make_dtu_train(tmp_path)
    img = tmp_path / "Rectified" / "scan1_train" / "rect_001_2_r5000.png"
    img.unlink()
    ds = DTUTrainDataset(tmp_path, lights=[0, 2], num_views=2, divisible_by=16)
    ds[0]  # light 0 is there
    with pytest.raises(FileNotFoundError, match="rect_001_2_r5000.png") as e:
        ds[4]
    assert str(img) in str(e.value)
    dep = tmp_path / "Depths" / "scan3_train" / "depth_map_0001.pfm"
    dep.unlink()
    with pytest.raises(FileNotFoundError) as e:
        ds[9]
    assert str(dep) in str(e.value)


def test_images_of_different_sizes(tmp_path):
    make_folder(tmp_path, scenes=("s",), n=5)
    odd = tmp_path / "s" / "images" / "00000003.png"
    write_image(odd, np.zeros((16, 20, 3)))
    ds = FolderDataset(tmp_path, num_views=3, divisible_by=8)
    with pytest.raises(ValueError, match="differ in size") as e:
        ds[0]
    msg = str(e.value)
    assert str(tmp_path / "s" / "images" / "00000000.png") in msg and str(odd) in msg
    assert "32x40" in msg and "16x20" in msg


def test_more_views_than_the_pair_entry_has(tmp_path):
    make_folder(tmp_path, scenes=("s",), n=5, depth=False)
    pair = tmp_path / "s" / "pair.txt"
    with pytest.raises(ValueError, match=r"reference view 0 has 4 source view\(s\), but 5 were asked") as e:
        FolderDataset(tmp_path, num_views=5, extra_views=1)
    assert str(pair) in str(e.value)
    p = _pairs(5)
    p[2] = p[2][:2]
    write_pair(pair, p)
    with pytest.raises(ValueError, match=r"reference view 2 has 2 source view\(s\), but 3 were asked"):
        FolderDataset(tmp_path, num_views=4)
    assert len(FolderDataset(tmp_path, num_views=3)) == 5


def test_empty_dataset_and_missing_scene(tmp_path):
    with pytest.raises(ValueError, match="no sample found") as e:
        FolderDataset(tmp_path)
    assert str(tmp_path) in str(e.value)
    make_folder(tmp_path, scenes=("s",), n=3, depth=False)
    (tmp_path / "s" / "pair.txt").write_text("0\n")
    with pytest.raises(ValueError, match="no sample found") as e:
        FolderDataset(tmp_path, num_views=2)
    assert str(tmp_path) in str(e.value)
    with pytest.raises(FileNotFoundError, match="scene 'nope' not found") as e:
        FolderDataset(tmp_path, scenes=["s", "nope"])
    assert str(tmp_path / "nope") in str(e.value)
    make_dtu_train(tmp_path / "dtu")
    with pytest.raises(FileNotFoundError) as e:
        DTUTrainDataset(tmp_path / "dtu", scenes=["scan2"])
    assert str(tmp_path / "dtu" / "Rectified" / "scan2_train") in str(e.value)
    with pytest.raises(FileNotFoundError, match="not a folder"):
        FolderDataset(tmp_path / "absent")


def test_size_the_layout_cannot_use(tmp_path):
    make_folder(tmp_path, scenes=("s",), n=3, depth=False)
    with pytest.raises(ValueError, match="not divisible by 4") as e:
        FolderDataset(tmp_path, num_views=2, image_size=(30, 40), divisible_by=1)[0]
    assert str(tmp_path / "s" / "images" / "00000000.png") in str(e.value)
    with pytest.raises(ValueError, match="not divisible by 16"):
        FolderDataset(tmp_path, num_views=2, stages=5, divisible_by=8)[0]


@pytest.mark.parametrize("kwargs, match", [
    ({"num_views": 1}, "num_views must be an int >= 2"),
    ({"extra_views": -1}, "extra_views must be an int >= 0"),
    ({"layout": "mvsnet"}, "layout must be 'cascade' or 'projection'"),
    ({"image_size": (32,)}, "image_size must be None or"),
    ({"interval_scale": 0}, "interval_scale must be > 0"),
    ({"divisible_by": 0}, "divisible_by must be an int >= 1"),
    ({"scenes": "s"}, r"write \['s'\]"),
])
def test_bad_options(tmp_path, kwargs, match):
    make_folder(tmp_path, scenes=("s",), n=3, depth=False)
    with pytest.raises(ValueError, match=match):
        FolderDataset(tmp_path, **kwargs)


def test_standard_splits_select_their_scans_and_refuse_absent_ones(tmp_path):
    from mvstta.data.splits import BLENDEDMVS_VAL, DTU_SPLITS

    assert [len(DTU_SPLITS[k]) for k in ("train", "val", "test")] == [79, 18, 22]
    every = [s for v in DTU_SPLITS.values() for s in v]
    assert len(set(every)) == len(every) == 119  # disjoint
    root = tmp_path / "dtu"
    root.mkdir()
    make_folder(root, scenes=DTU_SPLITS["test"][:2] + DTU_SPLITS["val"], n=3, depth=False)
    assert detect_layout(root) == "dtu_test"
    with pytest.raises(ValueError, match=r"'test' split lists 20 scene\(s\) that are not in the dataset: \['scan9'"):
        DTUTestDataset(root, num_views=2, split="test")
    ds = DTUTestDataset(root, num_views=2, split="val", divisible_by=8)
    assert ds.scenes == list(DTU_SPLITS["val"])  # the two test scans in the folder stay out
    assert {scene for scene, _ in ds.samples} == set(DTU_SPLITS["val"])
    with pytest.raises(ValueError, match="give scenes or split, not both"):
        DTUTestDataset(root, num_views=2, split="val", scenes=["scan3"])
    with pytest.raises(ValueError, match="FolderDataset has no standard splits"):
        FolderDataset(root, num_views=2, split="train")
    with pytest.raises(ValueError, match="split must be one of"):
        DTUTestDataset(root, num_views=2, split="training")
    blended = tmp_path / "blended"
    blended.mkdir()
    make_blended(blended, scenes=(BLENDEDMVS_VAL[0], "5aaaaaaaaaaaaaaaaaaaaaaa"))
    assert BlendedMVSDataset(blended, num_views=2, split="train", divisible_by=8).scenes == ["5aaaaaaaaaaaaaaaaaaaaaaa"]
    with pytest.raises(ValueError, match="'val' split lists 6 scene"):
        BlendedMVSDataset(blended, num_views=2, split="val")


def test_dtu_training_ground_truth_at_full_resolution_from_depths_raw(tmp_path):
    """Depths_raw (1200x1600 in DTU) is read as the public CasMVSNet loader does: every second pixel, then the
    centre crop of the image size; Depths/ (a quarter of the image size) is the fallback, with a note."""
    make_dtu_train(tmp_path, scans=("scan1",), n=3, lights=(0,))
    with pytest.warns(UserWarning, match="no full-resolution ground truth"):
        blocky = DTUTrainDataset(tmp_path, lights=[0], num_views=2, divisible_by=16)[0]["depth"]["stage3"]
    raw_h, raw_w = 2 * (DTU_H + 8), 2 * (DTU_W + 12)
    yy, xx = np.meshgrid(np.arange(raw_h), np.arange(raw_w), indexing="ij")
    raw = (500.0 + yy + 0.001 * xx).astype(np.float32)  # every pixel different
    raw[0, 0] = np.nan
    d = tmp_path / "Depths_raw" / "scan1"
    d.mkdir(parents=True)
    for v in range(3):
        write_pfm(d / f"depth_map_{v:04d}.pfm", raw)
    vis = np.ones((raw_h, raw_w, 3))
    vis[: 2 * (4 + 10)] = 0.0  # after subsampling and the 4-row crop, the top 10 rows are outside
    write_image(d / "depth_visual_0000.png", vis)
    item = DTUTrainDataset(tmp_path, lights=[0], num_views=2, divisible_by=16)[0]
    want = raw[::2, ::2][4:4 + DTU_H, 6:6 + DTU_W]
    np.testing.assert_array_equal(_np(item["depth"]["stage3"]), want)
    assert not np.array_equal(_np(item["depth"]["stage3"]), _np(blocky))
    m = _np(item["mask"]["stage3"])
    assert (m[:10] == 0).all() and (m[10:] == 1).all()
    np.testing.assert_array_equal(_np(item["depth"]["stage1"]), want[::4, ::4])
    write_pfm(d / "depth_map_0000.pfm", raw[: DTU_H, : DTU_W])
    with pytest.raises(ValueError, match="full-resolution ground truth is smaller than the images"):
        DTUTrainDataset(tmp_path, lights=[0], num_views=2, divisible_by=16)[0]


def test_a_reference_without_source_views_is_named_without_advising_fewer_views(tmp_path):
    """With the fewest views a sample can have (2: one source), lowering the views cannot help a reference that
    lists none: the message says what is wrong instead."""
    make_folder(tmp_path, scenes=("s",), n=3)
    pairs = _pairs(3)
    pairs[1] = []
    write_pair(tmp_path / "s" / "pair.txt", pairs)
    with pytest.raises(ValueError, match=r"reference view 1 has 0 source view\(s\), but 1 were asked for .*"
                                         r"a view without sources cannot be a reference"):
        FolderDataset(tmp_path, num_views=2, divisible_by=8)
    pairs[1] = [(0, 1.0)]
    write_pair(tmp_path / "s" / "pair.txt", pairs)
    with pytest.raises(ValueError, match=r"has 1 source view\(s\), but 2 were asked for .*lower num_views"):
        FolderDataset(tmp_path, num_views=3, divisible_by=8)
