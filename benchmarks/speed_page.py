"""The page of ``benchmarks/speed.py`` (docs/records/speed.md): statistics of its per-sample rows, the tables and
the text."""

from __future__ import annotations

import datetime
import platform
import shlex
import statistics
import sys
from pathlib import Path

import torch
from adaptation_page import SHIFTED, describe, scene_means
from run_experiments import bootstrap, fmt

from mvstta.adaptation.task import adaptation_size

ROOT = Path(__file__).resolve().parents[1]


def overrides(name: str) -> dict:
    """The TTAConfig fields (or the wrapper's runtime options) a variant of the shipped setting changes:
    ``"shipped, steps=4, adapt_scale=0.7, onednn_backward=True"`` -> ``{"steps": 4, "adapt_scale": 0.7,
    "onednn_backward": True}`` (``"shipped"``: none)."""
    out: dict = {}
    for part in name.split(", ")[1:]:
        key, value = part.split("=", 1)
        if value in ("True", "False"):
            out[key] = value == "True"
            continue
        try:
            out[key] = int(value) if value.isdigit() else float(value)
        except ValueError:  # e.g. params=^cost_regularization\.0\.prob\.
            out[key] = value
    return out


def adapted_scale(name: str) -> float:
    """The ``adapt_scale`` of a row (``"0.5"``, a shipped variant's ``adapt_scale=``; 1 otherwise)."""
    if name[0].isdigit():
        return float(name)
    return float(overrides(name).get("adapt_scale", 1.0)) if name.startswith("shipped") else 1.0


def flat(rows: dict[str, list[dict]], name: str, key: str = "rel") -> dict[str, list[dict]]:
    return {p: [{"scene": r["scene"], key: r[name][key]} for r in rs] for p, rs in rows.items()}


def gain(rows: dict[str, list[dict]], name: str) -> tuple[float, float, float]:
    """Paired change of rel against the plain model, scene bootstrap over the shifted domains."""
    vals = []
    for p in SHIFTED:
        a, b = scene_means(flat(rows, name)[p]), scene_means(flat(rows, "plain")[p])
        vals += [a[s] - b[s] for s in a]
    return bootstrap(vals)


def mean_rel(rows: dict[str, list[dict]], name: str, preset: str | None = None) -> float:
    presets = [preset] if preset else SHIFTED
    return statistics.fmean(statistics.fmean(scene_means(flat(rows, name)[p]).values()) for p in presets)


def time_ratio(rows: dict[str, list[dict]], name: str) -> float:
    """Sum of the setting's seconds over the sum of the plain model's, on the same samples."""
    every = [r for rs in rows.values() for r in rs]  # a setting timed in a pass of its own has its own plain time
    return sum(r[name]["seconds"] for r in every) / sum(
        r[name]["plain_seconds"] if "plain_seconds" in r[name] else r["plain"]["seconds"] for r in every)


def table(rows: dict[str, list[dict]], names: list[str], size: tuple[int, int], full_gain: float) -> list[str]:
    lines = ["| adaptation | adapted at | rel | Δ rel vs plain | share of full-resolution gain | worst domain Δ "
             "| time / plain | s / sample | rejected steps |", "|---|---|---|---|---|---|---|---|---|"]
    for n in names:
        every = [r for rs in rows.values() for r in rs]
        sec = statistics.fmean(r[n]["seconds"] for r in every)
        if n == "plain":
            lines.append(f"| none | | {mean_rel(rows, n):.3f} | | | | 1.00 | {sec:.3f} | |")
            continue
        g = gain(rows, n)
        worst = max(mean_rel(rows, n, p) - mean_rel(rows, "plain", p) for p in SHIFTED)
        h, w = adaptation_size(size, adapted_scale(n), 32)
        detail = {"last": " (last regulariser, final depth)", "coarse": " (stage-1 regulariser, stage-1 depth)",
                  "shipped": " (the meta checkpoint's own setting, timed in a pass of its own)"
                  if n == "shipped" else " (the shipped setting but for these fields, in a pass of its own)"}
        name = (label(n) + next((v for k, v in detail.items() if n.startswith(k)), "")).replace("|", "\\|")
        share = g[0] / full_gain if full_gain < 0 else float("nan")
        rej = statistics.fmean(r[n]["rejected"] for r in every)
        lines.append(f"| {name} | {h}×{w} | {mean_rel(rows, n):.3f} | {fmt(g, 3)} | {share:.0%} "
                     f"| {worst:+.3f} | {time_ratio(rows, n):.2f} | {sec:.3f} | {rej:.2f} |")
    return lines


def label(name: str) -> str:
    """``adapt_scale 0.5``, ``coarse 6 steps``, ``coarse 6 steps, no stop``, ``last``."""
    if name[0].isdigit():
        return f"adapt_scale {name}"
    if name.startswith("shipped"):
        return name
    if name.startswith("coarse"):
        k, *rest = name.split(", ")
        return ", ".join([f"{k} steps", *rest])
    return name



