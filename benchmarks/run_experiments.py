"""The paper's experiments at CPU scale, end to end; writes docs/records/results.md with tables, plots and commands.

    python benchmarks/run_experiments.py [--work /tmp/mvstta_exp] [--phases all] [--ship]

Every step is an ``mvstta`` command (printed, and listed in the page); each step's output is kept in WORK, so
an interrupted run continues where it stopped. Training, validation and test scenes come from disjoint seeds
(1000+, 2000+, 3000+); every hyperparameter is chosen on the validation scenes; the page reports test scenes.
``--ship`` copies the CasMVSNet checkpoints (with the validation-chosen TTA settings) into the package.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import random
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ["train", "weak_texture", "lighting", "outdoor", "noisy"]
SHIFTED = PRESETS[1:]
SIZE = ["96", "128"]
DATA = ["--views", "3", "--photo-views", "2", "--num-depth", "192"]
COMMANDS: list[str] = []


def mvstta(*args: str, subprocess_run: bool = False, needed: bool = True) -> None:
    """Record the command (for the page) and run it when its output is missing (``needed``)."""
    cmd = ["mvstta", *map(str, args)]
    COMMANDS.append(shlex.join(cmd))
    if not needed:
        return
    print("$ " + shlex.join(cmd), flush=True)
    if subprocess_run:
        res = subprocess.run([sys.executable, "-m", "mvstta.cli", *map(str, args)])
        code = res.returncode
    else:
        from mvstta.cli import main

        code = main([str(a) for a in args])
    if code != 0:
        raise SystemExit(f"command failed ({code}): {shlex.join(cmd)}")


def scenes_of(work: Path, split: str, preset: str) -> list[str]:
    return sorted(p.name for p in (work / "data" / split).iterdir() if p.name.startswith(preset + "_"))


#: TTAConfig's defaults until 2026-12-19, when they became the validated recipe: what the benchmarks written before
#: then built their settings on, pinned so that rerunning one measures what its page measured
BEFORE_RECIPE = {"steps": 2, "lr": 0.01, "params": None, "backtracks": 6, "sufficient_decrease": 0.5,
                 "max_step": None, "photo_stages": None}
#: ... and the runtime options of the wrapper they ran with (then a TTAConfig field): PyTorch's backward passes
BEFORE_RECIPE_RUNTIME = {"onednn_backward": False}


def evaluation(work: Path, name: str, ckpt: Path, split: str, preset: str, refs: list[int], steps: int = 0,
               lr: float = 1.0, params: str | None = None, top_k: int = 3, continual: bool = False,
               extra: tuple[str, ...] = (), subprocess_run: bool = False) -> dict:
    out = work / "eval" / name / split / preset
    args = ["eval", "--data", work / "data" / split, "--checkpoint", ckpt, "--out", out, *DATA,
            "--scenes", *scenes_of(work, split, preset), "--refs", *map(str, refs), "--no-files", "--resume",
            "--top-k", str(top_k), *extra]
    # every setting explicit: eval otherwise adapts with the checkpoint's stored settings; the paper's plain
    # steps (--no-guard) reproduce the tables of docs/records/results.md
    args += ["--tta-steps", str(steps)]
    if steps:
        args += ["--tta-lr", f"{lr:g}", "--no-guard", "--params", params or ".*", "--tta-max-step", "0",
                 "--no-onednn-backward"]
        if continual:
            args += ["--continual"]
    mvstta(*args, subprocess_run=subprocess_run, needed=not (out / "metrics.json").is_file())
    return json.loads((out / "metrics.json").read_text())


# ------------------------------------------------------------------------------------------ statistics
def per_scene(samples: list[dict], key: str) -> dict[str, float]:
    by: dict[str, list[float]] = {}
    for s in samples:
        if s[key] == s[key]:
            by.setdefault(s["scene"], []).append(s[key])
    return {k: statistics.fmean(v) for k, v in by.items()}


def bootstrap(values: list[float], n: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean and 95 % interval of the mean over the given (scene-level) values."""
    rng = random.Random(seed)
    means = sorted(statistics.fmean(rng.choices(values, k=len(values))) for _ in range(n))
    return statistics.fmean(values), means[int(0.025 * n)], means[int(0.975 * n) - 1]


