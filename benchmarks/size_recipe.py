"""The two lines' recipe across image sizes: candidates whose fields follow the image size, against the two lines'
default, for the shipped CasMVSNet-cpu checkpoints and the committed supervised MVSNet-cpu, from 96x128 (the size
they were trained at) to 576x768; writes docs/records/size_recipe.md.

    python benchmarks/size_recipe.py [--work /tmp/mvstta_sizes] [--cells DIR] [--models supervised meta mvsnet]
        [--rows ...] [--splits val3 test] [--sizes 96x128 192x256 384x512 576x768] [--scenes 6] [--refs 0 4]
        [--views 3] [--page-only]

Every cell (model, row, split, size, domain) is measured as benchmarks/recipe.py measures it (its ``cell``: plain
inference and the wrapper side by side, the order swapped from sample to sample). Cells are cached in CELLS
(default benchmarks/outputs/size_recipe_cells, committed) under the model's weights and the setting at that size, so a
killed run resumes, a later session goes on from the committed cells, and ``--page-only`` makes the page again from
them; rows whose fields are the same at a size share their cells (at 96x128 the size-aware rows are the default).
WORK holds the rendered scenes only. At 576x768 a cell takes minutes on 2 cores.
The page reports each size's plain rel too: a model trained at 96x128 may itself be poor at another size, which is
the model's gap, not the recipe's.

MODELS: ``supervised`` (``casmvsnet-cpu-baseline``) and ``meta`` (``casmvsnet-cpu-meta``), both in the two lines, and
``mvsnet`` (benchmarks/checkpoints/mvsnet-cpu-supervised.pt). CANDIDATES: each row's fields at image height ``H``
(fixed with the rule; ``TRAINED`` = 96, the models' training height):

* ``default``: the two lines;
* ``train-size``: the steps at the training size, ``adapt_scale = min(1, 96 / H)``, the prediction at full size;
* ``bound-down`` / ``bound-up``: the step bound scaled with size, ``max_step = 0.006 * sqrt(96 / H)`` /
  ``0.006 * sqrt(H / 96)``;
* ``steps-6``: 6 steps;
* ``two-stages`` (cascade models only): stage 1's and stage 2's regularisers adapting on both stages' loss;
* ``armijo``: the guard's sufficient-decrease condition, ``Guard(sufficient_decrease=0.5, backtracks=6)`` (a step
  must lower the loss by half of what its gradient predicts; docs/records/adaptation.md found it safer per domain,
  ``noisy`` included, on an earlier recipe). Added on 2026-12-24 after the first rows' 96x128 and 192x256 cells
  had shown ``noisy`` worse in mean for the default at 96x128 and before any ``armijo`` cell was measured; the rule
  below is unchanged.

RULE (fixed on 2026-12-24, before any cell of this page was measured): on the fresh validation scenes (``val3``),
a candidate passes for a family where, for each of the family's models (the CasMVSNet family: ``supervised`` and
``meta``; the MVSNet family: ``mvsnet``) at every size of ``--sizes``,

1. the 95 % interval of the paired per-scene change of mean rel lies below zero;
2. no shifted domain is worse in mean;
3. the CasMVSNet family costs at most ``COST`` (2.0) times plain inference (time / plain, sums of seconds); the
   MVSNet family, whose default costs about 5.5x (docs/records/mvsnet_recipe.md), at most ``MVSNET_COST`` (1.1)
   times the default's own cost at that size.

Among a family's passing candidates, the one with the lowest mean of adapted / plain rel over its models and the
sizes; where none passes, the default stays and the page says at which sizes and why each fails. The test scenes
are measured afterwards for the chosen candidates and the default, and reported whatever they show; they choose
nothing.

WHICH CELLS (2026-12-24, after the first 96x128 and 192x256 cells): ``steps-6``, ``two-stages`` and ``armijo`` are
measured at 96x128 and 192x256 only: each cost more than the rule allows at both sizes for every model (2.3x to
3.3x plain for the CasMVSNet family, 1.8x to 1.9x the default's cost for MVSNet), and the rule asks every size, so
cells at larger sizes cannot change their verdict. At 576x768 the rows run one at a time, the default first, then
``bound-up``, ``train-size``, ``bound-down``, as far as the time allows; a row without cells at a size is not
judged.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch

from mvstta import Guard

ROOT = Path(__file__).resolve().parents[1]
HERE = ROOT / "benchmarks"
sys.path.insert(0, str(HERE))
import recipe  # noqa: E402
from adaptation_page import SHIFTED  # noqa: E402

COST, MVSNET_COST, TRAINED = 2.0, 1.1, 96
#: model -> (checkpoint, family)
MODELS = {"supervised": ("casmvsnet-cpu-baseline", "CasMVSNet"), "meta": ("casmvsnet-cpu-meta", "CasMVSNet"),
          "mvsnet": (str(HERE / "checkpoints" / "mvsnet-cpu-supervised.pt"), "MVSNet")}
#: row -> (the two lines' fields at image height H, title, whether only cascade models have it)
#: every row as the size rounds measured it: its bound as given at every size (they came before the bound's scaling,
#: ``max_step_rows``, which the third round chose; the cells' keys leave it out at ``None``) and the runtime of
#: that day (`recipe.BACKWARD_ONLY`; a row's own ``runtime`` replaces it), and its steps at every size (they came
#: before the steps doubled from four times the training height, ``steps_rows``; a row's own ``steps`` says them)
AS_MEASURED = {"max_step_rows": None, "steps_rows": None, "runtime": recipe.BACKWARD_ONLY}
CANDIDATES: dict[str, tuple[Callable[[int], dict], str, bool]] = {
    "default": (lambda h: {}, "the two lines", False),
    "train-size": (lambda h: {"adapt_scale": min(1.0, TRAINED / h)},
                   "the steps at the training size (`adapt_scale = min(1, 96 / H)`), the prediction at full size",
                   False),
    "bound-down": (lambda h: {"max_step": 0.006 * (TRAINED / h) ** 0.5},
                   "the step bound shrinking with size (`max_step = 0.006 sqrt(96 / H)`)", False),
    "bound-up": (lambda h: {"max_step": 0.006 * (h / TRAINED) ** 0.5},
                 "the step bound growing with size (`max_step = 0.006 sqrt(H / 96)`)", False),
    "steps-6": (lambda h: {"steps": 6}, "6 steps", False),
    "two-stages": (lambda h: {"params": ["cost_regularization.0", "cost_regularization.1"],
                              "photo_stages": ["stage1", "stage2"]},
                   "stage 1's and stage 2's regularisers adapting, on both stages' photometric loss", True),
    "armijo": (lambda h: {"guard": Guard(sufficient_decrease=0.5, backtracks=6)},
               "the guard's sufficient-decrease condition (`Guard(sufficient_decrease=0.5, backtracks=6)`)", False),
}


def rows_of(model: str) -> list[str]:
    """The candidates a model is measured with (the cascade-only ones for the cascade models)."""
    return [r for r, (_, _, cascade) in CANDIDATES.items() if not cascade or MODELS[model][1] == "CasMVSNet"]


def family_failures(summaries: dict, row: str, models: list[str], sizes: list[str], split: str = "val3"
                    ) -> list[str] | None:
    """Why ``row`` fails the RULE for the family of ``models`` (``summaries[(model, row, split, size)]``); ``None``
    where a cell (or the MVSNet family's default, its cost reference) is missing."""
    failed = []
    for m in models:
        for z in sizes:
            c, ref = summaries.get((m, row, split, z)), summaries.get((m, "default", split, z))
            if c is None or ref is None:
                return None
            failed += [f"{m} at {z}: {x}" for x in misses(c, ref, m)]
    return failed


def misses(cell: dict, default: dict, model: str) -> list[str]:
    """Why a row's summary ``cell`` of ``model`` misses the done-when against plain inference (empty: it meets
    it): the change's interval reaching zero, a domain worse in mean, the cost above the family's bound
    (``default``: the default's summary at that size, the MVSNet family's cost reference)."""
    missed = []
    if cell["change"][2] >= 0:
        missed.append(f"interval of the change {cell['change'][1]:+.3f} to {cell['change'][2]:+.3f} reaches zero")
    worse = [d for d in SHIFTED if cell["domains"][d][0] > 0]
    if worse:
        missed.append(f"{', '.join(worse)} worse in mean")
    bound = COST if MODELS[model][1] == "CasMVSNet" else MVSNET_COST * default["time_ratio"]
    if cell["time_ratio"] > bound:
        missed.append(f"{cell['time_ratio']:.2f}x plain (at most {bound:.2f}x)")
    return missed


def choose(summaries: dict, models: list[str], sizes: list[str], split: str = "val3"
           ) -> dict[str, tuple[str | None, list[str]]]:
    """The RULE of the module docstring, per family: ``{family: (choice or None, a line per candidate)}``."""
    out = {}
    for family in dict.fromkeys(MODELS[m][1] for m in models):
        members = [m for m in models if MODELS[m][1] == family]
        lines, passed = [], {}
        for row in rows_of(members[0]):
            failed = family_failures(summaries, row, members, sizes, split)
            if failed is None:
                missing = [f"{m} at {z}" for m in members for z in sizes
                           if (m, row, split, z) not in summaries or (m, "default", split, z) not in summaries]
                lines.append(f"`{row}`: not measured for every model and size on {split} (not: "
                             f"{', '.join(missing)}); not judged.")
                continue
            ratio = statistics.fmean(summaries[m, row, split, z]["ratio"] for m in members for z in sizes)
            lines.append(f"`{row}`: adapted / plain rel {ratio:.3f} on average; "
                         + ("passes" if not failed else "fails: " + "; ".join(failed)) + ".")
            if not failed:
                passed[row] = ratio
        out[family] = (min(passed, key=passed.get) if passed else None), lines
    return out


def write_page(args, results: dict, seconds: float) -> None:
    sizes = [recipe.size_name(s) for s in args.sizes]
    summaries = {k: recipe.summary(v) for k, v in results.items()}
    chosen = choose(summaries, args.models, sizes)
    rule = __doc__[__doc__.index("RULE"):].strip()
    L = ["# The recipe across image sizes", "",
         recipe.generated("size_recipe.py", results, seconds)
         + " Each model in `TTAWrapper(model, PhotometricConsistencyLoss(), **fields)`, each row's fields at that "
         f"size below, against plain inference, {recipe.measured_as(args)}. The models were trained at 96×128: the "
         "plain rel column says how good each is at the other sizes before any adaptation.", ""]
    for model in args.models:
        mine = {(r, sp, z): s for (m, r, sp, z), s in summaries.items() if m == model}
        if not mine:
            continue
        L += [f"## {model} ({MODELS[model][0]})", ""]
        for split in args.splits:
            if any(k[1] == split for k in mine):
                L += [f"### {recipe.SPLITS[split][1]}", "", *recipe.table(split, mine, rows_of(model), sizes), ""]
        L += [f"* {v}" for v in recipe.verdicts(mine)] + [""]
    L += ["## The rule", "", rule, ""]
    for family, (choice, lines) in chosen.items():
        L += [f"{family} family:", "", *[f"* {x}" for x in lines], "",
              (f"Chosen: `{choice}`." if choice else "No candidate passes the rule; the default stays."), ""]
    L += ["## The rows", ""]
    L.append("Each row is `TTAWrapper(model, PhotometricConsistencyLoss(), **fields)`, the library's defaults but for "
             "these fields at each size:")
    L.append("")
    for r, (fields, title, cascade) in CANDIDATES.items():
        said = "; ".join(f"{z} `{fields(recipe.parse_size(z)[0]) or 'none'}`" for z in sizes)
        measured = [z for z in sizes if any(k[1:] == (r, "val3", z) for k in results)]
        L.append(f"* `{r}`: {title}{' (cascade models only)' if cascade else ''}: {said}; measured on the "
                 f"validation scenes at {', '.join(measured) or 'no size'}.")
    recipe.finish_page(args.out, [*L, ""], args.work)


def collect(args, todo: list[tuple[str, str, str, tuple[int, int]]], candidates: dict = CANDIDATES) -> dict:
    """The cells of each ``(model, row, split, size)`` of ``todo`` (``row`` a key of ``candidates``): measured
    (after rendering the scenes into ``args.work``) where wanted by ``args`` and not cached in ``args.cells``, else
    what the cache holds; ``{(model, row, split, "HxW"): {domain: cell}}`` for those with every shifted domain."""
    results: dict = {}
    for i, (m, r, split, size) in enumerate(todo, 1):
        wanted = split in args.splits and r in args.rows and m in args.models
        ckpt = str(Path(MODELS[m][0]).resolve()) if Path(MODELS[m][0]).exists() else MODELS[m][0]
        fields = {**AS_MEASURED, **candidates[r][0](size[0])}
        measure = wanted and not args.page_only
        data = args.work / "data" / recipe.size_name(size) / f"{split}-{args.scenes}"
        if measure:
            data = recipe.make_data(args.work, size, split, args.scenes)
        key = recipe.candidate_key(ckpt, fields, args.scenes, args.refs, args.views, size[0])
        where = f"{split}_{recipe.size_name(size)}"
        cells = recipe.candidate_cells(args.cells / m / key / where,
                                       f"[{i}/{len(todo)}] {m} {r} {split} {recipe.size_name(size)}", ckpt, fields,
                                       data, args.views, args.refs, measure)
        if len(cells) == len(SHIFTED):
            results[(m, r, split, recipe.size_name(size))] = cells
            if not measure:  # the scenes of cached cells: their command recorded for the page, nothing rendered
                recipe.make_data(args.work, size, split, args.scenes, render=False)
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_sizes"))
    ap.add_argument("--cells", type=Path, default=HERE / "outputs" / "size_recipe_cells",
                    help="where the measured cells are cached (committed, so the page is made again from them)")
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--rows", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES))
    recipe.add_cell_options(ap, [(96, 128), (192, 256), (384, 512), (576, 768)], [0, 4],
                            ROOT / "docs" / "records" / "size_recipe.md")
    args = ap.parse_args()
    warnings.simplefilter("ignore", UserWarning)  # the guard's rejection warning, counted in the tables instead
    torch.set_num_threads(2)
    started = time.perf_counter()
    todo = [(m, r, sp, sz) for sp in ["val3", "test"] for sz in args.sizes for m in MODELS for r in rows_of(m)]
    results = collect(args, todo)
    sizes = [recipe.size_name(s) for s in args.sizes]
    for family, (_, lines) in choose({k: recipe.summary(v) for k, v in results.items()}, args.models, sizes).items():
        print(f"{family}:\n" + "\n".join(lines), file=sys.stderr)
    write_page(args, results, time.perf_counter() - started)


if __name__ == "__main__":
    main()
