"""Per-scene adaptation: adapt on a scene's first K samples, predict its other views with their parameters.
Writes docs/records/scene_adaptation.md.

    python benchmarks/scene_adaptation.py [--work /tmp/scene] [--ks 1 2 3 4] [--ship]

The shipped meta-trained CasMVSNet-cpu with its adaptation steps; ``per-sample``: every sample adapts from
theta (the paper), ``scene K``: the same steps on each scene's first K
samples only (``TTAConfig(scene_samples=K, episodic=False)``, ``mvstta eval --scene-samples K``; ``--ship``
stores the chosen K in the shipped checkpoint). Scenes: the four shifted procedural domains at 96x128 with 16
views each (every view is a reference view once): 5 validation scenes per domain (seeds 2000+) choose K (the
cheapest whose gain is at least 90 % of per-sample adaptation's), 10 test scenes (seeds 3000+) report it, and
2 scenes per domain with 49 views (DTU's count; seeds 3100+) show the cost on a scene of that size. Every
scene runs each mode one after the other, so the time ratios are measured side by side. On the test scenes the
shipped supervised model also runs, plain and with the same adaptation (the paper's Table 4 with every view a
reference view). Results are cached per scene in WORK under a key of the checkpoint's adaptation setting (so a
re-shipped setting never reuses another's rows), and an interrupted run continues.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from adaptation_page import describe, setting_key  # noqa: E402
from run_experiments import bootstrap, fmt  # noqa: E402

from mvstta import TTAWrapper  # noqa: E402
from mvstta.data import ground_truth, open_dataset, to_device  # noqa: E402
from mvstta.metrics import depth_metrics  # noqa: E402
from mvstta.models import load_checkpoint, predict  # noqa: E402

CHECKPOINT = "casmvsnet-cpu-meta"
SHIFTED = ["weak_texture", "lighting", "outdoor", "noisy"]
#: split -> (seed, scenes per domain, views per scene)
SPLITS = {"val": (2000, 5, 16), "test": (3000, 10, 16), "long": (3100, 2, 49)}
COMMANDS: list[str] = []
SUPERVISED = "supervised "  # mode prefix: the shipped supervised model instead of the meta-trained one


def make_data(work: Path) -> None:
    import subprocess

    for split, (seed, n, views) in SPLITS.items():
        args = ["synth", "--out", str(work / "data" / split), "--presets", *SHIFTED, "--scenes", str(n),
                "--views", str(views), "--size", "96", "128", "--seed", str(seed)]
        COMMANDS.append("mvstta " + " ".join(args).replace(str(work), "WORK"))
        if not (work / "data" / split).is_dir():
            if subprocess.run([sys.executable, "-m", "mvstta.cli", *args]).returncode != 0:
                raise SystemExit(f"failed: mvstta {' '.join(args)}")


def run_scene(tta: TTAWrapper, batches: list[dict], mode: str, scene: str) -> list[dict]:
    """Per-sample rel and seconds of one mode over one scene's samples (in the dataset's order)."""
    cfg = tta.config
    rows = []
    mode = mode.removeprefix(SUPERVISED)
    for b in batches:
        t0 = time.perf_counter()
        if mode == "plain":
            out = predict(tta.model, "casmvsnet", b, cfg.model_views)
        elif mode == "per-sample":
            out = tta(b["imgs"], b["proj_matrices"], b["depth_values"])
        else:
            out = tta(b["imgs"], b["proj_matrices"], b["depth_values"], scene=scene)
        seconds = time.perf_counter() - t0
        gt, mask = ground_truth(b)
        rel = float(depth_metrics(out["depth"].detach(), gt, mask)["rel"][0])
        rows.append({"ref_view": int(b["ref_view"][0]), "rel": rel, "seconds": seconds,
                     "adapted": bool(out.get("tta", {}).get("adapted", mode == "per-sample"))})
    return rows


def run_split(work: Path, split: str, modes: list[str]) -> dict[str, dict[str, list[dict]]]:
    """mode -> scene -> per-sample rows, cached per scene in WORK/runs/SETTING/SPLIT/SCENE.json."""
    shipped = TTAWrapper.from_checkpoint(CHECKPOINT, scene_samples=None, episodic=True)
    ds = open_dataset(work / "data" / split, num_views=shipped.config.model_views,
                      extra_views=shipped.config.photo_views, num_depth=192)
    by_scene: dict[str, list[int]] = {}
    for i, (scene, _) in enumerate(ds.samples):
        by_scene.setdefault(scene, []).append(i)
    results: dict[str, dict[str, list[dict]]] = {m: {} for m in modes}
    cache = work / "runs" / setting_key(shipped.config, shipped.runtime) / split
    for scene, idx in sorted(by_scene.items()):
        path = cache / f"{scene}.json"
        cached = json.loads(path.read_text()) if path.is_file() else {}
        missing = [m for m in modes if m not in cached]
        if missing:
            batches = [to_device(torch.utils.data.default_collate([ds[i]]), torch.device("cpu")) for i in idx]
            for m in missing:
                cached[m] = run_scene(wrapper(m), batches, m, scene)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(cached))
            print(f"{split} {scene}: " + ", ".join(
                f"{m} {statistics.fmean(r['rel'] for r in cached[m]):.3f}" for m in modes), flush=True)
        for m in modes:
            results[m][scene] = cached[m]
    return results


def wrapper(mode: str) -> TTAWrapper:
    """The wrapper a mode runs: the shipped meta-trained model (or, with the ``supervised`` prefix, the shipped
    supervised one) with the meta checkpoint's steps, per sample or per scene (``scene K``)."""
    name = mode.removeprefix(SUPERVISED)
    k = int(name.split()[1]) if name.startswith("scene") else None
    tta = TTAWrapper.from_checkpoint(CHECKPOINT, scene_samples=k, episodic=k is None)
    if mode.startswith(SUPERVISED):
        tta = TTAWrapper.from_config(load_checkpoint("casmvsnet-cpu-baseline")[0], tta.config, runtime=tta.runtime)
    return tta


