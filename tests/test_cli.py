"""The command line end to end on tiny data: synth, train (with kill and resume), meta-train, eval, errors."""

import json
import signal

import pytest
import torch

from mvstta import TTAConfig
from mvstta.cli import main
from mvstta.models.registry import read_checkpoint


def run(*argv):
    return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    assert run("synth", "--out", root / "train", "--presets", "train", "--scenes", "2", "--views", "4",
               "--size", "32", "40", "--seed", "10") == 0
    assert run("synth", "--out", root / "test", "--presets", "lighting", "--scenes", "1", "--views", "4",
               "--size", "32", "40", "--seed", "20") == 0
    return root


TRAIN = ["--backbone", "tiny", "--batch-size", "2", "--views", "3", "--num-depth", "32"]


def test_synth_refuses_to_overwrite(data, capsys):
    assert run("synth", "--out", data / "train", "--presets", "train", "--scenes", "1", "--size", "32", "40",
               "--seed", "10") == 2
    assert "already exist" in capsys.readouterr().err


def test_train_eval_and_outputs(data, tmp_path, capsys):
    out = tmp_path / "run"
    assert run("train", "--data", data / "train", "--out", out, "--iters", "4", "--save-every", "2", *TRAIN) == 0
    ck = read_checkpoint(out / "model.pt")
    assert ck["backbone"] == "tiny" and ck["config"]["iters"] == 4
    assert ck["training_size"] == [32, 32]  # the images it was trained at (40 cropped to a multiple of 32)
    assert json.loads((out / "config.json").read_text())["backbone"] == "tiny"
    assert len((out / "log.csv").read_text().splitlines()) == 5
    ev = tmp_path / "eval"
    assert run("eval", "--data", data / "test", "--checkpoint", out / "model.pt", "--out", ev, "--views", "3",
               "--photo-views", "1", "--num-depth", "32", "--tta-steps", "2", "--tta-lr", "1.0", "--no-guard") == 0
    printed = capsys.readouterr().out
    assert "tau_1.03" in printed
    res = json.loads((ev / "metrics.json").read_text())
    assert set(res["summary"]) >= {"rel", "tau_1.03", "tau_1.10", "seconds_per_sample"}
    assert len(res["samples"]) == 4 and all(s["tta_steps"] == 2 for s in res["samples"])
    # trained at 32 rows: the cascade recipe's bound holds at 64 rows, so at these 32 it is 0.006 sqrt(1 / 2)
    assert all(s["tta_max_step"] == pytest.approx(0.006 * 0.5 ** 0.5) for s in res["samples"])
    mean_rel = sum(s["rel"] for s in res["samples"]) / 4
    assert res["summary"]["rel"] == pytest.approx(mean_rel)
    assert (ev / "metrics.csv").read_text().splitlines()[0].startswith("scene,ref_view,rel")
    assert len(list(ev.glob("*/depth_est/*.pfm"))) == 4 and len(list(ev.glob("*/vis/0*.png"))) == 4


def test_meta_train_runs_and_changes_the_model(data, tmp_path):
    base = tmp_path / "base"
    assert run("train", "--data", data / "train", "--out", base, "--iters", "2", *TRAIN) == 0
    meta = tmp_path / "meta"
    assert run("meta-train", "--data", data / "train", "--init", base / "model.pt", "--out", meta, "--iters", "2",
               "--alpha", "1.0", "--beta", "1e-3", "--views", "3", "--photo-views", "1", "--num-depth", "32",
               "--batch-size", "2", "--max-step", "0.01") == 0
    a, b = read_checkpoint(base / "model.pt")["model"], read_checkpoint(meta / "model.pt")["model"]
    assert any(not torch.equal(a[k], b[k]) for k in a)
    saved = read_checkpoint(meta / "model.pt")
    assert saved["config"]["command"] == "meta-train" and saved["config"]["max_step"] == 0.01
    assert saved["tta"]["max_step"] == 0.01  # the inner loop's bound is the one test time uses
    assert saved["tta"]["max_step_rows"] is None and saved["training_size"] == [32, 32]  # at every size, as trained
    assert saved["tta"]["steps_rows"] is None
    assert run("meta-train", "--data", data / "train", "--init", base / "model.pt", "--out", tmp_path / "bad",
               "--iters", "1", "--max-step", "-1") == 2


