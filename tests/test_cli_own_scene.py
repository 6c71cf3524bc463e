"""A user's own scene: eval, --fuse and fuse on a folder without ground-truth depth; the commands that need ground
truth say so; what a command needs beyond the core install is checked before any work."""

import importlib.util
import json
import shutil
import warnings

import pytest

from mvstta.data import FolderDataset

from .test_cli import data, run  # noqa: F401  (data: the module's fixture)
from .test_cli_records import ckpt  # noqa: F401  (a one-iteration tiny checkpoint)

EVAL = ["--num-depth", "32", "--views", "3", "--photo-views", "1", "--tta-steps", "2", "--tta-lr", "0.01",
        "--sufficient-decrease", "0"]


@pytest.fixture(scope="module")
def own(data, tmp_path_factory):  # noqa: F811
    """The test scene without its ``depths`` folder: a user's scene (images, cams, pair.txt)."""
    root = tmp_path_factory.mktemp("own") / "scenes"
    shutil.copytree(data / "test", root)
    for folder in root.glob("*/depths"):
        shutil.rmtree(folder)
    assert not FolderDataset(root, num_views=3).has_ground_truth
    return root


def test_eval_and_fuse_without_ground_truth_write_depth_pictures_and_a_cloud(own, data, ckpt, tmp_path,  # noqa: F811
                                                                             capsys):
    out = tmp_path / "ev"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the one-iteration model's steps may be rejected
        assert run("eval", "--data", own, "--checkpoint", ckpt, "--out", out, *EVAL, "--fuse", "--min-views", "1",
                   "--min-confidence", "0") == 0
    printed = capsys.readouterr().out
    assert "no ground-truth depth, so no depth metrics" in printed
    assert "the clouds are not scored" in printed
    res = json.loads((out / "metrics.json").read_text())
    assert res["complete"] and res["data"]["ground_truth"] is False
    assert res["summary"]["predicted"] == 4 and res["summary"]["samples"] == 0
    assert "rel" not in res["summary"] and res["errors"] == []
    assert all(s["tta_steps"] >= 0 and s["rel"] != s["rel"] for s in res["samples"])  # NaN: no metric
    (scene,) = [p.name for p in own.iterdir()]
    for v in range(4):
        for folder in ("depth_est", "confidence"):
            assert (out / scene / folder / f"{v:08d}.pfm").is_file()
        assert (out / scene / "cams" / f"{v:08d}_cam.txt").is_file()
        assert (out / scene / "vis" / f"{v:08d}.png").is_file()
    assert not (out / scene / "depth_gt").exists()
    fused = json.loads((out / "fusion.json").read_text())
    assert fused["scenes"][scene]["points"] > 0 and "metrics" not in fused["scenes"][scene]
    assert fused["summary"] == {} and (out / f"{scene}.ply").is_file()

    # the same scene with its ground truth gives the same depth maps, to the bit: the adaptation never reads it
    with_gt = tmp_path / "with_gt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        assert run("eval", "--data", data / "test", "--checkpoint", ckpt, "--out", with_gt, *EVAL) == 0
    assert json.loads((with_gt / "metrics.json").read_text())["summary"]["samples"] == 4
    for v in range(4):
        name = f"{scene}/depth_est/{v:08d}.pfm"
        assert (out / name).read_bytes() == (with_gt / name).read_bytes()
    assert (with_gt / scene / "depth_gt").is_dir()


@pytest.mark.parametrize("command, message", [
    (["tune", "--out", "{tmp}/t"], "mvstta tune chooses the recipe by the depth error against ground-truth depth, "
                                   "and the dataset has none"),
    (["train", "--backbone", "tiny", "--out", "{tmp}/r", "--iters", "1"],
     "mvstta train learns from ground-truth depth, and the dataset has none"),
    (["meta-train", "--out", "{tmp}/m", "--iters", "1", "--init", "{ckpt}"],
     "mvstta meta-train learns from ground-truth depth, and the dataset has none"),
])
def test_the_commands_that_need_ground_truth_say_so(own, ckpt, tmp_path, capsys, command, message):  # noqa: F811
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{ckpt}", str(ckpt)) for a in command]
    extra = ["--checkpoint", str(ckpt)] if command[0] == "tune" else []
    assert run(*argv[:1], "--data", own, *extra, *argv[1:], "--num-depth", "32", "--views", "3") == 2
    err = capsys.readouterr().err
    assert message in err and "depths/" in err and err.count("\n") == 1, err


