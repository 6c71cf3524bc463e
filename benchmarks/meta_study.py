"""Does meta-auxiliary training earn its place? Models meta-trained for exactly the test-time recipe, each scored
against the supervised model adapting with the same recipe. Writes docs/records/meta_study.md (its figure:
docs/records/img/meta_study.png).

    python benchmarks/meta_study.py [--work /tmp/mvstta_meta_study] [--candidates NAME ...] [--train-only]
        [--page-only]

Every model adapts with the recipe: the library's defaults (3 guarded steps of at most 0.006 of each tensor's
norm, stage 1's regulariser on stage 1's loss), 3 views for the model and 2 more for the loss, the steps'
backward passes on oneDNN (the wrapper's default). The candidates (``CANDIDATES``) are meta-trained from the
shipped supervised CasMVSNet-cpu on the training scenes with that recipe as the inner loop (plain steps: the
guard is test-time only), longer than the shipped meta checkpoint (200 iterations) and with the
vectorised/oneDNN meta-iteration; the shipped meta checkpoint is scored too. Training is resumable: run the
same command again and each ``mvstta meta-train`` continues from its ``last.pt``; scored cells are cached.
A second round (``CANDIDATES_2``, ``RULE_2``) meta-trains with a smooth stand-in for the bounded steps.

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

from mvstta import Runtime, TTAConfig  # noqa: E402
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
RULE_2 = """\
Round 2, fixed on 2026-12-21 after round 1's first candidate was scored and `benchmarks/meta_gradient_check.py`
had run, before any of its own candidates was trained or scored:

1. Training scenes, validation and test scenes, the test-time recipe and the reference are round 1's (rules 1-3).
2. Its candidates meta-train with a smooth stand-in for the recipe's bounded steps: 3 plain steps of stage 1's
   regulariser on stage 1's loss, each tensor with a fixed step size of 0.006 times its norm over the mean norm
   of its photometric gradient at the supervised weights on 16 training samples evenly spaced over the training
   set (so that a first step travels the bound's length on average, while the inner loop stays smooth in the
   weights); 2000 meta-iterations, batch 2, outer learning rate 1e-5, vectorised, oneDNN:
   * `smooth`: as above;
   * `smooth-shifts`: as above, each sample's views under one random global change of gamma, contrast,
     saturation and hue (`--task-shift 1`), none of which is a perturbation of the four test domains.