def summary(results: list[dict], key: str, base: list[dict] | None = None) -> tuple[float, float, float]:
    """Scene-level bootstrap of ``key`` over several result files (or of its difference from ``base``)."""
    vals: list[float] = []
    for i, r in enumerate(results):
        cur = per_scene(r["samples"], key)
        if base is None:
            vals += list(cur.values())
        else:
            ref = per_scene(base[i]["samples"], key)
            vals += [cur[s] - ref[s] for s in cur]
    return bootstrap(vals)


def fmt(m: tuple[float, float, float], digits: int = 2) -> str:
    return f"{m[0]:.{digits}f} [{m[1]:.{digits}f}, {m[2]:.{digits}f}]"


# ------------------------------------------------------------------------------------------ phases
def make_data(work: Path) -> None:
    for split, seed, scenes, presets in (("train", 1000, 40, ["train"]), ("val", 2000, 3, PRESETS),
                                          ("test", 3000, 5, PRESETS)):
        mvstta("synth", "--out", work / "data" / split, "--presets", *presets, "--scenes", scenes, "--views", 8,
               "--size", *SIZE, "--seed", seed, needed=not (work / "data" / split).is_dir())


def train(work: Path, backbone: str, iters: int, name: str, extra: tuple[str, ...] = ()) -> Path:
    out = work / "runs" / name
    mvstta("train", "--data", work / "data" / "train", "--out", out, "--backbone", backbone, "--iters", iters,
           "--batch-size", 2, "--lr", "1e-3", "--views", 3, "--save-every", 100, *extra,
           needed=not (out / "model.pt").is_file())
    return out / "model.pt"


def meta_train(work: Path, init: Path, name: str, alpha: float, params: str | None, iters: int,
               extra: tuple[str, ...] = (), beta: str = "1e-4") -> Path:
    out = work / "runs" / name
    args = ["meta-train", "--data", work / "data" / "train", "--init", init, "--out", out, "--iters", iters,
            "--batch-size", 2, "--inner-steps", 1, "--alpha", f"{alpha:g}", "--beta", beta, *DATA,
            "--save-every", 20, *extra]
    if params:
        args += ["--params", params]
    mvstta(*args, needed=not (out / "model.pt").is_file())
    return out / "model.pt"


