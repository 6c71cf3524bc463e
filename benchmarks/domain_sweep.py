"""Is guarded adaptation worse than the plain model on any shifted domain, at any step size? The step-size sweep of
``adaptation_sweep.py`` per domain, on every reference view of its test scenes; writes docs/adaptation_domains.md
and docs/img/adaptation_domains.png.

    python benchmarks/domain_sweep.py [--work /tmp/mvstta_sweep] [--models meta supervised mvs-meta mvs-supervised]
        [--families stages-armijo6 stages-plain stages-cov cov-armijo6 plain coarse6-cov ...]
        [--alphas 0.001 0.01 0.1 1 10] [--pairs stages-cov:0.01] [--refs 0 1 2 3 4 5 6 7] [--splits test val val2]
        [--page-only] [--ship] [--choose-on val|val2] [--rule mean|interval] [--out docs/adaptation_domains.md]
        [--discussion benchmarks/domain_sweep_discussion.md] [--title TITLE]

``adaptation_sweep.py`` scores reference view 0 of 10 test scenes per domain: 10 samples, too few to tell a domain's
mean change of a few hundredths of rel from scene-to-scene noise. Here every one of a scene's 8 views is a reference
view once (80 samples per domain; intervals are still bootstraps over the 10 scenes, of the paired change of each
scene's mean). Same data, models and settings as ``adaptation_sweep.py`` (its work folder is reused; the MVSNet-cpu
models are trained there as it trains them when they are missing, and so are ``meta-coarse1e-05`` and
``meta-coarse0.0001``, CasMVSNet-cpu meta-trained from the shipped supervised checkpoint with the inner loop of the
coarse adaptation, outer learning rate 1e-5 or 1e-4: ``adaptation_sweep.meta_coarse``); ``--splits val`` scores the
validation scenes the same way, ``--splits val2`` 10 fresh validation scenes per domain (seeds 4000+, rendered
when first asked for). Families, 2 steps over every parameter: for CasMVSNet-cpu (``meta``, ``supervised``)
``stages-armijo6`` - the per-stage photometric loss with the library's guard (coverage check, sufficient decrease
0.5, 6 backtracks) - and ``stages-plain``, the same steps unguarded (the paper's plain SGD), and ``stages-cov``, the
guard the shipped meta checkpoint carries (coverage check, 3 backtracks, no sufficient-decrease condition); for
MVSNet-cpu (``mvs-meta``, ``mvs-supervised``, one stage) ``cov-armijo6`` and ``plain``, the same on the final depth.
And for CasMVSNet-cpu ``coarseK-cov`` (K = 6, 3, 2): K steps of stage 1's regulariser alone on the photometric loss
of stage 1's depth, with the shipped guard (the cheap setting of speed.py: the steps stop after stage 1), and
``coarse6-cov-capT`` (T = 0.003, 0.01, 0.03), the same 6 steps each at most T of its tensor's norm (``max_step``);
for MVSNet-cpu ``cov-capT`` (T = 0.003, 0.01), its 2 steps with the shipped guard and the same bound. A
family is run for the models it applies to, at every ``--alphas`` (and at the alpha of each ``--pairs
FAMILY:ALPHA``, a setting to compare against); ``--out`` and ``--discussion`` write a page of some families on its
own. ``--ship`` stores the setting chosen on the validation scenes of ``--choose-on`` in the shipped meta checkpoint,
by ``--rule`` (``choose``): ``mean``, among the families that make no shifted domain worse in mean at any of their
measured alphas, the meta-trained model's setting with the lowest mean rel; ``interval``, the same among the
families that also keep every domain's interval at or below zero at every alpha of ``--alphas`` (if there is one).
Results are cached per model, setting and domain in WORK, so an interrupted run continues; the page lists what was
measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import shlex
import statistics
import sys
import textwrap
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import adaptation_sweep  # noqa: E402
from adaptation_page import SHIFTED, TITLES, mean_over, paired, scene_means  # noqa: E402
from adaptation_sweep import ARMIJO, COARSE, COMMANDS, STAGES, cfg, evaluate, make_data, mvsnet_models  # noqa: E402
from run_experiments import fmt  # noqa: E402

from mvstta import TTAConfig  # noqa: E402
from mvstta.models import shipped_checkpoint, tta_config  # noqa: E402
from mvstta.models.registry import read_checkpoint  # noqa: E402

#: outer learning rates of the meta-training aligned with the coarse adaptation (adaptation_sweep.meta_coarse)
COARSE_BETAS = (1e-5, 1e-4)
TITLES.update({f"meta-coarse{b:g}": f"meta-trained for the coarse adaptation (β = {b:g}), CasMVSNet-cpu"
               for b in COARSE_BETAS})

MODELS = {"meta": "casmvsnet-cpu-meta", "supervised": "casmvsnet-cpu-baseline",
          "mvs-meta": None, "mvs-supervised": None,  # MVSNet-cpu: trained in WORK (adaptation_sweep.mvsnet_models)
          **{f"meta-coarse{b:g}": None for b in COARSE_BETAS}}  # trained in WORK (adaptation_sweep.meta_coarse)
CASCADES = ("meta", "supervised", *(f"meta-coarse{b:g}" for b in COARSE_BETAS))
GUARD6 = dict(max_coverage_drop=0.01, sufficient_decrease=ARMIJO, backtracks=6)
COV = dict(max_coverage_drop=0.01, backtracks=3)  # the shipped meta checkpoint's guard
# family: (plot style, legend, TTAConfig fields, whether it is for the cascade models or for MVSNet-cpu)
FAMILIES = {
    "stages-armijo6": ("s-", "guarded (coverage + sufficient decrease, 6 backtracks)",
                       dict(photo_stages=STAGES, **GUARD6), True),
    "stages-plain": ("o--", "plain SGD (no guard)", dict(photo_stages=STAGES, guard=False), True),
    "stages-cov": ("^:", "the shipped meta checkpoint's guard (coverage, 3 backtracks, no sufficient decrease)",
                   dict(photo_stages=STAGES, **COV), True),
    "cov-armijo6": ("s-", "guarded (coverage + sufficient decrease, 6 backtracks)", GUARD6, False),
    "plain": ("o--", "plain SGD (no guard)", dict(guard=False), False),
    **{f"coarse{k}-cov": (mark, f"coarse: stage 1's regulariser on stage 1's depth, {k} steps, the shipped guard",
                          dict(**COARSE, steps=k, **COV), True)
       for k, mark in ((6, "D-."), (3, "v-."), (2, "x-."))},
    **{f"coarse6-cov-cap{t:g}": (mark, f"coarse, 6 steps, the shipped guard, each step at most {t:g} of its tensor's "
                                 "norm (max_step)", dict(**COARSE, steps=6, **COV, max_step=t), True)
       for t, mark in ((0.01, "P-"), (0.003, "*-"), (0.03, "h-"))},
    **{f"cov-cap{t:g}": (mark, f"the shipped guard, each step at most {t:g} of its tensor's norm (max_step)",
                         dict(**COV, max_step=t), False)
       for t, mark in ((0.01, "P-"), (0.003, "*-"))},
}
DOMAIN_COLOURS = {"weak_texture": "tab:blue", "lighting": "tab:orange", "outdoor": "tab:green", "noisy": "tab:red"}


def config(family: str, alpha: float) -> TTAConfig:
    """2 steps over every parameter (unless the family says otherwise), N = 3, 2 extra source views; the family's
    loss and guard."""
    return cfg(lr=alpha, **FAMILIES[family][2])


def shipped_is(family: str, alpha: float) -> bool:
    """Whether the shipped meta checkpoint adapts, per sample, as ``config(family, alpha)`` does."""
    ours = tta_config(read_checkpoint(shipped_checkpoint(MODELS["meta"])))
    return dataclasses.replace(ours, scene_samples=None, episodic=True) == config(family, alpha)


def shipped_among(cells: list[tuple[str, float]]) -> tuple[str, float] | None:
    """The setting of ``cells`` the shipped meta checkpoint adapts with (per sample), if one is."""
    return next((c for c in cells if applies(c[0], "meta") and shipped_is(*c)), None)


def choose(results: dict, cells: list[tuple[str, float]], split: str = "val", rule: str = "mean",
           alphas: list[float] = ()) -> tuple[str, float] | None:
    """The meta-trained model's setting chosen on ``split``'s scenes. Candidates: the families that make no shifted
    domain worse in mean at any of their measured alphas (a step size that transfers, not one lucky alpha).
    ``rule="mean"``: the candidate setting with the lowest mean rel. ``rule="interval"``: the same among the
    candidate families measured at every alpha of ``alphas`` whose every domain's 95 % interval lies at or below
    zero at every one of them (the worst domain helped beyond the scene-to-scene spread, whatever the step size),
    falling back to ``"mean"`` over all candidates when no family is such."""
    none = results.get((split, "meta", "none", None))
    measured = {c: res for c in cells if (res := results.get((split, "meta", *c))) is not None}
    deltas = {c: domain_deltas(res, none) for c, res in measured.items()}
    harmless = {c for c, d in deltas.items() if max(v[0] for v in d.values()) <= 0}
    ok = [c for c in measured if all(d in harmless for d in measured if d[0] == c[0])]
    if rule == "interval":
        clear = [c for c in ok if all((c[0], a) in measured and max(v[2] for v in deltas[(c[0], a)].values()) <= 0
                                      for a in alphas)]
        ok = clear or ok
    return min(ok, key=lambda c: mean_over(measured[c])) if ok else None


RULES = {"mean": "among the families that make no shifted domain worse in mean at any of their measured α, the "
                 "meta-trained model's setting with the lowest mean rel",
         "interval": "among the families measured at every α of `--alphas` that make no shifted domain worse in "
                     "mean at any α and keep every domain's 95 % interval at or below zero at every α, the "
                     "meta-trained model's setting with the lowest mean rel; if no family is such, the same among "
                     "the families that make no domain worse in mean"}

SPLIT_TITLES = {"test": "Test scenes (seeds 3000+)", "val": "Validation scenes (seeds 2000+, 5 per domain)",
                "val2": "Fresh validation scenes (seeds 4000+, 10 per domain)"}


def settings(families: list[str], alphas: list[float], pairs: list[tuple[str, float]]) -> list[tuple[str, float]]:
    """The (family, alpha) settings of a run: every family at every alpha, then each extra pair."""
    out = [(f, a) for f in families for a in alphas]
    return out + [p for p in pairs if p not in out]


def pair(text: str) -> tuple[str, float]:
    """``FAMILY:ALPHA`` of ``--pairs``."""
    fam, _, alpha = text.partition(":")
    if fam not in FAMILIES or not alpha:
        raise argparse.ArgumentTypeError(f"{text!r}: expected FAMILY:ALPHA with FAMILY one of {', '.join(FAMILIES)}")
    return fam, float(alpha)


def applies(family: str, model: str) -> bool:
    return FAMILIES[family][3] == (model in CASCADES)


def steps_per_sample(res: dict) -> str:
    """``rejected / kept`` candidates per sample over the shifted domains (a rejected one costs a forward)."""
    return " / ".join(f"{statistics.fmean(r[k] for d in SHIFTED for r in res[d]):.2f}" for k in ("rejected", "steps"))


def on_view(res: dict, ref: int) -> dict:
    """Each domain's samples with that reference view alone (as adaptation.md scores)."""
    return {d: [x for x in res[d] if x["ref_view"] == ref] for d in SHIFTED}


