"""Does meta-auxiliary training earn its place? Models meta-trained for exactly the test-time recipe, each scored
against the supervised model adapting with the same recipe. Writes docs/records/meta_study.md.

    python benchmarks/meta_study.py [--work /tmp/mvstta_meta_study] [--candidates NAME ...] [--train-only]
        [--page-only]

Every model adapts with the recipe: the library's defaults (3 guarded steps of at most 0.006 of each tensor's
norm, stage 1's regulariser on stage 1's loss), 3 views for the model and 2 more for the loss, the steps'
backward passes on oneDNN (the wrapper's default). The candidates (``CANDIDATES``) are meta-trained from the
shipped supervised CasMVSNet-cpu on the training scenes with that recipe as the inner loop (plain steps: the
guard is test-time only), longer than the shipped meta checkpoint (200 iterations) and with the
vectorised/oneDNN meta-iteration; the shipped meta checkpoint is scored too. Training is resumable: run the
same command again and each ``mvstta meta-train`` continues from its ``last.pt``; scored cells are cached.

The rule, fixed before any candidate was trained or scored (``RULE``, ``choose`` and ``ship``):
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from adaptation_page import SHIFTED, paired, scene_means  # noqa: E402
from adaptation_sweep import COMMANDS, evaluate, run_cli  # noqa: E402

from mvstta import RUNTIME_OPTIONS, TTAConfig  # noqa: E402
from mvstta.models import shipped_checkpoint  # noqa: E402

RULE = """\
1. Candidates are meta-trained on the training scenes only (the `train` domain, seeds 1000+); the four shifted
   domains are never seen in training.
2. Validation: fresh scenes of the four shifted domains (seeds 7000+, 6 per domain); test: the standard test
   scenes (seeds 3000+, 10 per domain); reference views 0, 2, 4 and 6 of every scene.
3. Every model adapts with the same recipe (above). The reference is the supervised model adapting with it.
4. On validation a candidate qualifies when its mean rel after adaptation is below the reference's with the 95 %
   interval of the paired per-scene difference below zero; the qualifying candidate with the lowest validation
   mean rel is chosen; none qualifying: no candidate.