def scene_rel(rows: list[dict]) -> float:
    return statistics.fmean(r["rel"] for r in rows if r["rel"] == r["rel"])


def domain_of(scene: str) -> str:
    return scene.rsplit("_", 1)[0]


def paired(res: dict, mode: str, base: str = "plain") -> tuple[float, float, float]:
    return bootstrap([scene_rel(res[mode][s]) - scene_rel(res[base][s]) for s in res[base]])


def mean_rel(res: dict, mode: str) -> float:
    by: dict[str, list[float]] = {}
    for s, rows in res[mode].items():
        by.setdefault(domain_of(s), []).append(scene_rel(rows))
    return statistics.fmean(statistics.fmean(v) for v in by.values())


def worst_domain(res: dict, mode: str) -> float:
    by: dict[str, list[float]] = {}
    for s in res["plain"]:
        by.setdefault(domain_of(s), []).append(scene_rel(res[mode][s]) - scene_rel(res["plain"][s]))
    return max(statistics.fmean(v) for v in by.values())


def time_ratio(res: dict, mode: str) -> float:
    total = lambda m: sum(r["seconds"] for rows in res[m].values() for r in rows)  # noqa: E731
    return total(mode) / total("plain")


def choose(res: dict, ks: list[int]) -> int | None:
    """The cheapest K whose gain (validation) is at least 90 % of per-sample adaptation's."""
    full = mean_rel(res, "plain") - mean_rel(res, "per-sample")
    for k in sorted(ks):
        if mean_rel(res, "plain") - mean_rel(res, f"scene {k}") >= 0.9 * full:
            return k
    return None