def domain_deltas(res: dict, none: dict) -> dict[str, tuple[float, float, float]]:
    """Per shifted domain, the paired change of mean rel against no adaptation with its interval."""
    return {d: paired(res, none, [d]) for d in SHIFTED}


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
    legend = 0.5 if cols > 1 else 0.8  # inches for the legend (one panel: a family's legend in two lines)
    height = 3.6 * rows + legend + 0.1
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, height), squeeze=False)
    families = list(dict.fromkeys(f for f, _ in cells))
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
    handles = [Line2D([], [], color=c, label=d) for d, c in DOMAIN_COLOURS.items()]
    styles = {FAMILIES[f][:2] for f in families  # the families with a point on some panel
              if any(("test", m, f, a) in results for m in models for g, a in cells if g == f)}
    wrap = 48 if cols == 1 else 200
    handles += [Line2D([], [], color="gray", ls=st[1:], marker=st[0], label=textwrap.fill(label, wrap))
                for st, label in sorted(styles)]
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
        plot(ROOT / "docs" / "img" / f"{out.stem}.png", results, tested, cells)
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/mvstta_sweep", type=Path)
    ap.add_argument("--models", nargs="+", default=["meta", "supervised", "mvs-meta", "mvs-supervised"],
                    choices=list(MODELS))
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    ap.add_argument("--alphas", nargs="+", type=float, default=[0.001, 0.01, 0.1, 1.0, 10.0])
    ap.add_argument("--pairs", nargs="+", type=pair, default=[], metavar="FAMILY:ALPHA",
                    help="settings to compare against, beyond every family at every alpha")
    ap.add_argument("--refs", nargs="+", type=int, default=list(range(8)))
    ap.add_argument("--splits", nargs="+", default=["test"], choices=list(SPLIT_TITLES))
    ap.add_argument("--choose-on", default="val", choices=["val", "val2"],
                    help="the validation scenes the setting is chosen on (val2: fresh ones, seeds 4000+)")
    ap.add_argument("--rule", default="mean", choices=list(RULES), help="how the setting is chosen (see choose)")
    ap.add_argument("--page-only", action="store_true", help="write the page from what is cached, run nothing new")
    ap.add_argument("--ship", action="store_true", help="store the setting chosen on validation in the shipped meta "
                    "checkpoint (per sample: scene_adaptation.py --ship chooses per-scene settings for it)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "adaptation_domains.md",
                    help="the page (its plot: docs/img/<its name>.png)")
    ap.add_argument("--discussion", type=Path, default=ROOT / "benchmarks" / "domain_sweep_discussion.md",
                    help="the reading appended to the page")
    ap.add_argument("--title", default="Adaptation per domain: every reference view of the test scenes")
    args = ap.parse_args()
    started = time.perf_counter()
    torch.manual_seed(0)
    make_data(args.work, ("train", "val", "test", *(s for s in args.splits if s == "val2")))
    refs = tuple(args.refs)
    tag = "refs" + "".join(map(str, refs))
    results: dict = {}

    ckpts = dict(MODELS)
    if any(m not in CASCADES for m in args.models):  # trains them when missing (not with --page-only)
        ckpts.update(mvsnet_models(args.work, train=not args.page_only))
    for b in COARSE_BETAS:
        if f"meta-coarse{b:g}" in args.models:
            ckpts[f"meta-coarse{b:g}"] = adaptation_sweep.meta_coarse(args.work, b, train=not args.page_only)

    def run(split: str, m: str, fam: str, a: float | None) -> None:
        name = f"domains_{m}_{fam}_{a:g}_{tag}" if a is not None else f"domains_{m}_none_{tag}"
        cache = args.work / "sweep" / name / split
        if args.page_only and not all((cache / f"{d}.json").is_file() for d in SHIFTED):
            return
        conf = config(fam, a) if a is not None else None
        results[(split, m, fam, a)] = {d: evaluate(args.work, name, ckpts[m], split, d, conf, refs)
                                       for d in SHIFTED}

    cells = settings(args.families, args.alphas, args.pairs)
    for split in args.splits:
        for m in args.models:  # in the order given: the guarded family first, it is what the page is about
            run(split, m, "none", None)
            for fam, a in [c for c in cells if applies(c[0], m)]:
                run(split, m, fam, a)
    models = [m for m in args.models if any((s, m, "none", None) in results for s in SPLIT_TITLES)]
    if args.ship and (chosen := choose(results, cells, args.choose_on, args.rule, args.alphas)) is not None:
        from adaptation_sweep import ship

        # per sample (episodic, no scene_samples): per-scene settings were chosen for another setting, and
        # scene_adaptation.py --ship chooses them again for this one
        ship(MODELS["meta"], config(*chosen))
    command = "python benchmarks/domain_sweep.py " + shlex.join(a for a in sys.argv[1:] if a != "--page-only")
    write_page(results, models, cells, refs, time.perf_counter() - started, command.strip(),
               args.work, args.out, args.discussion, args.title, args.choose_on, args.rule, args.alphas)


if __name__ == "__main__":
    main()
