"""Reliability, second round (continued): SIGTERM, checkpoints that are not checkpoints, batches of mixed sizes,
non-finite losses and weights, outputs without a graph, the command line's own option names."""

import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings

import pytest
import torch

from mvstta import PhotometricConsistencyLoss
from mvstta.models import build_model, load_checkpoint, save_checkpoint

from ._toys import wrapper
from .test_cli import TRAIN, data, run  # noqa: F401
from .test_tta import _NaNOnCall, _run, _toy

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def test_sigterm_ends_a_run_with_one_line_and_the_run_resumes(data, tmp_path):  # noqa: F811
    out = tmp_path / "t"
    cmd = [sys.executable, "-m", "mvstta.cli", "train", "--data", str(data / "train"), "--out", str(out),
           "--iters", "400", "--save-every", "1", *map(str, TRAIN)]
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 120
    while not (out / "last.pt").exists() and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert "interrupted; what was saved is consistent: run the same command again to resume" in err
    assert "Traceback" not in err and not (out / ".mvstta.lock").exists()


@pytest.mark.parametrize("command, words", [("eval", "run the same command with --resume added to resume"),
                                            ("tune", "run the same command with --resume added to resume")])
def test_an_interrupted_eval_or_tune_says_to_resume_with_the_flag(data, tmp_path, monkeypatch, capsys,  # noqa: F811
                                                                  command, words):
    import mvstta.cli.evaluate as evaluate_module

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate_module, "_sample_or_error", interrupted)
    argv = [command, "--data", data / "test", "--checkpoint", "casmvsnet-cpu-baseline", "--out", tmp_path / "o",
            "--views", "3", "--num-depth", "48"]
    if command == "tune":  # tune needs two scenes
        argv[2] = data / "train"
    assert run(*argv) == 2
    assert words in capsys.readouterr().err


def test_an_object_the_interrupt_cut_short_fails_silently_when_collected(data, tmp_path, monkeypatch,  # noqa: F811
                                                                        capsys):
    """A reader whose opening the interrupt ended fails again in its ``__del__`` (imageio's did, half opened): the
    run still ends with the one line, and that failure reaches no hook that would print its traceback."""
    import gc

    import mvstta.cli.evaluate as evaluate_module

    class HalfOpened:
        def __del__(self):
            raise AttributeError("'HalfOpened' object has no attribute '_to_write'")

    def interrupted(*a, **k):
        reader = HalfOpened()  # noqa: F841 (collected with the frames the interrupt unwinds)
        raise KeyboardInterrupt

    printed = []
    monkeypatch.setattr(evaluate_module, "_sample_or_error", interrupted)
    monkeypatch.setattr(sys, "unraisablehook", printed.append)  # as Python's own, which prints; restored after
    assert run("eval", "--data", data / "test", "--checkpoint", "casmvsnet-cpu-baseline", "--out", tmp_path / "o",
               "--views", "3", "--num-depth", "48") == 2
    gc.collect()
    assert "interrupted; what was saved is consistent" in capsys.readouterr().err
    assert printed == [] and sys.unraisablehook == printed.append  # the hook given back once the command ended


def test_a_cut_short_or_foreign_file_given_as_checkpoint_says_which(tmp_path):
    from mvstta.models.registry import shipped_checkpoint

    whole = shipped_checkpoint("casmvsnet-cpu-baseline").read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ValueError, match=r"cut\.pt is not a readable checkpoint \(the file is cut short"):
        load_checkpoint(cut)
    text = tmp_path / "notes.pt"
    text.write_text("just some notes\n")
    with pytest.raises(ValueError, match=r"notes\.pt is not a readable checkpoint \(it is not a torch file: it "
                                         r"begins with b'just'"):
        load_checkpoint(text)


def test_a_checkpoint_with_nan_weights_is_refused_naming_them(tmp_path):
    model = build_model("tiny")
    with torch.no_grad():
        next(model.parameters()).fill_(math.nan)
    save_checkpoint(tmp_path / "nan.pt", model, "tiny", {})
    with pytest.raises(ValueError, match=r"1 weight tensor\(s\) hold NaN or inf values \(\S+\); the training"):
        load_checkpoint(tmp_path / "nan.pt")