5. The chosen candidate ships only if on the test scenes its mean rel after adaptation is at least 5 % below the
   reference's, with the paired interval below zero and no domain worse in mean. Otherwise the shipped meta
   checkpoint stays, and the README and the checkpoint's description say that at this model size
   meta-training adds nothing measurable."""
__doc__ += "\n" + RULE + "\n"

#: the test-time recipe with the views eval gives it (the shipped meta checkpoint's stored setting)
RECIPE = TTAConfig(model_views=3, photo_views=2)
RUNTIME = dict(RUNTIME_OPTIONS)
#: split -> (first seed, scenes per domain, domains)
SPLITS = {"train": (1000, 40, ["train"]), "val7": (7000, 6, SHIFTED), "test": (3000, 10, SHIFTED)}
REFS = (0, 2, 4, 6)
#: the recipe as meta-training's inner loop: stage 1's regulariser on stage 1's loss, 3 steps, lr 1, bound 0.006
INNER = ("--params", r"^cost_regularization\.0\.", "--photo-stages", "stage1", "--inner-steps", "3", "--alpha", "1",
         "--max-step", "0.006", "--tta-steps", "3")
#: name -> (meta-iterations, outer learning rate, extra meta-train options)
CANDIDATES = {
    "recipe-b1e-05": (2000, 1e-5, ()),
    "recipe-b0.0001": (2000, 1e-4, ()),
    "recipe-meta-sgd": (2000, 1e-5, ("--learn-step-sizes", "--step-size-lr", "0.01")),
    "recipe-first-order": (2000, 1e-5, ("--first-order",)),
}
SHIP_GAIN = 0.05


def make_data(work: Path) -> None:
    for split, (seed, n, presets) in SPLITS.items():
        run_cli("synth", "--out", work / "data" / split, "--presets", *presets, "--scenes", n, "--views", 8,
                "--size", 96, 128, "--seed", seed, needed=not (work / "data" / split).is_dir())


def train(work: Path, name: str, needed: bool = True) -> Path:
    """``mvstta meta-train`` of candidate ``name`` into WORK/runs/NAME (continued from its last.pt)."""
    iters, beta, extra = CANDIDATES[name]
    out = work / "runs" / name
    run_cli("meta-train", "--data", work / "data" / "train", "--init", shipped_checkpoint("casmvsnet-cpu-baseline"),
            "--out", out, "--iters", iters, "--batch-size", 2, *INNER, "--beta", f"{beta:g}", "--views", 3,
            "--photo-views", 2, "--num-depth", 192, "--vectorize", "--onednn", *extra, "--save-every", 50,
            needed=needed and not (out / "model.pt").is_file())
    return out / "model.pt"


def score(work: Path, name: str, ckpt, split: str) -> dict[str, list[dict]]:
    """Per domain, the per-sample rows of ``ckpt`` adapting with the recipe (cached)."""
    return {p: evaluate(work, f"meta_study/{name}", ckpt, split, p, RECIPE, refs=REFS, runtime=RUNTIME)
            for p in SHIFTED}


def mean_rel(results: dict[str, list[dict]]) -> float:
    return statistics.fmean(v for p in SHIFTED for v in scene_means(results[p]).values())


def domain_changes(results: dict, base: dict) -> dict[str, float]:
    return {p: statistics.fmean(scene_means(results[p]).values()) - statistics.fmean(scene_means(base[p]).values())
            for p in SHIFTED}


def choose(val: dict[str, dict], reference: dict) -> str | None:
    """Rule 4: the qualifying candidate of ``val`` (name -> results) with the lowest mean rel, or ``None``."""
    qualifying = [m for m, r in val.items() if mean_rel(r) < mean_rel(reference) and paired(r, reference)[2] < 0]
    return min(qualifying, key=lambda m: mean_rel(val[m]), default=None)


def ship(test: dict, reference: dict) -> tuple[bool, str]:
    """Rule 5 on the chosen candidate's test results: whether it ships, and why (or why not)."""
    mean, _, high = paired(test, reference)
    share = mean / mean_rel(reference)
    worse = [p for p, d in domain_changes(test, reference).items() if d > 0]
    reasons = [] if share <= -SHIP_GAIN else [f"{-100 * share:.1f} % below the reference, not "
                                             f"{100 * SHIP_GAIN:.0f} %"]
    reasons += [] if high < 0 else ["the paired interval reaches zero"]
    reasons += [f"worse in mean on {', '.join(worse)}"] if worse else []
    return (not reasons, "; ".join(reasons) or f"{-100 * share:.1f} % below the reference, every domain better")


def row(name: str, results: dict, reference: dict | None) -> str:
    cells = [name, f"{mean_rel(results):.3f}"]
    if reference is None or results is reference:
        return "| " + " | ".join(cells + ["", "", "", ""]) + " |"
    m, lo, hi = paired(results, reference)
    changes = domain_changes(results, reference)
    cells += [f"{m:+.3f} [{lo:+.3f}, {hi:+.3f}]", f"{100 * m / mean_rel(reference):+.1f} %",
              ", ".join(f"{p} {d:+.3f}" for p, d in changes.items()),
              ", ".join(p for p, d in changes.items() if d > 0) or "none"]
    return "| " + " | ".join(cells) + " |"


def training_table(work: Path, trained: list[str], window: int = 100) -> list[str]:
    """Each trained candidate's outer loss (the primary loss after the inner steps, summed over the meta-batch)
    and inner loss before the first step, averaged over its first and last ``window`` meta-iterations
    (WORK/runs/NAME/log.csv)."""
    import csv

    lines = ["| candidate | outer loss, first / last 100 iterations | photometric loss at theta, first / last 100 |",
             "|---|---|---|"]
    for m in trained:
        rows = list(csv.DictReader((work / "runs" / m / "log.csv").open()))
        first, last = rows[:window], rows[-window:]
        mean = lambda rs, k: statistics.fmean(float(r[k]) for r in rs)  # noqa: E731
        lines.append(f"| `{m}` | {mean(first, 'primary_loss'):.2f} / {mean(last, 'primary_loss'):.2f} | "
                     f"{mean(first, 'inner_loss_0'):.3f} / {mean(last, 'inner_loss_0'):.3f} |")
    return [*lines, ""] if trained else []


