"""The page of ``adaptation_sweep.py`` (docs/records/adaptation.md and its figure) and the statistics it reports: means
over scenes, paired bootstrap intervals, the validation choice."""

from __future__ import annotations

import datetime
import os
import platform
import statistics
from pathlib import Path

import torch
from run_experiments import bootstrap, fmt

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ["train", "weak_texture", "lighting", "outdoor", "noisy"]
SHIFTED = PRESETS[1:]


def describe(cfg, runtime: dict | None = None) -> str:
    """A TTAConfig's adaptation in words, for a page: ``2 guarded steps, lr 0.01, all parameters, per-stage
    photometric loss over 3 + 2 views`` (and, by the wrapper's ``runtime`` options, whether the backward passes
    run on oneDNN; ``None``: PyTorch's)."""
    runtime = runtime_dict(runtime)
    params = "all parameters" if cfg.params is None else f"parameters `{cfg.params}`"
    stages = cfg.photo_stages or []
    loss = ("per-stage photometric loss" if len(stages) > 1 else f"photometric loss of {stages[0]}'s depth"
            if stages else "photometric loss of the final depth")
    bound = f", each step at most {cfg.max_step:g} of its tensor's norm" if cfg.max_step is not None else ""
    backward = ", the 3-D convolutions' backward passes on oneDNN" if runtime.get("onednn_backward") else ""
    backward += ", the steps' forward passes on oneDNN" if runtime.get("onednn_forward") else ""
    return (f"{cfg.steps} {'guarded' if cfg.guard else 'plain'} steps, lr {cfg.lr:g}{bound}, {params}, {loss} over "
            f"{cfg.model_views} + {cfg.photo_views} views{backward}")