def test_a_batch_of_images_of_different_sizes_is_named(data, tmp_path, capsys):  # noqa: F811
    import shutil

    mixed = tmp_path / "mixed"
    shutil.copytree(data / "train", mixed)
    assert run("synth", "--out", tmp_path / "big", "--presets", "train", "--scenes", "1", "--views", "4", "--size",
               "64", "80", "--seed", "99") == 0
    shutil.copytree(tmp_path / "big" / "train_00099", mixed / "train_00099")
    assert run("train", "--data", mixed, "--out", tmp_path / "t", "--iters", "3", *TRAIN) == 2
    err = capsys.readouterr().err
    assert "a batch holds images of different sizes" in err and "--image-size" in err


def test_a_nonfinite_loss_is_warned_once_per_wrapper():
    model, scene = _toy()
    tta = wrapper(model, _NaNOnCall(bad_call=2), steps=3, lr=1e-3, guard=False)
    with pytest.warns(UserWarning, match="met a non-finite photometric loss or gradient") as caught:
        assert _run(tta, scene)["tta"]["nonfinite"]
        tta.photo_loss.n = 0
        assert _run(tta, scene)["tta"]["nonfinite"]
    assert sum("non-finite" in str(w.message) for w in caught) == 1


@pytest.mark.parametrize("fields", [dict(steps=2), dict(steps=1), dict(steps=1, guard=False), dict(steps=0),
                                    dict(steps=2, guard=False)], ids=str)
