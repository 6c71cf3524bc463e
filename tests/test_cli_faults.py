"""Nothing lost on kill, no mixed results (docs/reliability.md, second round): each case with the fault injected
(tests/_faults.py)."""

# ruff: noqa: F811  (data and ckpt: the fixtures of the modules they come from)

import signal

import pytest
import torch

from mvstta.models.registry import read_checkpoint

from ._faults import run_faulty
from .test_cli import TRAIN, data, run  # noqa: F401
from .test_cli_records import _eval, _summary, ckpt  # noqa: F401


def _steps(out):
    return [int(r.split(",")[0]) for r in (out / "log.csv").read_text().splitlines()[1:]]


def test_a_kill_between_the_checkpoint_and_the_log_loses_no_log_row(data, tmp_path):
    args = ["train", "--data", data / "train", "--iters", "8", "--save-every", "2", *TRAIN]
    straight = tmp_path / "straight"
    assert run(*args, "--out", straight) == 0
    out = tmp_path / "killed"
    # killed with last.pt of iteration 2 written but before its log.csv; then killed again with iteration 4's
    first = run_faulty("kill", "log.csv", 1, *args, "--out", out)
    assert first.returncode == -signal.SIGKILL and read_checkpoint(out / "last.pt")["step"] == 2
    assert not (out / "log.csv").exists()
    second = run_faulty("kill", "log.csv", 1, *args, "--out", out)
    assert second.returncode == -signal.SIGKILL and read_checkpoint(out / "last.pt")["step"] == 4
    assert run(*args, "--out", out) == 0
    assert _steps(out) == list(range(1, 9))
    a, b = read_checkpoint(straight / "model.pt")["model"], read_checkpoint(out / "model.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (out / "log.csv").read_text().splitlines()[1:] != [] and [r.split(",")[1] for r in (
        out / "log.csv").read_text().splitlines()[1:]] == [r.split(",")[1] for r in (
            straight / "log.csv").read_text().splitlines()[1:]]  # the same losses


def test_a_resume_without_the_earlier_log_says_which_steps_it_lacks(data, tmp_path):
    args = ["train", "--data", data / "train", "--iters", "4", "--save-every", "2", *TRAIN]
    out = tmp_path / "r"
    assert run_faulty("kill", "last.pt", 2, *args, "--out", out).returncode == -signal.SIGKILL
    state = read_checkpoint(out / "last.pt")
    del state["log"]  # a checkpoint written before the log was stored in it, and its log.csv lost
    torch.save(state, out / "last.pt")
    (out / "log.csv").unlink()
    with pytest.warns(UserWarning, match=r"lacks steps 1\.\.2 \(2 of 2\)"):
        assert run(*args, "--out", out) == 0
    assert _steps(out) == [3, 4]


def test_train_resumed_with_more_iterations_follows_the_schedule_of_the_new_count_or_is_refused(data, tmp_path,
                                                                                                 capsys):
    fresh = tmp_path / "fresh"
    assert run("train", "--data", data / "train", "--out", fresh, "--iters", "10", *TRAIN) == 0
    early = tmp_path / "early"  # 2 of 5 done: no milestone passed (3 and 4 for 5; 6 and 8 for 10)
    assert run("train", "--data", data / "train", "--out", early, "--iters", "5", "--save-every", "2", *TRAIN) == 0
    state = read_checkpoint(early / "last.pt")
    assert state["step"] == 5
    assert run("train", "--data", data / "train", "--out", early, "--iters", "10", *TRAIN) == 2
    assert "milestones [3, 4]" in capsys.readouterr().err  # 5 done: the decays of --iters 5 happened
    partial = tmp_path / "partial"
    assert run_faulty("kill", "last.pt", 2, "train", "--data", data / "train", "--out", partial, "--iters", "5",
                      "--save-every", "2", *TRAIN).returncode == -signal.SIGKILL  # last.pt at 2 of 5
    assert run("train", "--data", data / "train", "--out", partial, "--iters", "10", *TRAIN) == 0
    assert "halve at iterations [6, 8]" in capsys.readouterr().out
    a, b = read_checkpoint(fresh / "model.pt")["model"], read_checkpoint(partial / "model.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)  # the run a fresh --iters 10 makes


# ------------------------------------------------------------------------------------------------- eval

def test_resume_refuses_a_replaced_checkpoint_and_names_the_setting_but_takes_the_same_folder_by_another_path(
        data, ckpt, tmp_path, monkeypatch, capsys):
    import shutil

    mine = tmp_path / "ck.pt"
    shutil.copy(ckpt, mine)
    out = tmp_path / "e"
    assert _eval(data, mine, out, "--max-samples", "2") == 0
    monkeypatch.chdir(data)
    assert run("eval", "--data", "./test", "--checkpoint", mine, "--out", out, "--num-depth", "32", "--views", "3",
               "--photo-views", "0", "--resume") == 0  # ./test and .../test: one folder
    assert _summary(out)["summary"]["samples"] == 4
    other = tmp_path / "other"
    assert run("train", "--data", data / "train", "--out", other, "--iters", "1", "--seed", "5", *TRAIN) == 0
    shutil.copy(other / "model.pt", mine)  # another model under the same name
    capsys.readouterr()
    assert _eval(data, mine, out, "--resume") == 2
    err = capsys.readouterr().err
    assert "other settings: weights_sha256:" in err and "data" not in err.split("other settings:")[1]


def test_a_bad_first_sample_is_recorded_retried_on_resume_and_excluded_samples_are_never_read(
        data, ckpt, tmp_path, capsys):
    copy = tmp_path / "d"
    import shutil

    shutil.copytree(data / "test", copy)
    image = copy / "lighting_00020" / "depths" / "00000000.pfm"  # read by sample 0 alone (its ground truth)
    good = image.read_bytes()
    image.write_bytes(good[:40])  # truncated
    args = ["eval", "--data", copy, "--checkpoint", ckpt, "--num-depth", "32", "--views", "3", "--photo-views", "0"]
    assert run(*args, "--out", tmp_path / "refs", "--refs", "1", "2", "3") == 0  # sample 0 is not read
    out = tmp_path / "e"
    assert run(*args, "--out", out) == 1
    assert "--resume tries them again" in capsys.readouterr().err
    res = _summary(out)
    assert res["summary"]["samples"] == 3 and len(res["errors"]) == 1 and "00000000" in res["errors"][0]["error"]
    image.write_bytes(good)  # repaired
    assert run(*args, "--out", out, "--resume") == 0
    assert _summary(out)["summary"]["samples"] == 4 and _summary(out)["errors"] == []


@pytest.mark.parametrize("bad", ['{"header": {}}', "[1, 2]", '{"scene": "s"}', "3"])
def test_a_malformed_record_is_named_with_its_line(data, ckpt, tmp_path, capsys, bad):
    out = tmp_path / "e"
    assert _eval(data, ckpt, out, "--max-samples", "2") == 0
    record = out / "samples.jsonl"
    lines = record.read_text().splitlines()
    record.write_text("\n".join([*lines[:2], bad, *lines[2:]]) + "\n")
    assert _eval(data, ckpt, out, "--resume") == 2
    assert f"{record}, line 3: not a sample's record" in capsys.readouterr().err


def test_a_folder_another_run_is_writing_is_refused_and_a_stale_lock_taken_over(data, ckpt, tmp_path,
                                                                                capsys):
    import socket
    import subprocess
    import sys

    out = tmp_path / "e"
    out.mkdir()
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / ".mvstta.lock").write_text(f"{other.pid} {socket.gethostname()}")
        assert _eval(data, ckpt, out) == 2
        assert f"being written by another mvstta run (pid {other.pid})" in capsys.readouterr().err
        assert run("train", "--data", data / "train", "--out", out, "--iters", "1", *TRAIN) == 2
    finally:
        other.kill()
        other.wait()
    assert _eval(data, ckpt, out) == 0  # its owner is gone: stale, taken over
    assert not (out / ".mvstta.lock").exists()  # released at the end


