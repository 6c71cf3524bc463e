import hashlib

import numpy as np
import pytest
import torch

from mvstta import PhotometricConsistencyLoss, inverse_warp, relative_pose
from mvstta.data import read_cam, read_pair, read_pfm
from mvstta.data.synthetic import PRESETS, generate_dataset, render_scene, scene_folders, write_scene


def _tensors(scene, ids):
    imgs = torch.tensor(scene.images[ids]).permute(0, 3, 1, 2)[None].double()
    return (imgs, torch.tensor(scene.depths[ids[0]])[None].double(), torch.tensor(scene.intrinsics[ids])[None],
            torch.tensor(scene.extrinsics[ids])[None])


@pytest.fixture(scope="module")
def scenes():
    return {p: render_scene(p, seed=1, views=6, height=128, width=160) for p in PRESETS}


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_true_depth_is_photo_consistent_and_perturbed_is_not(scenes, preset):
    s = scenes[preset]
    ids = [0] + [j for j, _ in s.pairs[0][:4]]
    imgs, depth, K, E = _tensors(s, ids)
    loss = PhotometricConsistencyLoss(top_k=1, ssim_weight=0.0, reproj_weight=1.0, grad_weight=0.0)
    true = float(loss(depth, imgs, K, E))
    off = min(float(loss(depth * f, imgs, K, E)) for f in (0.95, 1.05))
    if PRESETS[preset].lambertian and PRESETS[preset].noise_std == 0:
        assert true < 0.004, true  # near zero: what is left is occlusion and resampling
        assert off > 1.5 * true, (true, off)
    else:
        assert off > 1.3 * true, (true, off)  # still clearly better than a wrong depth


def test_views_warp_onto_each_other_through_gt_depth(scenes):
    s = scenes["train"]
    src = s.pairs[0][0][0]
    imgs, depth, K, E = _tensors(s, [0, src])
    warped, valid = inverse_warp(imgs[:, 1], depth[:, None], K[:, 0], K[:, 1], relative_pose(E[:, 0], E[:, 1]))
    err = (warped - imgs[:, 0]).abs().mean(1)[valid[:, 0] > 0]
    assert valid.mean() > 0.5
    assert float(err.median()) < 0.01  # most pixels match; the rest are occluded in the source


def test_depth_is_exact_for_the_ground_plane():
    # A ray through pixel (u, v) hits the plane z = 0 at a depth we can compute independently.
    s = render_scene("train", seed=4, views=2, height=32, width=40)
    K, E = s.intrinsics[0], s.extrinsics[0]
    R, t = E[:3, :3], E[:3, 3]
    C = -R.T @ t
    hits = 0
    for v in range(32):
        for u in range(40):
            ray = R.T @ np.linalg.inv(K) @ np.array([u, v, 1.0])
            lam = -C[2] / ray[2]
            X = C + lam * ray
            if lam > 0 and np.linalg.norm(X[:2]) > 250:  # far from every object: only the ground there
                assert s.depths[0, v, u] == pytest.approx(lam, rel=1e-5)
                hits += 1
    assert hits > 20


def test_same_seed_gives_byte_identical_files_and_another_seed_differs(tmp_path):
    def digest(folder):
        return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(folder.rglob("*")) if p.is_file()}

    a = generate_dataset(tmp_path / "a", presets=["train", "outdoor"], scenes=1, views=3, height=32, width=40, seed=7)
    b = generate_dataset(tmp_path / "b", presets=["train", "outdoor"], scenes=1, views=3, height=32, width=40, seed=7)
    assert [p.name for p in a] == ["train_00007", "outdoor_00007"]
    for pa, pb in zip(a, b):
        assert digest(pa) == digest(pb)
    c = generate_dataset(tmp_path / "c", presets=["train"], scenes=1, views=3, height=32, width=40, seed=8)
    assert digest(c[0])["images/00000000.png"] != digest(a[0])["images/00000000.png"]


def test_shares_write_every_scene_once_in_scene_folders_order(tmp_path):
    kw = dict(presets=["train", "noisy"], scenes=2, views=2, height=16, width=20, seed=5)
    parts = [generate_dataset(tmp_path, **kw, share=(k, 3)) for k in range(3)]
    assert [[p.name for p in part] for part in parts] == [["train_00005", "noisy_00006"], ["noisy_00005"],
                                                          ["train_00006"]]
    assert [path for _, _, path in scene_folders(tmp_path, **{k: kw[k] for k in ("presets", "scenes", "seed")})] == [
        tmp_path / n for n in ("train_00005", "noisy_00005", "train_00006", "noisy_00006")]
    with pytest.raises(ValueError, match=r"share \(3, 3\)"):
        generate_dataset(tmp_path / "x", **kw, share=(3, 3))


