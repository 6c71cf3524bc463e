"""How much does adaptation depend on its step size? Plain vs guarded vs relative vs learned steps; writes
docs/records/adaptation.md and docs/records/img/adaptation_sensitivity.png.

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
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from adaptation_page import FAMILIES, PRESETS, SHIFTED, as_runtime, choose, config_of, mean_over, write_page  # noqa: E402
from run_experiments import BEFORE_RECIPE, BEFORE_RECIPE_RUNTIME  # noqa: E402

from mvstta import TTAConfig, TTAWrapper  # noqa: E402
from mvstta.data import ground_truth, open_dataset, to_device  # noqa: E402
from mvstta.metrics import depth_metrics  # noqa: E402
from mvstta.models import get_backbone, load_checkpoint, predict, shipped_checkpoint  # noqa: E402

SGD_GRID = [0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0]
REL_GRID = [1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1]
LEARNED_GRID = [0.1, 0.3, 1.0, 3.0, 10.0]  # factors on the learned step sizes
DEFAULTS_GRID = [0.001, 0.01, 0.1, 1.0]  # the library's default family, with and without sufficient decrease
LAST = r"^cost_regularization\.2\."
STAGES = ["stage1", "stage2", "stage3"]
#: coarse-stage adaptation (speed.py, domain_sweep.py): stage 1's regulariser only, scored on stage 1's depth
COARSE = {"params": r"^cost_regularization\.0\.", "photo_stages": ["stage1"]}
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


#: split -> (first seed, scenes per domain, domains); ``val2``: fresh validation scenes, rendered on request
SPLITS = {"train": (1000, 40, ["train"]), "val": (2000, 5, PRESETS), "test": (3000, 10, PRESETS),
          "val2": (4000, 10, SHIFTED)}


def make_data(work: Path, splits: tuple[str, ...] = ("train", "val", "test")) -> None:
    for split in splits:
        seed, n, presets = SPLITS[split]
        run_cli("synth", "--out", work / "data" / split, "--presets", *presets, "--scenes", n, "--views", 8,
                "--size", 96, 128, "--seed", seed, needed=not (work / "data" / split).is_dir())


def meta_run(work: Path, name: str, inner_steps: int, alpha: float, beta: float, extra: tuple = (),
             before_beta: tuple = (), needed: bool = True, init: str = "casmvsnet-cpu-baseline") -> Path:
    """``mvstta meta-train`` from the shipped supervised CasMVSNet-cpu (or the shipped checkpoint ``init``) on the
    training scenes into WORK/runs/NAME, 200 iterations of batch 2 as the shipped meta checkpoint was trained;
    ``extra`` and ``before_beta``: the run's own options. Trained when its model is missing (and ``needed``)."""
    out = work / "runs" / name
    run_cli("meta-train", "--data", work / "data" / "train", "--init", shipped_checkpoint(init),
            "--out", out, "--iters", 200, "--batch-size", 2, "--inner-steps", inner_steps, "--alpha", alpha,
            *before_beta, "--beta", beta, "--views", 3, "--photo-views", 2, "--num-depth", 192, *extra,
            "--save-every", 20, needed=needed and not (out / "model.pt").is_file())
    return out / "model.pt"


def meta_sgd(work: Path) -> Path:
    return meta_run(work, "cas_meta_sgd", 1, 0.03, "1e-5",
                    ("--params", LAST, "--learn-step-sizes", "--step-size-lr", "0.01"))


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
             refs: tuple[int, ...] = (0,), runtime: dict | None = None) -> list[dict]:
    """Per-sample metrics (cached in WORK/sweep/NAME/SPLIT/PRESET.json); ``runtime``: the wrapper's runtime
    options (``None``: PyTorch's backward passes, as the sweeps ran before they were options)."""
    path = work / "sweep" / name / split / f"{preset}.json"
    if path.is_file():
        return json.loads(path.read_text())
    model, ck = load_checkpoint(ckpt)
    order, ds = samples(work, split, preset, refs, get_backbone(ck["backbone"]).layout)
    tta = None
    if config is not None and config.steps > 0:
        tta = TTAWrapper.from_config(model, config, adapter=get_backbone(ck["backbone"]).adapter(),
                                     runtime=as_runtime(BEFORE_RECIPE_RUNTIME if runtime is None else runtime))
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


