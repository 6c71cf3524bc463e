"""What does adaptation cost on top of inference, and what does a cheaper setting keep of its accuracy?
Writes docs/records/speed.md.

    python benchmarks/speed.py [--work /tmp/mvstta_speed] [--scales 1 0.7 0.5 0.25] [--coarse-steps 2 4 6]
        [--shipped [--variants steps=4 adapt_scale=0.7 onednn_backward=True ...]] [--compile] [--ship]
        [--out docs/records/speed.md] [--discussion benchmarks/discussions/speed_discussion.md] [--title TITLE]

For every image size (procedural scenes of the four shifted domains, rendered at that size from the seeds of
``adaptation_sweep.py``: 5 validation scenes per domain from 2000, 10 test scenes from 3000, reference view 0) each
sample runs the plain shipped meta-trained CasMVSNet-cpu and then full-resolution adaptation (FULL: 2 steps over
every parameter on the per-stage loss at lr 0.01, the checkpoint's guard) with ``adapt_scale`` in SCALES, then the
coarse-stage settings (only stage 1's regulariser adapts, on the photometric loss of stage 1's depth, for each step
count of ``--coarse-steps``; the steps stop after stage 1), one after the other on the same sample, so that every
time ratio is measured side by side in one run. ``--shipped`` times the shipped checkpoint's own setting against
plain inference in a pass of its own, ``--variants`` that setting with some fields changed (each a pass of its own,
and a candidate of the choice). The setting is chosen on the validation scenes: the cheapest whose
gain in mean rel is at least 90 % of full-resolution adaptation's at every size; ``--ship`` stores it in the shipped
meta checkpoint, per sample (its guard and views unchanged). Per-sample results are cached in WORK, so
an interrupted run continues. ``--out``, ``--discussion`` and ``--title`` write a page of some settings on its own
(with ``--coarse-steps`` given no values, no coarse rows).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from adaptation_page import LATER_FIELDS, SHIFTED, flat_config, setting_key, split_runtime, wrapper_kwargs  # noqa: E402
from adaptation_sweep import COARSE, run_cli, ship  # noqa: E402
from speed_page import gain, overrides, time_ratio, write_page  # noqa: E402

from mvstta import CascadeAdapter, TTAWrapper  # noqa: E402
from mvstta.data import ground_truth, open_dataset  # noqa: E402
from mvstta.metrics import depth_metrics  # noqa: E402
from mvstta.models import predict  # noqa: E402

CHECKPOINT = "casmvsnet-cpu-meta"
SPLITS = {"val": (2000, 5), "test": (3000, 10)}


def make_data(work: Path, size: tuple[int, int]) -> Path:
    root = work / f"{size[0]}x{size[1]}" / "data"
    for split, (seed, n) in SPLITS.items():
        run_cli("synth", "--out", root / split, "--presets", *SHIFTED, "--scenes", n, "--views", 8,
                "--size", *size, "--seed", seed, needed=not (root / split).is_dir())
    return root


#: full-resolution adaptation, the reference whose gain the cheaper settings keep a fraction of: what the shipped
#: meta checkpoint carried before this script's --ship (its guard is the checkpoint's), on PyTorch's dispatch
FULL = {"steps": 2, "lr": 0.01, "max_step": None, "params": None, "photo_stages": ["stage1", "stage2", "stage3"],
        "adapt_scale": 1.0, "onednn_backward": False}

#: the last regulariser only, scored on the final depth: the setting the prefix split can serve (features and
#: stages 1-2 computed once per sample), with and without the split
LAST = {"params": r"^cost_regularization\.2\.", "photo_stages": None}


class _WholeModel(CascadeAdapter):
    """The cascade adapter without the model's split: every step runs the whole model."""

    def split(self, model, adapted):
        return None


class _NoStop(CascadeAdapter):
    """The cascade adapter without stopping after the last scored stage: every step runs every stage."""

    def truncation(self, model):
        return None


def reference() -> TTAWrapper:
    """The shipped meta checkpoint adapting every sample with FULL."""
    return TTAWrapper.from_checkpoint(CHECKPOINT, scene_samples=None, episodic=True, **wrapper_kwargs(FULL))


def setting(name: str) -> dict:
    """The TTAConfig fields that turn FULL into a setting the choice is among (``0.5``, ``coarse 6``)."""
    if name.startswith("coarse"):
        return {**COARSE, "steps": int(name.split()[1])}
    return {"adapt_scale": float(name)}


