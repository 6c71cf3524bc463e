"""The commands under torchrun: 2 CPU processes (gloo) give what one process gives with the same global batch."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from mvstta.models.registry import read_checkpoint

from .test_cli import TRAIN, data, run  # noqa: F401  (data: a fixture)


def torchrun(*argv, timeout=240, env=None):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "mvstta",
           *map(str, argv)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


@pytest.fixture(scope="module")
def setup(data):  # noqa: F811  (test_cli's tiny procedural train and test scenes)
    assert run("train", "--data", data / "train", "--out", data / "base", "--iters", "1", *TRAIN) == 0
    return data


META = ["--iters", "4", "--batch-size", "2", "--views", "3", "--photo-views", "1", "--num-depth", "32",
        "--alpha", "0.01", "--beta", "1e-3", "--save-every", "2"]


def test_two_process_meta_training_equals_one_process_and_writes_one_checkpoint(setup):
    """With --task-shift too: each sample's change depends on its place in the global batch, not on the rank."""
    one, two = setup / "meta1", setup / "meta2"
    assert run("meta-train", "--data", setup / "train", "--init", setup / "base" / "model.pt", "--out", one,
               *META, "--task-shift", "1") == 0
    res = torchrun("meta-train", "--data", setup / "train", "--init", setup / "base" / "model.pt", "--out", two,
                   *META, "--task-shift", "1")
    assert res.returncode == 0, res.stderr
    assert "global batch 2 = 1 per process x 2" in res.stdout
    assert sorted(p.name for p in two.iterdir()) == ["config.json", "last.pt", "log.csv", "model.pt"]
    a, b = read_checkpoint(one / "model.pt")["model"], read_checkpoint(two / "model.pt")["model"]
    for k in a:  # the same sums of per-sample meta-gradients, added in another order
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-7)
    assert (one / "log.csv").read_text().splitlines()[0] == (two / "log.csv").read_text().splitlines()[0]
    primary = [[float(r.split(",")[1]) for r in (d / "log.csv").read_text().splitlines()[1:]] for d in (one, two)]
    assert primary[0] == pytest.approx(primary[1], rel=1e-5)  # the global batch's loss, summed over ranks


def test_two_process_eval_merges_into_the_single_process_result(setup):
    ckpt = setup / "base" / "model.pt"
    # no guard: its decision on a loss change at floating-point noise level can flip with the thread schedule
    args = ["--data", setup / "test", "--checkpoint", ckpt, "--num-depth", "32", "--views", "3", "--photo-views",
            "1", "--tta-steps", "1", "--tta-lr", "0.01", "--no-guard"]
    assert run("eval", *args, "--out", setup / "ev1") == 0
    res = torchrun("eval", *args, "--out", setup / "ev2")
    assert res.returncode == 0, res.stderr
    a, b = (json.loads((setup / d / "metrics.json").read_text()) for d in ("ev1", "ev2"))
    assert [(s["scene"], s["ref_view"]) for s in a["samples"]] == [(s["scene"], s["ref_view"]) for s in b["samples"]]
    for x, y in zip(a["samples"], b["samples"]):
        assert x["rel"] == pytest.approx(y["rel"], rel=1e-6) and x["tta_loss_last"] == pytest.approx(
            y["tta_loss_last"], rel=1e-6)
    assert a["summary"]["rel"] == pytest.approx(b["summary"]["rel"], rel=1e-6) and len(b["samples"]) == 4
    assert len(list((setup / "ev2").glob("*/depth_est/*.pfm"))) == 4  # every rank wrote its depth maps


def test_two_process_per_scene_eval_equals_one_process(setup):
    """--scene-samples deals whole scenes to the ranks: each scene's adaptation is the single process's."""
    args = ["--data", setup / "train", "--checkpoint", setup / "base" / "model.pt", "--num-depth", "32", "--views",
            "3", "--photo-views", "1", "--tta-steps", "2", "--tta-lr", "0.01", "--scene-samples", "2", "--no-files",
            "--no-guard"]  # as above
    assert run("eval", *args, "--out", setup / "sc1") == 0
    res = torchrun("eval", *args, "--out", setup / "sc2")
    assert res.returncode == 0, res.stderr
    a, b = (json.loads((setup / d / "metrics.json").read_text())["samples"] for d in ("sc1", "sc2"))
    assert [(s["scene"], s["ref_view"], s["tta_adapted"]) for s in a] == [
        (s["scene"], s["ref_view"], s["tta_adapted"]) for s in b]
    assert [s["rel"] for s in a] == pytest.approx([s["rel"] for s in b], rel=1e-6) and len(a) == 8