# --------------------------------------------------------------------------------------------- experiment
def meta_stages(work: Path) -> Path:
    """Meta-training aligned with the per-stage adaptation: the inner loop scores every stage and adapts every
    parameter (alpha 0.003: the supervised model's validation-chosen per-stage step size), otherwise as shipped."""
    return meta_run(work, "cas_meta_stages", 1, 0.003, "1e-5", ("--photo-stages", *STAGES))


def meta_coarse(work: Path, beta: float, train: bool = True, primary_at_start: float | None = None,
                init: str = "casmvsnet-cpu-baseline") -> Path:
    """Meta-training aligned with the shipped coarse adaptation: the inner loop adapts stage 1's regulariser alone
    on the photometric loss of stage 1's depth, 2 steps at alpha 1 with every step at most 1 % of its tensor's
    norm (the shipped lr and bound; 2 of its 6 steps), second order; outer Adam at ``beta`` for 200
    iterations, otherwise as shipped. ``primary_at_start``: the weight of the primary loss before the steps
    added to the outer loss (``mvstta meta-train --primary-at-start``; ``None``: the paper's outer loss);
    ``init``: the shipped checkpoint it starts from."""
    start = () if primary_at_start is None else ("--primary-at-start", f"{primary_at_start:g}")
    name = (f"cas_meta_coarse_{beta:g}" + ("" if primary_at_start is None else f"_start{primary_at_start:g}")
            + ("" if init == "casmvsnet-cpu-baseline" else f"_from_{init}"))
    return meta_run(work, name, 2, 1, f"{beta:g}",
                    ("--params", COARSE["params"], "--photo-stages", *COARSE["photo_stages"], "--vectorize", *start),
                    before_beta=("--max-step", 0.01), needed=train, init=init)


def cfg(**kw) -> TTAConfig:
    """2 steps, N = 3, 2 extra source views; the loss-only guard unless ``max_coverage_drop`` is given and no
    sufficient-decrease condition unless ``sufficient_decrease`` is (the families measured before these checks
    existed keep their meaning)."""
    return config_of({**BEFORE_RECIPE, "steps": 2, "model_views": 3, "photo_views": 2, "max_coverage_drop": None,
                      "sufficient_decrease": 0.0, **kw})


def meta_stages_variants() -> dict[str, tuple]:
    out = {"meta-stages/none": ("meta-stages", None, None, "none", False)}
    for a in (0.001, 0.003, 0.01, 0.03):
        out[f"meta-stages/stages-cov/{a:g}"] = ("meta-stages", cfg(lr=a, photo_stages=STAGES, max_coverage_drop=0.01),
                                                a, "stages-cov", False)
    return out


def mvsnet_models(work: Path, train: bool = True) -> dict[str, Path]:
    """MVSNet-cpu as in run_experiments.py: supervised 1000 iterations, meta-trained 100 (alpha 0.001, its
    validation-chosen TTA lr there); trained when missing unless ``train`` is False (the commands are recorded
    either way)."""
    base, meta = work / "runs" / "mvs_baseline", work / "runs" / "mvs_meta"
    data = ["--views", 3, "--num-depth", 48, "--interval-scale", 4]
    run_cli("train", "--data", work / "data" / "train", "--out", base, "--backbone", "mvsnet-cpu", "--iters", 1000,
            "--batch-size", 2, "--lr", "1e-3", "--save-every", 100, *data,
            needed=train and not (base / "model.pt").is_file())
    run_cli("meta-train", "--data", work / "data" / "train", "--init", base / "model.pt", "--out", meta, "--iters", 100,
            "--batch-size", 2, "--inner-steps", 1, "--alpha", 0.001, "--beta", "1e-4", "--photo-views", 2, *data,
            "--save-every", 20, needed=train and not (meta / "model.pt").is_file())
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
    write_page(table, val, test, learned, time.perf_counter() - started, chosen, full, table4, COMMANDS)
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


if __name__ == "__main__":
    main()