def wrappers(scales: list[float], coarse_steps: list[int]) -> tuple[TTAWrapper, dict[str, TTAWrapper]]:
    base = reference()
    run = base.runtime  # FULL's
    out = {f"{s:g}": TTAWrapper.from_config(base.model, dataclasses.replace(base.config, **setting(f"{s:g}")),
                                            runtime=run) for s in scales}
    last = dataclasses.replace(base.config, **LAST)
    out["last"] = TTAWrapper.from_config(base.model, last, runtime=run)
    out["last, no split"] = TTAWrapper.from_config(base.model, last, adapter=_WholeModel(), runtime=run)
    for k in coarse_steps:
        out[f"coarse {k}"] = TTAWrapper.from_config(
            base.model, dataclasses.replace(base.config, **setting(f"coarse {k}")), runtime=run)
    if coarse_steps:
        k = max(coarse_steps)
        out[f"coarse {k}, no stop"] = TTAWrapper.from_config(
            base.model, dataclasses.replace(base.config, **{**COARSE, "photo_stages": None}, steps=k),
            adapter=_NoStop(stages=COARSE["photo_stages"]), runtime=run)
    return base, out


def reference_views(root: Path, preset: str, photo_views: int):
    """``(batch, gt, mask)`` of reference view 0 of each of the preset's scenes in ``root``."""
    scenes = sorted(p.name for p in root.iterdir() if p.name.startswith(preset + "_"))
    ds = open_dataset(root, num_views=3, extra_views=photo_views, num_depth=192, scenes=scenes)
    for i, (_, ref) in enumerate(ds.samples):
        if ref == 0:
            batch = torch.utils.data.default_collate([ds[i]])
            yield (batch, *ground_truth(batch))


def run_preset(root: Path, cache: Path, split: str, preset: str, scales: list[float], coarse_steps: list[int]
               ) -> list[dict]:
    """Per sample: metrics and seconds of the plain model and of every adaptation scale (cached)."""
    if cache.is_file():
        return json.loads(cache.read_text())
    base, tta = wrappers(scales, coarse_steps)
    rows = []
    for batch, gt, mask in reference_views(root / split, preset, base.config.photo_views):
        row = {"scene": batch["scene"][0]}
        for name, w in {"plain": None, **tta}.items():
            t0 = time.perf_counter()
            if w is None:
                out = predict(base.model, "casmvsnet", batch, 3)
            else:
                out = w(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
            seconds = time.perf_counter() - t0
            m = depth_metrics(out["depth"].detach(), gt, mask)
            row[name] = {"rel": float(m["rel"][0]), "tau_1.03": float(m["tau_1.03"][0]), "seconds": seconds,
                         "rejected": out.get("tta", {}).get("rejected", 0)}
        rows.append(row)
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(rows))
    print(f"  {cache.parents[2].name} {split} {preset}: " + ", ".join(
        f"{k} {statistics.fmean(r[k]['rel'] for r in rows):.3f}" for k in rows[0] if k != "scene"), flush=True)
    return rows


def run_shipped(root: Path, cache: Path, split: str, preset: str, name: str = "shipped") -> list[dict]:
    """Per sample: the plain model and the shipped meta checkpoint's own per-sample setting (``name``
    ``"shipped"``) or a variant of it (``"shipped, steps=4"``: :func:`~speed_page.overrides`), one after the
    other (a pass of its own, so that a setting shipped after the main pass is timed side by side too; cached
    under the setting, so a pass run under another name of the same setting is read back under ``name``)."""
    shipped = TTAWrapper.from_checkpoint(CHECKPOINT, scene_samples=None, episodic=True,
                                         **wrapper_kwargs(overrides(name)))
    if cache.is_file():
        measured = {**flat_config(shipped.config), **shipped.runtime.to_dict()}
        return renamed(json.loads(cache.read_text()), name, measured)
    rows = []
    for batch, gt, mask in reference_views(root / split, preset, shipped.config.photo_views):
        t0 = time.perf_counter()
        predict(shipped.model, "casmvsnet", batch, 3)
        plain = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = shipped(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        seconds = time.perf_counter() - t0
        m = depth_metrics(out["depth"].detach(), gt, mask)
        rows.append({"scene": batch["scene"][0], name: {
            "rel": float(m["rel"][0]), "tau_1.03": float(m["tau_1.03"][0]), "seconds": seconds,
            "plain_seconds": plain, "rejected": out["tta"]["rejected"],
            "config": {**flat_config(shipped.config), **shipped.runtime.to_dict()}}})
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(rows))
    print(f"  {cache.parents[2].name} {split} {preset} {name}: "
          f"{statistics.fmean(r[name]['rel'] for r in rows):.3f}", flush=True)
    return rows