3. Rules 4 and 5 choose and ship among round 2's candidates alone, against the same reference. Should both
   rounds ship a candidate, the one with the lower validation mean rel ships."""
__doc__ += "\n" + RULE + "\n\n" + RULE_2 + "\n"

#: the test-time recipe with the views eval gives it (the shipped meta checkpoint's stored setting)
RECIPE = TTAConfig(model_views=3, photo_views=2)
RUNTIME = Runtime().to_dict()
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
#: round 2: plain steps with calibrated per-tensor step sizes (``calibrate``) in place of the bound
INNER_2 = ("--params", r"^cost_regularization\.0\.", "--photo-stages", "stage1", "--inner-steps", "3", "--alpha",
           "1", "--tta-steps", "3")
CANDIDATES_2 = {
    "smooth": (2000, 1e-5, ()),
    "smooth-shifts": (2000, 1e-5, ("--task-shift", "1")),
}
ROUNDS = {"round 1": CANDIDATES, "round 2": CANDIDATES_2}
SHIP_GAIN = 0.05


def make_data(work: Path) -> None:
    for split, (seed, n, presets) in SPLITS.items():
        run_cli("synth", "--out", work / "data" / split, "--presets", *presets, "--scenes", n, "--views", 8,
                "--size", 96, 128, "--seed", seed, needed=not (work / "data" / split).is_dir())


def calibrate(work: Path, samples: int = 16, bound: float = 0.006) -> Path:
    """Round 2's step sizes (rule 2), written once to WORK/runs/smooth_step_sizes.json: per tensor of stage 1's
    regulariser, ``bound * |theta| / mean |g|``, ``g`` its gradient of stage 1's photometric loss at the shipped
    supervised weights, over ``samples`` training samples evenly spaced over the training set."""
    import json

    from mvstta.adapters.staging import with_photo_stages
    from torch.utils.data import default_collate

    from mvstta import PhotometricConsistencyLoss
    from mvstta.adaptation import prepare, select_parameter_names, set_adaptation_mode
    from mvstta.adaptation.steps import OK, InnerLoop
    from mvstta.data import open_dataset
    from mvstta.models import get_backbone, load_checkpoint

    path = work / "runs" / "smooth_step_sizes.json"
    if path.is_file():
        return path
    model, ck = load_checkpoint("casmvsnet-cpu-baseline")
    set_adaptation_mode(model)
    adapter = with_photo_stages(get_backbone(ck["backbone"]).adapter(), ["stage1"])
    names = select_parameter_names(model, r"^cost_regularization\.0\.")
    theta = {k: v for k, v in model.named_parameters() if k in names}
    ds = open_dataset(work / "data" / "train", num_views=3, extra_views=2, num_depth=192)
    sums = dict.fromkeys(names, 0.0)
    picked = [round(i * len(ds) / samples) for i in range(samples)]
    for i in picked:
        s = default_collate([ds[i]])
        task = prepare(adapter, s["imgs"], s["proj_matrices"], s["depth_values"], None, 3)
        _, grads, status = InnerLoop(model, PhotometricConsistencyLoss(top_k=3), task, 1.0).gradient(theta)
        if status != OK:
            raise RuntimeError(f"training sample {i}: the photometric gradient is {status}")
        for k, g in zip(names, grads):
            sums[k] += float(g.norm())
    sizes = {k: bound * float(theta[k].detach().norm()) / (sums[k] / len(picked)) for k in names}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(sizes, indent=1))
    print(f"wrote {path}: {len(sizes)} step sizes from samples {picked}")
    return path


def candidate(name: str) -> tuple[int, float, tuple, bool]:
    """``(meta-iterations, outer learning rate, extra options, round 2?)`` of candidate ``name``."""
    if name in CANDIDATES:
        return (*CANDIDATES[name], False)
    return (*CANDIDATES_2[name], True)


def train(work: Path, name: str, needed: bool = True) -> Path:
    """``mvstta meta-train`` of candidate ``name`` into WORK/runs/NAME (continued from its last.pt)."""
    iters, beta, extra, smooth = candidate(name)
    out = work / "runs" / name
    needed = needed and not (out / "model.pt").is_file()
    inner = INNER
    if smooth:
        inner = (*INNER_2, "--step-sizes", calibrate(work) if needed else work / "runs" / "smooth_step_sizes.json")
    run_cli("meta-train", "--data", work / "data" / "train", "--init", shipped_checkpoint("casmvsnet-cpu-baseline"),
            "--out", out, "--iters", iters, "--batch-size", 2, *inner, "--beta", f"{beta:g}", "--views", 3,
            "--photo-views", 2, "--num-depth", 192, "--vectorize", "--onednn", *extra, "--save-every", 50,
            needed=needed)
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


def training_log(work: Path, name: str) -> list[dict[str, str]]:
    """The rows of candidate ``name``'s meta-training log, WORK/runs/NAME/log.csv (one per meta-iteration)."""
    import csv

    with (work / "runs" / name / "log.csv").open() as f:
        return list(csv.DictReader(f))


def training_table(work: Path, trained: list[str], window: int = 100) -> list[str]:
    """Each trained candidate's outer loss (the primary loss after the inner steps, summed over the meta-batch)
    and inner loss before the first step, averaged over its first and last ``window`` meta-iterations
    (`training_log`)."""
    lines = ["| candidate | outer loss, first / last 100 iterations | photometric loss at theta, first / last 100 |",
             "|---|---|---|"]
    for m in trained:
        rows = training_log(work, m)
        first, last = rows[:window], rows[-window:]
        mean = lambda rs, k: statistics.fmean(float(r[k]) for r in rs)  # noqa: E731
        lines.append(f"| `{m}` | {mean(first, 'primary_loss'):.2f} / {mean(last, 'primary_loss'):.2f} | "
                     f"{mean(first, 'inner_loss_0'):.3f} / {mean(last, 'inner_loss_0'):.3f} |")
    return [*lines, ""] if trained else []


