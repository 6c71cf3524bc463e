"""Does a training run reproduce? Reruns the first iterations of a finished ``mvstta train`` run with this
checkout and with another revision, and compares their logged losses with the run's own, bit for bit.

    python benchmarks/train_reproducibility.py --run /tmp/mvstta_sweep/runs/mvs_baseline --base 76e9916 \
        [--steps 200] > benchmarks/outputs/train_reproducibility.txt

The command is rebuilt from the run's ``config.json`` (same data, options and seed; the full ``--iters``, since
the learning-rate schedule depends on it); each rerun is stopped once its ``log.csv`` has ``--steps`` rows.
Equal losses here and different models elsewhere mean the difference is the machine, not the code or the seed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from same_numbers import revision_tree  # noqa: E402

#: config.json key -> ``mvstta train`` option (the options a supervised run records)
OPTIONS = {"backbone": "--backbone", "data": "--data", "iters": "--iters", "batch_size": "--batch-size",
           "lr": "--lr", "loss": "--loss", "views": "--views", "num_depth": "--num-depth",
           "interval_scale": "--interval-scale", "seed": "--seed"}


def losses(log: Path, steps: int) -> list[str]:
    """The first ``steps`` logged losses, as written (so that equal means bit for bit)."""
    rows = log.read_text().splitlines()[1:steps + 1]
    return [r.split(",")[1] for r in rows]


def rerun(config: dict, src: Path, out: Path, steps: int) -> list[str]:
    """Run the recorded command with ``src`` on the path until its log has ``steps`` rows."""
    args = [sys.executable, "-m", "mvstta.cli", config["command"], "--out", str(out), "--save-every", "1000000"]
    for key, opt in OPTIONS.items():
        if config.get(key) is not None:
            args += [opt, str(config[key])]
    env = {**os.environ, "PYTHONPATH": str(src)}
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = out / "log.csv"
    try:
        while proc.poll() is None and not (log.is_file() and len(log.read_text().splitlines()) > steps):
            time.sleep(0.5)
    finally:
        proc.terminate()
        proc.wait()
    return losses(log, steps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True, help="a finished mvstta train run (config.json, log.csv)")
    ap.add_argument("--base", required=True, help="another revision to rerun it with")
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    config = json.loads((args.run / "config.json").read_text())
    if config.get("command") != "train":
        raise SystemExit(f"{args.run / 'config.json'}: command {config.get('command')!r}, expected 'train'")
    reference = losses(args.run / "log.csv", args.steps)
    print(f"run {args.run}: {len(reference)} logged losses compared; {os.cpu_count()} CPU cores")
    with tempfile.TemporaryDirectory() as tmp:
        with revision_tree(args.base, Path(tmp) / "base") as tree:
            for name, src in (("this checkout", ROOT / "src"), (f"revision {args.base}", tree / "src")):
                got = rerun(config, src, Path(tmp) / name.replace(" ", "_"), args.steps)
                same = sum(a == b for a, b in zip(got, reference))
                first = next((i + 1 for i, (a, b) in enumerate(zip(got, reference)) if a != b), None)
                print(f"{name}: {same} of {len(reference)} losses equal to the run's"
                      + (f"; first difference at iteration {first}" if first else ""))

if __name__ == "__main__":
    main()
