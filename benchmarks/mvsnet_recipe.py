"""The MVSNet family's recipe, second round: candidates that adapt fewer of the regulariser's layers (its first ones,
the cost volume and the features computed once per sample by the reference MVSNet's split), fewer steps or
reduced-resolution steps, against the two lines' default and full adaptation, on a supervised MVSNet-cpu; writes
docs/records/mvsnet_recipe.md.

    python benchmarks/mvsnet_recipe.py [--mvsnet CKPT] [--work /tmp/mvstta_recipe] [--rows ...] [--splits val3 test]
        [--sizes 96x128 192x256] [--scenes 6] [--refs 0 2 4 6] [--views 3] [--page-only]

CKPT: a supervised MVSNet-cpu, by default benchmarks/checkpoints/mvsnet-cpu-supervised.pt (trained as
benchmarks/checkpoints/README.md says, as docs/records/recipe.md trains it). Every cell
is measured as benchmarks/recipe.py measures it (its ``cell``: plain inference and the wrapper side by side, the
order swapped from sample to sample, cached in WORK under the setting, so a killed run resumes).

RULE (fixed on 2026-12-24, before any cell of this page was measured; the first round, docs/records/recipe.md,
asked for at most 2x plain with no domain worse in mean, and no candidate passed, full adaptation included): on the
fresh validation scenes (``val3``), at every size of ``--sizes``, a candidate must

1. cost at most ``COST`` (2.5) times plain inference (time / plain, sums of seconds);
2. keep at least ``GAIN`` (90 %) of the larger of the two reference gains, the two lines' default (``mvs-default``)
   and full adaptation (``mvs-all``), the gain being the decrease of mean rel against plain inference;
3. leave no shifted domain significantly worse: no domain whose 95 % interval of the paired per-scene change lies
   above zero.

Among those, the cheapest (mean time / plain over the sizes). The test scenes are measured for the chosen candidate
and the two references afterwards and reported whatever they show; they choose nothing.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
HERE = ROOT / "benchmarks"
sys.path.insert(0, str(HERE))
import recipe  # noqa: E402
from adaptation_page import SHIFTED, config_of, describe  # noqa: E402
from recipe import (  # noqa: E402
    SPLITS,
    candidate_cells,
    candidate_key,
    make_data,
    rule_failures,
    size_name,
    summary,
    table,
)

COST, GAIN = 2.5, 0.9
REFERENCES = ("mvs-default", "mvs-all")
DECODER = r"^cost_regularization\.(conv7|conv9|conv11|prob)\."
#: row -> (the two lines' fields, title); fixed with the rule
CANDIDATES = {
    "mvs-default": ({}, "the two lines (the regulariser adapts; the features and the cost volume once per sample)"),
    "mvs-all": ({"params": None}, "every parameter adapting (`params=None`): full adaptation"),
    "mvs-decoder": ({"params": DECODER}, "the regulariser's decoder adapting (`conv7`, `conv9`, `conv11`, `prob`); "
                    "its encoder once per sample"),
    "mvs-tail": ({"params": r"^cost_regularization\.(conv11|prob)\."},
                 "the regulariser's last two layers adapting (`conv11`, `prob`)"),
    "mvs-decoder-2": ({"params": DECODER, "steps": 2}, "the decoder, 2 steps"),
    "mvs-decoder-half": ({"params": DECODER, "adapt_scale": 0.5}, "the decoder, steps at half resolution"),
    "mvs-half": ({"adapt_scale": 0.5}, "the two lines' parameters, steps at half resolution (`adapt_scale=0.5`)"),
    "mvs-1": ({"steps": 1}, "the two lines' parameters, 1 step"),
}


def choose(summaries: dict, sizes: list[str], split: str = "val3", candidates: dict = CANDIDATES,
           cost: float = COST) -> tuple[str | None, list[str]]:
    """The RULE of the module docstring on ``summaries[(row, split, size)]``: the choice among ``candidates``
    (``None`` when none passes or a cell is missing) and a line per candidate; ``cost``: the bound of rule 1."""
    lines, passed = [], {}
    refs = {z: [summaries.get((r, split, z)) for r in REFERENCES] for z in sizes}
    for row in candidates:
        cells = {z: summaries.get((row, split, z)) for z in sizes}
        if any(c is None for c in cells.values()) or any(r is None for z in sizes for r in refs[z]):
            lines.append(f"`{row}`: not measured at every size on {split} (or a reference is not).")
            continue
        failed, shares = [], []
        for z, c in cells.items():
            best = max(-r["change"][0] for r in refs[z])
            shares.append(f"{-c['change'][0] / best:.0%}" if best > 0 else "n/a")
            failed += rule_failures(c, best, z, cost, GAIN, "the larger reference gain", 1, "worse beyond the spread")
        costs = ", ".join(f"{cells[z]['time_ratio']:.2f}×" for z in sizes)
        lines.append(f"`{row}`: {costs} plain, {', '.join(shares)} of the larger reference gain "
                     f"({' / '.join(sizes)}): " + ("passes" if not failed else "fails: " + "; ".join(failed)) + ".")
        if not failed:
            passed[row] = statistics.fmean(cells[z]["time_ratio"] for z in sizes)
    return (min(passed, key=passed.get) if passed else None), lines


#: this round's page: its script, title, rule (its docstring from "RULE" on), candidates and rule 1's cost bound
ROUND = ("mvsnet_recipe.py", "The MVSNet family's recipe: fewer layers, steps or pixels", __doc__, CANDIDATES, COST)


def write_page(args, results: dict, seconds: float, round_: tuple = ROUND) -> None:
    script, title, doc, candidates, cost = round_[:5]
    after = round_[5] if len(round_) > 5 else ""  # what was written after the verdict, said as such
    sizes = [size_name(s) for s in args.sizes]
    summaries = {k: summary(v) for k, v in results.items()}
    rows = [r for r in candidates if any(k[0] == r for k in summaries)]
    choice, lines = choose(summaries, sizes, candidates=candidates, cost=cost)
    rule = doc[doc.index("RULE"):].strip()
    L = [f"# {title}", "",
         recipe.generated(script, results, seconds)
         + " A supervised MVSNet-cpu (not shipped; trained as the module docstring says) in "
         "`TTAWrapper(model, PhotometricConsistencyLoss(), **fields)`, each row's fields below, against plain "
         f"inference, {recipe.measured_as(args)}.", ""]
    for split in args.splits:
        if any(k[1] == split for k in summaries):
            L += [f"## {SPLITS[split][1]}", "", *table(split, summaries, rows, sizes), ""]
    L += ["## The rule", "", rule, "", *[f"* {x}" for x in lines], "",
          (f"Chosen: `{choice}`." if choice else "No candidate passes the rule."), "",
          *([after.strip(), ""] if after else []), "## The rows", ""]
    for r in rows:
        first = next(c for k, cells in results.items() if k[0] == r for c in cells.values())
        L.append(f"* `{r}`: {candidates[r][1]}; {describe(config_of(first['config']), first['runtime'])}.")
    recipe.finish_page(args.out, [*L, ""], args.work)


def main(round_: tuple = ROUND, out: Path = ROOT / "docs" / "records" / "mvsnet_recipe.md",
         cells: Path | None = None) -> None:
    """Measure ``round_``'s candidates (cached in ``cells``, default WORK/runs) and write its page ``out``."""
    _, _, doc, candidates, cost = round_[:5]
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mvsnet", metavar="CKPT", default=str(HERE / "checkpoints" / "mvsnet-cpu-supervised.pt"),
                    help="a supervised MVSNet-cpu checkpoint")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_recipe"))
    ap.add_argument("--rows", nargs="+", default=list(candidates), choices=list(candidates))
    ap.add_argument("--cells", type=Path, default=cells, help="where the cells are cached (default WORK/runs)")
    recipe.add_cell_options(ap, [(96, 128), (192, 256)], [0, 2, 4, 6], out)
    args = ap.parse_args()
    warnings.simplefilter("ignore", UserWarning)  # the guard's rejection warning, counted in the tables instead
    torch.set_num_threads(2)
    started = time.perf_counter()
    # each row's checkpoint: its own where the row names one, else --mvsnet
    ckpts = {r: str(Path(candidates[r][2] if len(candidates[r]) > 2 else args.mvsnet).resolve()) for r in candidates}
    fields = {r: {"runtime": recipe.BACKWARD_ONLY, **candidates[r][0]} for r in candidates}  # as measured then
    keys = {(r, h): candidate_key(ckpts[r], fields[r], args.scenes, args.refs, args.views, h)
            for r in candidates for h in {size[0] for size in args.sizes}}
    runs = args.cells or args.work / "runs"
    results: dict = {}
    todo = [(r, sp, sz) for sp in ["val3", "test"] for sz in args.sizes for r in candidates]
    for i, (r, split, size) in enumerate(todo, 1):
        measure = split in args.splits and r in args.rows and not args.page_only
        data = args.work / "data" / size_name(size) / f"{split}-{args.scenes}"
        if measure:
            data = make_data(args.work, size, split, args.scenes)
        cells = candidate_cells(runs / r / keys[r, size[0]] / f"{split}_{size_name(size)}",
                                f"[{i}/{len(todo)}] {r} {split} {size_name(size)}", ckpts[r], fields[r], data,
                                args.views, args.refs, measure)
        if len(cells) == len(SHIFTED):
            results[(r, split, size_name(size))] = cells
            if not measure:  # the scenes of cached cells: their command recorded for the page, nothing rendered
                make_data(args.work, size, split, args.scenes, render=False)
    sizes = [size_name(s) for s in args.sizes]
    print("\n".join(choose({k: summary(v) for k, v in results.items()}, sizes, candidates=candidates, cost=cost)[1]),
          file=sys.stderr)
    write_page(args, results, time.perf_counter() - started, round_)


if __name__ == "__main__":
    main()