def test_a_full_disk_at_the_record_names_it_and_leaves_neither_a_blocking_record_nor_an_empty_lock(
        data, ckpt, tmp_path, monkeypatch):  # noqa: F811
    import errno

    from mvstta.cli import _records

    out = tmp_path / "e"
    args = ["eval", "--data", data / "test", "--checkpoint", ckpt, "--out", out, "--num-depth", "32", "--views",
            "3", "--photo-views", "0"]
    res = run_faulty("full", "samples.jsonl", 0, *args)  # not even the header fits
    assert res.returncode == 2 and "cannot write" in res.stderr and "samples.jsonl" in res.stderr
    assert "No space left" in res.stderr
    assert run(*args, "--resume") == 0 and _summary(out)["summary"]["samples"] == 4  # the empty record blocks nothing

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_records.os, "write", full)
    with pytest.raises(OSError, match=r"cannot write .*\.mvstta\.lock: No space left"):
        _records.OutputLock(tmp_path).__enter__()
    assert not (tmp_path / _records.OutputLock.NAME).exists()


def test_two_runs_taking_over_one_stale_lock_cannot_both_hold_it(tmp_path, monkeypatch):
    """Both see the lock file as stale (its owner gone) at once: the kernel's lock lets only one of them hold it."""
    from mvstta.cli._errors import CLIError
    from mvstta.cli._records import OutputLock

    (tmp_path / OutputLock.NAME).write_text("999999999 nohost")  # a stale lock file
    monkeypatch.setattr(OutputLock, "_owner", lambda self: None)  # every reading says stale, as in the race
    first = OutputLock(tmp_path).__enter__()
    try:
        with pytest.raises(CLIError, match="being written by another mvstta run"):
            OutputLock(tmp_path).__enter__()
    finally:
        first.__exit__(None, None, None)
    with OutputLock(tmp_path):  # released: taken again
        pass
    assert not (tmp_path / OutputLock.NAME).exists()


def test_a_full_disk_names_the_file_leaves_no_partial_file_and_resume_finishes(data, ckpt, tmp_path):
    out = tmp_path / "e"
    args = ["eval", "--data", data / "test", "--checkpoint", ckpt, "--out", out, "--num-depth", "32", "--views",
            "3", "--photo-views", "0"]
    res = run_faulty("full", ".00000002.pfm", 10, *args)
    assert res.returncode == 2
    assert "cannot write" in res.stderr and "00000002.pfm" in res.stderr and "No space left" in res.stderr
    depth = out / "lighting_00020" / "depth_est"
    assert sorted(p.name for p in depth.iterdir()) == ["00000000.pfm", "00000001.pfm"]  # no partial, no temporary
    assert run(*args, "--resume") == 0 and _summary(out)["summary"]["samples"] == 4
