"""The page ``domain_sweep.py`` writes: per-domain tables for each split, the settings against the shipped one,
the chosen setting, and the plot."""

from __future__ import annotations

import datetime
import os
import platform
import statistics
import sys
import textwrap
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from adaptation_page import SHIFTED, TITLES, mean_over, paired, scene_means  # noqa: E402
from adaptation_sweep import COMMANDS  # noqa: E402
from domain_families import FAMILIES, RULES, SPLIT_TITLES, applies, choose, domain_deltas, shipped_among  # noqa: E402
from run_experiments import fmt  # noqa: E402

DOMAIN_COLOURS = {"weak_texture": "tab:blue", "lighting": "tab:orange", "outdoor": "tab:green", "noisy": "tab:red"}


def steps_per_sample(res: dict) -> str:
    """``rejected / kept`` candidates per sample over the shifted domains (a rejected one costs a forward)."""
    return " / ".join(f"{statistics.fmean(r[k] for d in SHIFTED for r in res[d]):.2f}" for k in ("rejected", "steps"))


def on_view(res: dict, ref: int) -> dict:
    """Each domain's samples with that reference view alone (as adaptation.md scores)."""
    return {d: [x for x in res[d] if x["ref_view"] == ref] for d in SHIFTED}


def worst_on_one_view(res: dict, none: dict, ref: int) -> str:
    """The largest domain mean change over that reference view's samples alone."""
    deltas = {d: v[0] for d, v in domain_deltas(on_view(res, ref), on_view(none, ref)).items()}
    d = max(deltas, key=deltas.get)
    return f"{deltas[d]:+.3f} ({d})"


def section(split: str, m: str, results: dict, cells: list[tuple[str, float]], refs: tuple[int, ...]) -> list[str]:
    none = results[(split, m, "none", None)]
    n = sum(len(none[d]) for d in SHIFTED) // len(SHIFTED)
    L = [f"### {TITLES[m]}", "", f"No adaptation: mean rel {mean_over(none):.3f} ({n} samples per domain: "
         f"{len(scene_means(none[SHIFTED[0]]))} scenes × {len(refs)} reference views); per domain "
         + ", ".join(f"{d} {statistics.fmean(scene_means(none[d]).values()):.3f}" for d in SHIFTED)
         + f"; view {refs[0]} only (as adaptation.md scores): "
         f"{mean_over(on_view(none, refs[0])):.3f}.", "",
         "| family | α | mean rel | Δ vs no adaptation | " + " | ".join(f"Δ {d}" for d in SHIFTED)
         + f" | worst domain Δ (mean) | domains worse in mean | worst domain Δ, view {refs[0]} only | "
         "rejected / kept steps per sample |",
         "|---" * (8 + len(SHIFTED)) + "|"]
    missing = {}
    for fam, a in [c for c in cells if applies(c[0], m)]:
        res = results.get((split, m, fam, a))
        if res is None:
            missing.setdefault(fam, []).append(f"{a:g}")
            continue
        deltas = domain_deltas(res, none)
        worse = [d for d in SHIFTED if deltas[d][0] > 0]
        L.append(f"| {fam} | {a:g} | {mean_over(res):.3f} | {fmt(paired(res, none), 3)} | "
                 + " | ".join(fmt(deltas[d], 3) for d in SHIFTED)
                 + f" | {max(v[0] for v in deltas.values()):+.3f} | {', '.join(worse) or 'none'} | "
                 f"{worst_on_one_view(res, none, refs[0])} | {steps_per_sample(res)} |")
    if missing:
        L += ["", "Not measured: " + "; ".join(f"`{f}` at α = {', '.join(v)}" for f, v in missing.items()) + "."]
    return L + [""]