def write_page(work: Path, scored: dict, seconds: float, command: str) -> Path:
    trained = [m for m in CANDIDATES if ("val7", m) in scored]
    ref_val, ref_test = scored[("val7", "supervised")], scored[("test", "supervised")]
    chosen = choose({m: scored[("val7", m)] for m in trained}, ref_val)
    head = "| model | mean rel | change vs the reference [95 % interval] | change, % | per domain | domains worse |"
    lines = [
        "# Meta-auxiliary training against the supervised model adapting the same way", "",
        f"Generated by `{command}` on {datetime.date.today().isoformat()}, {platform.machine()}, "
        f"{torch.get_num_threads()} CPU threads, torch {torch.__version__} ({seconds / 60:.0f} min in this run; "
        "trained runs and scored cells are reused).", "",
        "Every model adapts with the recipe (the library's defaults, 3 views for the model and 2 more for the "
        "loss); *the reference* is the supervised CasMVSNet-cpu adapting with it. Mean rel is over the scenes "
        "of the four shifted domains (reference views 0, 2, 4, 6); intervals are 95 % paired bootstrap intervals "
        "over scenes.", "",
        "## The rule, fixed before any candidate was trained or scored", "", RULE, "",
        "## Candidates", "",
        f"Meta-trained from the shipped supervised checkpoint, inner loop `{' '.join(INNER)}`, batch 2, "
        "vectorised, oneDNN:", ""]
    lines += [f"* `{m}`: {it} meta-iterations, outer learning rate {b:g}" + (f", `{' '.join(x)}`" if x else "")
              + ("" if m in trained else " (not trained yet)") for m, (it, b, x) in CANDIDATES.items()]
    lines += ["* `shipped meta`: today's `casmvsnet-cpu-meta` (200 iterations, another inner loop).", ""]
    lines += training_table(work, trained)
    for split, title in (("val7", "Fresh validation scenes (seeds 7000+)"), ("test", "Test scenes (seeds 3000+)")):
        ref = ref_val if split == "val7" else ref_test
        lines += [f"## {title}", "", head, "|---|---|---|---|---|---|", row("supervised (the reference)", ref, None)]
        lines += [row(m, scored[(split, m)], ref) for m in ["shipped meta", *trained] if (split, m) in scored]
        lines.append("")
    lines += ["## Verdict", ""]
    missing = [m for m in CANDIDATES if m not in trained]
    if missing:
        lines.append(f"Not every candidate is trained yet ({', '.join(missing)}): the rule is not applied.")
    elif chosen is None:
        lines.append("No candidate qualifies on validation (rule 4): the shipped meta checkpoint stays; at this "
                     "model size meta-training adds nothing measurable over adapting the supervised model.")
    else:
        ok, why = ship(scored[("test", chosen)], ref_test)
        lines.append(f"Chosen on validation: `{chosen}`. On test: {why}: "
                     + ("it ships (rule 5)." if ok else "it does not ship (rule 5); the shipped meta checkpoint "
                        "stays, and at this model size meta-training adds nothing measurable."))
    discussion = ROOT / "benchmarks" / "discussions" / "meta_study_discussion.md"
    if discussion.is_file():
        lines += ["", discussion.read_text().rstrip()]
    lines += ["", "## Commands", "", *[f"    {c}" for c in dict.fromkeys(COMMANDS)], ""]
    out = ROOT / "docs" / "records" / "meta_study.md"
    out.write_text("\n".join(lines))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_meta_study"))
    ap.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES))
    ap.add_argument("--train-only", action="store_true", help="train the candidates, score nothing")
    ap.add_argument("--page-only", action="store_true",
                    help="train nothing: score what is trained (cached cells are reused) and write the page")
    args = ap.parse_args()
    t0 = time.perf_counter()
    torch.set_num_threads(2)
    make_data(args.work)
    models = {m: train(args.work, m, needed=not args.page_only) for m in args.candidates}
    if args.train_only:
        return
    scored = {}
    for split in ("val7", "test"):
        for name, ckpt in [("supervised", "casmvsnet-cpu-baseline"), ("shipped meta", "casmvsnet-cpu-meta"),
                           *models.items()]:
            if Path(str(ckpt)).is_file() or not str(ckpt).endswith(".pt"):
                scored[(split, name)] = score(args.work, name.replace(" ", "_"), ckpt, split)
    command = "python benchmarks/meta_study.py " + " ".join(sys.argv[1:])
    print(write_page(args.work, scored, time.perf_counter() - t0, command.strip()).read_text())


if __name__ == "__main__":
    main()