def test_meta_train_max_step_bounds_the_inner_steps(data, tmp_path):
    """With the bound binding, every inner step is max_step * |phi| long whatever alpha: the losses of the first
    meta-iteration (after the inner steps, before any outer update) agree for alphas 1000x apart, and without the
    bound they do not."""
    base = tmp_path / "base"
    assert run("train", "--data", data / "train", "--out", base, "--iters", "2", *TRAIN) == 0
    common = ["meta-train", "--data", data / "train", "--init", base / "model.pt", "--iters", "1", "--views", "3",
              "--photo-views", "1", "--num-depth", "32", "--inner-steps", "2"]
    logs = {}
    for alpha, bound in (("1e3", "0.01"), ("1e6", "0.01"), ("1e3", None)):
        out = tmp_path / f"m{alpha}{bound}"
        assert run(*common, "--alpha", alpha, *(["--max-step", bound] if bound else []), "--out", out) == 0
        head, row = (out / "log.csv").read_text().splitlines()[:2]
        logs[alpha, bound] = {k: float(v) for k, v in zip(head.split(","), row.split(","))}
    a, b, unbounded = logs["1e3", "0.01"], logs["1e6", "0.01"], logs["1e3", None]
    for key in ("inner_loss_1", "primary_loss"):  # at phi_1, and at phi_2 (the outer loss)
        assert a[key] == pytest.approx(b[key], rel=1e-6), key
    # unbounded, alpha 1e3 moves phi far further (this barely trained model's losses change little: 3e-4 here)
    assert unbounded["primary_loss"] != pytest.approx(a["primary_loss"], rel=1e-4)