def test_a_killed_rank_ends_the_run_and_a_restart_resumes(setup):
    out = setup / "killed"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "mvstta",
           "meta-train", "--data", str(setup / "train"), "--init", str(setup / "base" / "model.pt"), "--out", str(out),
           "--iters", "400", "--batch-size", "2", "--views", "3",
           "--photo-views", "1", "--num-depth", "32", "--alpha", "0.01", "--beta", "1e-3", "--save-every", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1", "MVSTTA_DIST_TIMEOUT": "20"})
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "last.pt").exists():
        time.sleep(0.1)
    assert (out / "last.pt").exists(), "no checkpoint before the deadline"
    pattern = f"-m mvstta meta-train .*--out {out}"
    workers = subprocess.run(["pgrep", "-f", "--", pattern], capture_output=True, text=True).stdout.split()
    workers = [int(p) for p in workers if int(p) != proc.pid]
    assert workers, "no worker process found"
    os.kill(max(workers), signal.SIGKILL)  # one rank dies
    try:
        _, err = proc.communicate(timeout=90)  # the others must not hang
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the run hung after one rank was killed")
    assert proc.returncode == 1, err  # torchrun's status for a failed worker
    assert "SIGKILL" in err  # torchrun names the signal that ended the killed rank
    done = read_checkpoint(out / "last.pt")["iteration"]
    # the restart may use another number of processes: --batch-size is the global batch
    assert run("meta-train", "--data", setup / "train", "--init", setup / "base" / "model.pt", "--out", out,
               "--iters", str(done + 2), "--batch-size", "2", "--views", "3", "--photo-views", "1",
               "--num-depth", "32", "--alpha", "0.01", "--beta", "1e-3", "--save-every", "2") == 0
    assert read_checkpoint(out / "model.pt")["step"] == done + 2
    steps = [int(r.split(",")[0]) for r in (out / "log.csv").read_text().splitlines()[1:]]
    assert steps == list(range(1, done + 3))


def test_two_process_supervised_training_runs_with_ddp_and_writes_once(setup):
    out = setup / "ddp"
    res = torchrun("train", "--data", setup / "train", "--out", out, "--iters", "3", "--save-every", "2", *TRAIN)
    assert res.returncode == 0, res.stderr
    assert "global batch 2 = 1 per process x 2" in res.stdout
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "last.pt", "log.csv", "model.pt"]
    assert [int(r.split(",")[0]) for r in (out / "log.csv").read_text().splitlines()[1:]] == [1, 2, 3]
    three = torchrun("train", "--data", setup / "train", "--out", setup / "ddp3", "--iters", "1", *TRAIN[:2],
                     "--batch-size", "3", *TRAIN[4:])
    assert three.returncode != 0 and "must be divisible by the 2 processes" in three.stderr


def test_a_write_that_fails_on_one_rank_stops_every_rank_with_its_message_and_keeps_the_round(setup):
    """Rank 1 cannot write its first depth map (a full disk): rank 0 says so, naming the rank and the file, rank
    0's sample of that round is recorded, and --resume finishes the run."""
    from ._faults import run_faulty

    out = setup / "full"
    args = ["eval", "--data", setup / "test", "--checkpoint", setup / "base" / "model.pt", "--num-depth", "32",
            "--views", "3", "--photo-views", "0", "--out", out]
    res = run_faulty("full", ".00000001.pfm", 10, *args, processes=2, timeout=240)
    assert res.returncode == 1, res.stderr  # torchrun's status when a worker exits with an error
    said = [line for line in res.stderr.splitlines() if line.startswith("mvstta: error:")]
    assert len(said) == 1, res.stderr  # once, by rank 0
    for part in ("rank 1: OSError:", "cannot write", "00000001.pfm", "No space left"):
        assert part in said[0], said[0]
    assert "--resume continues" in said[0] and "Connection closed" not in res.stderr
    rows = [json.loads(r) for r in (out / "samples.jsonl").read_text().splitlines()[1:]]
    assert [r["ref_view"] for r in rows] == [0]  # rank 0's sample of the failed round
    assert not list(out.glob("*/depth_est/*1.pfm*"))  # no partial file
    assert run(*args, "--resume") == 0
    assert json.loads((out / "metrics.json").read_text())["summary"]["samples"] == 4


def test_a_sample_that_cannot_be_read_on_one_rank_stops_training_on_every_rank_in_one_line(setup, tmp_path):
    """Rank 1's first sample has a corrupt ground-truth depth map: rank 0 says so once, naming the rank, the
    iteration and the file, instead of waiting in the gradients' all-reduce for a rank that is gone."""
    import shutil

    from mvstta.cli import build_parser
    from mvstta.cli._data import dataset
    from mvstta.cli._training import step_indices

    copy = tmp_path / "train"
    shutil.copytree(setup / "train", copy)
    args = build_parser().parse_args(["train", "--data", str(copy), "--out", str(tmp_path / "run"), "--iters", "2",
                                      *TRAIN])
    ds = dataset(args, "tiny", need_gt=None, extra_views=0)
    first = step_indices(len(ds), 0, 2, args.seed)  # rank 0 takes the global batch's first sample, rank 1 the 2nd
    scene, ref = ds.samples[first[1]][:2]
    assert ds.samples[first[0]][:2] != (scene, ref)
    bad = copy / scene / "depths" / f"{ref:08d}.pfm"
    bad.write_bytes(b"PF\n")
    res = torchrun("train", "--data", copy, "--out", tmp_path / "run", "--iters", "2", *TRAIN)
    assert res.returncode != 0
    said = [line for line in res.stderr.splitlines() if line.startswith("mvstta: error:")]
    assert len(said) == 1, res.stderr
    assert said[0].startswith("mvstta: error: stopped at iteration 1: rank 1: ") and str(bad) in said[0], said[0]
    assert "rank 0" not in said[0] and "Connection closed" not in res.stderr and "interrupted" not in res.stderr
    assert not (tmp_path / "run" / "model.pt").exists()