def test_the_output_never_carries_a_graph_even_for_inputs_that_require_grad(fields):
    model, scene = _toy()
    imgs = scene["imgs"].clone().requires_grad_(True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = wrapper(model, PhotometricConsistencyLoss(), lr=1e-3, **fields)(imgs, scene["proj_matrices"],
                                                                             scene["depth_values"])
    assert not out["depth"].requires_grad and out["depth"].grad_fn is None


def test_the_command_line_names_its_options_not_the_librarys_arguments(data, tmp_path, capsys):  # noqa: F811
    ckpt = tmp_path / "run"
    assert run("train", "--data", data / "train", "--out", ckpt, "--iters", "1", *TRAIN) == 0
    assert run("eval", "--data", data / "test", "--checkpoint", ckpt / "model.pt", "--out", tmp_path / "e",
               "--views", "4", "--photo-views", "2", "--num-depth", "32") == 2
    err = capsys.readouterr().err
    assert "--views 4 + --photo-views 2 - 1 reference" in err and "lower --views or --photo-views" in err
    assert "num_views" not in err and "extra_views" not in err
    for option, value, words in (("--tta-lr", "-1", "must be a finite float > 0, got -1.0"),
                                 ("--tta-adapt-scale", "3", "must be a float in (0, 1], got 3.0"),
                                 ("--views", "1", "must be an int >= 2")):
        assert run("eval", "--data", data / "test", "--checkpoint", ckpt / "model.pt", "--out", tmp_path / "e",
                   option, value, "--num-depth", "32") == 2
        assert f"mvstta: error: {option}: {words}" in capsys.readouterr().err
    # the datasets', the wrapper's and fusion's messages, and settings every sample would fail on, before any sample
    ev = ["eval", "--data", data / "test", "--checkpoint", ckpt / "model.pt", "--out", tmp_path / "e2"]
    for argv, words in (([*ev, "--num-depth", "1"], "--num-depth must be an int >= 2, got 1"),
                        ([*ev, "--interval-scale", "nan"], "--interval-scale must be > 0, got nan"),
                        ([*ev, "--params", "x", "--num-depth", "32"], "--params 'x' matches no parameter of"),
                        ([*ev, "--image-size", "30", "30", "--num-depth", "32"],
                         "--image-size 30 30: smaller than 32, the multiple the images are cropped to"),
                        ([*ev, "--photo-stages", "stage9", "--num-depth", "32"],
                         "--photo-stages stage9: the backbone's cameras have stages stage1, stage2, stage3"),
                        (["fuse", tmp_path, "--min-views", "0"], "--min-views must be an int >= 1, got 0"),
                        (["fuse", tmp_path, "--f-threshold", "-1"], "--f-threshold must be a distance > 0"),
                        (["fuse", tmp_path, "--max-dist", "0"], "--max-dist must be a distance > 0"),
                        (["fuse", tmp_path, "--density", "-1"], "--density must be a distance > 0")):
        assert run(*argv) == 2
        err = capsys.readouterr().err
        assert f"mvstta: error: {words}" in err, err
        assert "samples" not in err and not (tmp_path / "e2" / "samples.jsonl").exists()


def test_a_large_reduction_averages_blocks_first_and_keeps_the_sampling_positions():
    """resize_images by more than AREA_FIRST_ABOVE: the positions of the MVSNet convention (a linear ramp comes out
    as x * W / w), at the memory of a small image."""
    from mvstta.geometry.cameras import resize_images

    H, W = 400, 500
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    out = resize_images(torch.stack([x, y])[None], (40, 50))
    torch.testing.assert_close(out[0, 0, 5:35, 5:45], (torch.arange(50.0) * 10)[5:45].expand(30, 40).double())
    torch.testing.assert_close(out[0, 1, 5:35, 5:45], (torch.arange(40.0) * 10)[5:35, None].expand(30, 40).double())


def test_images_too_large_for_this_machine_are_refused_before_any_work(data, tmp_path, monkeypatch, capsys):  # noqa: F811
    import mvstta.cli._data as common

    monkeypatch.setattr(common, "_physical_memory", lambda: 32 * 40 * 3 * 4 * 2.5 * 3 / 0.5)  # 3 views: half of it
    with pytest.warns(UserWarning, match=r"its 40x32 images take about 0\.0 GiB per sample to read \(3 views\)"):
        assert run("eval", "--data", data / "test", "--checkpoint", "casmvsnet-cpu-baseline", "--out",
                   tmp_path / "w", "--tta-steps", "0", "--views", "3", "--photo-views", "0", "--num-depth", "32",
                   "--no-files") == 0
    monkeypatch.setattr(common, "_physical_memory", lambda: 32 * 40 * 3 * 4 * 2.5 * 3)  # all of it
    assert run("eval", "--data", data / "test", "--checkpoint", "casmvsnet-cpu-baseline", "--out", tmp_path / "r",
               "--tta-steps", "0", "--views", "3", "--photo-views", "0", "--num-depth", "32") == 2
    assert "resize the images on disk first" in capsys.readouterr().err
    assert not (tmp_path / "r" / "samples.jsonl").exists()


def test_loss_only_views_the_scenes_lack_are_lowered_once_unless_given(data, tmp_path, capsys):  # noqa: F811
    """The shipped meta checkpoint stores 3 model views + 2 loss-only views; the scenes list 3 source views."""
    args = ["eval", "--data", data / "test", "--checkpoint", "casmvsnet-cpu-meta", "--num-depth", "32",
            "--max-samples", "1", "--no-files"]
    with pytest.warns(UserWarning, match=r"lists only 3 source views .* uses 1 view\(s\) beyond the model's 3, "
                                         r"not 2 \(from the checkpoint; .*--photo-views sets them\)") as seen:
        assert run(*args, "--out", tmp_path / "low") == 0
    assert sum("lists only" in str(w.message) for w in seen) == 1
    res = json.loads((tmp_path / "low" / "metrics.json").read_text())
    assert res["tta"]["settings"]["photo_views"] == 1 and res["tta"]["sources"]["photo_views"] == "the scenes' views"
    assert res["data"]["photo_views"] == 1 and res["samples"][0]["tta_steps"] >= 1
    capsys.readouterr()
    assert run(*args, "--photo-views", "2", "--out", tmp_path / "given") == 2  # given: kept, and refused
    assert "--views 3 + --photo-views 2 - 1 reference" in capsys.readouterr().err