# a 2-iteration model on 32x40 toy scenes: its steps may be rejected; which settings run is the point here
@pytest.mark.filterwarnings("ignore:test-time adaptation kept:UserWarning")
def test_eval_adapts_with_the_checkpoints_settings_unless_an_option_overrides(data, tmp_path, capsys):
    base = tmp_path / "base"
    assert run("train", "--data", data / "train", "--out", base, "--iters", "2", *TRAIN) == 0
    meta = tmp_path / "meta"
    assert run("meta-train", "--data", data / "train", "--init", base / "model.pt", "--out", meta, "--iters", "2",
               "--alpha", "0.01", "--views", "3", "--photo-views", "1", "--num-depth", "32", "--tta-steps", "3",
               "--learn-step-sizes", "--step-size-lr", "0.1") == 0
    stored = read_checkpoint(meta / "model.pt")["tta"]
    assert stored["steps"] == 3 and stored["guard"] and len(stored["step_sizes"]) > 0
    capsys.readouterr()
    ev = tmp_path / "ev"
    assert run("eval", "--data", data / "test", "--checkpoint", meta / "model.pt", "--out", ev, "--overwrite",
               "--num-depth", "32", "--no-files") == 0
    printed = capsys.readouterr().out
    assert "steps=3 (checkpoint)" in printed and "learned step sizes" in printed
    res = json.loads((ev / "metrics.json").read_text())
    assert res["tta"]["settings"]["step_sizes"] == pytest.approx(stored["step_sizes"])
    assert all(s["tta_steps"] + s["tta_rejected"] >= 1 for s in res["samples"])
    assert res["tta"]["settings"]["adapt_scale"] == 1.0
    for option, field, good, bad, refused in (
            ("--tta-adapt-scale", "adapt_scale", 0.5, 2, "--tta-adapt-scale: must be a float in (0, 1]"),
            ("--tta-adapt-depths", "adapt_depths", 0.5, 2, "--tta-adapt-depths: must be a float in (0, 1]"),
            ("--tta-adapt-crop", "adapt_crop", 0.5, 2, "--tta-adapt-crop: must be a float in (0, 1]"),
            ("--sufficient-decrease", "guard.sufficient_decrease", 0.5, 1,
             "--sufficient-decrease: must be a float in [0, 1)"),
            ("--tta-max-step", "max_step", 0.01, -1, "--tta-max-step: must be None or a finite float > 0"),
            ("--tta-max-step-rows", "max_step_rows", 64, -1, "--tta-max-step-rows: expected an int of image rows"),
            ("--tta-steps-rows", "steps_rows", 16, "x", "--tta-steps-rows: expected an int of image rows")):
        assert run("eval", "--data", data / "test", "--checkpoint", meta / "model.pt", "--out", ev, "--overwrite",
                   "--num-depth", "32", "--no-files", option, str(good)) == 0
        assert f"{field}={good} (option)" in capsys.readouterr().out
        settings = json.loads((ev / "metrics.json").read_text())["tta"]["settings"]
        assert settings[field] == good if "." not in field else settings["guard"][field[6:]] == good
        assert run("eval", "--data", data / "test", "--checkpoint", meta / "model.pt", "--out", ev, "--overwrite",
                   "--num-depth", "32", "--no-files", option, str(bad)) == 2  # out of range: a one-line error
        assert refused in capsys.readouterr().err
    stored_guard = read_checkpoint(meta / "model.pt")["tta"]["guard"]  # the guard as one setting
    assert run("eval", "--data", data / "test", "--checkpoint", meta / "model.pt", "--out", ev, "--overwrite",
               "--num-depth", "32", "--no-files") == 0
    assert f"guard.backtracks={stored_guard['backtracks']} (checkpoint)" in capsys.readouterr().out
    assert run("eval", "--data", data / "test", "--checkpoint", meta / "model.pt", "--out", ev, "--overwrite",
               "--num-depth", "32", "--no-files", "--backtracks", "2") == 0
    printed = capsys.readouterr().out  # the option changes one field of the stored guard, the others stay
    assert "guard.backtracks=2 (option)" in printed
    assert f"guard.max_coverage_drop={stored_guard['max_coverage_drop']!r} (checkpoint)" in printed
    assert json.loads((ev / "metrics.json").read_text())["tta"]["settings"]["guard"] == {**stored_guard,
                                                                                          "backtracks": 2}
    assert run("eval", "--data", data / "test", "--checkpoint", meta / "model.pt", "--out", ev, "--overwrite",
               "--num-depth", "32", "--no-files", "--backtracks", "0") == 2  # the guard needs a retry
    assert "--backtracks: must be an int >= 1, got 0" in capsys.readouterr().err
    assert run("eval", "--data", data / "test", "--checkpoint", meta / "model.pt", "--out", ev, "--overwrite",
               "--num-depth", "32", "--no-files", "--backtracks", "2", "--no-guard") == 2
    assert "--backtracks: a setting of the guard, which is off (--no-guard)" in capsys.readouterr().err
    assert run("eval", "--data", data / "test", "--checkpoint", meta / "model.pt", "--out", ev, "--overwrite",
               "--num-depth", "32", "--no-files", "--tta-steps", "0") == 0
    assert "adaptation: none (steps=0, from option)" in capsys.readouterr().out
    assert "tta_steps" not in json.loads((ev / "metrics.json").read_text())["samples"][0]
    assert run("eval", "--data", data / "test", "--checkpoint", base / "model.pt", "--out", ev, "--overwrite",
               "--num-depth", "32", "--no-files") == 0  # a supervised checkpoint stores no adaptation: the defaults
    shown = capsys.readouterr().out
    assert "adaptation: steps=3 (default)" in shown and "params='auto' (default)" in shown
    recorded = json.loads((ev / "metrics.json").read_text())["tta"]["settings"]
    assert {k: v for k, v in recorded.items() if k not in ("model_views", "photo_views")} == \
        {k: v for k, v in TTAConfig().to_dict().items() if k not in ("model_views", "photo_views")}