def test_a_process_that_lost_its_peer_says_so_in_one_line_without_gloos_words(monkeypatch, capsys):
    """gloo's error in a rank whose peer stopped first names the cause, not the socket."""
    import torch.distributed as dist

    from mvstta.cli import synth

    def lost(args):
        raise dist.DistBackendError("[../third_party/gloo/gloo/transport/tcp/pair.cc:534] Connection closed by peer "
                                    "[127.0.0.1]:29500")

    monkeypatch.setattr(synth, "run_synth", lost)
    assert run("synth", "--out", "unused") == 2
    err = capsys.readouterr().err
    assert err.count("mvstta: error:") == 1 and "another process of this torchrun run stopped first" in err
    assert "gloo" not in err and "Connection closed" not in err


def test_two_process_synth_writes_each_scene_once_and_what_one_process_writes(tmp_path):
    synth = ["synth", "--presets", "train", "noisy", "--scenes", "2", "--views", "3", "--size", "24", "32",
             "--seed", "40"]
    assert run(*synth, "--out", tmp_path / "one") == 0
    res = torchrun(*synth, "--out", tmp_path / "two")
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("wrote 4 scenes to") == 1, res.stdout

    def files(root):
        return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    one, two = files(tmp_path / "one"), files(tmp_path / "two")
    assert sorted(one) == sorted(two) and len({p.parts[0] for p in two}) == 4  # no .partial folder left
    assert all(one[k] == two[k] for k in one)
    again = torchrun(*synth, "--out", tmp_path / "two")
    assert again.returncode != 0 and again.stderr.count("4 scene folder(s) already exist") == 1, again.stderr
    assert files(tmp_path / "two") == two


def test_two_process_tune_scores_what_one_process_scores_and_writes_once(setup, tmp_path):
    """Each candidate's pass is split over the ranks as eval's; rank 0 scores them: the same rel, change and
    interval for every candidate (the costs are timings, which differ), one table, one stored recipe."""
    assert run("synth", "--out", tmp_path / "val", "--presets", "lighting", "--scenes", "3", "--views", "4",
               "--size", "32", "40", "--seed", "30") == 0
    args = ["tune", "--data", tmp_path / "val", "--checkpoint", setup / "base" / "model.pt", "--num-depth", "32",
            "--views", "3"]
    assert run(*args, "--out", tmp_path / "one") == 0
    res = torchrun(*args, "--out", tmp_path / "two")
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("| candidate |") == 1 and res.stderr.count("tune: [1/") == 1, res.stdout + res.stderr

    def scored(folder):
        rows = json.loads((tmp_path / folder / "tune.json").read_text())["rows"]
        return [r["name"] for r in rows], [[r["rel"], r["delta"], *r["interval"]] for r in rows]

    (names_one, one), (names_two, two) = scored("one"), scored("two")
    assert names_two == names_one
    torch.testing.assert_close(torch.tensor(two), torch.tensor(one), rtol=1e-6, atol=1e-7)
    assert (tmp_path / "two" / "model.pt").is_file() and not list((tmp_path / "two").glob("*.partial*"))


@pytest.mark.parametrize("command", [["colmap", "--photos", "."], ["demo"]])
def test_the_one_process_commands_refuse_torchrun_in_one_line(tmp_path, command):
    res = torchrun(*command, "--out", tmp_path / "out")
    assert res.returncode != 0 and res.stderr.count(f"mvstta {command[0]} runs in one process") == 1, res.stderr
    assert not (tmp_path / "out").exists()


def test_fuse_under_torchrun_fuses_once(setup, tmp_path):
    out = tmp_path / "ev"
    assert run("eval", "--data", setup / "test", "--checkpoint", setup / "base" / "model.pt", "--out", out,
               "--num-depth", "32", "--views", "3", "--photo-views", "0", "--tta-steps", "0", "--no-pictures") == 0
    res = torchrun("fuse", out, "--min-views", "1", "--min-confidence", "0")
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("fusion: standard") == 1 and (out / "fusion.json").is_file()