def write_page(args, sizes, names, results, chosen, compiled, reference, shipped, repeats=None) -> None:
    """docs/records/speed.md (``args.out``); ``reference``: the wrapper of full-resolution adaptation; ``shipped``: the
    shipped setting's;
    ``repeats``: per (size, split) the shipped setting's *time / plain* in further passes."""
    minutes = sum(r[n]["seconds"] for rows in results.values() for rs in rows.values() for r in rs
                  for n in names) / 60
    words, shipped_words = describe(reference.config, reference.runtime), describe(shipped.config, shipped.runtime)
    lines = [
        f"# {args.title}",
        "",
        f"Generated by `python benchmarks/speed.py {shlex.join(sys.argv[1:])}` on "
        f"{datetime.date.today()}, {platform.machine()}, 2 CPU cores (`torch.set_num_threads(2)`), torch "
        f"{torch.__version__}, {minutes:.0f} min of timed calls. Model: the shipped "
        f"meta-trained CasMVSNet-cpu; full-resolution adaptation: {words} (the checkpoint's guard; "
        "what it carried until `--ship` stored the setting chosen here)"
        + (", `adapt_scale` varied; " if len(args.scales) > 1 else "; ")
        + ("the same settings with only stage 1's regulariser adapting, scored on stage 1's "
           "depth (`params='^cost_regularization\\.0\\.'`, `photo_stages=['stage1']`: *coarse*, with "
           f"{', '.join(map(str, args.coarse_steps))} steps; the steps stop after stage 1, the prediction runs the "
           "whole model; the most steps also without stopping, *no stop*); " if args.coarse_steps else "")
        + "the v0.1 setting (last regulariser, "
        "final depth), with and without computing the features and stages 1–2 once (*no split*)"
        + (f"; *shipped*: the meta checkpoint's own per-sample setting now ({shipped_words}), timed "
           "against plain inference in a pass of its own over the same samples" if args.shipped else "")
        + ("; *shipped, FIELD=VALUE*: the same with those fields changed, each in a pass of its own"
           if args.shipped and args.variants else "")
        + ". Scenes: the "
        "four shifted procedural domains, 5 validation (seeds 2000+) and 10 "
        "test scenes (seeds 3000+) per domain, reference view 0, rendered at each size. Every sample runs the "
        "plain model and then each setting, one after the other, so *time / plain* is a ratio measured side by "
        "side (sum of seconds over the same samples). Intervals: 95 % bootstrap over scenes of the paired "
        "change against the plain model. The setting is chosen on the validation scenes among "
        + ", ".join(["the scales"] + (["the coarse settings"] if args.coarse_steps else [])
                    + (["the shipped setting and its variants"] if args.shipped and args.variants else []))
        + " (the cheapest whose gain is at least 90 % of full-resolution adaptation's at every size).",
        "",
    ]
    for size in sizes:
        for split in ("test", "val"):
            rows = results[size, split]
            full = gain(rows, names[1])[0]
            lines += [f"## {size[0]}×{size[1]}, {'test' if split == 'test' else 'validation'} scenes", ""]
            lines += table(rows, names, size, full) + [""]
    lines += [f"Chosen on validation: `{label(chosen)}`" + ("." if args.ship else " (stored in the shipped checkpoint "
              "only by `--ship`, which this run did not use).") , ""]
    if repeats:
        lines += repeat_table(results, repeats) + [""]
    if compiled is not None:
        (h, w), c = compiled
        lines += [f"**`torch.compile`** (`benchmarks/speed.py --compile`: the model compiled with inductor, static "
                  f"shapes, inside the wrapper with the settings above; {h}×{w}, lighting test scenes): first call "
                  f"{c['compiled_first_call']:.0f} s (eager {c['eager_first_call']:.2f} s), then, alternating sample "
                  f"by sample over {c['timed_calls']} calls each, a median of {c['compiled_per_sample']:.3f} s "
                  f"({c['compiled_min_max'][0]:.3f}–{c['compiled_min_max'][1]:.3f}) per sample against "
                  f"{c['eager_per_sample']:.3f} s ({c['eager_min_max'][0]:.3f}–{c['eager_min_max'][1]:.3f}) eager "
                  f"(×{c['compiled_per_sample'] / c['eager_per_sample']:.2f}).", ""]
    if args.discussion.is_file():
        lines += [args.discussion.read_text().strip(), ""]
    lines += ["Commands run for the data:", "", "```", *sorted(set(run_commands())), "```", ""]
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}; chosen {label(chosen)}")


def repeat_table(results, repeats) -> list[str]:
    """Markdown lines: the shipped setting's *time / plain* in its pass above and in each further pass."""
    n = len(next(iter(repeats.values())))
    lines = [f"**The shipped setting's ratio from pass to pass** (`--repeat-shipped {n}`: its pass timed {n} more "
             "times, one after another, each against plain inference on the same samples; the ratio's sum of "
             "seconds over every shifted domain):", "",
             "| size | scenes | time / plain, pass above | further passes | median (min–max) of all |",
             "|---|---|---|---|---|"]
    for (size, split), more in repeats.items():
        first = time_ratio(results[size, split], "shipped")
        every = sorted([first, *more])
        lines.append(f"| {size[0]}×{size[1]} | {'test' if split == 'test' else 'validation'} | {first:.2f} | "
                     + ", ".join(f"{r:.2f}" for r in more)
                     + f" | {statistics.median(every):.2f} ({every[0]:.2f}–{every[-1]:.2f}) |")
    return lines


def run_commands() -> list[str]:
    from adaptation_sweep import COMMANDS

    return COMMANDS


