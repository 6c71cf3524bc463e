"""The recipe across image sizes, fourth round: twice the steps on images of four times the training height and more
(``steps-6``), against the two lines' default (``bound-192``'s bound, the cascade family's recipe since
docs/records/size_anchor.md), on the third round's fresh validation scenes at 384x512 and 576x768; writes
docs/records/size_steps.md.

    python benchmarks/size_steps.py [--work /tmp/mvstta_sizes] [--cells DIR] [--models supervised meta]
        [--sizes 384x512 576x768] [--scenes 6] [--refs 0 4] [--views 3] [--report test] [--page-only]

Why this candidate: on ``val5`` (docs/records/size_anchor.md) the default costs 1.20-1.28x plain inference at
384x512 and 576x768 for the CasMVSNet family, its three steps about 0.07-0.09x plain each, so three more stay well
under the issue's 2x; and there the guard keeps 2.94-3.00 of the 3 steps per sample (0.27-0.48 rejected), so the
photometric loss still falls where the steps stop. At 192x256 six steps cost about 2.5x plain
(docs/records/size_recipe.md), over the bound, so below 384 rows the candidate is the default itself and is not
judged. The rows run the size rounds' runtime (`recipe.BACKWARD_ONLY`, `size_recipe.AS_MEASURED`), so the default's
cells are the third round's own (cached in CELLS under ``val5_*`` and ``test_*``) and the pair differs only in the
step count; the wrapper's runtime now (the steps' forward passes on oneDNN too) costs 0.93-0.98x that one at these
sizes (docs/records/onednn_cost.md). The real photographs at full size (480x736, 1088x1280) are above 384 rows.

RULE (fixed on 2026-12-24, before any ``steps-6`` cell was measured): ``steps-6`` becomes the CasMVSNet family's
recipe at heights of ``ABOVE`` (384) rows and more where, for each of its models (``supervised``, ``meta``), on
``val5`` at every size of ``--sizes``,

1. it meets the issue's done-when against plain inference on the same samples: the 95 % interval of the paired
   per-scene change of rel below zero, no shifted domain worse in mean, at most ``COST`` (2) times plain inference;
2. the mean of its paired per-scene change of rel against the default is below zero;
3. at the largest size of ``--sizes`` (576x768) that change's 95 % bootstrap interval lies below zero.

If it passes, the family's adapter takes twice the configured steps on images of at least four times the height a
model declares it was trained at (``model.training_size``; 384 rows for the shipped checkpoints), the configured
steps below that and for a model that declares none, and docs/settings.md says so. Otherwise the default stays and
the page says where and why. The test scenes are measured for both rows afterwards and reported whatever they show;
they choose nothing.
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
from run_experiments import fmt  # noqa: E402

SPLIT, ABOVE, TRAINED = "val5", 384, size_recipe.TRAINED
_BOUND = size_anchor.CANDIDATES["bound-192"][0]
#: row -> (the two lines' fields at image height H, title, whether only cascade models have it)
CANDIDATES = {
    "default": (_BOUND, "the two lines (the bound `max_step = 0.006 sqrt(H / 192)`)", False),
    "steps-6": (lambda h: {**_BOUND(h), **({"steps": 6} if h >= 4 * TRAINED else {})},
                "the default with 6 steps from 384 rows (four times the training height)", False),
}


def failures(summaries: dict, comparisons: dict, models: list[str], sizes: list[str]) -> list[str] | None:
    """Why ``steps-6`` fails the RULE for ``models`` (``summaries[(model, row, split, size)]``, ``comparisons
    [(model, size)]`` from `size_bound.against_default`); ``None`` where a cell is missing."""
    failed = []
    largest = max(sizes, key=lambda z: recipe.parse_size(z)[0])
    for m in models:
        for z in sizes:
            cand, ref = summaries.get((m, "steps-6", SPLIT, z)), summaries.get((m, "default", SPLIT, z))
            if cand is None or ref is None or (m, z) not in comparisons:
                return None
            failed += [f"{m} at {z}: {x}" for x in size_recipe.misses(cand, ref, m)]
            change = comparisons[m, z]["change"]
            if change[0] >= 0:
                failed.append(f"{m} at {z}: mean change {change[0]:+.3f} against the default")
            elif z == largest and change[2] >= 0:
                failed.append(f"{m} at {z}: interval of the change against the default {fmt(change, 3)} reaches "
                              "zero")
    return failed


def main() -> None:
    args, results, comparisons, started = size_bound.measure(
        __doc__, [(384, 512), (576, 768)], HERE.parent / "docs" / "records" / "size_steps.md", "steps-6", SPLIT,
        CANDIDATES, ["supervised", "meta"])
    sizes = [recipe.size_name(s) for s in args.sizes]
    summaries = {k: recipe.summary(v) for k, v in results.items() if k[2] == SPLIT}
    cascade = [m for m in args.models if size_recipe.MODELS[m][1] == "CasMVSNet"]
    said = {"CasMVSNet": failures(summaries, comparisons[SPLIT], cascade, sizes)}
    print(f"CasMVSNet: {said['CasMVSNet']}", file=sys.stderr)
    L = size_bound.page_lines(args, results, comparisons, time.perf_counter() - started, "size_steps.py",
                              "The recipe across image sizes: twice the steps from four times the training height",
                              "steps-6", "steps = 6 where H >= 384", SPLIT, "max_step = 0.006 sqrt(H / 192)")
    L += ["## The rule", "", __doc__[__doc__.index("RULE"):].strip(), ""]
    L += size_bound.verdict_lines("steps-6", said)
    recipe.finish_page(args.out, L, args.work)


if __name__ == "__main__":
    main()
