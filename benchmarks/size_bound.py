"""The recipe across image sizes, second round: the step bound growing with the image size (``bound-up``) against the
two lines' default, paired on fresh validation scenes at the sizes above the models' training size; writes
docs/records/size_bound.md.

    python benchmarks/size_bound.py [--work /tmp/mvstta_sizes] [--cells DIR] [--models supervised meta mvsnet]
        [--sizes 192x256 384x512 576x768] [--scenes 6] [--refs 0 4] [--views 3] [--page-only]

Why this round: on the first round's validation scenes (``val3``, docs/records/size_recipe.md) no candidate passed
that round's rule, which asked 96x128 too, where every size-aware row is the default itself; there ``bound-up``
(``max_step = 0.006 sqrt(H / 96)``) had the lowest adapted / plain rel of every row at 384x512 and 576x768 for each
model, at the default's cost. Those scenes chose the candidate, so they cannot judge it: this round measures it on
scenes no benchmark has rendered (``val4``, seeds 8000+), measured as the first round measures (benchmarks/
size_recipe.py's models, rows and cells, cached in the same CELLS, default benchmarks/outputs/size_recipe_cells).

RULE (fixed on 2026-12-24, before any ``val4`` cell was measured): ``bound-up`` becomes the recipe of a family
where, for each of its models (the CasMVSNet family: ``supervised`` and ``meta``; the MVSNet family: ``mvsnet``),
comparing ``bound-up`` with the default on the same samples (adapted rel against adapted rel),

1. at every size of ``--sizes`` the mean of the paired per-scene change of rel is below zero, and at heights of
   ``CLEAR`` (384) rows and more its 95 % bootstrap interval lies below zero;
2. at every size no shifted domain is worse in mean than under the default;
3. at every size it costs at most ``COST`` (1.1) times the default's cost (each cell's time / plain, sums of
   seconds, plain inference and the wrapper side by side).

If it passes, the family's adapter scales the bound with the image height ``H`` against the height ``H_train`` the
checkpoint was trained at: ``max_step = 0.006 sqrt(H / H_train)`` where ``H > H_train`` and ``H_train`` is known,
else 0.006, and docs/settings.md says so. Otherwise the default stays and the page says where and why.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import recipe  # noqa: E402
import size_recipe  # noqa: E402
from adaptation_page import SHIFTED, paired  # noqa: E402
from run_experiments import fmt  # noqa: E402
from speed_page import flat, time_ratio  # noqa: E402

ROWS, SPLIT, COST, CLEAR = ["default", "bound-up"], "val4", 1.1, 384


def against_default(cells: dict, default: dict) -> dict:
    """``bound-up``'s cells against the default's on the same samples: the paired per-scene change of adapted rel
    with its 95 % interval, each shifted domain's, and the cost ratio (each cell's time / plain)."""
    rows = {d: cells[d]["samples"] for d in SHIFTED}
    ref = {d: default[d]["samples"] for d in SHIFTED}
    a, b = flat(rows, "adapted"), flat(ref, "adapted")
    return {"change": paired(a, b), "domains": {d: paired(a, b, [d]) for d in SHIFTED},
            "cost": time_ratio(rows, "adapted") / time_ratio(ref, "adapted")}


def failures(comparisons: dict, models: list[str], sizes: list[str]) -> list[str] | None:
    """Why ``bound-up`` fails the RULE for ``models`` (``comparisons[(model, size)]`` from `against_default`);
    ``None`` where a comparison is missing."""
    failed = []
    for m in models:
        for z in sizes:
            c = comparisons.get((m, z))
            if c is None:
                return None
            mean, _, hi = c["change"]
            if mean >= 0:
                failed.append(f"{m} at {z}: mean change {mean:+.3f} against the default")
            elif recipe.parse_size(z)[0] >= CLEAR and hi >= 0:
                failed.append(f"{m} at {z}: interval of the change {fmt(c['change'], 3)} reaches zero")
            worse = [f"{d} {c['domains'][d][0]:+.3f}" for d in SHIFTED if c["domains"][d][0] > 0]
            if worse:
                failed.append(f"{m} at {z}: {', '.join(worse)} worse in mean than the default")
            if c["cost"] > COST:
                failed.append(f"{m} at {z}: {c['cost']:.2f}x the default's cost (at most {COST}x)")
    return failed


def verdict(comparisons: dict, models: list[str], sizes: list[str]) -> dict[str, list[str] | None]:
    """The RULE per family: ``{family: failures}`` (empty: ``bound-up`` passes; ``None``: not measured in full)."""
    families = dict.fromkeys(size_recipe.MODELS[m][1] for m in models)
    return {f: failures(comparisons, [m for m in models if size_recipe.MODELS[m][1] == f], sizes) for f in families}


def comparison_table(comparisons: dict, models: list[str], sizes: list[str], row: str = "bound-up") -> list[str]:
    lines = [f"| model | size | Δ rel, {row} − default | " + " | ".join(f"Δ {d}" for d in SHIFTED)
             + " | cost / the default's |", "|---" * (4 + len(SHIFTED)) + "|"]
    for m in models:
        for z in sizes:
            c = comparisons.get((m, z))
            if c is not None:
                dom = [fmt(v, 3) if v[0] <= 0 else f"**{fmt(v, 3)}**" for v in (c["domains"][d] for d in SHIFTED)]
                lines.append(f"| {m} | {z.replace('x', '×')} | {fmt(c['change'], 3)} | " + " | ".join(dom)
                             + f" | {c['cost']:.2f} |")
    return lines


def page_lines(args, results: dict, comparisons: dict, seconds: float, script: str, title: str, row: str,
               formula: str, split: str, default: str = "none") -> list[str]:
    """A size round's page up to its rule: ``row`` (its fields ``formula``) against the default (its fields
    ``default``) on ``split``, sample by sample, then each model against plain inference; then the same on each
    split of ``args.report`` (``comparisons[split]``), reported."""
    L = [f"# {title}", "",
         recipe.generated(script, results, seconds)
         + " Each model in `TTAWrapper(model, PhotometricConsistencyLoss(), **fields)` with the default's fields "
         f"({default}) and `{row}`'s (`{formula}`), against plain inference, "
         f"{recipe.measured_as(args)}, on {recipe.SPLITS[split][1].lower()}. The models were trained at 96×128.", "",
         *_split_lines(args, results, comparisons[split], row, split, "##")]
    for other in args.report:
        L += [f"## {recipe.SPLITS[other][1]}: reported, they choose nothing", "",
              *_split_lines(args, results, comparisons.get(other, {}), row, other, "###")]
    return L


def _split_lines(args, results: dict, comparisons: dict, row: str, split: str, level: str) -> list[str]:
    sizes = [recipe.size_name(s) for s in args.sizes]
    summaries = {k: recipe.summary(v) for k, v in results.items() if k[2] == split}
    L = [f"{level} {row} against the default, sample by sample", "",
         f"Paired per-scene change of mean rel (negative: `{row}` better), its 95 % bootstrap interval over the "
         f"scenes, each domain's (bold: worse in mean), and `{row}`'s time / plain over the default's.", "",
         *comparison_table(comparisons, args.models, sizes, row), ""]
    for model in args.models:
        mine = {(r, sp, z): s for (m, r, sp, z), s in summaries.items() if m == model}
        if mine:
            L += [f"{level} {model} ({size_recipe.MODELS[model][0]}) against plain inference", "",
                  *recipe.table(split, mine, ["default", row], sizes), "",
                  *[f"* {v}" for v in recipe.verdicts(mine)], ""]
    return L


def verdict_lines(row: str, said: dict[str, list[str] | None]) -> list[str]:
    """The page's verdict per family (``said``: ``{family: failures}``, ``None`` where not measured in full)."""
    return [line for family, failed in said.items() for line in (
        f"{family} family: " + ("not measured for every model and size; not judged." if failed is None
                                else f"`{row}` passes." if not failed
                                else f"`{row}` fails: " + "; ".join(failed) + ". The default stays."), "")]


