"""eval keeps what it computed: per-sample record, --resume, stale folders, bad samples, unusable --out."""

import json
import warnings

import numpy as np
import pytest

import mvstta.cli.evaluate as evaluate_module
from mvstta.cli import main
from mvstta.data import write_pfm

from .test_cli import TRAIN, data, run  # noqa: F401  (data: the module's fixture)


@pytest.fixture(scope="module")
def ckpt(data, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("ck") / "run"
    assert run("train", "--data", data / "train", "--out", out, "--iters", "1", *TRAIN) == 0
    return out / "model.pt"


def _eval(data, ckpt, out, *extra):  # noqa: F811
    return run("eval", "--data", data / "test", "--checkpoint", ckpt, "--out", out, "--num-depth", "32",
               "--views", "3", "--photo-views", "0", *extra)


def _summary(out):
    return json.loads((out / "metrics.json").read_text())


def test_an_interrupted_eval_resumes_to_the_uninterrupted_result(data, ckpt, tmp_path, monkeypatch, capsys):  # noqa: F811
    clean = tmp_path / "clean"
    assert _eval(data, ckpt, clean) == 0
    expected = _summary(clean)
    assert expected["complete"] and len(expected["samples"]) == 4
    assert expected["data"] == {"layout": "FolderDataset", "interval_scale": 1.0, "num_depth": 32, "views": 3,
                                "photo_views": 0, "ground_truth": True}  # the values used, recorded

    out = tmp_path / "killed"
    real, calls = evaluate_module._sample_or_error, []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(evaluate_module, "_sample_or_error", interrupted)
    assert _eval(data, ckpt, out) == 2
    assert "--resume" in capsys.readouterr().err
    monkeypatch.setattr(evaluate_module, "_sample_or_error", real)
    assert not (out / "metrics.json").exists()  # a partial folder never looks finished
    record = (out / "samples.jsonl").read_text().splitlines()
    assert len(record) == 1 + 2 and "header" in json.loads(record[0])
    moved = tmp_path / "elsewhere" / "killed"  # moved (the remedy of a full disk): the place changes no result
    moved.parent.mkdir()
    out = out.rename(moved)
    with open(out / "samples.jsonl", "a") as f:
        f.write('{"scene": "cut sh')  # a line the kill cut short
    assert _eval(data, ckpt, out) == 2  # not without --resume
    assert "earlier run" in capsys.readouterr().err
    assert _eval(data, ckpt, out, "--resume") == 0
    got = _summary(out)
    assert [s["rel"] for s in got["samples"]] == [s["rel"] for s in expected["samples"]]
    assert got["summary"]["rel"] == expected["summary"]["rel"]
    assert len((out / "samples.jsonl").read_text().splitlines()) == 1 + 4
    assert _eval(data, ckpt, out, "--resume", "--num-depth", "48") == 2  # other settings: refused
    assert "other settings" in capsys.readouterr().err


def test_a_finished_folder_is_replaced_only_on_request(data, ckpt, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "e"
    assert _eval(data, ckpt, out, "--max-samples", "2") == 0
    stale = out / "old_scene" / "depth_est" / "00000000.pfm"
    stale.parent.mkdir(parents=True)
    write_pfm(stale, np.ones((2, 2), np.float32))
    stale_cloud = out / "old_scene.ply"
    stale_cloud.write_bytes(b"ply\n")
    assert _eval(data, ckpt, out) == 2
    assert "--overwrite" in capsys.readouterr().err and _summary(out)["summary"]["samples"] == 2
    assert _eval(data, ckpt, out, "--overwrite") == 0
    assert not stale.exists() and not stale_cloud.exists() and _summary(out)["summary"]["samples"] == 4
    assert _eval(data, ckpt, out, "--overwrite", "--resume") == 2


def test_an_unreadable_sample_is_recorded_and_the_others_kept(data, ckpt, tmp_path, capsys):  # noqa: F811
    clean = tmp_path / "clean"
    assert _eval(data, ckpt, clean) == 0
    copy = tmp_path / "data"
    import shutil

    shutil.copytree(data / "test", copy / "test")
    scene = sorted(p for p in (copy / "test").iterdir() if p.is_dir())[0]
    victim = sorted((scene / "depths").glob("*.pfm"))[-1]
    victim.write_bytes(victim.read_bytes()[:40])  # truncated
    code = run("eval", "--data", copy / "test", "--checkpoint", ckpt, "--out", tmp_path / "e", "--num-depth", "32",
               "--views", "3", "--photo-views", "0")
    err = capsys.readouterr().err
    assert code == 1 and victim.name in err and "1 sample(s) failed" in err
    res = _summary(tmp_path / "e")
    assert len(res["samples"]) == 3 and len(res["errors"]) == 1 and victim.name in res["errors"][0]["error"]
    kept = {(s["scene"], s["ref_view"]): s["rel"] for s in res["samples"]}
    assert all(kept[(s["scene"], s["ref_view"])] == s["rel"] for s in _summary(clean)["samples"]
               if (s["scene"], s["ref_view"]) in kept)


def test_an_unusable_out_fails_before_any_work(data, ckpt, tmp_path, capsys, monkeypatch):  # noqa: F811
    afile = tmp_path / "afile"
    afile.write_text("x")
    started = []
    monkeypatch.setattr(evaluate_module, "load_checkpoint", lambda *a, **k: started.append(1))
    for out, message in ((afile, "is a file, not a folder"), (afile / "sub", "is not writable")):
        for extra in ((), ("--no-files",)):
            assert _eval(data, ckpt, out, *extra) == 2
            assert message in capsys.readouterr().err
    assert started == []
    assert main(["demo", "--out", str(afile)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("option,value", [("--max-samples", "-1"), ("--max-samples", "0"), ("--tta-steps", "-3"),
                                          ("--max-samples", "two")])
def test_invalid_counts_are_refused_by_the_parser(data, ckpt, tmp_path, capsys, option, value):  # noqa: F811
    with pytest.raises(SystemExit) as e:
        _eval(data, ckpt, tmp_path / "e", option, value)
    assert e.value.code == 2 and option in capsys.readouterr().err


def test_resume_cleans_orphans_and_keeps_a_cut_log_readable(data, tmp_path):  # noqa: F811
    """A checkpoint written before the log was stored in it: the history comes from log.csv, whose cut-short
    row is reported."""
    import signal

    import torch

    from mvstta.models.registry import read_checkpoint

    from ._faults import run_faulty

    out = tmp_path / "t"
    args = ["train", "--data", data / "train", "--out", out, "--save-every", "2", "--iters", "4", *TRAIN]
    assert run_faulty("kill", "last.pt", 2, *args).returncode == -signal.SIGKILL  # last.pt and log.csv at step 2
    state = read_checkpoint(out / "last.pt")
    del state["log"]
    torch.save(state, out / "last.pt")
    orphans = [out / "last.pt.abc123.tmp", out / "config.json.tmp", out / "log.csv.tmp"]
    for p in orphans:
        p.write_bytes(b"half")
    keep = out / "notes.tmp"  # not ours: left alone
    keep.write_text("mine")
    log = out / "log.csv"
    text = log.read_text()
    log.write_text(text[: text.rindex("\n", 0, len(text) - 1) + 5])  # the last row cut short
    with pytest.warns(UserWarning, match=r"lacks steps 2\.\.2 \(1 of 2\)"):
        assert run(*args) == 0
    assert not any(p.exists() for p in orphans) and keep.exists()
    steps = [int(r.split(",")[0]) for r in log.read_text().splitlines()[1:]]
    assert steps == [1, 3, 4]  # the readable history kept, the lost row reported


def test_dtu_trees_get_the_papers_views_and_the_public_interval_scale(tmp_path, capsys):  # noqa: F811
    from mvstta.models import build_model, save_checkpoint

    dtu = tmp_path / "dtu"
    assert run("synth", "--out", dtu, "--presets", "lighting", "--scenes", "1", "--views", "8", "--size", "32", "40",
               "--seed", "4") == 0
    (dtu / "lighting_00004").rename(dtu / "scan1")  # a DTU test tree
    plain = save_checkpoint(tmp_path / "plain.pt", build_model("tiny").eval(), "tiny", {})  # stores no settings
    assert run("eval", "--data", dtu, "--checkpoint", plain, "--out", tmp_path / "e", "--num-depth", "32",
               "--max-samples", "1", "--no-files") == 0
    assert "model_views=5 (default)" in capsys.readouterr().out
    res = _summary(tmp_path / "e")
    assert res["data"]["layout"] == "DTUTestDataset" and res["data"]["interval_scale"] == 1.06
    assert res["data"]["views"] == 5 and res["data"]["photo_views"] == 2
    assert run("eval", "--data", dtu, "--checkpoint", plain, "--out", tmp_path / "e2", "--num-depth", "32",
               "--max-samples", "1", "--no-files", "--lights", "3") == 2
    assert "--lights applies to the DTU training tree" in capsys.readouterr().err


def test_eval_on_the_dtu_test_scans_of_a_training_tree(tmp_path, capsys):  # noqa: F811
    """The paper's depth-map protocol: the 22 test scans of the DTU training tree (ground truth there), one
    light, through mvstta eval."""
    from mvstta.data.splits import DTU_SPLITS
    from mvstta.models import build_model, save_checkpoint

    from .data.test_datasets import make_dtu_train

    root = tmp_path / "dtu_training"
    make_dtu_train(root, scans=DTU_SPLITS["test"] + ("scan2",), n=8, lights=(3,))
    plain = save_checkpoint(tmp_path / "plain.pt", build_model("tiny").eval(), "tiny", {})
    with pytest.warns(UserWarning, match="no full-resolution ground truth"):
        code = run("eval", "--data", root, "--checkpoint", plain, "--out", tmp_path / "e", "--split", "test",
                   "--lights", "3", "--num-depth", "32", "--no-files", "--refs", "0", "5", "--tta-steps", "0")
    assert code == 0, capsys.readouterr().err
    res = _summary(tmp_path / "e")
    assert {s["scene"] for s in res["samples"]} == set(DTU_SPLITS["test"])  # scan2 (training) stays out
    assert {s["ref_view"] for s in res["samples"]} == {0, 5} and len(res["samples"]) == 22 * 2  # two views a scan
    assert res["data"] == {"layout": "DTUTrainDataset", "interval_scale": 1.06, "num_depth": 32, "views": 5,
                           "photo_views": 2, "ground_truth": True}


def test_temporary_files_a_kill_left_in_scene_folders_are_removed_by_resume_and_fuse(data, ckpt, tmp_path):  # noqa: F811
    out = tmp_path / "e"
    assert _eval(data, ckpt, out) == 0
    scene = next(p for p in out.iterdir() if p.is_dir())
    kept = sorted(p for p in out.rglob("*") if p.is_file())
    orphans = [scene / "depth_est" / ".00000002.pfm.4242.tmp", scene / "vis" / ".00000001.png.4242.tmp",
               scene / ".pair.txt.4242.tmp", out / f".{scene.name}.ply.4242.tmp"]
    for p in orphans:
        p.write_bytes(b"half")
    assert _eval(data, ckpt, out, "--resume") == 0
    assert not any(p.exists() for p in orphans)
    for p in orphans:
        p.write_bytes(b"half")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a one-iteration model's small cloud is not what is tested
        assert run("fuse", out, "--min-views", "1", "--min-confidence", "0") == 0
    assert not any(p.exists() for p in orphans)
    assert all(p.is_file() for p in kept)  # no finished file removed


def test_a_recorded_depth_map_deleted_before_resume_is_written_again(data, ckpt, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "e"
    assert _eval(data, ckpt, out) == 0
    scene = next(p.name for p in out.iterdir() if p.is_dir())
    lost = out / scene / "depth_est" / "00000002.pfm"
    before = lost.read_bytes()
    lost.unlink()
    capsys.readouterr()
    assert _eval(data, ckpt, out, "--resume") == 0
    assert "1 recorded sample(s) lack their depth map" in capsys.readouterr().err
    from mvstta.data.outputs import read_scene_pairs

    assert lost.read_bytes() == before and 2 in read_scene_pairs(out / scene)  # written again, and listed


def test_an_output_folder_removed_during_the_run_is_never_called_complete(data, ckpt, tmp_path, monkeypatch,  # noqa: F811
                                                                          capsys):
    import shutil

    out = tmp_path / "e"
    real, calls = evaluate_module._sample_or_error, []

    def removing(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            shutil.rmtree(out)  # someone removes OUT while the run goes on
        return real(*a, **k)

    monkeypatch.setattr(evaluate_module, "_sample_or_error", removing)
    assert _eval(data, ckpt, out) == 2
    assert "is missing although its sample is recorded" in capsys.readouterr().err
    assert not (out / "metrics.json").exists()


def test_inputs_changed_before_resume_run_again_and_match_a_fresh_run(data, ckpt, tmp_path, capsys):  # noqa: F811
    """A cam file edited after the run (its depth_min lowered by a tenth): `--resume` computes the samples that read it
    again, says so, and ends with the metrics a fresh run on the edited data gives; the others are kept."""
    import shutil

    copy = tmp_path / "data"
    shutil.copytree(data / "test", copy / "test")
    out = tmp_path / "e"
    assert _eval(copy, ckpt, out) == 0
    scene = next(p for p in (copy / "test").iterdir() if p.is_dir())
    cam = scene / "cams" / "00000000_cam.txt"
    lines = cam.read_text().splitlines()
    last = next(i for i in range(len(lines) - 1, -1, -1) if lines[i].strip())
    numbers = lines[last].split()
    lines[last] = " ".join([f"{float(numbers[0]) * 0.9:g}", *numbers[1:]])
    cam.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert _eval(copy, ckpt, out, "--resume") == 0
    err = capsys.readouterr().err
    assert "recorded sample(s) read input files that changed since (the first: " in err and str(cam) in err
    fresh = tmp_path / "fresh"
    assert _eval(copy, ckpt, fresh) == 0
    got = {(s["scene"], s["ref_view"]): s["rel"] for s in _summary(out)["samples"]}
    want = {(s["scene"], s["ref_view"]): s["rel"] for s in _summary(fresh)["samples"]}
    assert got == pytest.approx(want, rel=1e-6) and "inputs" not in _summary(out)["samples"][0]