def plot(work: Path, scored: dict, trained: list[str], path: Path, window: int = 50) -> Path:
    """The figure of the page: each trained candidate's outer loss over its meta-iterations (a running mean over
    ``window``; `training_log`), and every scored model's change of mean rel against the reference on
    validation and test with its 95 % paired interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (curves, changes) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1.2, 1]})
    colours = {m: plt.get_cmap("tab10")(i) for i, m in enumerate(["shipped meta", *trained])}
    for m in trained:
        loss = [float(r["primary_loss"]) for r in training_log(work, m)]
        mean = [statistics.fmean(loss[max(0, i - window + 1):i + 1]) for i in range(len(loss))]
        curves.plot(range(1, len(mean) + 1), mean, color=colours[m], lw=1.2, label=m)
    curves.set(xlabel="meta-iteration", ylabel=f"outer loss (running mean over {window})", yscale="log",
               title="training: the outer loss each candidate minimises")
    curves.legend(fontsize=7, frameon=False)
    models = [m for m in ["shipped meta", *trained] if ("val7", m) in scored]
    for split, dx, marker in (("val7", -0.15, "o"), ("test", 0.15, "s")):
        ref = scored[(split, "supervised")]
        for i, m in enumerate(models):
            mean, lo, hi = (100 * v / mean_rel(ref) for v in paired(scored[(split, m)], ref))
            changes.errorbar([i + dx], [mean], yerr=[[mean - lo], [hi - mean]], fmt=marker, color=colours[m],
                             ms=5, capsize=3, mfc="white" if split == "test" else colours[m])
    changes.axhline(0, color="k", lw=0.8)
    changes.axhline(-100 * SHIP_GAIN, color="k", lw=0.8, ls=":")
    changes.set_xticks(range(len(models)), models, rotation=30, ha="right", fontsize=7)
    changes.set(ylabel="mean rel vs the reference (%)", title="validation (filled) and test (open), 95 % interval")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def verdict(scored: dict, names: list[str]) -> tuple[str | None, bool, str]:
    """Rules 4 and 5 over candidates ``names`` (all trained and scored): ``(chosen, ships, one sentence)``."""
    chosen = choose({m: scored[("val7", m)] for m in names}, scored[("val7", "supervised")])
    if chosen is None:
        return None, False, "no candidate qualifies on validation (rule 4)."
    ok, why = ship(scored[("test", chosen)], scored[("test", "supervised")])
    return chosen, ok, (f"chosen on validation: `{chosen}`; on test: {why}: "
                        + ("it ships (rule 5)." if ok else "it does not ship (rule 5)."))


def candidate_lines(work: Path, names: dict, trained: list[str], inner: tuple, note: str) -> list[str]:
    lines = [f"Meta-trained from the shipped supervised checkpoint, inner loop `{' '.join(inner)}`{note}, batch 2, "
             "vectorised, oneDNN:", ""]
    lines += [f"* `{m}`: {it} meta-iterations, outer learning rate {b:g}" + (f", `{' '.join(x)}`" if x else "")
              + ("" if m in trained else " (not trained yet)") for m, (it, b, x) in names.items()]
    return [*lines, "", *training_table(work, [m for m in names if m in trained])]


def write_page(work: Path, scored: dict, seconds: float, command: str) -> Path:
    trained = [m for r in ROUNDS.values() for m in r if ("val7", m) in scored]
    ref_val, ref_test = scored[("val7", "supervised")], scored[("test", "supervised")]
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
        "## Round 1: the recipe's bounded steps as the inner loop", "",
        *candidate_lines(work, CANDIDATES, trained, INNER, ""),
        "## Round 2: a smooth stand-in for the bound", "", RULE_2, "",
        *candidate_lines(work, CANDIDATES_2, trained, INNER_2,
                         " with the per-tensor step sizes of `WORK/runs/smooth_step_sizes.json` (`--step-sizes`)"),
        "`shipped meta` below is today's `casmvsnet-cpu-meta` (200 iterations, another inner loop).", ""]
    for split, title in (("val7", "Fresh validation scenes (seeds 7000+)"), ("test", "Test scenes (seeds 3000+)")):
        ref = ref_val if split == "val7" else ref_test
        lines += [f"## {title}", "", head, "|---|---|---|---|---|---|", row("supervised (the reference)", ref, None)]
        lines += [row(m, scored[(split, m)], ref) for m in ["shipped meta", *trained] if (split, m) in scored]
        lines.append("")
    lines += ["## Verdict", ""]
    try:
        image = plot(work, scored, trained, ROOT / "docs" / "records" / "img" / "meta_study.png")
        lines += [f"![training curves and changes against the reference](img/{image.name})", "",
                  "The dotted line: the 5 % gain rule 5 asks for on test.", ""]
    except ImportError:  # matplotlib: the bench extra
        print("matplotlib missing (pip install matplotlib): no figure", file=sys.stderr)
    shipping = []
    for title, names in ROUNDS.items():
        missing = [m for m in names if m not in trained]
        if missing:
            lines.append(f"* {title.capitalize()}: not every candidate is trained yet ({', '.join(missing)}): its "
                         "rule is not applied.")
            continue
        chosen, ok, sentence = verdict(scored, list(names))
        lines.append(f"* {title.capitalize()}: {sentence}")
        shipping += [chosen] if ok else []
    if shipping:
        best = min(shipping, key=lambda m: mean_rel(scored[("val7", m)]))
        lines += ["", f"`{best}` ships as `casmvsnet-cpu-meta`."]
    elif all(m in trained for r in ROUNDS.values() for m in r):
        lines += ["", "No candidate ships: the shipped meta checkpoint stays; at this model size meta-training adds "
                  "nothing measurable over adapting the supervised model."]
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
    every = [*CANDIDATES, *CANDIDATES_2]
    ap.add_argument("--candidates", nargs="+", default=every, choices=every)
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