def select_lr(work: Path, tag: str, ckpt: Path, grid: list[float], params_options: list[str | None],
              extra: tuple[str, ...] = ()) -> tuple[dict, list]:
    """Choose the TTA lr (and parameter set) by mean rel over the shifted validation domains."""
    rows = []
    base = [evaluation(work, f"{tag}_val_steps0", ckpt, "val", p, [0, 4], extra=extra) for p in SHIFTED]
    rows.append((None, None, statistics.fmean(r["summary"]["rel"] for r in base)))
    for params in params_options:
        for lr in grid:
            key = f"{tag}_val_lr{lr:g}_{'last' if params else 'all'}"
            res = [evaluation(work, key, ckpt, "val", p, [0, 4], steps=2, lr=lr, params=params, extra=extra)
                   for p in SHIFTED]
            rows.append((lr, params, statistics.fmean(r["summary"]["rel"] for r in res)))
    best = min(rows[1:], key=lambda r: r[2])
    return {"lr": best[0], "params": best[1], "val_rel": best[2], "val_rel_no_tta": rows[0][2]}, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/mvstta_exp", help="data, runs and evaluations (kept between runs)")
    ap.add_argument("--ship", action="store_true", help="copy the CasMVSNet checkpoints into the package")
    ap.add_argument("--skip-mvsnet", action="store_true", help="leave out the MVSNet backbone")
    args = ap.parse_args()
    work = Path(args.work)
    started = time.perf_counter()
    refs = [0, 3, 6]
    make_data(work)

    # CasMVSNet (CPU size): supervised baseline, TTA selection, meta-training, selection for the full model.
    base = train(work, "casmvsnet-cpu", 2000, "cas_baseline")
    grid = [0.001, 0.003, 0.01, 0.03]
    last = r"^cost_regularization\.2\."
    tta_sel, tta_rows = select_lr(work, "cas_base", base, grid, [None, last])
    # The outer learning rate beta is chosen on validation too (by the full framework's validation rel).
    metas = {}
    for beta, mtag in (("1e-4", "cas"), ("1e-5", "cas_b1e-5")):
        run = "cas_meta" if beta == "1e-4" else f"cas_meta_b{beta}"
        ck = meta_train(work, base, run, tta_sel["lr"], tta_sel["params"], 200, beta=beta)
        sel, rows = select_lr(work, run, ck, grid, [tta_sel["params"]])
        metas[beta] = {"ckpt": ck, "sel": {**sel, "beta": beta}, "rows": rows, "tag": mtag}
    chosen = min(metas.values(), key=lambda m: m["sel"]["val_rel"])
    meta, full_sel, mtag = chosen["ckpt"], chosen["sel"], chosen["tag"]
    full_rows = [(f"{lr:g}" if lr is not None else None, p, r, b) for b, m in metas.items() for lr, p, r in m["rows"]]
    lr_t, par_t, lr_f, par_f = tta_sel["lr"], tta_sel["params"], full_sel["lr"], full_sel["params"]

    def rows4(tag: str, b: Path, m: Path, lt: float, pt: str | None, lf: float, pf: str | None, extra=(),
              mtag: str | None = None):
        mtag = mtag or tag
        out = {}
        for p in PRESETS:
            out[p] = {
                "baseline": evaluation(work, f"{tag}_base", b, "test", p, refs, extra=extra),
                "TTA w/o meta": evaluation(work, f"{tag}_tta", b, "test", p, refs, steps=2, lr=lt, params=pt,
                                           extra=extra),
                "meta w/o TTA": evaluation(work, f"{mtag}_meta", m, "test", p, refs, extra=extra),
                "full": evaluation(work, f"{mtag}_full", m, "test", p, refs, steps=2, lr=lf, params=pf, extra=extra),
            }
        return out

    table4 = rows4("cas", base, meta, lr_t, par_t, lr_f, par_f, mtag=mtag)
    steps_curve = {"TTA w/o meta": [], "full": []}
    for k in range(6):
        for label, ck, lr, par in (("TTA w/o meta", base, lr_t, par_t), ("full", meta, lr_f, par_f)):
            res = [evaluation(work, f"cas_tta_steps{k}" if ck == base else f"{mtag}_full_steps{k}", ck, "test", p,
                              [0], steps=k, lr=lr, params=par) for p in SHIFTED]
            steps_curve[label].append((summary(res, "rel"), summary(res, "tau_1.03")))
    topk = {}
    for k in (1, 2, 3, 4):
        res = [evaluation(work, f"{mtag}_full_top{k}", meta, "test", p, [0], steps=2, lr=lr_f, params=par_f,
                          top_k=k) for p in SHIFTED]
        topk[k] = (summary(res, "rel"), summary(res, "tau_1.03"))
    continual = {p: evaluation(work, "cas_continual", base, "test", p, refs, steps=2, lr=lr_t, params=par_t,
                               continual=True) for p in PRESETS}
    timing = {
        "baseline": evaluation(work, "time_base", base, "test", "lighting", refs, subprocess_run=True),
        "MVS-TTA": evaluation(work, f"time_full{mtag[3:]}", meta, "test", "lighting", refs, steps=2, lr=lr_f,
                              params=par_f, subprocess_run=True),
        "MVS-TTA (all parameters)": evaluation(work, f"time_full_all{mtag[3:]}", meta, "test", "lighting", refs,
                                               steps=2, lr=lr_f, subprocess_run=True),
    }

    mvs = None
    if not args.skip_mvsnet:
        mextra = ("--num-depth", "48", "--interval-scale", "4")
        mbase = train(work, "mvsnet-cpu", 1000, "mvs_baseline", extra=("--num-depth", "48", "--interval-scale", "4"))
        global DATA
        saved = DATA
        DATA = ["--views", "3", "--photo-views", "2", *mextra]
        try:
            msel, mrows = select_lr(work, "mvs_base", mbase, grid, [None])
            mmeta = meta_train(work, mbase, "mvs_meta", msel["lr"], None, 100)
            mfsel, _ = select_lr(work, "mvs_meta", mmeta, grid, [None])
            mvs = {"table": rows4("mvs", mbase, mmeta, msel["lr"], None, mfsel["lr"], None), "sel": (msel, mfsel)}
        finally:
            DATA = saved

    write_page(work, table4, tta_sel, full_sel, tta_rows, full_rows, steps_curve, topk, continual, timing, mvs,
               time.perf_counter() - started)
    if args.ship:
        ship(base, meta, full_sel)