def selection(split: str, m: str, results: dict, family: str, alphas: list[float], pivot: float) -> list[str]:
    """Per domain: the samples that keep a step at alpha = ``pivot`` (where nearly every candidate is rejected)
    against the others, each group's mean change at every alpha: is a harm at ``pivot`` the step size's, or the
    samples' whose steps are kept there?"""
    none = results[(split, m, "none", None)]
    at = results.get((split, m, family, pivot))
    shown = [a for a in alphas if (split, m, family, a) in results and a <= pivot]
    if at is None or len(shown) < 2:
        return []

    def key(r: dict) -> tuple:
        return r["scene"], r["ref_view"]

    L = [f"#### {TITLES[m]}: the samples that keep a step at α = {pivot:g}", "",
         f"`{family}`. Mean change of rel (per sample) over the samples of a domain that keep at least one step "
         f"at α = {pivot:g} (*kept*), and over its other samples (*rest*; at α = {pivot:g} they are the plain "
         "model's), at each α.", "",
         f"| domain | samples kept at α = {pivot:g} | " + " | ".join(f"kept, α = {a:g}" for a in shown) + " | "
         + " | ".join(f"rest, α = {a:g}" for a in shown[:-1]) + " |",
         "|---" * (1 + 2 * len(shown)) + "|"]
    for d in SHIFTED:
        base = {key(r): r["rel"] for r in none[d]}
        kept = {key(r) for r in at[d] if r["steps"] > 0}
        change = {a: {key(r): r["rel"] - base[key(r)] for r in results[(split, m, family, a)][d]} for a in shown}

        def mean(a: float, group: set, change: dict = change) -> str:
            return f"{statistics.fmean(change[a][k] for k in group):+.3f}" if group else ""

        rest = set(base) - kept
        L.append(f"| {d} | {len(kept)} of {len(base)} | " + " | ".join(mean(a, kept) for a in shown) + " | "
                 + " | ".join(mean(a, rest) for a in shown[:-1]) + " |")
    return L + [""]


def against_shipped(split: str, m: str, results: dict, cells: list[tuple[str, float]],
                    shipped: tuple[str, float], others: list[str] = ()) -> list[str]:
    """Every measured setting against the shipped checkpoint's (``shipped``: family, alpha) on the same samples:
    would scoring every view of the validation scenes have chosen differently, and by how much? ``others``: further
    cascade models (meta-trained here) whose settings are compared with the same shipped model and setting."""
    ref = results.get((split, m, *shipped))
    if ref is None:
        return []
    L = [f"#### {TITLES[m]}: each setting against the shipped one (`{shipped[0]}`, α = {shipped[1]:g})", "",
         "Δ: paired change of mean rel over the shifted domains against the shipped setting (95 % bootstrap "
         "interval over scenes); the worst domain against no adaptation; forwards of rejected candidates per "
         "sample (each costs about one plain inference).", "",
         "| model | family | α | mean rel | Δ vs shipped | worst domain Δ vs no adaptation | rejected / kept steps "
         "per sample |",
         "|---|---|---|---|---|---|---|"]
    for model in (m, *others):
        none = results[(split, model, "none", None)]
        L.append(f"| {model} | none | | {mean_over(none):.3f} | {fmt(paired(none, ref), 3)} | | |")
        for fam, a in [c for c in cells if applies(c[0], model)]:
            res = results.get((split, model, fam, a))
            if res is None:
                continue
            worst = max(v[0] for v in domain_deltas(res, none).values())
            L.append(f"| {model} | {fam} | {a:g} | {mean_over(res):.3f} | "
                     + ("(shipped)" if (model, fam, a) == (m, *shipped) else fmt(paired(res, ref), 3))
                     + f" | {worst:+.3f} | {steps_per_sample(res)} |")
    return L + [""]


