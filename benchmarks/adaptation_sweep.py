"""How much does adaptation depend on its step size? Plain vs guarded vs relative vs learned steps; writes
docs/adaptation.md and docs/img/adaptation_sensitivity.png.

    python benchmarks/adaptation_sweep.py [--work /tmp/mvstta_sweep] [--ship]

Data: procedural scenes from the seeds of ``run_experiments.py`` (training 1000+, validation 2000+, test 3000+),
with 5 validation and 10 test scenes per domain. Models: the shipped CasMVSNet-cpu checkpoints (supervised and
meta-trained, made by ``run_experiments.py`` on the same training scenes) and a Meta-SGD model meta-trained here
from the supervised one (``mvstta meta-train --learn-step-sizes``). Every setting is chosen on the validation
scenes (mean rel over the shifted domains); the test scenes give the sensitivity curves and the final tables.
Results are cached in WORK, so an interrupted run continues. ``--ship`` writes the validation-chosen settings
(and the Meta-SGD weights, if chosen) into the shipped meta checkpoint.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from run_experiments import bootstrap, fmt  # noqa: E402

from mvstta import TTAConfig, TTAWrapper  # noqa: E402
from mvstta.cli._common import ground_truth, predict, to_device  # noqa: E402
from mvstta.data import open_dataset  # noqa: E402
from mvstta.metrics import depth_metrics  # noqa: E402
from mvstta.models import get_backbone, load_checkpoint, shipped_checkpoint  # noqa: E402

PRESETS = ["train", "weak_texture", "lighting", "outdoor", "noisy"]
SHIFTED = PRESETS[1:]
SGD_GRID = [0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0]
REL_GRID = [1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1]
LEARNED_GRID = [0.1, 0.3, 1.0, 3.0, 10.0]  # factors on the learned step sizes
DEFAULTS_GRID = [0.001, 0.01, 0.1, 1.0]  # the library's default family, with and without sufficient decrease
LAST = r"^cost_regularization\.2\."
STAGES = ["stage1", "stage2", "stage3"]
#: the guard's sufficient decrease (Armijo's c): 0.5 never steps past the minimum along a step on a quadratic loss
ARMIJO = 0.5
COMMANDS: list[str] = []


def run_cli(*args: str, needed: bool = True) -> None:
    """Record the command (for the page) and run it when its output is missing (``needed``)."""
    cmd = ["mvstta", *map(str, args)]
    COMMANDS.append(" ".join(cmd))
    if not needed:
        return
    print("$ " + " ".join(cmd), flush=True)
    if subprocess.run([sys.executable, "-m", "mvstta.cli", *map(str, args)]).returncode != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}")


def make_data(work: Path) -> None:
    for split, seed, n, presets in (("train", 1000, 40, ["train"]), ("val", 2000, 5, PRESETS),
                                     ("test", 3000, 10, PRESETS)):
        run_cli("synth", "--out", work / "data" / split, "--presets", *presets, "--scenes", n, "--views", 8,
                "--size", 96, 128, "--seed", seed, needed=not (work / "data" / split).is_dir())


def meta_sgd(work: Path) -> Path:
    out = work / "runs" / "cas_meta_sgd"
    run_cli("meta-train", "--data", work / "data" / "train", "--init", shipped_checkpoint("casmvsnet-cpu-baseline"),
                "--out", out, "--iters", 200, "--batch-size", 2, "--inner-steps", 1, "--alpha", 0.03, "--beta", "1e-5",
                "--views", 3, "--photo-views", 2, "--num-depth", 192, "--params", LAST, "--learn-step-sizes",
                "--step-size-lr", "0.01", "--save-every", 20, needed=not (out / "model.pt").is_file())
    return out / "model.pt"


_DATASETS: dict = {}


#: reader options per camera layout: CasMVSNet as in run_experiments.py; MVSNet-cpu with 48 hypotheses at 4x
#: the cam files' interval, as it was trained
DATA = {"cascade": {"num_depth": 192}, "projection": {"num_depth": 48, "interval_scale": 4.0, "layout": "projection"}}


def samples(work: Path, split: str, preset: str, refs: tuple[int, ...], layout: str = "cascade") -> list[dict]:
    key = (split, preset, refs, layout)
    if key not in _DATASETS:
        root = work / "data" / split
        scenes = sorted(p.name for p in root.iterdir() if p.name.startswith(preset + "_"))
        ds = open_dataset(root, num_views=3, extra_views=2, scenes=scenes, **DATA[layout])
        _DATASETS[key] = [i for i, (_, ref) in enumerate(ds.samples) if ref in refs], ds
    return _DATASETS[key]


def evaluate(work: Path, name: str, ckpt: Path | str, split: str, preset: str, config: TTAConfig | None,
             refs: tuple[int, ...] = (0,)) -> list[dict]:
    """Per-sample metrics (cached in WORK/sweep/NAME/SPLIT/PRESET.json)."""
    path = work / "sweep" / name / split / f"{preset}.json"
    if path.is_file():
        return json.loads(path.read_text())
    model, ck = load_checkpoint(ckpt)
    order, ds = samples(work, split, preset, refs, get_backbone(ck["backbone"]).layout)
    tta = None
    if config is not None and config.steps > 0:
        tta = TTAWrapper.from_config(model, config, adapter=get_backbone(ck["backbone"]).adapter())
    rows = []
    for i in order:
        batch = to_device(torch.utils.data.default_collate([ds[i]]), torch.device("cpu"))
        t0 = time.perf_counter()
        if tta is None:
            pred, info = predict(model, ck["backbone"], batch, 3), {}
        else:
            pred = tta(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
            info = pred["tta"]
        gt, mask = ground_truth(batch)
        m = {k: float(v[0]) for k, v in depth_metrics(pred["depth"].detach(), gt, mask).items()}
        rows.append({"scene": batch["scene"][0], "ref_view": int(batch["ref_view"][0]), **m,
                     "seconds": time.perf_counter() - t0, "steps": info.get("steps", 0),
                     "rejected": info.get("rejected", 0)})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows))
    print(f"  {name} {split} {preset}: rel {statistics.fmean(r['rel'] for r in rows):.3f}", flush=True)
    return rows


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


# --------------------------------------------------------------------------------------------- experiment
def meta_stages(work: Path) -> Path:
    """Meta-training aligned with the per-stage adaptation: the inner loop scores every stage and adapts every
    parameter (alpha 0.003: the supervised model's validation-chosen per-stage step size), otherwise as shipped."""
    out = work / "runs" / "cas_meta_stages"
    run_cli("meta-train", "--data", work / "data" / "train", "--init", shipped_checkpoint("casmvsnet-cpu-baseline"),
            "--out", out, "--iters", 200, "--batch-size", 2, "--inner-steps", 1, "--alpha", 0.003, "--beta", "1e-5",
            "--views", 3, "--photo-views", 2, "--num-depth", 192, "--photo-stages", *STAGES, "--save-every", 20,
            needed=not (out / "model.pt").is_file())
    return out / "model.pt"


def cfg(**kw) -> TTAConfig:
    """2 steps, N = 3, 2 extra source views; the loss-only guard unless ``max_coverage_drop`` is given and no
    sufficient-decrease condition unless ``sufficient_decrease`` is (the families measured before these checks
    existed keep their meaning)."""
    return TTAConfig(**{"steps": 2, "model_views": 3, "photo_views": 2, "max_coverage_drop": None,
                        "sufficient_decrease": 0.0, **kw})


def meta_stages_variants() -> dict[str, tuple]:
    out = {"meta-stages/none": ("meta-stages", None, None, "none", False)}
    for a in (0.001, 0.003, 0.01, 0.03):
        out[f"meta-stages/stages-cov/{a:g}"] = ("meta-stages", cfg(lr=a, photo_stages=STAGES, max_coverage_drop=0.01),
                                                a, "stages-cov", False)
    return out


def mvsnet_models(work: Path) -> dict[str, Path]:
    """MVSNet-cpu as in run_experiments.py: supervised 1000 iterations, meta-trained 100 (alpha 0.001, its
    validation-chosen TTA lr there)."""
    base, meta = work / "runs" / "mvs_baseline", work / "runs" / "mvs_meta"
    data = ["--views", 3, "--num-depth", 48, "--interval-scale", 4]
    run_cli("train", "--data", work / "data" / "train", "--out", base, "--backbone", "mvsnet-cpu", "--iters", 1000,
            "--batch-size", 2, "--lr", "1e-3", "--save-every", 100, *data, needed=not (base / "model.pt").is_file())
    run_cli("meta-train", "--data", work / "data" / "train", "--init", base / "model.pt", "--out", meta, "--iters", 100,
            "--batch-size", 2, "--inner-steps", 1, "--alpha", 0.001, "--beta", "1e-4", "--photo-views", 2, *data,
            "--save-every", 20, needed=not (meta / "model.pt").is_file())
    return {"mvs-supervised": base / "model.pt", "mvs-meta": meta / "model.pt"}


def mvsnet_variants() -> dict[str, tuple]:
    out = {}
    for m in ("mvs-supervised", "mvs-meta"):
        out[f"{m}/none"] = (m, None, None, "none", False)
        for a in SGD_GRID:
            out[f"{m}/plain/{a:g}"] = (m, cfg(lr=a, guard=False), a, "plain", False)
            out[f"{m}/guarded/{a:g}"] = (m, cfg(lr=a), a, "guarded", False)
            out[f"{m}/guarded-cov/{a:g}"] = (m, cfg(lr=a, max_coverage_drop=0.01), a, "guarded-cov", False)
            out[f"{m}/cov-armijo/{a:g}"] = (m, cfg(lr=a, max_coverage_drop=0.01, sufficient_decrease=ARMIJO), a,
                                            "cov-armijo", False)
            out[f"{m}/cov-armijo6/{a:g}"] = (m, cfg(lr=a, max_coverage_drop=0.01, sufficient_decrease=ARMIJO,
                                                    backtracks=6), a, "cov-armijo6", False)
        for a in REL_GRID:
            out[f"{m}/relative/{a:g}"] = (m, cfg(lr=a, step_rule="relative"), a, "relative", False)
    return out


def variants(models: dict[str, Path | str], learned: dict[str, float]) -> dict[str, tuple]:
    """name -> (model, config or None, x value, family, unused)."""
    out = {}
    for m in ("supervised", "meta"):
        out[f"{m}/none"] = (m, None, None, "none", False)
        for a in SGD_GRID:
            out[f"{m}/plain/{a:g}"] = (m, cfg(lr=a, params=LAST, guard=False), a, "plain", False)
            out[f"{m}/guarded/{a:g}"] = (m, cfg(lr=a, params=LAST), a, "guarded", False)
            # the per-stage photometric loss: every stage's depth scored, every stage adapts
            out[f"{m}/stages/{a:g}"] = (m, cfg(lr=a, photo_stages=STAGES), a, "stages", False)
            out[f"{m}/stages-cov/{a:g}"] = (m, cfg(lr=a, photo_stages=STAGES, max_coverage_drop=0.01), a,
                                            "stages-cov", False)
            out[f"{m}/stages-armijo/{a:g}"] = (m, cfg(lr=a, photo_stages=STAGES, max_coverage_drop=0.01,
                                                      sufficient_decrease=ARMIJO), a, "stages-armijo", False)
            out[f"{m}/stages-armijo6/{a:g}"] = (m, cfg(lr=a, photo_stages=STAGES, max_coverage_drop=0.01,
                                                       sufficient_decrease=ARMIJO, backtracks=6), a,
                                                "stages-armijo6", False)
        for a in REL_GRID:
            out[f"{m}/relative/{a:g}"] = (m, cfg(lr=a, params=LAST, step_rule="relative"), a, "relative", False)
        for a in DEFAULTS_GRID:  # the library's defaults otherwise: every parameter, the final depth's loss
            out[f"{m}/all-cov/{a:g}"] = (m, cfg(lr=a, max_coverage_drop=0.01), a, "all-cov", False)
            out[f"{m}/all-armijo6/{a:g}"] = (m, cfg(lr=a, max_coverage_drop=0.01, sufficient_decrease=ARMIJO,
                                                    backtracks=6), a, "all-armijo6", False)
    out["meta-sgd/none"] = ("meta-sgd", None, None, "none", False)
    for f in LEARNED_GRID:
        sizes = {k: v * f for k, v in learned.items()}
        out[f"meta-sgd/learned/{f:g}"] = ("meta-sgd", cfg(lr=0.03, params=LAST, step_sizes=sizes), f, "learned",
                                          False)
    return out


#: The test scenes see a subset (compute time): every validation-chosen setting, and for the curves four
#: decades of alpha at half-decade gaps left out; the families that lose on validation are shown there.
TEST_ALPHAS = {0.001, 0.01, 0.1, 1.0, 10.0}
TEST_FAMILIES = {"none", "plain", "guarded", "stages-cov", "learned", "guarded-cov", "stages-armijo", "cov-armijo",
                 "stages-armijo6", "cov-armijo6"}


def on_test(name: str, table: dict, chosen_on_val: set[str]) -> bool:
    m, x, fam = table[name][0], table[name][2], table[name][3]
    if name in chosen_on_val or fam == "none":
        return True
    if fam == "learned":
        return x in (1.0, 3.0)
    if fam.startswith("all-"):
        return True
    if fam.endswith("armijo6"):  # the step scale that should not matter: every decade
        return x in TEST_ALPHAS
    if m == "meta-stages" or (m.startswith("mvs") and fam == "guarded"):
        return False
    if fam in ("stages-cov", "guarded-cov", "stages-armijo", "cov-armijo") or m.startswith("mvs"):
        return fam in TEST_FAMILIES and x in TEST_ALPHAS - {1.0}
    return fam in TEST_FAMILIES and x in TEST_ALPHAS


def run_split(work: Path, models: dict, table: dict, split: str, presets: list[str]) -> dict:
    res = {}
    for name, (m, cfg, *_) in table.items():
        res[name] = {p: evaluate(work, name.replace("/", "_"), models[m], split, p, cfg)
                     for p in presets}
    return res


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/mvstta_sweep", type=Path)
    ap.add_argument("--ship", action="store_true")
    ap.add_argument("--mvsnet", action="store_true", help="also train and sweep MVSNet-cpu")
    ap.add_argument("--meta-stages", action="store_true", help="also meta-train with the per-stage inner loss")
    args = ap.parse_args()
    started = time.perf_counter()
    torch.manual_seed(0)
    work = args.work
    make_data(work)
    sgd_ckpt = meta_sgd(work)
    models = {"supervised": "casmvsnet-cpu-baseline", "meta": "casmvsnet-cpu-meta", "meta-sgd": sgd_ckpt}
    learned = torch.load(sgd_ckpt, weights_only=True)["tta"]["step_sizes"]
    table = variants(models, learned)
    if args.mvsnet:
        models.update(mvsnet_models(work))
        table.update(mvsnet_variants())
    if args.meta_stages:
        models["meta-stages"] = meta_stages(work)
        table.update(meta_stages_variants())
    val = run_split(work, models, table, "val", SHIFTED)
    metas = [m for m in ("meta", "meta-sgd", "meta-stages") if m in models]
    chosen = {m: choose(val, table, f"{m}/") for m in ("supervised", *metas)}
    best = {choose(val, table, f"{m}/{fam}/") for m in models for fam in FAMILIES if any(
        k.startswith(f"{m}/{fam}/") for k in val)}
    test = run_split(work, models, {k: v for k, v in table.items() if on_test(k, table, best | set(chosen.values()))},
                     "test", SHIFTED)
    full = min(metas, key=lambda m: mean_over(val[chosen[m]]))  # the meta-trained model to ship
    rows = {"baseline": ("supervised", None), "TTA w/o meta": ("supervised", chosen["supervised"]),
            "meta w/o TTA": (full, None), "full": (full, chosen[full])}
    table4 = {label: {p: evaluate(work, (k or m + "/none").replace("/", "_"), models[m], "test", p,
                                  table[k][1] if k else None) for p in PRESETS} for label, (m, k) in rows.items()}
    write_page(work, args, table, val, test, learned, models, time.perf_counter() - started, chosen, full, table4)
    if args.ship:
        ship(models[full], table[chosen[full]][1])


def ship(ckpt: Path | str, config: TTAConfig) -> None:
    """The chosen meta-trained weights and their validation-chosen adaptation as the shipped meta checkpoint."""
    from mvstta.models.registry import read_checkpoint, save_checkpoint

    src = shipped_checkpoint(ckpt) if isinstance(ckpt, str) else ckpt
    ck = read_checkpoint(src)
    model, _ = load_checkpoint(src)
    cfg = dict(ck["config"])
    if isinstance(ckpt, Path):
        cfg["made_by"] = [c for c in COMMANDS if "meta-train" in c]
    dest = ROOT / "src" / "mvstta" / "checkpoints" / "casmvsnet-cpu-meta.pt"
    save_checkpoint(dest, model.float(), ck["backbone"], cfg, tta=config, step=ck.get("step"))
    print(f"shipped {src} with {config} to {dest}")


def choose(val: dict, table: dict, prefix: str) -> str:
    keys = [k for k in val if k.startswith(prefix)]
    return min(keys, key=lambda k: mean_over(val[k]))


def write_page(work, args, table, val, test, learned, models, seconds, chosen, full, table4) -> None:  # noqa: C901
    model_keys = [m for m in TITLES if f"{m}/none" in test]
    plot(ROOT / "docs" / "img" / "adaptation_sensitivity.png", test, table, model_keys)
    L = ["# Adaptation without hand-tuning: step-size sensitivity", "",
         f"Generated by `python benchmarks/adaptation_sweep.py` on {datetime.date.today().isoformat()}, "
         f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, in {seconds / 60:.0f} min. "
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
    notes = ROOT / "benchmarks" / "adaptation_discussion.md"
    if notes.is_file():  # hand-written reading of the tables above (no numbers of its own beyond rounding)
        L += ["", notes.read_text().strip(), ""]
    L += ["", "Commands:", "", "```", *COMMANDS, "```", ""]
    (ROOT / "docs" / "adaptation.md").write_text("\n".join(L))
    print(f"wrote {ROOT / 'docs' / 'adaptation.md'}")


if __name__ == "__main__":
    main()