def test_written_files_round_trip(tmp_path):
    s = render_scene("train", seed=2, views=4, height=32, width=40)
    out = write_scene(s, tmp_path, "scene")
    assert sorted(p.name for p in out.iterdir()) == ["cams", "depths", "images", "pair.txt", "scene.json"]
    np.testing.assert_array_equal(read_pfm(out / "depths" / "00000002.pfm"), s.depths[2])
    cam = read_cam(out / "cams" / "00000001_cam.txt")
    np.testing.assert_allclose(cam.intrinsic, s.intrinsics[1], rtol=1e-9)
    np.testing.assert_allclose(cam.extrinsic, s.extrinsics[1], rtol=1e-9, atol=1e-9)
    assert cam.depth_min == pytest.approx(s.depth_ranges[1, 0]) and cam.depth_max == pytest.approx(s.depth_ranges[1, 1])
    assert cam.num_depth == 192
    assert cam.depth_min + 191 * cam.depth_interval == pytest.approx(cam.depth_max)
    pairs = read_pair(out / "pair.txt")
    assert set(pairs) == {0, 1, 2, 3} and all(len(v) == 3 and ref not in [j for j, _ in v] for ref, v in pairs.items())
    # Depth covers the gt of the reference view.
    d = s.depths[1][s.depths[1] > 0]
    assert cam.depth_min < d.min() and d.max() < cam.depth_max


def test_pairs_prefer_nearby_views():
    s = render_scene("train", seed=3, views=8, height=32, width=40)
    centres = np.stack([-E[:3, :3].T @ E[:3, 3] for E in s.extrinsics])
    for ref, srcs in s.pairs.items():
        dist = {j: np.linalg.norm(centres[j] - centres[ref]) for j, _ in srcs}
        assert dist[srcs[0][0]] < np.median(list(dist.values())) + 1e-9


def test_presets_differ_as_documented(scenes):
    assert scenes["outdoor"].depths.max() / scenes["outdoor"].depths[scenes["outdoor"].depths > 0].min() > 3
    assert scenes["train"].depths.max() / scenes["train"].depths.min() < 3
    assert (scenes["outdoor"].depths == 0).any()  # sky
    gray = {p: s.images.mean(-1) for p, s in scenes.items()}
    assert gray["lighting"].mean(axis=(1, 2)).std() > 3 * gray["train"].mean(axis=(1, 2)).std()  # per-view exposure
    sharp = {p: np.median(np.abs(np.diff(g, axis=2))) for p, g in gray.items()}
    assert sharp["weak_texture"] < sharp["train"]


def test_existing_output_is_not_overwritten_without_flag(tmp_path):
    s = render_scene("train", seed=0, views=2, height=16, width=20)
    write_scene(s, tmp_path, "x")
    with pytest.raises(FileExistsError, match="overwrite"):
        write_scene(s, tmp_path, "x")
    write_scene(s, tmp_path, "x", overwrite=True)
    with pytest.raises(FileExistsError, match="already exist"):
        generate_dataset(tmp_path, presets="train", scenes=1, views=2, height=16, width=20, seed=0)
        generate_dataset(tmp_path, presets="train", scenes=1, views=2, height=16, width=20, seed=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train_00000", "x"]


def test_nothing_is_written_outside_the_output_folder(tmp_path):
    s = render_scene("train", seed=0, views=2, height=16, width=20)
    out = tmp_path / "out"
    out.mkdir()
    for bad in ("../escape", "a/b", "..", ""):
        with pytest.raises(ValueError, match="plain folder name"):
            write_scene(s, out, bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"] and not any(out.iterdir())


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown preset"):
        render_scene("mars")
    with pytest.raises(ValueError, match="views"):
        render_scene("train", views=1)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_loads_through_the_dtu_reader(tmp_path, preset):
    from mvstta.data import DTUTestDataset, FolderDataset, detect_layout, open_dataset

    s = render_scene(preset, seed=5, views=4, height=64, width=80)
    write_scene(s, tmp_path, f"scan{len(preset)}")
    assert detect_layout(tmp_path) == "dtu_test"  # scene folders named scanN
    ds = DTUTestDataset(tmp_path, num_views=3, extra_views=1, num_depth=32, divisible_by=16)
    assert isinstance(open_dataset(tmp_path, num_views=3), DTUTestDataset)
    assert ds.interval_scale == 1.06 and FolderDataset(tmp_path, num_views=3).interval_scale == 1.0
    item = ds[0]
    assert item["imgs"].shape == (4, 3, 64, 80)
    np.testing.assert_allclose(item["imgs"][0].permute(1, 2, 0).numpy(), s.images[0], atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(item["depth"]["stage3"].numpy(), s.depths[0])
    np.testing.assert_allclose(item["intrinsics"][0].numpy(), s.intrinsics[0], rtol=1e-6)
    assert item["view_ids"].tolist() == [0] + [j for j, _ in s.pairs[0][:3]]
    assert float(item["depth_values"][0]) == pytest.approx(s.depth_ranges[0, 0], rel=1e-6)
    # ... and the photometric loss through the reader's cameras is as small as on the in-memory scene.
    loss = PhotometricConsistencyLoss(top_k=1, ssim_weight=0.0, reproj_weight=1.0, grad_weight=0.0)
    b = {k: v[None] for k, v in item.items() if torch.is_tensor(v)}
    read = float(loss(item["depth"]["stage3"][None], b["imgs"], b["intrinsics"], b["extrinsics"]))
    perturbed = float(loss(item["depth"]["stage3"][None] * 1.05, b["imgs"], b["intrinsics"], b["extrinsics"]))
    assert read < perturbed