def measure(doc: str, sizes: list[tuple[int, int]], out: Path, row: str, split: str,
            candidates: dict | Callable[[str], dict] = size_recipe.CANDIDATES, models: list[str] | None = None
            ) -> tuple[argparse.Namespace, dict, dict, float]:
    """A size round's command line and cells: ``(args, results, comparisons, started)``, the comparisons of
    ``row`` with the default (`against_default`) per split, then ``(model, size)``, measured in full: ``split``
    (the rule's) and those of ``--report``. ``candidates``: the rows, or the rows of each model (a function of its
    name); ``models``: those ``--models`` defaults to (every model of the size rounds)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_sizes"))
    ap.add_argument("--cells", type=Path, default=HERE / "outputs" / "size_recipe_cells",
                    help="where the measured cells are cached (committed, so the page is made again from them)")
    ap.add_argument("--models", nargs="+", default=models or list(size_recipe.MODELS),
                    choices=list(size_recipe.MODELS))
    ap.add_argument("--report", nargs="*", default=[], choices=["test"],
                    help="splits measured and reported after the rule's (they choose nothing)")
    recipe.add_cell_options(ap, sizes, [0, 4], out, splits=False)
    args = ap.parse_args()
    args.splits, args.rows = [split, *args.report], ["default", row]
    warnings.simplefilter("ignore", UserWarning)  # the guard's rejection warning, counted in the tables instead
    torch.set_num_threads(2)
    started = time.perf_counter()
    todo = [(m, r, sp, sz) for sp in args.splits for sz in args.sizes for m in args.models for r in args.rows]
    results = {}
    for m in args.models:
        results.update(size_recipe.collect(args, [t for t in todo if t[0] == m],
                                           candidates(m) if callable(candidates) else candidates))
    names = [recipe.size_name(s) for s in args.sizes]
    comparisons = {sp: {(m, z): against_default(results[m, row, sp, z], results[m, "default", sp, z])
                        for m in args.models for z in names
                        if (m, row, sp, z) in results and (m, "default", sp, z) in results} for sp in args.splits}
    return args, results, comparisons, started


def write_page(args, results: dict, comparisons: dict, seconds: float) -> None:
    sizes = [recipe.size_name(s) for s in args.sizes]
    L = page_lines(args, results, comparisons, seconds, "size_bound.py",
                   "The recipe across image sizes: the growing step bound on fresh scenes", "bound-up",
                   "max_step = 0.006 sqrt(H / 96)", SPLIT)
    L += ["## The rule", "", __doc__[__doc__.index("RULE"):].strip(), ""]
    L += verdict_lines("bound-up", verdict(comparisons[SPLIT], args.models, sizes))
    recipe.finish_page(args.out, L, args.work)


def main() -> None:
    args, results, comparisons, started = measure(__doc__, [(192, 256), (384, 512), (576, 768)],
                                                  HERE.parent / "docs" / "records" / "size_bound.md", "bound-up",
                                                  SPLIT)
    for family, failed in verdict(comparisons[SPLIT], args.models,
                                  [recipe.size_name(s) for s in args.sizes]).items():
        print(f"{family}: {failed}", file=sys.stderr)
    write_page(args, results, comparisons, time.perf_counter() - started)


if __name__ == "__main__":
    main()
