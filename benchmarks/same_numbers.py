"""Does a change move any number? Runs the same commands with this checkout and with another revision.

    python benchmarks/same_numbers.py --base REV [--work /tmp/mvstta_same]

Checks out ``REV`` into a temporary git worktree, then runs with each source tree (``PYTHONPATH``): the demo;
``mvstta eval`` of the shipped checkpoints on two procedural ``lighting`` scenes without adaptation, with
2 steps of the validated setting, with continual all-parameter adaptation, and with 3 unguarded steps;
4 iterations of ``mvstta train`` and 3 of ``mvstta meta-train`` of the tiny backbone. Prints every metric,
photometric loss and weight comparison and exits 1 if any differs (timings aside). For restructuring changes,
where nothing may move.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

COMMANDS = [
    "demo --out {o}/demo",
    "synth --out {o}/data --presets lighting --scenes 2 --views 5 --size 96 128 --seed 900",
    "eval --data {o}/data --checkpoint casmvsnet-cpu-meta --out {o}/ev0 --no-files --max-samples 4",
    "eval --data {o}/data --checkpoint casmvsnet-cpu-meta --out {o}/ev2 --no-files --max-samples 4 --tta-steps 2 "
    "--tta-lr 0.03 --photo-views 2 --params ^cost_regularization\\.2\\.",
    "eval --data {o}/data --checkpoint casmvsnet-cpu-baseline --out {o}/evall --no-files --max-samples 3 "
    "--tta-steps 2 --tta-lr 0.01 --continual",
    "eval --data {o}/data --checkpoint casmvsnet-cpu-meta --out {o}/evplain --no-files --max-samples 3 --tta-steps 3 "
    "--no-guard",
    "synth --out {o}/tr --presets train --scenes 2 --views 5 --size 32 40 --seed 1",
    "train --data {o}/tr --out {o}/run --backbone tiny --iters 4 --save-every 2 --num-depth 32",
    "meta-train --data {o}/tr --init {o}/run/model.pt --out {o}/meta --iters 3 --save-every 2 --num-depth 32 "
    "--alpha 0.01 --photo-views 1",
]


def run_all(src: Path, out: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(src)}
    out.mkdir(parents=True)
    for cmd in COMMANDS:
        args = [sys.executable, "-m", "mvstta.cli", *cmd.format(o=out).split()]
        res = subprocess.run(args, env=env, cwd=out, capture_output=True, text=True)
        if res.returncode != 0:
            raise SystemExit(f"{src}: mvstta {cmd} failed:\n{res.stderr[-2000:]}")


def compare(a: Path, b: Path) -> list[tuple[str, object, object]]:
    rows = []
    for name in ("ev0", "ev2", "evall", "evplain"):
        A, B = (json.loads((d / name / "metrics.json").read_text()) for d in (a, b))
        for k in ("rel", "tau_1.03", "tau_1.10"):
            rows.append((f"{name} {k}", A["summary"][k], B["summary"][k]))
        for i, (s, t) in enumerate(zip(A["samples"], B["samples"])):
            if "tta_loss_last" in s:
                rows.append((f"{name} sample {i} photometric loss", s["tta_loss_last"], t.get("tta_loss_last")))
    A, B = (json.loads((d / "demo" / "demo.json").read_text())["rows"] for d in (a, b))
    for k in A:
        rows.append((f"demo {k} rel", A[k]["rel"], B[k]["rel"]))
    for f in ("run/model.pt", "meta/model.pt"):
        x, y = (torch.load(d / f, weights_only=True)["model"] for d in (a, b))
        rows.append((f"{f} weights equal", True, list(x) == list(y) and all(torch.equal(x[k], y[k]) for k in x)))
    return rows


def same(x, y) -> bool:
    """Equal, with NaN equal to NaN (the loss of a sample that did not adapt)."""
    return x == y or (isinstance(x, float) and isinstance(y, float) and x != x and y != y)


@contextlib.contextmanager
def revision_tree(rev: str, tree: Path):
    """``rev`` checked out at ``tree`` (a detached git worktree of this repository), removed afterwards."""
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(tree), rev], check=True,
                   capture_output=True)
    try:
        yield tree
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the revision to compare with (e.g. a commit before the change)")
    ap.add_argument("--work", type=Path, default=None, help="folder for the runs (default: a temporary one)")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="mvstta_same_"))
    with revision_tree(args.base, work / "base_tree") as tree:
        run_all(tree / "src", work / "base")
        run_all(ROOT / "src", work / "this")
    rows = compare(work / "base", work / "this")
    differ = [r for r in rows if not same(r[1], r[2])]
    for name, x, y in rows:
        print(f"{'SAME ' if same(x, y) else 'DIFF '} {name}: {x} | {y}")
    print(f"\n{len(rows) - len(differ)} of {len(rows)} equal (base {args.base} | this checkout); runs in {work}")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