def test_killed_training_resumes_to_the_same_result(data, tmp_path):
    """SIGKILL as the 4th checkpoint is about to replace last.pt (which holds step 6): the resumed run ends
    bit-identical to the uninterrupted one (tests/_faults.py kills at that moment, not after a wall-clock wait)."""
    from ._faults import run_faulty

    args = ["train", "--data", data / "train", "--iters", "12", "--save-every", "2", *TRAIN]
    straight = tmp_path / "straight"
    assert run(*args, "--out", straight) == 0
    killed = tmp_path / "killed"
    assert run_faulty("kill", "last.pt", 4, *args, "--out", killed).returncode == -signal.SIGKILL
    assert not (killed / "model.pt").exists()
    assert read_checkpoint(killed / "last.pt")["step"] == 6
    assert run(*args, "--out", killed) == 0  # resumes from last.pt
    a, b = read_checkpoint(straight / "model.pt")["model"], read_checkpoint(killed / "model.pt")["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    rows = (killed / "log.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == list(range(1, 13))


def test_resume_with_other_settings_is_refused(data, tmp_path, capsys):
    out = tmp_path / "r"
    assert run("train", "--data", data / "train", "--out", out, "--iters", "2", *TRAIN) == 0
    assert run("train", "--data", data / "train", "--out", out, "--iters", "2", *TRAIN[:-2], "--num-depth", "48") == 2
    assert "other settings" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["eval", "--data", "{test}", "--checkpoint", "{tmp}/missing.pt", "--out", "{tmp}/e"], "checkpoint not found"),
    (["eval", "--data", "{tmp}", "--checkpoint", "{ckpt}", "--out", "{tmp}_e"], "unknown MVS dataset layout"),
    (["eval", "--data", "{test}", "--checkpoint", "{ckpt}", "--out", "{tmp}/e", "--views", "4", "--photo-views", "2"],
     "were asked for"),
    (["eval", "--data", "{test}", "--checkpoint", "{ckpt}", "--out", "{tmp}/e", "--backbone", "casmvsnet"],
     "is a 'tiny' checkpoint, not 'casmvsnet'"),
    (["train", "--data", "{test}", "--out", "{tmp}/t", "--backbone", "nope"], "unknown backbone"),
    (["eval", "--data", "{test}", "--checkpoint", "{notckpt}", "--out", "{tmp}/e"], "not an mvstta checkpoint"),
])
def test_user_errors_are_one_clear_line(data, tmp_path, capsys, argv, message):
    base = tmp_path / "b"
    assert run("train", "--data", data / "train", "--out", base, "--iters", "1", *TRAIN) == 0
    torch.save({"weights": torch.ones(1)}, tmp_path / "plain.pt")
    (tmp_path / "junk").mkdir()
    subs = {"{test}": str(data / "test"), "{tmp}": str(tmp_path / "junk"), "{ckpt}": str(base / "model.pt"),
            "{notckpt}": str(tmp_path / "plain.pt")}
    filled = []
    for a in argv:
        for k, v in subs.items():
            a = a.replace(k, v)
        filled.append(a)
    capsys.readouterr()
    assert main(filled + ["--num-depth", "32"] if filled[0] == "eval" and "--views" not in filled else filled) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("mvstta: error:"), err


def test_help_for_every_command(capsys):
    for cmd in ("synth", "train", "meta-train", "eval", "tune", "demo"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert "--device" in out and "--seed" in out


def test_meta_training_continues_from_its_checkpoint_to_the_same_result(data, tmp_path):
    base = tmp_path / "base"
    assert run("train", "--data", data / "train", "--out", base, "--iters", "2", *TRAIN) == 0
    common = ["meta-train", "--data", data / "train", "--init", base / "model.pt", "--alpha", "1.0", "--beta", "1e-3",
              "--views", "3", "--photo-views", "1", "--num-depth", "32", "--save-every", "1"]
    assert run(*common, "--out", tmp_path / "straight", "--iters", "4") == 0
    assert run(*common, "--out", tmp_path / "parts", "--iters", "2") == 0  # stopped after 2 ...
    assert run(*common, "--out", tmp_path / "parts", "--iters", "4") == 0  # ... and continued
    a = read_checkpoint(tmp_path / "straight" / "model.pt")["model"]
    b = read_checkpoint(tmp_path / "parts" / "model.pt")["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_eval_max_step_zero_removes_the_checkpoints_bound():
    from mvstta import TTAConfig
    from mvstta.cli import build_parser
    from mvstta.cli._settings import tta_settings

    ckpt = {"tta": TTAConfig(steps=2, max_step=0.01).to_dict()}
    argv = ["eval", "--data", "D", "--checkpoint", "C", "--out", "O"]
    stored, sources = tta_settings(build_parser().parse_args(argv), ckpt)
    assert stored.max_step == 0.01 and sources["max_step"] == "checkpoint"
    off, sources = tta_settings(build_parser().parse_args([*argv, "--tta-max-step", "0"]), ckpt)
    assert off.max_step is None and sources["max_step"] == "option" and off.steps == 2


def test_every_option_has_help_with_its_default_and_there_is_a_version(capsys):
    import argparse

    from mvstta import __version__
    from mvstta.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    for name, command in commands.items():
        text = " ".join(command.format_help().split())
        for action in command._actions:
            if not action.option_strings or action.help == argparse.SUPPRESS:
                continue
            assert action.help, f"{name} {action.option_strings[0]}: no help"
            shown = action.default
            if shown not in (None, False, True, argparse.SUPPRESS):
                shown = " ".join(map(str, shown)) if isinstance(shown, list) else str(shown)
                assert "default" in action.help or f"(default: {shown})" in text, f"{name} {action.option_strings[0]}"
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"mvstta {__version__}"