def plot(path: Path, results: dict, models: list[str], cells: list[tuple[str, float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    cols = min(len(models), 2)
    rows = -(-len(models) // cols)
    families = list(dict.fromkeys(f for f, _ in cells))
    handles = [Line2D([], [], color=c, label=d) for d, c in DOMAIN_COLOURS.items()]
    styles = {FAMILIES[f][:2] for f in families  # the families with a point on some panel
              if any(("test", m, f, a) in results for m in models for g, a in cells if g == f)}
    wrap = 48 if cols == 1 else 200
    handles += [Line2D([], [], color="gray", ls=st[1:], marker=st[0], label=textwrap.fill(label, wrap))
                for st, label in sorted(styles)]
    # inches for the legend: one row of single lines under several panels; under one panel the families' wrapped
    # labels stacked in the second column (about 0.12 inch a line at 7 points, with a gap between entries)
    legend = 0.5 if cols > 1 else 0.2 + 0.12 * max(
        len(DOMAIN_COLOURS), sum(h.get_label().count("\n") + 1.4 for h in handles[len(DOMAIN_COLOURS):]))
    height = 3.6 * rows + legend + 0.1
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, height), squeeze=False)
    alphas = [a for _, a in cells]
    for ax, m in zip(axes.flat, models):
        none = results[("test", m, "none", None)]
        for fam in [f for f in families if applies(f, m)]:
            pts = sorted(a for f, a in cells if f == fam and ("test", m, fam, a) in results)
            for d in SHIFTED:
                ys = [paired(results[("test", m, fam, a)], none, [d])[0] for a in pts]
                ax.plot(pts, ys, FAMILIES[fam][0], color=DOMAIN_COLOURS[d], ms=4)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlim(min(alphas) / 2, max(alphas) * 2)
        ax.set_yscale("symlog", linthresh=0.1)  # linear within ±0.1 rel, where "worse in mean" is decided
        ax.margins(y=0.15)
        ax.set_xlabel("α", fontsize=8)
        ax.set_ylabel("Δ mean rel vs no adaptation (%, symlog)", fontsize=8)
        ax.set_title(TITLES[m], fontsize=9)
    for ax in list(axes.flat)[len(models):]:
        ax.set_visible(False)
    fig.legend(handles=handles, loc="lower center", ncol=3 if cols > 1 else 2, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, legend / height, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_page(results: dict, models: list[str], cells: list[tuple[str, float]], refs: tuple[int, ...],
               seconds: float, command: str, work: Path, out: Path, discussion: Path,
               title: str = "Adaptation per domain: every reference view of the test scenes",
               choose_on: str = "val", rule: str = "mean", alphas: list[float] = ()) -> None:
    families = list(dict.fromkeys(f for f, _ in cells))
    tested = [m for m in models if ("test", m, "none", None) in results]
    if tested:
        plot(out.parent / "img" / f"{out.stem}.png", results, tested, cells)  # beside the page, as it links it
    day = datetime.date.today().isoformat()
    L = [f"# {title}", "",
         f"Generated by `{command}` on {day}, {platform.machine()}, {os.cpu_count()} CPU cores, torch "
         f"{torch.__version__} ({seconds / 60:.0f} min in this run; cached evaluations are reused). The data and "
         "models of [adaptation.md](adaptation.md): the four shifted procedural domains, 10 test scenes per domain "
         "(seeds 3000+), 96×128 images, N = 3 views for the model and 4 source views for the loss. Families: "
         + "; ".join(f"`{f}`: {FAMILIES[f][1]}" for f in families) + ". Unless a family says otherwise, 2 "
         "adaptation steps over every parameter, guarded as the library's defaults (coverage check, sufficient "
         "decrease 0.5, 6 backtracks: `…armijo6`), as the shipped meta checkpoint (`…-cov`: coverage check, 3 "
         "backtracks, no sufficient-decrease condition) or plain; for CasMVSNet-cpu of the per-stage photometric "
         "loss (`photo_stages=['stage1', 'stage2', 'stage3']`, the shipped checkpoint's loss until the coarse "
         "setting: families `stages-…`), for MVSNet-cpu (one stage) of the final depth's. adaptation.md scores "
         "reference view 0 of each scene; "
         f"here each of views {', '.join(map(str, refs))} is the reference once. Δ: change of mean rel (%) against "
         "the same model without adaptation, with a 95 % bootstrap interval over scenes of the paired change of "
         "each scene's mean; *worse in mean*: Δ above zero, whatever its interval.", "",
         f"![per domain](img/{out.stem}.png)", ""]
    for split, title in SPLIT_TITLES.items():
        shown = [m for m in models if (split, m, "none", None) in results]
        if shown:
            L += [f"## {title}", ""]
        for m in shown:
            L += section(split, m, results, cells, refs)
        shipped = shipped_among(cells)
        if "meta" in shown and shipped is not None:
            L += against_shipped(split, "meta", results, cells, shipped,
                                 [m for m in shown if m.startswith("meta-coarse")])
        if split == choose_on and "meta" in shown:
            c = choose(results, cells, split, rule, alphas)
            L += [f"Chosen on these scenes (`--ship`, `--rule {rule}`: {RULES[rule]}): "
                  + (f"`{c[0]}` at α = {c[1]:g}." if c else "none."), ""]
        if split == "test":
            for m in shown:
                guarded = [f for f in families if applies(f, m) and "armijo" in f]
                L += selection(split, m, results, guarded[0], [a for f, a in cells if f == guarded[0]], 1.0) \
                    if guarded else []
    if discussion.is_file():  # the reading, written by hand after a run
        L += [discussion.read_text().strip(), ""]
    L += ["Commands run for the data and the models trained here (WORK is `--work`; `meta` and `supervised` are the "
          "shipped checkpoints):", "", "```",
          *[c.replace(str(work), "WORK").replace(str(ROOT) + "/", "") for c in COMMANDS], "```", ""]
    out.write_text("\n".join(L))
