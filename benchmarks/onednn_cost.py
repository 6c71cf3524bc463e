"""The steps' forward passes on oneDNN, their cost measured side by side with the default's: plain inference, the
two lines (the default of that day, ``Runtime(onednn_forward=False)``: `recipe.BACKWARD_ONLY`) and the two lines
with ``Runtime(onednn_forward=True)`` on the same samples, one after the other in one process, the order rotating
over the six permutations from sample to sample; writes docs/records/onednn_cost.md and caches its cells in
benchmarks/outputs/onednn_cost_cells.

    python benchmarks/onednn_cost.py [--work /work/sizes5] [--cells DIR] [--models supervised meta mvsnet]
        [--sizes 96x128 192x256 384x512 576x768] [--scenes 3] [--refs 0] [--views 3] [--page-only]

Why this round: the size round of benchmarks/size_onednn.py (docs/records/size_onednn.md) found
``onednn-forward``'s accuracy the default's within the spread at every size for the three models (its rules 1 and
2, fixed before its cells), and failed it on its rule 3, cost, at 1.01x and 1.02x the default's; but there the two
settings' ratios to plain inference came from different runs (the default's from the third size round's), whose
plain seconds per sample differed by up to 2x on the same samples (0.096 and 0.051 s for the meta model at 96x128),
so it could not resolve a difference of a few per cent. Here both run on each sample, side by side. The samples:
``--scenes`` scenes of each shifted domain of the third size round's validation scenes (``val5``, seeds 8500+, as
``benchmarks/size_onednn.py`` renders them under WORK), reference views ``--refs``, at each size; each wrapper's
first call (the recipe's resolution) on the first sample, untimed. Each model is its family's default (the two
lines with nothing else); the MVSNet-cpu is ``benchmarks/checkpoints/mvsnet-cpu-supervised.pt``.

RULE (fixed on 2026-12-24, before any cell of this round was measured): ``onednn-forward`` becomes the wrapper's
default runtime (``Runtime()`` with ``onednn_forward=True``; meta-training's runtime unchanged) if

1. its accuracy passed rules 1 and 2 of benchmarks/size_onednn.py on ``val5`` (measured before this rule was
   written: it did, at every size for every model), and
2. for every model at every size of ``--sizes`` it is not dearer than the default beyond the spread: the 95 %
   bootstrap interval (over the samples) of the geometric mean of the paired per-sample ratio of seconds
   (``onednn-forward`` / default) has its lower end below 1, and
3. for every model it is cheaper over the sizes: the geometric mean of that ratio over all its samples of all
   sizes is below 1 with its 95 % interval's upper end below 1.

The runtime is one setting for every family, so a failure for any model keeps today's default. The public code
(``benchmarks/public_speed.py --variants``) is measured and reported afterwards; it chooses nothing.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import recipe  # noqa: E402
import size_recipe  # noqa: E402
from adaptation_page import SHIFTED  # noqa: E402
from run_experiments import bootstrap  # noqa: E402

from mvstta import PhotometricConsistencyLoss, Runtime, TTAWrapper  # noqa: E402
from mvstta.metrics import depth_metrics  # noqa: E402
from mvstta.models import get_backbone, load_checkpoint, predict  # noqa: E402

SPLIT = "val5"
RUNS = ("plain", "default", "onednn-forward")
ORDERS = list(itertools.permutations(RUNS))


def log_interval(ratios: list[float], n: int = 10000, seed: int = 0) -> tuple[float, float, float]:
    """The geometric mean of ``ratios`` and the 95 % bootstrap interval of it (resampling the ratios)."""
    mean, low, high = bootstrap([math.log(r) for r in ratios], n, seed)
    return math.exp(mean), math.exp(low), math.exp(high)


def measure_cell(ckpt: str, root: Path, views: int, scenes: int, refs: list[int]) -> dict:
    """Plain inference, the default and ``onednn-forward`` on each sample, in the rotating order."""
    model, ck = load_checkpoint(ckpt)
    backbone = ck["backbone"]
    loss = PhotometricConsistencyLoss()
    # the default when measured: its runtime, and 3 steps at every size (before the steps doubled from 384 rows)
    wrappers = {"default": TTAWrapper(model, loss, runtime=recipe.BACKWARD_ONLY, steps_rows=None),
                "onednn-forward": TTAWrapper(model, loss, runtime=Runtime(onednn_forward=True), steps_rows=None)}
    batches = []
    for domain in SHIFTED:
        found = recipe.samples(root, domain, get_backbone(backbone).layout, views, 0, refs)
        first = sorted({b[0]["scene"][0] for b in found})[:scenes]  # the domain's first scenes
        batches += [b for b in found if b[0]["scene"][0] in first]

    def run(name: str, b: dict) -> dict:
        if name == "plain":
            return predict(model, backbone, b, b["imgs"].shape[1])
        return wrappers[name](b["imgs"], b["proj_matrices"], b["depth_values"])

    for name in RUNS[1:]:
        run(name, batches[0][0])  # the recipe's resolution and a warm-up, untimed
    rows = []
    for i, (batch, gt, mask) in enumerate(batches):
        row = {"scene": batch["scene"][0], "ref_view": int(batch["ref_view"][0]), "order": list(ORDERS[i % 6])}
        for name in ORDERS[i % 6]:
            t0 = time.perf_counter()
            out = run(name, batch)
            row[name] = {"seconds": time.perf_counter() - t0,
                         "rel": float(depth_metrics(out["depth"].detach(), gt, mask)["rel"][0])}
            if name != "plain":
                row[name]["steps"] = int(out["tta"]["steps"])
        rows.append(row)
    return {"checkpoint": ckpt, "backbone": backbone, "views": views, "samples": rows,
            "runtimes": {k: w.runtime.to_dict() for k, w in wrappers.items()}}


def cell(args, model: str, size: tuple[int, int]) -> dict | None:
    path = args.cells / f"{model}_{recipe.size_name(size)}.json"
    if path.is_file():
        recipe.make_data(args.work, size, SPLIT, 6, render=False)  # its scenes' command, for the page
        return json.loads(path.read_text())
    if args.page_only:
        return None
    root = recipe.make_data(args.work, size, SPLIT, 6)
    res = measure_cell(size_recipe.MODELS[model][0], root, args.views, args.scenes, args.refs)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".tmp").write_text(json.dumps(res))
    path.with_suffix(".tmp").replace(path)
    return res


def ratios(c: dict) -> list[float]:
    return [s["onednn-forward"]["seconds"] / s["default"]["seconds"] for s in c["samples"]]


def to_plain(c: dict, name: str) -> float:
    """Time / plain: sums of seconds over the cell's samples."""
    return sum(s[name]["seconds"] for s in c["samples"]) / sum(s["plain"]["seconds"] for s in c["samples"])


