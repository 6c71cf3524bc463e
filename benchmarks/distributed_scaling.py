"""Time per meta-training iteration with 1 and 2 processes (torchrun, gloo on the CPU), same global batch.

    python benchmarks/distributed_scaling.py [--iters 30] [--batch-size 4] > benchmarks/outputs/distributed_scaling.txt

Procedural training scenes (96x128), the CPU CasMVSNet meta-trained from the shipped supervised checkpoint
with the shipped recipe's inner loop (1 step, last regulariser); seconds per iteration from ``log.csv`` (the
first 5 iterations left out as warm-up). On a 2-core machine two processes share the same two cores, so this
measures the overhead of the reduction more than any speed-up.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

from mvstta.models import shipped_checkpoint


def seconds_per_iteration(log: Path, warmup: int = 5) -> float:
    rows = list(csv.DictReader(open(log)))
    t = [float(r["elapsed"]) for r in rows]
    return (t[-1] - t[warmup - 1]) / (len(t) - warmup)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=4, help="the global batch")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="mvstta_scaling_"))
    py = [sys.executable, "-m", "mvstta"]
    subprocess.run([*py, "synth", "--out", work / "train", "--presets", "train", "--scenes", "8", "--views", "6",
                    "--size", "96", "128", "--seed", "1000"], check=True, capture_output=True)
    meta = ["meta-train", "--data", work / "train", "--init", shipped_checkpoint("casmvsnet-cpu-baseline"),
            "--iters", args.iters, "--batch-size", args.batch_size, "--inner-steps", 1, "--alpha", 0.03,
            "--beta", "1e-5", "--views", 3, "--photo-views", 2, "--num-depth", 192,
            "--params", r"^cost_regularization\.2\.", "--save-every", args.iters]
    rows = []
    for procs, threads in ((1, 2), (2, 1)):
        out = work / f"p{procs}"
        launch = py if procs == 1 else [sys.executable, "-m", "torch.distributed.run", "--standalone",
                                        "--nproc-per-node", str(procs), "-m", "mvstta"]
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        subprocess.run([*launch, *map(str, meta), "--out", str(out)], check=True, capture_output=True, env=env)
        rows.append((procs, threads, seconds_per_iteration(out / "log.csv")))
    print(f"# benchmarks/distributed_scaling.py --iters {args.iters} --batch-size {args.batch_size}: "
          f"{datetime.date.today()}, {platform.machine()}, {os.cpu_count()} CPU cores, CPU only (no GPU lent)")
    print("| processes | threads each | s / iteration | relative to 1 process |")
    print("|---|---|---|---|")
    base = rows[0][2]
    for procs, threads, s in rows:
        print(f"| {procs} | {threads} | {s:.3f} | {s / base:.2f} |")
    print(f"(mean over iterations 6-{args.iters}; global batch {args.batch_size} in both)")


if __name__ == "__main__":
    main()