def setting_key(config, runtime: dict | None = None) -> str:
    """A short name of an adaptation setting (a ``TTAConfig`` and the wrapper's ``runtime`` options, ``None``:
    PyTorch's dispatch), for a cache's folder or file: rows measured with one setting are never read back for
    another. Fields added since at their defaults (``LATER_FIELDS``) are left out, so that a setting measured
    before they existed keeps its key."""
    import hashlib
    import json

    merged = {**flat_config(config), "onednn_backward": False, "onednn_forward": False, **runtime_dict(runtime)}
    fields = {k: v for k, v in merged.items() if k not in LATER_FIELDS or LATER_FIELDS[k] != v}
    return hashlib.sha1(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()[:10]


#: TTAConfig fields (and runtime options) added after settings were measured and cached, with their defaults
LATER_FIELDS = {"onednn_forward": False, "adapt_depths": 1.0, "adapt_crop": 1.0, "max_step_rows": None,
                "steps_rows": None}


def flat_config(config) -> dict:
    """A ``TTAConfig``'s dict in the flat form the benchmarks' caches were written in, before the guard's fields
    were nested in one setting: ``guard`` a bool, its fields beside it (a config without a guard holds
    ``Guard()``'s there, as ``TTAConfig(guard=False)`` did)."""
    from dataclasses import asdict

    from mvstta import Guard

    d = config.to_dict()
    return {**{k: v for k, v in d.items() if k != "guard"}, "guard": config.guard is not None,
            **asdict(config.guard or Guard())}


def config_of(fields: dict):
    """The ``TTAConfig`` of a setting named in that flat form (the guard's fields beside ``guard``, today's defaults
    for the fields it does not name), as the benchmarks name settings."""
    from mvstta import TTAConfig
    from mvstta.config import GUARD_FIELDS

    rest = {k: v for k, v in fields.items() if k not in GUARD_FIELDS}
    if isinstance(rest.get("guard", True), bool):
        own = {k: fields[k] for k in GUARD_FIELDS if k in fields}
        rest["guard"] = own if rest.get("guard", True) else None
    return TTAConfig(**rest)


def split_runtime(fields: dict) -> tuple[dict, dict]:
    """``fields`` as (the TTAConfig fields, the wrapper's runtime options: ``mvstta.Runtime``'s fields)."""
    from mvstta import Runtime

    names = Runtime().to_dict()
    return ({k: v for k, v in fields.items() if k not in names}, {k: v for k, v in fields.items() if k in names})


def runtime_dict(runtime) -> dict:
    """The wrapper's runtime options as the benchmarks' caches hold them: a dict (from an ``mvstta.Runtime``, a
    dict, or ``None``: none given)."""
    return runtime.to_dict() if hasattr(runtime, "to_dict") else dict(runtime or {})


def as_runtime(runtime: dict):
    """The ``mvstta.Runtime`` of runtime options held as a dict (the options it does not name at the defaults)."""
    from mvstta import Runtime

    return Runtime(**runtime)


def wrapper_kwargs(fields: dict) -> dict:
    """``TTAWrapper`` keywords for a setting named as the benchmarks name it, TTAConfig fields and runtime options
    in one dict: the fields, and ``runtime=Runtime(...)`` where it names runtime options."""
    recipe, runtime = split_runtime(fields)
    return {**recipe, **({"runtime": as_runtime(runtime)} if runtime else {})}


def scene_means(rows: list[dict], key: str = "rel") -> dict[str, float]:
    by: dict[str, list[float]] = {}
    for r in rows:
        if r[key] == r[key]:
            by.setdefault(r["scene"], []).append(r[key])
    return {k: statistics.fmean(v) for k, v in by.items()}


def mean_over(results: dict[str, list[dict]], presets=SHIFTED, key: str = "rel") -> float:
    return statistics.fmean(statistics.fmean(scene_means(results[p], key).values()) for p in presets)


def paired(results: dict, base: dict, presets=SHIFTED, key: str = "rel") -> tuple[float, float, float]:
    vals = []
    for p in presets:
        a, b = scene_means(results[p], key), scene_means(base[p], key)
        vals += [a[s] - b[s] for s in a]
    return bootstrap(vals)


def pooled(results: dict, presets=SHIFTED, key: str = "rel") -> tuple[float, float, float]:
    return bootstrap([v for p in presets for v in scene_means(results[p], key).values()])


TITLES = {"supervised": "supervised CasMVSNet-cpu", "meta": "meta-trained CasMVSNet-cpu (shipped)",
          "meta-sgd": "Meta-SGD CasMVSNet-cpu", "meta-stages": "meta-trained with per-stage loss, CasMVSNet-cpu",
          "mvs-supervised": "supervised MVSNet-cpu",
          "mvs-meta": "meta-trained MVSNet-cpu"}
FAMILIES = {"plain": ("o-", "plain SGD, α"), "guarded": ("s-", "guarded SGD, α"),
            "relative": ("^-", "guarded relative step, α"), "learned": ("d-", "guarded, learned sizes × factor"),
            "stages": ("v-", "guarded, per-stage loss, all parameters, α"),
            "stages-cov": ("P-", "guarded + coverage, per-stage loss, all parameters, α"),
            "guarded-cov": ("x-", "guarded + coverage SGD, α"),
            "stages-armijo": ("*-", "guarded + coverage + sufficient decrease, per-stage loss, all parameters, α"),
            "cov-armijo": ("D-", "guarded + coverage + sufficient decrease SGD, α"),
            "stages-armijo6": ("h-", "as stages-armijo, 6 backtracks, α"),
            "cov-armijo6": ("H-", "as cov-armijo, 6 backtracks, α"),
            "all-cov": ("1-", "guarded + coverage, final depth, all parameters, α"),
            "all-armijo6": ("2-", "as all-cov + sufficient decrease, 6 backtracks (the defaults), α")}


def curve(test: dict, table: dict, m: str, fam: str) -> list[tuple[float, float]]:
    return sorted((table[k][2], mean_over(test[k])) for k in test if k.startswith(f"{m}/{fam}/"))


def plot(path: Path, test: dict, table: dict, model_keys: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 3
    rows = -(-len(model_keys) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows + 1.2), squeeze=False)
    handles: dict[str, object] = {}
    for ax, m in zip(axes.flat, model_keys):
        none = mean_over(test[f"{m}/none"])
        lows = [none]
        for fam, (style, label) in FAMILIES.items():
            pts = curve(test, table, m, fam)
            if pts:
                (line,) = ax.plot([p[0] for p in pts], [p[1] for p in pts], style, label=label, ms=4)
                handles.setdefault(label, line)
                lows += [p[1] for p in pts]
        handles.setdefault("no adaptation", ax.axhline(none, color="k", ls="--", lw=1, label="no adaptation"))
        ax.set_ylim(min(lows) - 0.1 * none, 1.25 * none)  # plain steps far above: off the top
        ax.set_xscale("log")
        ax.set_xlabel("α (or factor on the learned step sizes)", fontsize=8)
        ax.set_ylabel("mean rel, shifted test domains (%)", fontsize=8)
        ax.set_title(TITLES[m] + ", 2 steps", fontsize=9)
    for ax in list(axes.flat)[len(model_keys):]:
        ax.axis("off")
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 1.1 / (3.4 * rows + 1.2), 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def worst_domain(res: dict, none: dict) -> float:
    return max(statistics.fmean(scene_means(res[d]).values()) - statistics.fmean(scene_means(none[d]).values())
               for d in SHIFTED)


def worse_domains(res: dict, none: dict) -> str:
    """The shifted domains where adaptation is worse than none with the paired 95 % interval above zero."""
    return ", ".join(d for d in SHIFTED if paired(res, none, [d])[1] > 0) or "none"


def validation_grid(val: dict, table: dict, m: str) -> list[str]:
    """Mean rel over the shifted validation domains, every family and alpha of the sweep, as one table."""
    fams = [f for f in FAMILIES if any(k.startswith(f"{m}/{f}/") for k in val)]
    xs = sorted({table[k][2] for k in val if k.startswith(f"{m}/") and table[k][2] is not None})
    L = [f"{TITLES[m]} (validation; no adaptation {mean_over(val[f'{m}/none']):.3f}):", "",
         "| α | " + " | ".join(fams) + " |", "|---" * (len(fams) + 1) + "|"]
    for x in xs:
        cells = []
        for f in fams:
            k = next((k for k in val if k.startswith(f"{m}/{f}/") and table[k][2] == x), None)
            cells.append(f"{mean_over(val[k]):.3f}" if k else "")
        L.append(f"| {x:g} | " + " | ".join(cells) + " |")
    return L + [""]


def sensitivity_section(test: dict, table: dict, m: str) -> list[str]:
    none = test[f"{m}/none"]
    L = [f"### {TITLES[m]}", "", f"No adaptation: rel {fmt(pooled(none))}.", "",
         "| family | α | rel | Δ vs no adaptation | worst shifted domain Δ | domains worse (interval > 0) | "
         "rejected steps per sample |",
         "|---|---|---|---|---|---|---|"]
    for fam in FAMILIES:
        for a, _ in curve(test, table, m, fam):
            k = next(k for k in test if k.startswith(f"{m}/{fam}/") and table[k][2] == a)
            rej = statistics.fmean(r["rejected"] for d in SHIFTED for r in test[k][d])
            L.append(f"| {fam} | {a:g} | {mean_over(test[k]):.3f} | {fmt(paired(test[k], none), 3)} | "
                     f"{worst_domain(test[k], none):+.3f} | {worse_domains(test[k], none)} | {rej:.2f} |")
    return L + [""]


def choose(val: dict, table: dict, prefix: str) -> str:
    keys = [k for k in val if k.startswith(prefix)]
    return min(keys, key=lambda k: mean_over(val[k]))


def write_page(table, val, test, learned, seconds, chosen, full, table4, commands) -> None:  # noqa: C901
    model_keys = [m for m in TITLES if f"{m}/none" in test]
    plot(ROOT / "docs" / "records" / "img" / "adaptation_sensitivity.png", test, table, model_keys)
    L = ["# Adaptation without hand-tuning: step-size sensitivity", "",
         f"Generated by `python benchmarks/adaptation_sweep.py` on {datetime.date.today().isoformat()}, "
         f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__} (this run: "
         f"{seconds / 60:.0f} min, reusing the evaluations cached in its work folder). "
         "CasMVSNet-cpu: 2 adaptation steps on the last regulariser (`^cost_regularization\\.2\\.`); MVSNet-cpu "
         "(where shown; as trained in `run_experiments.py`, 48 hypotheses): 2 steps on all parameters. N = 3 views "
         "for the model, 4 source views for the loss, 96×128 images. Validation: 5 scenes per domain (seeds "
         "2000+), test: 10 scenes per domain (seeds 3000+), reference view 0 of each scene; numbers are mean rel "
         "(%) over the four shifted domains (weak texture, lighting, outdoor, noisy), intervals are 95 % "
         "bootstraps over scenes. Models: the shipped supervised and meta-trained checkpoints, and a Meta-SGD "
         "model meta-trained here (same recipe as the shipped one — 200 iterations, α₀ = 0.03, β = 1e-5 — plus "
         "one learned step size per adapted tensor, outer learning rate 0.01 on their logarithms).", "",
         "![sensitivity](img/adaptation_sensitivity.png)", "",
         "## Sensitivity to α (test scenes)", ""]
    for m in model_keys:
        L += sensitivity_section(test, table, m)
    L += [f"Meta-SGD's learned step sizes of the {len(learned)} adapted tensors: geometric mean "
          f"{statistics.geometric_mean(learned.values()):.3g}, range {min(learned.values()):.3g} – "
          f"{max(learned.values()):.3g} (initialised at 0.03)."]
    L += ["", "## Every setting on the validation scenes", ""]
    for m in [m for m in TITLES if f"{m}/none" in val]:
        L += validation_grid(val, table, m)
    L += ["", "## Chosen on validation", "",
          "| model | family | chosen | val rel | test rel | test Δ vs no adaptation |", "|---|---|---|---|---|---|"]
    for m in model_keys:
        for fam in FAMILIES:
            if not any(k.startswith(f"{m}/{fam}/") for k in val):
                continue
            k = choose(val, table, f"{m}/{fam}/")
            L.append(f"| {m} | {fam} | {table[k][2]:g} | {mean_over(val[k]):.3f} | {mean_over(test[k]):.3f} | "
                     f"{fmt(paired(test[k], test[f'{m}/none']), 3)} |")
    L += ["", "## Table 4 with 10 test scenes per domain (reference view 0 of each; settings chosen on validation)", "",
          f"TTA w/o meta: the supervised model with `{chosen['supervised']}`; meta w/o TTA and full: the "
          f"{TITLES[full]} model (chosen on validation among the meta-trained ones), full with "
          f"`{chosen[full]}`. Δ: paired difference to the baseline on the same scenes.", "",
          "| domain | row | rel ↓ | Δrel | τ(1.03) ↑ | Δτ(1.03) |", "|---|---|---|---|---|---|"]
    for p in PRESETS:
        for label, res in table4.items():
            b = table4["baseline"]
            d_rel = "" if label == "baseline" else fmt(paired(res, b, [p]))
            d_tau = "" if label == "baseline" else fmt(paired(res, b, [p], "tau_1.03"))
            L.append(f"| {p} | {label} | {fmt(pooled(res, [p]))} | {d_rel} | {fmt(pooled(res, [p], 'tau_1.03'))} | "
                     f"{d_tau} |")
    L += ["", "Averaged over the four shifted domains:", "", "| row | rel ↓ | Δrel | Δrel vs meta w/o TTA | "
          "τ(1.03) ↑ | Δτ(1.03) |", "|---|---|---|---|---|---|"]
    for label, res in table4.items():
        b, mw = table4["baseline"], table4["meta w/o TTA"]
        L.append(f"| {label} | {fmt(pooled(res))} | {'' if label == 'baseline' else fmt(paired(res, b))} | "
                 f"{fmt(paired(res, mw)) if label == 'full' else ''} | {fmt(pooled(res, key='tau_1.03'))} | "
                 f"{'' if label == 'baseline' else fmt(paired(res, b, key='tau_1.03'))} |")
    notes = ROOT / "benchmarks" / "discussions" / "adaptation_discussion.md"
    if notes.is_file():  # hand-written reading of the tables above (no numbers of its own beyond rounding)
        L += ["", notes.read_text().strip(), ""]
    L += ["", "Commands:", "", "```", *commands, "```", ""]
    (ROOT / "docs" / "records" / "adaptation.md").write_text("\n".join(L))
    print(f"wrote {ROOT / 'docs' / 'adaptation.md'}")
