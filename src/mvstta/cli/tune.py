"""``mvstta tune``: the adaptation recipe for a user's own model, chosen on their validation scenes.

Every candidate of a fixed set (`CANDIDATES`, the library's defaults among them, and the checkpoint's stored
settings where it has some) is evaluated as ``mvstta eval`` would, beside plain inference, on the scenes of
``--data``. `choose` applies the rule fixed before any of them is scored: a candidate qualifies when it
lowers mean rel beyond the scene-to-scene spread (the 95 % paired bootstrap interval over scenes of its change
from plain inference lies below zero; with ``--every-scene``, also no scene worse in mean) and its seconds per
sample are at most ``--max-cost`` times plain inference's (medians over the samples); the qualifying candidate
with the lowest mean rel over scenes is chosen (none: no adaptation). The
table goes to stdout, ``OUT/tune.md`` and ``OUT/tune.json``; ``OUT/model.pt`` is a copy of the checkpoint with the
chosen recipe stored in it (``TTAWrapper.from_checkpoint`` and ``mvstta eval`` adapt with it). Each candidate's
evaluation is kept in ``OUT/candidates/NAME`` and continues where it stopped with ``--resume``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import random
import statistics
import sys
from pathlib import Path

import torch

from .._checkpoint import write_checkpoint
from ..config import TTAConfig
from . import _dist
from ._data import data_layout, dataset
from ._errors import CLIError
from ._files import write_json, write_text_atomic
from ._options import add_common, add_data_options, device_of, positive_int
from ._records import check_apart, run_locked

#: the candidate recipes, fixed before any is scored: name -> the TTAConfig fields that differ from the defaults
#: (bound 0.024: for images well above the model's training size, where a larger bound gained more,
#: docs/records/size_recipe.md; bound fixed: the bound not scaled with the image height, where the default scales it
#: from the model's training size, docs/records/size_anchor.md; steps fixed: the steps not doubled on images of four
#: times the training height, where the default doubles them, docs/records/size_steps.md)
CANDIDATES: dict[str, dict] = {
    "default": {},
    "2 steps": {"steps": 2},
    "1 step": {"steps": 1},
    "bound 0.003": {"max_step": 0.003},
    "bound 0.012": {"max_step": 0.012},
    "bound 0.024": {"max_step": 0.024},
    "half-resolution steps": {"adapt_scale": 0.5},
    "bound fixed": {"max_step_rows": None},
    "steps fixed": {"steps_rows": None},
}
PLAIN, STORED = "plain", "stored"
#: why tune refuses scenes without ground truth: it chooses by the depth error against it
NEEDS_GT = "mvstta tune chooses the recipe by the depth error against ground-truth depth"
#: the fewest scenes tune's rule can be applied to (with one, the interval over scenes is a single point)
MIN_SCENES = 2
#: the most seconds per sample a chosen candidate may take, in units of plain inference's
MAX_COST = 2.0


def add_tune_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune", help="choose the adaptation recipe for a model on validation scenes with ground truth",
        description="Scores a fixed set of candidate recipes (the defaults, 2 and 1 steps, step bounds 0.003, "
                    "0.012 and 0.024, half-resolution steps, the bound not scaled with the image height, the steps "
                    "not doubled on large images, and the "
                    "checkpoint's stored settings) against plain inference on every sample of --data, and chooses "
                    "the one with the lowest mean rel among those whose gain over plain inference is beyond the "
                    "scene-to-scene spread (95 % bootstrap interval over scenes below zero) and that cost at most "
                    "--max-cost times plain inference (none: no adaptation). Writes OUT/tune.md, OUT/tune.json and "
                    "OUT/model.pt, the checkpoint with the chosen recipe stored in it.")
    p.add_argument("--data", required=True, help="validation scenes with ground truth (any layout the readers "
                                                 "support); not the scenes you will report on")
    p.add_argument("--checkpoint", required=True, help="model.pt of mvstta train / meta-train, a shipped name, or "
                                                       "with --backbone a checkpoint of the public code")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--backbone", help="as for mvstta eval: the backbone to load a public checkpoint into")
    p.add_argument("--max-cost", type=float, default=MAX_COST, metavar="X",
                   help=f"the most seconds per sample a chosen recipe may take, times plain inference's ({MAX_COST:g})")
    p.add_argument("--every-scene", action="store_true",
                   help="a candidate must also make no scene worse in mean (strict: with few samples per scene, "
                        "noise alone makes some scene worse)")
    p.add_argument("--max-samples", type=positive_int, help="score only the first samples")
    p.add_argument("--refs", type=int, nargs="+", help="only these reference view ids of every scene")
    p.add_argument("--resume", action="store_true", help="continue an interrupted tune in OUT")
    p.add_argument("--overwrite", action="store_true", help="start anew in an OUT that holds an earlier tune")
    add_data_options(p, views=None, photo_views=None, default_help="checkpoint's; without one 3 and 1, on DTU 5 and 2")
    add_common(p)
    p.set_defaults(func=run_tune)


def candidates(stored: TTAConfig | None, base: TTAConfig) -> dict[str, TTAConfig]:
    """The configs scored: plain inference, each of `CANDIDATES` on the defaults with ``base``'s views and
    ``top_k``, and ``stored`` (the checkpoint's) where it is not one of them."""
    views = {k: getattr(base, k) for k in ("model_views", "photo_views", "top_k")}
    out = {PLAIN: TTAConfig.from_dict(base.to_dict(), steps=0)}
    out.update({name: TTAConfig(**{**views, **fields}) for name, fields in CANDIDATES.items()})
    if stored is not None and stored not in out.values():
        out[STORED] = stored
    return out


def scene_means(samples: list[dict]) -> dict[str, float]:
    """Mean rel per scene over its samples with valid ground truth."""
    by: dict[str, list[float]] = {}
    for s in samples:
        if s["rel"] == s["rel"]:
            by.setdefault(s["scene"], []).append(s["rel"])
    return {k: statistics.fmean(v) for k, v in sorted(by.items())}


def interval(deltas: list[float], n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """The 95 % bootstrap interval of the mean of ``deltas`` (resampled ``n`` times with a fixed seed)."""
    rng = random.Random(seed)
    means = sorted(statistics.fmean(rng.choices(deltas, k=len(deltas))) for _ in range(n))
    return means[int(0.025 * n)], means[int(0.975 * n) - 1]


def score(results: dict[str, dict], max_cost: float = MAX_COST, every_scene: bool = False) -> list[dict]:
    """One row per candidate of ``results`` (name -> eval result, `PLAIN` among them): mean rel over scenes,
    its change from plain inference with its interval, the scenes made worse, the cost, and whether the rule
    admits it."""
    plain = scene_means(results[PLAIN]["samples"])
    plain_s = _median_seconds(results[PLAIN])
    rows = []
    for name, res in results.items():
        ours = scene_means(res["samples"])
        if set(ours) != set(plain):
            raise CLIError(f"candidate {name!r} scored scenes {sorted(ours)}, plain inference {sorted(plain)}")
        deltas = {k: ours[k] - plain[k] for k in plain}
        cost = _median_seconds(res) / plain_s if plain_s > 0 else math.inf
        worse = sorted(k for k, d in deltas.items() if d > 0)
        lo, hi = interval(list(deltas.values()))
        why = [] if hi < 0 else [f"gain within the spread (interval up to {hi:+.4f})"]
        why += [f"{len(worse)} scene(s) worse in mean ({', '.join(worse[:3])}{', ...' if len(worse) > 3 else ''})"
                ] if worse and every_scene else []
        why += [f"{cost:.2f}x plain inference > {max_cost:g}x"] if cost > max_cost else []
        rows.append({"name": name, "rel": statistics.fmean(ours.values()),
                     "delta": statistics.fmean(deltas.values()), "interval": [lo, hi],
                     "worst_scene_delta": max(deltas.values()),
                     "scenes": len(plain), "scenes_worse": len(worse), "cost": cost,
                     "qualifies": name != PLAIN and not why, "why_not": "; ".join(why)})
    return rows


def image_sizes(samples: list[dict]) -> list[list[int]]:
    """The distinct ``[height, width]`` of the images the samples were predicted at."""
    return [list(s) for s in sorted({(s["height"], s["width"]) for s in samples if "height" in s})]


def _median_seconds(result: dict) -> float:
    """The median of a pass's seconds per sample (the first call's one-time work, e.g. reading the model's
    recipe, does not decide the cost)."""
    return statistics.median(s["seconds"] for s in result["samples"])


def choose(rows: list[dict]) -> str:
    """The qualifying candidate with the lowest mean rel (the cheaper on a tie); `PLAIN` when none is."""
    ok = [r for r in rows if r["qualifies"]]
    return min(ok, key=lambda r: (r["rel"], r["cost"]))["name"] if ok else PLAIN


def table(rows: list[dict], chosen: str) -> list[str]:
    """The markdown table of `score`'s rows, the chosen one marked."""
    lines = ["| candidate | mean rel | change [95 % interval] | worst scene | scenes worse | time / plain "
             "| qualifies |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        mark = " **(chosen)**" if r["name"] == chosen else ""
        verdict = "—" if r["name"] == PLAIN else ("yes" if r["qualifies"] else f"no: {r['why_not']}")
        change = "—" if r["name"] == PLAIN else f"{r['delta']:+.4f} [{r['interval'][0]:+.4f}, {r['interval'][1]:+.4f}]"
        lines.append(f"| {r['name']}{mark} | {r['rel']:.4f} | {change} | {r['worst_scene_delta']:+.4f} | "
                     f"{r['scenes_worse']}/{r['scenes']} | {r['cost']:.2f}× | {verdict} |")
    return lines


def run_tune(args: argparse.Namespace) -> int:
    out = Path(args.out)
    check_apart(Path(args.data), out)
    return run_locked(out, lambda: _tune(args, out))  # one run per folder


def _tune(args: argparse.Namespace, out: Path) -> int:
    from ._settings import tta_settings
    from .evaluate import _load, evaluate

    if args.resume and args.overwrite:
        raise CLIError("--resume continues the tune in --out, --overwrite starts anew: give one of them")
    if not (args.max_cost > 0):
        raise CLIError(f"--max-cost must be > 0, got {args.max_cost}")
    model, ckpt = _load(args, device_of(args.device))
    layout = data_layout(Path(args.data)) if Path(args.data).exists() else "folder"
    base, _ = tta_settings(args, ckpt, layout)
    scenes = dataset(args, ckpt["backbone"], need_gt=NEEDS_GT, views=base.model_views, extra_views=0).scenes
    if len(scenes) < MIN_SCENES:  # before any pass
        raise CLIError(f"{args.data} holds {len(scenes)} scene(s) ({', '.join(scenes)}): tune's rule reads the spread "
                       f"of the change over scenes, which needs at least {MIN_SCENES} validation scenes")
    stored = None if ckpt.get("tta") is None else base
    configs = candidates(stored, base)
    results = {}
    main = _dist.is_main()  # under torchrun each pass is split over the processes as eval's; rank 0 scores
    for k, (name, config) in enumerate(configs.items(), 1):
        if main:
            sys.stderr.write(f"tune: [{k}/{len(configs)}] {name}\n")
        folder = out / "candidates" / name.replace(" ", "-")
        resume = _dist.broadcast(args.resume and folder.exists())  # seen before rank 0 makes the folder
        run = argparse.Namespace(**{**vars(args), "out": str(folder), "no_files": True, "func": None,
                                    "resume": resume})
        with contextlib.redirect_stdout(sys.stderr):  # each pass's settings and progress; the table on stdout
            results[name] = evaluate(run, config=config, need_gt=NEEDS_GT)
    if not main:
        return 0
    rows = score(results, args.max_cost, args.every_scene)
    chosen = choose(rows)
    recipe = configs[chosen]
    tuned_on = {"data": str(Path(args.data).resolve()), "image_sizes": image_sizes(results[PLAIN]["samples"])}
    state = {k: v for k, v in ckpt.items() if k not in ("format", "model_sha256", "model", "tta", "tuned_on")}
    write_checkpoint(out / "model.pt", {**state, "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                                        "tta": recipe.to_dict(), "tuned_on": tuned_on})
    said = (f"chosen: {chosen!r}" if chosen != PLAIN else
            "no candidate qualifies: the model is best used without adaptation on these scenes (steps=0)")
    lines = [f"# mvstta tune: {args.checkpoint} on {args.data}", "",
             "Rule: among the candidates whose change in mean rel from plain inference has its 95 % bootstrap "
             "interval over scenes below zero" + (", that make no scene worse in mean" if args.every_scene else "")
             + f" and that take at most {args.max_cost:g}× its median seconds per sample, the lowest mean rel over "
             "scenes. Each candidate in its own pass over every sample, after the plain pass, in this process.", "",
             *table(rows, chosen), "", said + f"; stored in {out / 'model.pt'}, with the validation images' size ("
             + ", ".join(f"{h}x{w}" for h, w in tuned_on["image_sizes"]) + "): mvstta eval says when it serves "
             "images of another size.", ""]
    print("\n".join(lines[4:]))
    write_text_atomic(out / "tune.md", "\n".join(lines))
    write_json(out / "tune.json", {"rule": {"interval_below_zero": True, "no_scene_worse": args.every_scene,
                                            "max_cost": args.max_cost}, "rows": rows,
                                   "chosen": chosen, "recipe": recipe.to_dict(), "tuned_on": tuned_on,
                                   "candidates": {n: c.to_dict() for n, c in configs.items()},
                                   "torch": torch.__version__})
    return 0