def renamed(rows: list[dict], name: str, config: dict) -> list[dict]:
    """A shipped pass's cached rows (``{"scene": ..., NAME: result}``) under ``name``; the result must have been
    measured with ``config`` (a field it predates counts as that field's default)."""
    out = []
    for r in rows:
        (result,) = [v for k, v in r.items() if k != "scene"]
        if {**LATER_FIELDS, **result["config"]} != {**LATER_FIELDS, **config}:
            raise ValueError(f"cached shipped pass of scene {r['scene']} was measured with {result['config']}, "
                             f"not {config}")
        out.append({"scene": r["scene"], name: result})
    return out


def shipped_wrapper(name: str = "shipped") -> TTAWrapper:
    """The shipped checkpoint adapting per sample with its setting, or its variant ``name``."""
    return TTAWrapper.from_checkpoint(CHECKPOINT, scene_samples=None, episodic=True,
                                         **wrapper_kwargs(overrides(name)))


def shipped_config(name: str = "shipped"):
    """The recipe of :func:`shipped_wrapper` ``(name)``."""
    return shipped_wrapper(name).config


def compile_check(root: Path, cache: Path, rounds: int = 2) -> dict:
    """``torch.compile`` of the model (inductor, static shapes) inside the wrapper: compile time (the first
    call), then, sample by sample and alternating with the eager wrapper, seconds per sample over the lighting
    test scenes' reference views, ``rounds`` times (median and min-max; cached)."""
    if cache.is_file():
        return json.loads(cache.read_text())
    base = reference()
    compiled = TTAWrapper.from_config(torch.compile(base.model, dynamic=False), base.config, runtime=base.runtime)
    scenes = sorted(p.name for p in (root / "test").iterdir() if p.name.startswith("lighting_"))
    ds = open_dataset(root / "test", num_views=3, extra_views=base.config.photo_views, num_depth=192, scenes=scenes)
    batches = [torch.utils.data.default_collate([ds[i]]) for i, (_, ref) in enumerate(ds.samples) if ref == 0]
    wrappers = {"compiled": compiled, "eager": base}
    res: dict = {}
    for name, w in wrappers.items():
        t0 = time.perf_counter()
        w(batches[0]["imgs"], batches[0]["proj_matrices"], batches[0]["depth_values"])
        res[f"{name}_first_call"] = time.perf_counter() - t0
    seconds: dict[str, list[float]] = {name: [] for name in wrappers}
    for _ in range(rounds):
        for b in batches[1:]:
            for name, w in wrappers.items():
                t0 = time.perf_counter()
                out = w(b["imgs"], b["proj_matrices"], b["depth_values"])
                seconds[name].append(time.perf_counter() - t0)
                res[f"{name}_last_loss"] = out["tta"]["loss"][-1]
    for name, v in seconds.items():
        res[f"{name}_per_sample"] = statistics.median(v)
        res[f"{name}_min_max"] = [min(v), max(v)]
    res["timed_calls"] = len(seconds["eager"])
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(res))
    return res