def failures(cells: dict, models: list[str], sizes: list[str]) -> list[str] | None:
    """Why ``onednn-forward`` fails rules 2 and 3 (``cells[(model, size)]``); ``None`` where a cell is missing."""
    if any((m, z) not in cells for m in models for z in sizes):
        return None
    failed = []
    for m in models:
        for z in sizes:
            g, low, high = log_interval(ratios(cells[m, z]))
            if low >= 1:
                failed.append(f"{m} at {z}: dearer than the default beyond the spread ({g:.3f}x [{low:.3f}, "
                              f"{high:.3f}])")
        g, low, high = log_interval([r for z in sizes for r in ratios(cells[m, z])])
        if g >= 1 or high >= 1:
            failed.append(f"{m} over the sizes: not cheaper than the default ({g:.3f}x [{low:.3f}, {high:.3f}])")
    return failed


def page(args, cells: dict, seconds: float) -> list[str]:
    sizes = [recipe.size_name(s) for s in args.sizes]
    timed = sum(s[n]["seconds"] for c in cells.values() for s in c["samples"] for n in RUNS) / 60
    L = ["# The steps' forward passes on oneDNN: their cost side by side with the default's", "",
         recipe.generated("onednn_cost.py", {}, seconds, minutes=False)
         + f" ({timed:.0f} min of timed calls; {seconds / 60:.0f} min in this run, cached cells are reused). "
         f"{args.scenes} scenes of each shifted domain of `{SPLIT}` (seeds 8500+), reference views "
         f"{', '.join(map(str, args.refs))}, {args.views} views; on each sample plain inference, the two lines "
         "(the default) and the two lines with `Runtime(onednn_forward=True)`, one after the other, the order "
         "rotating over the six permutations. The default was `Runtime(onednn_backward=True, onednn_forward=False)` "
         "when these cells were measured (benchmarks/recipe.py's `BACKWARD_ONLY`); `Runtime()` is now "
         "`onednn-forward`.", "",
         "| model | size | samples | plain s (median) | default: time / plain | onednn-forward: time / plain | "
         "onednn-forward / default, per sample (geometric mean, 95 % interval) | mean rel: default / "
         "onednn-forward | steps per sample: default / onednn-forward |", "|---|---|---|---|---|---|---|---|---|"]
    for m in args.models:
        for z in sizes:
            c = cells.get((m, z))
            if c is None:
                L.append(f"| {m} | {z} | not measured | | | | | | |")
                continue
            s = c["samples"]
            g, low, high = log_interval(ratios(c))
            mean = {n: statistics.fmean(x[n]["rel"] for x in s) for n in RUNS[1:]}
            steps = {n: statistics.fmean(x[n]["steps"] for x in s) for n in RUNS[1:]}
            L.append(f"| {m} | {z} | {len(s)} | {statistics.median(x['plain']['seconds'] for x in s):.3f} | "
                     f"{to_plain(c, 'default'):.2f} | {to_plain(c, 'onednn-forward'):.2f} | {g:.3f} [{low:.3f}, "
                     f"{high:.3f}] | {mean['default']:.3f} / {mean['onednn-forward']:.3f} | "
                     f"{steps['default']:.2f} / {steps['onednn-forward']:.2f} |")
    L += ["", "## The rule", "", __doc__[__doc__.index("RULE"):].strip(), ""]
    failed = failures(cells, args.models, sizes)
    if failed is not None:
        for m in args.models:
            g, low, high = log_interval([r for z in sizes for r in ratios(cells[m, z])])
            L.append(f"* {m}, every size: onednn-forward / default {g:.3f}x [{low:.3f}, {high:.3f}].")
        L.append("")
    L += [("Not measured for every model and size; not judged." if failed is None
           else "`onednn-forward` passes: the wrapper's default runtime runs the steps' forward passes on oneDNN."
           if not failed else "`onednn-forward` fails: " + "; ".join(failed) + ". The default runtime stays."), ""]
    return L


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/work/sizes5"))
    ap.add_argument("--cells", type=Path, default=HERE / "outputs" / "onednn_cost_cells")
    ap.add_argument("--models", nargs="+", default=list(size_recipe.MODELS), choices=list(size_recipe.MODELS))
    ap.add_argument("--sizes", nargs="+", type=recipe.parse_size,
                    default=[(96, 128), (192, 256), (384, 512), (576, 768)])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--refs", type=int, nargs="+", default=[0])
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--page-only", action="store_true")
    ap.add_argument("--out", type=Path, default=HERE.parent / "docs" / "records" / "onednn_cost.md")
    args = ap.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    torch.set_num_threads(2)
    started = time.perf_counter()
    cells = {}
    for z in args.sizes:
        for m in args.models:
            c = cell(args, m, z)
            if c is not None:
                cells[m, recipe.size_name(z)] = c
                print(f"{m} {recipe.size_name(z)}: {log_interval(ratios(c))}", file=sys.stderr, flush=True)
    recipe.finish_page(args.out, page(args, cells, time.perf_counter() - started), args.work)


if __name__ == "__main__":
    main()