def table(res: dict, modes: list[str]) -> list[str]:
    full = mean_rel(res, "plain") - mean_rel(res, "per-sample") if "per-sample" in res else None
    lines = ["| adaptation | rel | Δ rel vs plain | share of per-sample gain | worst domain Δ | time / plain | "
             "s / sample | adapted samples per scene |", "|---|---|---|---|---|---|---|---|"]
    for m in modes:
        rows = [r for rs in res[m].values() for r in rs]
        secs = statistics.fmean(r["seconds"] for r in rows)
        adapted = sum(r["adapted"] for r in rows) / len(res[m]) if m != "plain" else 0
        if m == "plain":
            lines.append(f"| none | {mean_rel(res, m):.3f} | | | | 1.00 | {secs:.3f} | 0 |")
            continue
        share = f"{(mean_rel(res, 'plain') - mean_rel(res, m)) / full:.0%}" if full else ""
        lines.append(f"| {m} | {mean_rel(res, m):.3f} | {fmt(paired(res, m), 3)} | {share} | "
                     f"{worst_domain(res, m):+.3f} | {time_ratio(res, m):.2f} | {secs:.3f} | {adapted:.0f} |")
    return lines


def domain_means(res: dict, mode: str) -> dict[str, float]:
    by: dict[str, list[float]] = {}
    for s, rows in res[mode].items():
        by.setdefault(domain_of(s), []).append(scene_rel(rows))
    return {d: statistics.fmean(v) for d, v in by.items()}


def table4(res: dict, k: str, chosen: bool) -> list[str]:
    """The paper's Table 4 on these scenes: baseline, meta-trained without adaptation, adaptation without meta-
    training, the full framework; per sample and per scene (``k``: the ``scene K`` mode measured; ``chosen``:
    whether validation chose it, so that it is what ``--ship`` stores, or per-sample adaptation is)."""
    base = SUPERVISED + "plain"
    rows = [("supervised baseline", base), ("meta-trained, no adaptation", "plain"),
            ("adaptation without meta-training, per sample", SUPERVISED + "per-sample"),
            (f"adaptation without meta-training, {k}", SUPERVISED + k),
            ("full framework, per sample" + ("" if chosen else " (shipped)"), "per-sample"),
            (f"full framework, {k}" + (" (shipped)" if chosen else ""), k)]
    doms = list(domain_means(res, base))
    lines = ["| method | mean rel | " + " | ".join(doms) + " | Δ vs baseline | Δ vs baseline, % |",
             "|---|---|" + "---|" * len(doms) + "---|---|"]
    b = mean_rel(res, base)
    for name, mode in rows:
        dm = domain_means(res, mode)
        delta = "" if mode == base else fmt(paired(res, mode, base), 3)
        pct = "" if mode == base else f"{(mean_rel(res, mode) - b) / b:+.0%}"
        lines.append(f"| {name} | {mean_rel(res, mode):.3f} | " + " | ".join(f"{dm[d]:.3f}" for d in doms)
                     + f" | {delta} | {pct} |")
    lines += ["", f"The adaptation steps themselves (full framework against the meta-trained model without "
              f"adaptation, paired over scenes): per sample {fmt(paired(res, 'per-sample', 'plain'), 3)}, "
              f"{k} {fmt(paired(res, k, 'plain'), 3)}."]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/scene"))
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "records" / "scene_adaptation.md")
    ap.add_argument("--ship", action="store_true",
                    help="store the validation-chosen K in the shipped meta checkpoint's adaptation settings")
    args = ap.parse_args()
    torch.set_num_threads(2)
    warnings.simplefilter("ignore", UserWarning)  # the guard's one-per-wrapper note, for every mode
    make_data(args.work)
    val_modes = ["plain", "per-sample"] + [f"scene {k}" for k in args.ks]
    val = run_split(args.work, "val", val_modes)
    k = choose(val, args.ks)
    picked = [f"scene {k}"] if k is not None else [f"scene {max(args.ks)}"]
    table4 = [SUPERVISED + m for m in ("plain", "per-sample", *picked)]
    test = run_split(args.work, "test", ["plain", "per-sample", *picked, *table4])
    long = run_split(args.work, "long", ["plain", "per-sample", *picked])
    timed = sum(r["seconds"] for res in (val, test, long) for scenes in res.values() for rows in scenes.values()
                for r in rows)
    write_page(args, val, val_modes, test, long, picked, k, timed / 60)
    if args.ship:
        ship(k)