def choose(vals: list[dict[str, list[dict]]], names: list[str]) -> str:
    """The cheapest setting (time ratio on the largest size) whose validation gain is at least 90 % of
    full-resolution adaptation's (``names[0]``) at every size; full resolution when none is."""
    ok = [n for n in names if all(gain(v, names[0])[0] < 0 and gain(v, n)[0] <= 0.9 * gain(v, names[0])[0]
                                  for v in vals)]
    return min(ok, key=lambda n: time_ratio(vals[-1], n)) if ok else names[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_speed"))
    ap.add_argument("--sizes", nargs="+", default=["96x128", "192x256"], help="image sizes HxW")
    ap.add_argument("--scales", nargs="+", type=float, default=[1.0, 0.7, 0.5, 0.25])
    ap.add_argument("--coarse-steps", nargs="*", type=int, default=[2, 4, 6],
                    help="step counts of the coarse-stage settings")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "records" / "speed.md")
    ap.add_argument("--discussion", type=Path, default=ROOT / "benchmarks" / "discussions" / "speed_discussion.md",
                    help="the reading appended to the page")
    ap.add_argument("--title", default="What adaptation costs")
    ap.add_argument("--compile", action="store_true", help="also measure torch.compile of the model (minutes)")
    ap.add_argument("--ship", action="store_true", help="store the chosen setting in the shipped meta checkpoint")
    ap.add_argument("--shipped", action="store_true",
                    help="also time the shipped checkpoint's own setting against plain inference, in a pass of its own")
    ap.add_argument("--variants", nargs="*", default=[], metavar="FIELD=VALUE[,FIELD=VALUE]",
                    help="with --shipped: also the shipped setting with these TTAConfig fields changed, each in a "
                         "pass of its own and among the settings the choice is among (e.g. steps=4 adapt_scale=0.7)")
    ap.add_argument("--repeat-shipped", type=int, default=0, metavar="R",
                    help="with --shipped: time the shipped setting's pass R more times (how much a ratio moves from "
                         "pass to pass)")
    args = ap.parse_args()
    warnings.simplefilter("ignore", UserWarning)  # the guard's rejection warning, counted in the tables instead
    torch.set_num_threads(2)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes]
    coarse = [f"coarse {k}" for k in args.coarse_steps]
    names = (["plain"] + [f"{s:g}" for s in args.scales] + ["last", "last, no split"] + coarse
             + ([f"coarse {max(args.coarse_steps)}, no stop"] if coarse else [])
             + (["shipped"] if args.shipped else []))
    variants = ["shipped, " + v.replace(",", ", ") for v in args.variants] if args.shipped else []
    names += variants
    # a shipped pass is cached under its setting: a re-shipped checkpoint is timed again, never read from another's
    keys = {n: key(n) for n in (["shipped"] if args.shipped else []) + variants}
    # the main pass is cached under its scales and coarse step counts: a run with other rows never reads it
    main_key = f"scales{'-'.join(f'{s:g}' for s in args.scales)}_coarse{'-'.join(map(str, args.coarse_steps))}"
    results = {}
    for size in sizes:
        root = make_data(args.work, size)
        for split in SPLITS:
            results[size, split] = {p: run_preset(root, args.work / f"{size[0]}x{size[1]}" / "runs" / split
                                                  / f"{p}.{main_key}.json", split, p, args.scales, args.coarse_steps)
                                    for p in SHIFTED}
            for n, k in keys.items():
                for p in SHIFTED:
                    cache = args.work / f"{size[0]}x{size[1]}" / "runs" / split / f"{p}.shipped-{k}.json"
                    extra = run_shipped(root, cache, split, p, n)
                    assert [r["scene"] for r in extra] == [r["scene"] for r in results[size, split][p]]
                    for r, e in zip(results[size, split][p], extra):
                        r[n] = e[n]
    repeats = {(size, split): [shipped_ratio(args.work / f"{size[0]}x{size[1]}", size, split, r)
                               for r in range(1, args.repeat_shipped + 1)]
               for size in sizes for split in SPLITS} if args.shipped and args.repeat_shipped else {}
    candidates = names[1:1 + len(args.scales)] + coarse + (["shipped"] if args.variants else []) + variants
    chosen = choose([results[size, "val"] for size in sizes], candidates)
    compiled = None
    if args.compile:
        size = sizes[0]
        compiled = (size, compile_check(args.work / f"{size[0]}x{size[1]}" / "data",
                                        args.work / f"{size[0]}x{size[1]}" / "runs" / "compile.json"))
    write_page(args, sizes, names, results, chosen, compiled, reference(), shipped_wrapper(), repeats)
    if args.ship:  # per sample (per-scene settings were chosen for another setting: scene_adaptation.py --ship
        # chooses them again); the checkpoint's guard and views unchanged
        ship(CHECKPOINT, shipped_config(chosen) if chosen.startswith("shipped") else
             dataclasses.replace(shipped_config(), **{**split_runtime(FULL)[0], **setting(chosen)}))


def shipped_ratio(work: Path, size: tuple[int, int], split: str, rep: int) -> float:
    """*time / plain* of a further pass ``rep`` of the shipped setting over every shifted domain of ``split``
    (cached under its repetition)."""
    k = key("shipped")
    return time_ratio({p: run_shipped(work / "data", work / "runs" / split / f"{p}.shipped-{k}.rep{rep}.json", split, p)
                       for p in SHIFTED}, "shipped")


def key(name: str) -> str:
    """The cache key of the shipped setting or its variant ``name``."""
    w = shipped_wrapper(name)
    return setting_key(w.config, w.runtime)


if __name__ == "__main__":
    main()
