"""mvstta eval --scene-samples: each scene's first samples adapt, its others reuse their parameters."""

import json

import pytest

import mvstta.cli.evaluate as evaluate_module

from .test_cli import data, run  # noqa: F401  (data: the module's fixture)
from .test_cli_records import ckpt  # noqa: F401  (a one-iteration tiny checkpoint)

# no sufficient-decrease condition: the one-iteration model's steps would backtrack to a few 1e-7 of loss, too
# little to tell carried parameters from theta by rel
ADAPT = ["--tta-steps", "2", "--tta-lr", "0.01", "--sufficient-decrease", "0", "--no-files"]


def _eval(data, ckpt, out, *extra):  # noqa: F811
    # the training folder: 2 scenes of 4 views, each view a reference view once
    return run("eval", "--data", data / "train", "--checkpoint", ckpt, "--out", out, "--num-depth", "32",
               "--views", "3", "--photo-views", "1", *ADAPT, *extra)


def _samples(out):
    return json.loads((out / "metrics.json").read_text())["samples"]


def test_each_scene_adapts_anew_on_its_first_samples(data, ckpt, tmp_path, capsys):  # noqa: F811
    assert _eval(data, ckpt, tmp_path / "scene", "--scene-samples", "2") == 0
    printed = capsys.readouterr().out
    assert "episodic=False (option)" in printed and "scene_samples=2 (option)" in printed
    rows = _samples(tmp_path / "scene")
    scenes = sorted({r["scene"] for r in rows})
    assert len(scenes) == 2 and len(rows) == 8
    for s in scenes:
        mine = [r for r in rows if r["scene"] == s]
        assert [r["tta_adapted"] for r in mine] == [True, True, False, False]
        assert all(r["tta_loss_first"] != r["tta_loss_first"] for r in mine[2:])  # no loss computed: NaN
    assert _eval(data, ckpt, tmp_path / "each", "--scene-samples", "0") == 0
    assert "scene_samples=None (option)" in capsys.readouterr().out
    each = _samples(tmp_path / "each")
    assert all(r["tta_adapted"] for r in each)
    # a scene's first sample starts from the trained weights: the same as per-sample adaptation, also in the
    # second scene (it did not carry the first scene's adaptation)
    for s in scenes:
        first = [r for r in rows if r["scene"] == s][0]
        assert first["rel"] == pytest.approx(next(r for r in each if r["scene"] == s)["rel"], rel=1e-9)
    assert _eval(data, ckpt, tmp_path / "plain", "--tta-steps", "0") == 0
    plain = _samples(tmp_path / "plain")
    carried = [(r, p) for r, p in zip(rows, plain) if not r["tta_adapted"]]
    assert any(abs(r["rel"] - p["rel"]) > 1e-6 for r, p in carried)  # the carried parameters are not theta


def test_an_interrupted_scene_resumes_to_the_uninterrupted_result(data, ckpt, tmp_path, monkeypatch):  # noqa: F811
    assert _eval(data, ckpt, tmp_path / "clean", "--scene-samples", "2") == 0
    expected = _samples(tmp_path / "clean")
    real, calls, killed = evaluate_module._sample_or_error, [], []

    def interrupted(*a, **k):
        calls.append(a[2])
        if len(calls) == 4 and not killed:  # after the first scene's two adapting samples and one carried one
            killed.append(True)
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(evaluate_module, "_sample_or_error", interrupted)
    out = tmp_path / "killed"
    assert _eval(data, ckpt, out, "--scene-samples", "2") == 2
    calls.clear()
    assert _eval(data, ckpt, out, "--scene-samples", "2", "--resume") == 0
    # the first scene's two adapting samples run again (their adaptation is the carried parameters), then its
    # last sample, then the whole second scene
    assert len(calls) == 2 + 1 + 4
    got = _samples(out)
    assert [(r["scene"], r["ref_view"], r["tta_adapted"]) for r in got] == [
        (r["scene"], r["ref_view"], r["tta_adapted"]) for r in expected]
    assert [r["rel"] for r in got] == pytest.approx([r["rel"] for r in expected], rel=1e-9)
