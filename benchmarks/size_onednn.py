"""The steps' forward passes on oneDNN as the wrapper's default, across image sizes: ``Runtime(onednn_forward=True)``
against the two lines' default (``Runtime()``: only the backward passes on oneDNN), on the fresh validation scenes
of the third size round from 96x128 to 576x768; writes docs/records/size_onednn.md.

    python benchmarks/size_onednn.py [--work /tmp/mvstta_sizes] [--cells DIR] [--models supervised meta mvsnet]
        [--sizes 96x128 192x256 384x512 576x768] [--scenes 6] [--refs 0 4] [--views 3] [--report test]
        [--page-only]

Why this round: on the CPU, PyTorch runs small 3-D convolutions on its unfold path; the steps' forward passes on
oneDNN take the shipped supervised model's two lines from 1.80x to 1.56x plain inference at 96x128 and from 1.72x
to 1.30x at 192x256 (one scene, 9 alternating calls, 2026-12-24; docs/records/conv3d_dispatch.md: 5.03x to 3.41x
on the MVSNet-cpu). Plain inference and the prediction stay PyTorch's; the steps' losses and gradients differ from
PyTorch's at float rounding, which can move a guard decision. An earlier round (2026-12-18,
docs/records/adaptation_domains_onednn_forward.md, the recipe of that day at 96x128 and 192x256) kept it off: it
met that round's accuracy criteria and failed one on cost and gain (89.96 % of full-resolution adaptation's gain at
192x256, where it asked 90 %). This round judges it with the size rounds' done-when, at every size, on the third
round's scenes (``val5``, seeds 8500+), whose default cells it reuses: for the CasMVSNet family the default is
``bound-192`` (benchmarks/size_anchor.py; the same setting as ``max_step_rows="auto"`` for the shipped models), for
the MVSNet family the bound fixed at 0.006. Measured as the first round measures (benchmarks/size_recipe.py's models
and cells, cached in the same CELLS, default benchmarks/outputs/size_recipe_cells).

RULE (fixed on 2026-12-24, before any ``onednn-forward`` cell was measured): the done-when of each cell is the
issue's (benchmarks/size_recipe.py ``misses``): against plain inference on the same samples, the 95 % interval of
the paired per-scene change of rel below zero, no shifted domain worse in mean, and at most ``COST`` (2) times plain
inference for the CasMVSNet family (for the MVSNet family at most ``MVSNET_COST`` (1.1) times the default's own
cost). ``onednn-forward`` becomes the wrapper's default runtime (``Runtime()`` with ``onednn_forward=True``) if, for
every model (``supervised``, ``meta``, ``mvsnet``) at every size of ``--sizes``,

1. where the default meets the done-when, ``onednn-forward`` meets it too; where the default does not,
   ``onednn-forward`` meets it, or its paired per-scene change of rel against the default has a mean below zero;
2. its paired per-scene change of rel against the default is not worse beyond the scene spread: the 95 % interval's
   lower end is at most zero;
3. it costs less than the default: its time / plain below the default's (each a ratio measured side by side with
   plain inference in its own cell; the default's cells come from the third round's run).

The runtime is one setting for every family, so a failure for any model keeps today's default, and the page says
where and why.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import recipe  # noqa: E402
import size_anchor  # noqa: E402
import size_bound  # noqa: E402
import size_recipe  # noqa: E402

from mvstta import Runtime  # noqa: E402

SPLIT, ROW = size_anchor.SPLIT, "onednn-forward"
ONEDNN_FORWARD = Runtime(onednn_forward=True)


def candidates(model: str) -> dict:
    """A model's rows: its family's default (for the CasMVSNet family ``bound-192``, the cells of the third round)
    and the same with the steps' forward passes on oneDNN."""
    default = (size_anchor.CANDIDATES["bound-192"] if size_recipe.MODELS[model][1] == "CasMVSNet"
               else size_anchor.CANDIDATES["default"])
    fields, title, cascade = default
    return {"default": default,
            ROW: (lambda h: {**fields(h), "runtime": ONEDNN_FORWARD}, title + ", the steps' forward passes on oneDNN",
                  cascade)}


def failures(summaries: dict, comparisons: dict, models: list[str], sizes: list[str]) -> list[str] | None:
    """Why ``onednn-forward`` fails the RULE for ``models`` (``summaries[(model, row, split, size)]``,
    ``comparisons[(model, size)]`` from `size_bound.against_default`); ``None`` where a cell is missing."""
    failed = []
    for m in models:
        for z in sizes:
            cand, ref = summaries.get((m, ROW, SPLIT, z)), summaries.get((m, "default", SPLIT, z))
            if cand is None or ref is None or (m, z) not in comparisons:
                return None
            mine, theirs = size_recipe.misses(cand, ref, m), size_recipe.misses(ref, ref, m)
            change, low = comparisons[m, z]["change"][0], comparisons[m, z]["change"][1]
            if not theirs and mine:
                failed.append(f"{m} at {z}: the default meets the done-when, {ROW} not ({'; '.join(mine)})")
            elif theirs and mine and change >= 0:
                failed.append(f"{m} at {z}: neither meets the done-when and {ROW} is not better in mean "
                              f"({change:+.3f})")
            if low > 0:
                failed.append(f"{m} at {z}: worse than the default beyond the spread (interval from {low:+.3f})")
            if comparisons[m, z]["cost"] >= 1:
                failed.append(f"{m} at {z}: {comparisons[m, z]['cost']:.2f}x the default's cost")
    return failed


def main() -> None:
    args, results, comparisons, started = size_bound.measure(
        __doc__, [(96, 128), (192, 256), (384, 512), (576, 768)], HERE.parent / "docs" / "records" / "size_onednn.md",
        ROW, SPLIT, candidates)
    sizes = [recipe.size_name(s) for s in args.sizes]
    summaries = {k: recipe.summary(v) for k, v in results.items() if k[2] == SPLIT}
    failed = failures(summaries, comparisons[SPLIT], args.models, sizes)
    print(f"{ROW}: {failed}", file=sys.stderr)
    L = size_bound.page_lines(args, results, comparisons, time.perf_counter() - started, "size_onednn.py",
                              "The steps' forward passes on oneDNN across image sizes", ROW,
                              "runtime=Runtime(onednn_forward=True)", SPLIT,
                              default="CasMVSNet family: `max_step = 0.006 sqrt(H / 192)`, the third round's "
                                      "`bound-192`; MVSNet family: none")
    L += ["## The rule", "", __doc__[__doc__.index("RULE"):].strip(), ""]
    L += [("Not measured for every model and size; not judged." if failed is None
           else f"`{ROW}` passes for every model at every size: the wrapper's default runtime runs the steps' forward "
                "passes on oneDNN." if not failed
           else f"`{ROW}` fails: " + "; ".join(failed) + ". The default runtime stays."), ""]
    recipe.finish_page(args.out, L, args.work)


if __name__ == "__main__":
    main()