def ship(k: int | None) -> None:
    """The shipped meta checkpoint with ``scene_samples=k`` (and ``episodic=False``) in its adaptation settings,
    or per-sample adaptation (``scene_samples=None``, ``episodic=True``) when no K was chosen; the weights and
    every other setting unchanged."""
    import dataclasses

    from adaptation_sweep import ship as store

    config = TTAWrapper.from_checkpoint(CHECKPOINT).config
    store(CHECKPOINT, dataclasses.replace(config, scene_samples=k, episodic=k is None))


def write_page(args, val, val_modes, test, long, picked, k, minutes) -> None:
    shipped = TTAWrapper.from_checkpoint(CHECKPOINT, scene_samples=None, episodic=True)
    cfg = shipped.config
    lines = [
        "# Per-scene adaptation",
        "",
        f"Generated by `python benchmarks/scene_adaptation.py --ks {' '.join(map(str, args.ks))}` on "
        f"{datetime.date.today()}, {platform.machine()}, 2 CPU cores (`torch.set_num_threads(2)`), torch "
        f"{torch.__version__}, {minutes:.0f} min of timed calls. Model: the shipped meta-trained "
        f"CasMVSNet-cpu with its adaptation settings ({describe(cfg, shipped.runtime)}). "
        "*per-sample*: every sample adapts from the trained weights (the paper; what the checkpoint does unless "
        "`--ship` stores a K chosen here). "
        "*scene K*: the same steps on each scene's first K samples only, each continuing from the last; the "
        "scene's other samples are predicted with those parameters (`mvstta eval --scene-samples K`, "
        "`TTAConfig(scene_samples=K, episodic=False)`). Scenes: the four shifted procedural domains at 96×128; "
        "every view of a scene is a reference view once. rel is the mean over a scene's samples, then over "
        "scenes and domains; intervals are 95 % bootstraps over scenes of the paired change against the plain "
        "model. *time / plain* is the sum of seconds over the same samples, each scene running every mode "
        "one after the other. K is chosen on the validation scenes: the cheapest whose gain is at least 90 % "
        "of per-sample adaptation's.",
        "",
        f"## Validation: {SPLITS['val'][1]} scenes per domain, {SPLITS['val'][2]} views each (seeds "
        f"{SPLITS['val'][0]}+)",
        "",
        *table(val, val_modes),
        "",
        f"Chosen on validation: {f'K = {k}' if k is not None else 'none (no K reached 90 %)'}.",
        "",
        f"## Test: {SPLITS['test'][1]} scenes per domain, {SPLITS['test'][2]} views each (seeds "
        f"{SPLITS['test'][0]}+)",
        "",
        *table(test, ["plain", "per-sample", *picked]),
        "",
        "### Table 4 on the test scenes (every view a reference view; mean rel, %)",
        "",
        *table4(test, picked[0], k is not None),
        "",
        f"## Scenes of DTU's size: {SPLITS['long'][1]} scenes per domain, {SPLITS['long'][2]} views each "
        f"(seeds {SPLITS['long'][0]}+)",
        "",
        *table(long, ["plain", "per-sample", *picked]),
        "",
    ]
    discussion = ROOT / "benchmarks" / "discussions" / "scene_adaptation_discussion.md"
    if discussion.is_file():
        lines += [discussion.read_text().strip(), ""]
    lines += ["Commands run for the data (WORK is `--work`):", "", "```", *COMMANDS, "```", ""]
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