def test_fusion_without_its_packages_is_refused_before_any_work(own, ckpt, tmp_path, monkeypatch,  # noqa: F811
                                                                 capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "plyfile" else real(name, *a))
    out = tmp_path / "ev"
    assert run("eval", "--data", own, "--checkpoint", ckpt, "--out", out, *EVAL, "--fuse") == 2
    err = capsys.readouterr().err
    assert "mvstta eval --fuse needs plyfile" in err and 'pip install "mvstta[fusion]"' in err
    assert not out.exists()  # refused before any work
    out.mkdir()
    assert run("fuse", out) == 2
    assert 'pip install "mvstta[fusion]"' in capsys.readouterr().err


def test_fusion_warns_when_no_view_has_the_sources_min_views_asks_for(own, ckpt, tmp_path):  # noqa: F811
    out = tmp_path / "ev"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        assert run("eval", "--data", own, "--checkpoint", ckpt, "--out", out, *EVAL[:-6], "--tta-steps", "0") == 0
    with pytest.warns(UserWarning, match=r"each view has at most 3 source view\(s\), fewer than the 5 agreeing"):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "fusion of scene", UserWarning)  # the empty cloud's own warning
            assert run("fuse", out) == 0


def test_the_quick_starts_own_scene_walkthrough_runs_as_written(tmp_path, monkeypatch):
    """docs/quickstart.md's "Your own scene" commands, as written (the install line aside), in a fresh folder."""
    import re
    import shlex
    from pathlib import Path

    from mvstta.cli import main

    text = (Path(__file__).resolve().parents[1] / "docs" / "quickstart.md").read_text()
    block = re.search(r"## Your own scene\n.*?```bash\n(.*?)```", text, flags=re.S).group(1)
    commands = [shlex.split(line, comments=True) for line in block.splitlines() if line.startswith("mvstta ")]
    assert [c[1] for c in commands] == ["synth", "colmap", "eval", "eval"]
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # fusion's notes on a small scene are not what is tested
        for argv in commands:
            assert main(argv[1:]) == 0, argv
    for out in ("MINE_PLAIN", "MINE_TTA"):
        assert (tmp_path / out / "mine.ply").is_file() and (tmp_path / out / "mine" / "vis" / "cloud.png").is_file()


@pytest.mark.parametrize("out_of", ["{data}", "{data}/inside", "{parent}"])
def test_an_output_folder_that_overlaps_the_input_is_refused_before_any_work(own, ckpt, tmp_path, capsys,  # noqa: F811
                                                                              out_of):
    scenes = tmp_path / "scenes"
    shutil.copytree(own, scenes)
    before = sorted((p.relative_to(scenes), p.read_bytes()) for p in scenes.rglob("*") if p.is_file())
    out = out_of.replace("{data}", str(scenes)).replace("{parent}", str(tmp_path))
    for argv in (["eval", "--data", scenes, "--checkpoint", ckpt, "--out", out, *EVAL],
                 ["tune", "--data", scenes, "--checkpoint", ckpt, "--out", out, *EVAL[:6]],
                 ["train", "--data", scenes, "--backbone", "tiny", "--out", out, "--iters", "1"]):
        assert run(*argv) == 2
        err = capsys.readouterr().err
        assert "the command would write over its input or read its own output" in err, err
    after = sorted((p.relative_to(scenes), p.read_bytes()) for p in scenes.rglob("*") if p.is_file())
    assert after == before  # nothing written, nothing changed