def ship(base: Path, meta: Path, full_sel: dict) -> None:
    from adaptation_page import config_of

    from mvstta.models.registry import build_model, read_checkpoint, save_checkpoint

    dest = ROOT / "src" / "mvstta" / "checkpoints"
    dest.mkdir(exist_ok=True)
    for src, name, tta in ((base, "casmvsnet-cpu-baseline", None), (meta, "casmvsnet-cpu-meta", full_sel)):
        ck = read_checkpoint(src)
        model = build_model(ck["backbone"])
        model.load_state_dict(ck["model"])
        cfg = dict(ck["config"])
        run = src.parent.name
        cfg["made_by"] = [c for c in COMMANDS if f"/runs/{run} " in c + " " and c.split()[1] in ("train", "meta-train")]
        tta_cfg = None if not tta else config_of({**BEFORE_RECIPE, "lr": tta["lr"], "params": tta["params"],
                                                  "top_k": 3, "photo_views": 2, "model_views": cfg["views"]})
        save_checkpoint(dest / f"{name}.pt", model.float(), ck["backbone"], cfg, tta=tta_cfg, step=ck.get("step"))
    print(f"shipped checkpoints to {dest}")


def compute_minutes(work: Path) -> float:
    """Training time from the runs' logs plus per-sample evaluation time, in minutes (data generation aside)."""
    import csv

    total = 0.0
    for log in (work / "runs").glob("*/log.csv"):
        with open(log, newline="") as f:
            rows = list(csv.DictReader(f))
        if rows:
            total += float(rows[-1].get("elapsed") or rows[-1].get("seconds") or 0.0)
    for m in (work / "eval").rglob("metrics.json"):
        total += sum(x["seconds"] for x in json.loads(m.read_text())["samples"])
    return total / 60


