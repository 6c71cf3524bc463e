"""The recipe across image sizes, third round: the step bound scaled with the image height from twice the training
height (``bound-192``: ``max_step = 0.006 sqrt(H / 192)``, the default itself at 192x256), against the two lines'
default, on fresh validation scenes from 96x128 to 576x768; writes docs/records/size_anchor.md.

    python benchmarks/size_anchor.py [--work /tmp/mvstta_sizes] [--cells DIR] [--models supervised meta mvsnet]
        [--sizes 96x128 192x256 384x512 576x768] [--scenes 6] [--refs 0 4] [--views 3] [--report test]
        [--page-only]

Why this candidate: in the second round (docs/records/size_bound.md, ``val4``) the bound growing from the training
height (``max_step = 0.006 sqrt(H / 96)``) lowered the mean rel against the default at every size for every model,
most at 384x512 and 576x768, and failed where it was already larger than the default at 192x256 (a domain worse
in mean than the default for each model there); on the first round's scenes and the test scenes the default fails
the done-when only at 96x128, the training size, where ``noisy`` gets worse (docs/records/size_recipe.md), that is
where the default's steps are too long for the noisiest images. One bound anchored at 192 rows is smaller than the
default at 96x128, the default at 192x256 and larger above (0.0085 at 384, 0.0104 at 576). Measured as the first
round measures (benchmarks/size_recipe.py's models and cells, cached in the same CELLS, default
benchmarks/outputs/size_recipe_cells) on scenes no benchmark has rendered (``val5``, seeds 8500+).

RULE (fixed on 2026-12-24, before any ``val5`` cell was measured): the done-when of each cell is the issue's, against
plain inference on the same samples: the 95 % interval of the paired per-scene change of rel below zero, no shifted
domain worse in mean, and at most ``COST`` (2) times plain inference for the CasMVSNet family (for the MVSNet family
at most ``MVSNET_COST`` (1.1) times the default's own cost at that size, as in the first round). ``bound-192``
becomes the recipe of a family where, for each of its models (``supervised`` and ``meta``; ``mvsnet``),

1. at every size of ``--sizes`` where the default meets the done-when, ``bound-192`` meets it too;
2. at every size where the default does not, ``bound-192`` meets it, or its paired per-scene change of rel against
   the default has a mean below zero;
3. at every height of ``ABOVE`` (384) rows and more, its paired per-scene change of rel against the default has a
   mean below zero.

At 192x256 the two are the same setting (the same cells), which the rule does not judge. If it passes, the
family's adapter scales the bound with the image height ``H``: ``max_step = 0.006 sqrt(H / 192)`` for the
checkpoints trained at 96 rows, and docs/settings.md says so. Otherwise the default stays and the page says where
and why.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import recipe  # noqa: E402
import size_bound  # noqa: E402
import size_recipe  # noqa: E402

SPLIT, ABOVE, ANCHOR = "val5", 384, 192
COST, MVSNET_COST = size_recipe.COST, size_recipe.MVSNET_COST  # the rule's bounds, applied by size_recipe.misses
#: row -> (the two lines' fields at image height H, title, whether only cascade models have it)
CANDIDATES = {
    "default": size_recipe.CANDIDATES["default"],
    "bound-192": (lambda h: {"max_step": 0.006 * (h / ANCHOR) ** 0.5} if h != ANCHOR else {},
                  "the step bound scaled from twice the training height (`max_step = 0.006 sqrt(H / 192)`)", False),
}
ROWS = list(CANDIDATES)


def failures(summaries: dict, comparisons: dict, models: list[str], sizes: list[str]) -> list[str] | None:
    """Why ``bound-192`` fails the RULE for ``models`` (``summaries[(model, row, split, size)]``, ``comparisons
    [(model, size)]`` from `size_bound.against_default`); ``None`` where a cell is missing."""
    failed = []
    for m in models:
        for z in sizes:
            if recipe.parse_size(z)[0] == ANCHOR:  # the same setting as the default
                continue
            cand, ref = summaries.get((m, "bound-192", SPLIT, z)), summaries.get((m, "default", SPLIT, z))
            if cand is None or ref is None or (m, z) not in comparisons:
                return None
            mine, theirs = size_recipe.misses(cand, ref, m), size_recipe.misses(ref, ref, m)
            mean = comparisons[m, z]["change"][0]
            if not theirs and mine:
                failed.append(f"{m} at {z}: the default meets the done-when, bound-192 not ({'; '.join(mine)})")
            elif theirs and mine and mean >= 0:
                failed.append(f"{m} at {z}: neither meets the done-when and bound-192 is not better in mean "
                              f"({mean:+.3f})")
            if recipe.parse_size(z)[0] >= ABOVE and mean >= 0:
                failed.append(f"{m} at {z}: mean change {mean:+.3f} against the default")
    return failed


def verdict(results: dict, comparisons: dict, models: list[str], sizes: list[str]) -> dict[str, list[str] | None]:
    """The RULE per family: ``{family: failures}`` (empty: ``bound-192`` passes; ``None``: not measured in full)."""
    summaries = {k: recipe.summary(v) for k, v in results.items()}
    families = dict.fromkeys(size_recipe.MODELS[m][1] for m in models)
    return {f: failures(summaries, comparisons, [m for m in models if size_recipe.MODELS[m][1] == f], sizes)
            for f in families}


def main() -> None:
    args, results, comparisons, started = size_bound.measure(
        __doc__, [(96, 128), (192, 256), (384, 512), (576, 768)], HERE.parent / "docs" / "records" / "size_anchor.md",
        "bound-192", SPLIT, CANDIDATES)
    sizes = [recipe.size_name(s) for s in args.sizes]
    said = verdict({k: v for k, v in results.items() if k[2] == SPLIT}, comparisons[SPLIT], args.models, sizes)
    for family, failed in said.items():
        print(f"{family}: {failed}", file=sys.stderr)
    L = size_bound.page_lines(args, results, comparisons, time.perf_counter() - started, "size_anchor.py",
                              "The recipe across image sizes: the step bound scaled from twice the training height",
                              "bound-192", "max_step = 0.006 sqrt(H / 192)", SPLIT)
    L += ["## The rule", "", __doc__[__doc__.index("RULE"):].strip(), ""]
    L += size_bound.verdict_lines("bound-192", said)
    recipe.finish_page(args.out, L, args.work)


if __name__ == "__main__":
    main()
