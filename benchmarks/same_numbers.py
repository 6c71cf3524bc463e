"""Does a change move any number? Runs the same commands with this checkout and with another revision.

    python benchmarks/same_numbers.py --base REV [--work /tmp/mvstta_same]

Checks out ``REV`` into a temporary git worktree, then runs with each source tree (``PYTHONPATH``): the demo;
``mvstta eval`` of the shipped checkpoints on two procedural ``lighting`` scenes with the meta checkpoint's
setting, with 2 steps of another, with continual all-parameter adaptation, with 3 unguarded steps, with the two
lines' defaults on the supervised checkpoint (its plan made at the first call) and on the supervised MVSNet-cpu of
``benchmarks/checkpoints`` (the reference MVSNet's split); 4 iterations of ``mvstta train`` and 3 of
``mvstta meta-train`` of the tiny backbone; and the two lines on the stand-ins with the five public repositories'
module structure (``tests/_public_structure.py``, the steps' shortcuts), twice each, with the defaults and with
steps large enough to move them. Prints every metric, photometric loss, depth and weight comparison and exits 1
if any differs (timings aside). For restructuring changes, where nothing may move.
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
    "eval --data {o}/data --checkpoint casmvsnet-cpu-baseline --out {o}/evauto --no-files --max-samples 3",
    "eval --data {o}/data --checkpoint " + str(ROOT / "benchmarks" / "checkpoints" / "mvsnet-cpu-supervised.pt")
    + " --out {o}/evmvsnet --no-files --max-samples 3",
    "synth --out {o}/tr --presets train --scenes 2 --views 5 --size 32 40 --seed 1",
    "train --data {o}/tr --out {o}/run --backbone tiny --iters 4 --save-every 2 --num-depth 32",
    "meta-train --data {o}/tr --init {o}/run/model.pt --out {o}/meta --iters 3 --save-every 2 --num-depth 32 "
    "--alpha 0.01 --photo-views 1",
]


EVALS = ("ev0", "ev2", "evall", "evplain", "evauto", "evmvsnet")


def run_all(src: Path, out: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(src)}
    out.mkdir(parents=True)
    for cmd in COMMANDS:
        args = [sys.executable, "-m", "mvstta.cli", *cmd.format(o=out).split()]
        res = subprocess.run(args, env=env, cwd=out, capture_output=True, text=True)
        if res.returncode != 0:
            raise SystemExit(f"{src}: mvstta {cmd} failed:\n{res.stderr[-2000:]}")
    # the stand-ins come from this checkout's tests (the same module structure for both trees)
    res = subprocess.run([sys.executable, __file__, "--stand-ins", str(out / "stand_ins.pt")],
                         env={**env, "PYTHONPATH": f"{src}{os.pathsep}{ROOT}"}, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"{src}: the stand-ins failed:\n{res.stderr[-2000:]}")


def stand_ins(path: Path) -> None:
    """The two lines on each public repository's stand-in, twice (the first call makes the plan and finds the
    shortcuts, the second uses them), with the defaults and with larger steps; depths and reports to ``path``."""
    import warnings

    from tests import _public_structure as ps

    import mvstta as m
    from mvstta.data.synthetic import textured_plane_scene

    torch.set_num_threads(1)
    expectation = lambda inner: lambda: m.ExpectationDepth(inner())  # noqa: E731
    families = {"casmvsnet": (ps.CascadeStructure, m.CascadeAdapter, (64, 80), "cascade"),
                "transmvsnet": (ps.TransStructure, expectation(m.CascadeAdapter), (64, 80), "cascade"),
                "geomvsnet": (ps.GeoStructure, expectation(m.GeoMVSNetAdapter), (64, 64), "cascade"),
                "mvsformerpp": (ps.FormerStructure, m.MVSFormerPPAdapter, (64, 64), "cascade"),
                "mvsnet": (ps.MVSNetStructure, m.ProjectionAdapter, (64, 80), "projection")}
    found = {}
    for name, (cls, adapter, (h, w), layout) in families.items():
        for setting, fields in (("defaults", {}), ("larger steps", {"steps": 3, "lr": 0.05, "max_step": 0.02})):
            torch.manual_seed(0)
            model = cls().eval()
            s = textured_plane_scene(views=4, height=h, width=w, seed=1, layout=layout)
            tta = m.TTAWrapper(model, m.PhotometricConsistencyLoss(), adapter=adapter(), **fields)
            for call in (1, 2):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    out = tta(s["imgs"], s["proj_matrices"], s["depth_values"])
                found[f"{name} {setting} call {call}"] = {
                    "depth": out["depth"], "loss": out["tta"]["loss"], "steps": out["tta"]["steps"]}
    torch.save(found, path)


def compare(a: Path, b: Path) -> list[tuple[str, object, object]]:
    rows = []
    for name in EVALS:
        A, B = (json.loads((d / name / "metrics.json").read_text()) for d in (a, b))
        for k in ("rel", "tau_1.03", "tau_1.10"):
            rows.append((f"{name} {k}", A["summary"][k], B["summary"][k]))
        for i, (s, t) in enumerate(zip(A["samples"], B["samples"])):
            if "tta_loss_last" in s:
                rows.append((f"{name} sample {i} photometric loss", s["tta_loss_last"], t.get("tta_loss_last")))
    A, B = (json.loads((d / "demo" / "demo.json").read_text())["rows"] for d in (a, b))
    for k in A:
        rows.append((f"demo {k} rel", A[k]["rel"], B[k]["rel"]))
    X, Y = (torch.load(d / "stand_ins.pt", weights_only=True) for d in (a, b))
    for k in X:
        rows.append((f"stand-in {k} losses", X[k]["loss"], Y[k]["loss"]))
        rows.append((f"stand-in {k} steps", X[k]["steps"], Y[k]["steps"]))
        rows.append((f"stand-in {k} depth equal", True, bool(torch.equal(X[k]["depth"], Y[k]["depth"]))))
    for f in ("run/model.pt", "meta/model.pt"):
        x, y = (torch.load(d / f, weights_only=True)["model"] for d in (a, b))
        rows.append((f"{f} weights equal", True, list(x) == list(y) and all(torch.equal(x[k], y[k]) for k in x)))
    return rows


def same(x, y) -> bool:
    """Equal, with NaN equal to NaN (the loss of a sample that did not adapt), lists element by element."""
    if isinstance(x, list) and isinstance(y, list):
        return len(x) == len(y) and all(map(same, x, y))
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
    ap.add_argument("--base", help="the revision to compare with (e.g. a commit before the change)")
    ap.add_argument("--work", type=Path, default=None, help="folder for the runs (default: a temporary one)")
    ap.add_argument("--stand-ins", type=Path, help=argparse.SUPPRESS)  # the child that runs the stand-ins
    args = ap.parse_args()
    if args.stand_ins:
        stand_ins(args.stand_ins)
        return 0
    if not args.base:
        ap.error("--base is required")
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