def plot(path: Path, curve: dict, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for label, pts in curve.items():
        xs = list(range(len(pts)))
        for ax, j, name in ((axes[0], 0, "rel (%, lower is better)"), (axes[1], 1, "τ(1.03) (%, higher is better)")):
            m = [p[j][0] for p in pts]
            lo = [p[j][0] - p[j][1] for p in pts]
            hi = [p[j][2] - p[j][0] for p in pts]
            ax.errorbar(xs, m, yerr=[lo, hi], marker="o", capsize=3, label=label)
            ax.set_xlabel("adaptation steps")
            ax.set_title(name, fontsize=10)
    axes[0].legend()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_page(work, table4, tta_sel, full_sel, tta_rows, full_rows, steps_curve, topk, continual, timing, mvs,
               seconds) -> None:
    img = ROOT / "docs" / "records" / "img"
    img.mkdir(parents=True, exist_ok=True)
    plot(img / "results_steps.png", steps_curve, "CasMVSNet (CPU size), shifted test domains, mean and 95% interval")
    L = ["# Results at CPU scale", "",
         "*These tables are v0.1's (the paper's plain adaptation steps, `run_experiments.py` passes `--no-guard`). "
         "Guarded per-stage adaptation, its step-size sensitivity and Table 4 with 10 test scenes per domain are "
         "in [adaptation.md](adaptation.md); the coarse-stage adaptation the shipped meta checkpoint carries, per "
         "domain, in [adaptation_domains_coarse.md](adaptation_domains_coarse.md), its step bound chosen again on "
         "fresh validation scenes in [adaptation_domains_fresh.md](adaptation_domains_fresh.md); Table 4 with that "
         "setting and "
         "every view of 16-view test scenes a reference view in [scene_adaptation.md](scene_adaptation.md); "
         "meta-training for that setting in [meta_training_coarse.md](meta_training_coarse.md).*", "",
         f"Generated by `python benchmarks/run_experiments.py` on {datetime.date.today().isoformat()}, "
         f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}; "
         f"{compute_minutes(work):.0f} min of training and evaluation recorded in its outputs. Numbers are means "
         "over test scenes with a 95 % bootstrap interval over "
         "scenes in brackets (5 scenes per domain, 3 reference views each, 96×128 images); Δ columns are paired "
         "differences to the baseline on the same scenes.", "",
         "## Setup", "",
         "* Data: procedural scenes ([synthetic.md](../synthetic.md)). Training: 40 scenes of the `train` domain "
         "(seeds 1000–1039); validation: 3 scenes per domain (seeds 2000–2002); test: 5 scenes per domain "
         "(seeds 3000–3004). 8 views per scene; the model sees N = 3 views, the photometric loss M = 4 source views.",
         "* Backbone: CasMVSNet, CPU size (`casmvsnet-cpu`: 16/8/8 hypotheses, interval ratios 8/4/2, 4-channel "
         "features, 234,320 parameters), supervised for 2000 iterations (batch 2, Adam 1e-3).",
         f"* TTA without meta-training: the supervised model adapted with 2 steps; lr {tta_sel['lr']:g} and "
         f"parameters `{tta_sel['params'] or 'all'}` chosen on validation (mean rel over the shifted domains).",
         f"* Meta-training: 200 meta-iterations from the supervised model (Alg. 1, second order, 1 inner step, "
         f"α = {tta_sel['lr']:g}, Adam with β ∈ {{1e-4, 1e-5}}, meta-batch 2, batch norm frozen); chosen on "
         f"validation: β = {full_sel['beta']}, full framework with 2 steps at lr {full_sel['lr']:g}.", ""]
    L += ["## Table 4 at our scale: ablation per domain", "",
          "| domain | row | rel ↓ | Δrel | τ(1.03) ↑ | Δτ(1.03) | τ(1.10) ↑ |", "|---|---|---|---|---|---|---|"]
    for p, rows in table4.items():
        for name, r in rows.items():
            b = rows["baseline"]
            d_rel = "" if name == "baseline" else fmt(summary([r], "rel", [b]))
            d_tau = "" if name == "baseline" else fmt(summary([r], "tau_1.03", [b]))
            L.append(f"| {p} | {name} | {fmt(summary([r], 'rel'))} | {d_rel} | {fmt(summary([r], 'tau_1.03'))} | "
                     f"{d_tau} | {fmt(summary([r], 'tau_1.10'))} |")
    L += ["", "Averaged over the four shifted domains:", "", "| row | rel ↓ | Δrel | τ(1.03) ↑ | Δτ(1.03) |",
          "|---|---|---|---|---|"]
    for name in ("baseline", "TTA w/o meta", "meta w/o TTA", "full"):
        rs = [table4[p][name] for p in SHIFTED]
        bs = [table4[p]["baseline"] for p in SHIFTED]
        L.append(f"| {name} | {fmt(summary(rs, 'rel'))} | {'' if name == 'baseline' else fmt(summary(rs, 'rel', bs))}"
                 f" | {fmt(summary(rs, 'tau_1.03'))} | "
                 f"{'' if name == 'baseline' else fmt(summary(rs, 'tau_1.03', bs))} |")
    L += ["", "## Number of adaptation steps (Fig. 7)", "",
          "Shifted test domains, reference view 0 of each scene (20 samples per point).", "",
          "![steps](img/results_steps.png)", "",
          "| steps | TTA w/o meta: rel | full: rel | TTA w/o meta: τ(1.03) | full: τ(1.03) |", "|---|---|---|---|---|"]
    for k in range(6):
        a, f = steps_curve["TTA w/o meta"][k], steps_curve["full"][k]
        L.append(f"| {k} | {fmt(a[0])} | {fmt(f[0])} | {fmt(a[1])} | {fmt(f[1])} |")
    L += ["", "## Top-K source views (Table 5), full framework, shifted domains", "",
          "Reference view 0 of each scene (20 samples per row), M = 4 source views.", "", "| K | rel ↓ | τ(1.03) ↑ |",
          "|---|---|---|"]
    for k, (r, t) in topk.items():
        L.append(f"| {k} | {fmt(r)} | {fmt(t)} |")
    L += ["", "## Continual adaptation (Tonioni et al., Table 1's L2A row)", "",
          "The supervised model adapted sample after sample without reset, in test-set order.", "",
          "| domain | baseline rel | continual rel | episodic TTA rel | full rel |", "|---|---|---|---|---|"]
    for p in PRESETS:
        L.append(f"| {p} | {fmt(summary([table4[p]['baseline']], 'rel'))} | {fmt(summary([continual[p]], 'rel'))} | "
                 f"{fmt(summary([table4[p]['TTA w/o meta']], 'rel'))} | {fmt(summary([table4[p]['full']], 'rel'))} |")
    L += ["", "## Time and memory per sample (lighting test domain, measured in one run, one process each)", "",
          "| mode | s/sample | × baseline | peak RSS MB |", "|---|---|---|---|"]
    t0 = timing["baseline"]["summary"]["seconds_per_sample"]
    for name, r in timing.items():
        s = r["summary"]
        L.append(f"| {name} | {s['seconds_per_sample']:.3f} | {s['seconds_per_sample'] / t0:.1f} | "
                 f"{s.get('peak_rss_mb', float('nan')):.0f} |")
    if mvs:
        msel, mfsel = mvs["sel"]
        L += ["", "## A second backbone: MVSNet (CPU size)", "",
              f"`mvsnet-cpu` (4-channel features, 48 hypotheses at 4× the cam interval), supervised 1000 iterations, "
              f"meta-trained 100; TTA lr {msel['lr']:g}, full lr {mfsel['lr']:g} (validation).", "",
              "| row | rel ↓ (shifted) | Δrel | τ(1.03) ↑ | Δτ(1.03) | rel (train domain) |",
              "|---|---|---|---|---|---|"]
        for name in ("baseline", "TTA w/o meta", "meta w/o TTA", "full"):
            rs = [mvs["table"][p][name] for p in SHIFTED]
            bs = [mvs["table"][p]["baseline"] for p in SHIFTED]
            dr = "" if name == "baseline" else fmt(summary(rs, "rel", bs))
            dt = "" if name == "baseline" else fmt(summary(rs, "tau_1.03", bs))
            L.append(f"| {name} | {fmt(summary(rs, 'rel'))} | {dr} | {fmt(summary(rs, 'tau_1.03'))} | {dt} | "
                     f"{fmt(summary([mvs['table']['train'][name]], 'rel'))} |")
    L += ["", "## Validation choices", "", "| model | lr | parameters | mean val rel (shifted) |", "|---|---|---|---|"]
    for lr, params, rel in tta_rows:
        L.append(f"| supervised | {'no TTA' if lr is None else f'{lr:g}'} | {params or 'all'} | {rel:.3f} |")
    for lr, params, rel, beta in full_rows:
        L.append(f"| meta-trained, β = {beta} | {lr or 'no TTA'} | {params or 'all'} | {rel:.3f} |")
    notes = ROOT / "benchmarks" / "discussions" / "results_discussion.md"
    if notes.is_file():  # hand-written reading of the tables above (no numbers of its own)
        L += ["", notes.read_text().strip(), ""]
    L += ["", "## Commands", "", "Run in this order (the script runs them; each resumes if interrupted):", "",
          "```bash", *sorted(set(COMMANDS), key=COMMANDS.index), "```", ""]
    (ROOT / "docs" / "records" / "results.md").write_text("\n".join(L))
    print(f"wrote {ROOT / 'docs' / 'results.md'}")


if __name__ == "__main__":
    main()
