"""The two lines with the library's defaults against plain inference: what ``TTAWrapper(model,
PhotometricConsistencyLoss())`` - no other argument - gains and costs on the shifted domains, for each shipped
CasMVSNet-cpu checkpoint, on fresh validation and on test scenes, at two image sizes; writes docs/records/recipe.md and
docs/records/img/recipe.png.

    python benchmarks/recipe.py [--work /tmp/mvstta_recipe] [--cells CELLS] [--rows supervised meta meta-stored]
        [--mvsnet CKPT] [--splits val3 test] [--sizes 96x128 192x256] [--scenes 6] [--refs 0 1 2 3 4 5 6 7]
        [--views 3] [--page-only] [--out docs/records/recipe.md]
        [--discussion benchmarks/discussions/recipe_discussion.md] [--title TITLE]

Rows (``ROWS``): ``supervised`` and ``meta``, the shipped supervised and meta-trained checkpoints, each
``load_checkpoint`` and then the two lines, so that they adapt with whatever the library's defaults are when this
runs; ``meta-stored``, the meta checkpoint with the settings stored in it (``TTAWrapper.from_checkpoint``);
``--mvsnet CKPT`` adds ``mvs-supervised``, a supervised MVSNet-cpu checkpoint (read with 48 hypotheses at 4x the
cam interval, as ``adaptation_sweep.mvsnet_models`` trains it) with the two lines. The two lines are given
``--views`` views of each sample, which the model and the loss both see (the defaults' ``model_views=None``); a
stored setting is given its ``model_views + photo_views``. Plain inference is the model's own call on the views
the wrapper's model sees, under ``no_grad`` (``mvstta.models.predict``); on each cell's first sample it is checked
to equal the wrapper's output at ``steps=0`` to the bit (recorded). Data: the four shifted domains (SHIFTED),
``--scenes`` scenes per domain and split rendered at each size (``val3``: fresh validation scenes, seeds 5000+,
used by no other benchmark; ``test``: the standard test scenes, seeds 3000+), reference views ``--refs`` of each.
Every sample runs plain inference and the wrapper one after the other, the order swapped from sample to sample,
so *time / plain* is measured side by side in one process; each cell (row, split, size, domain) first runs both
once untimed on its first sample (that call resolves the defaults: ``tta.plan.config.to_dict()`` after it is
recorded). Cells are cached in CELLS (default benchmarks/outputs/recipe_cells, committed) under the row's setting
before its first call (``setting_key``, `keyed`) and the counts, so a killed run resumes and a changed default is
measured anew; ``--page-only`` writes the page from the cache.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
import types
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
HERE = ROOT / "benchmarks"
sys.path.insert(0, str(ROOT / "benchmarks"))
from adaptation_page import SHIFTED, describe, flat_config, paired, setting_key  # noqa: E402
from adaptation_sweep import DATA  # noqa: E402
from domain_page import DOMAIN_COLOURS  # noqa: E402
from run_experiments import fmt  # noqa: E402
from speed_page import flat, mean_rel, time_ratio  # noqa: E402

from mvstta import AUTO, PhotometricConsistencyLoss, Runtime, TTAConfig, TTAWrapper  # noqa: E402
from mvstta.adapters import CascadeAdapter, ProjectionAdapter  # noqa: E402
from mvstta.config import ROWS_FIELDS  # noqa: E402
from mvstta.data import ground_truth, open_dataset  # noqa: E402
from mvstta.metrics import depth_metrics  # noqa: E402
from mvstta.models import get_backbone, load_checkpoint, predict, shipped_checkpoint  # noqa: E402
from mvstta.models.registry import read_checkpoint  # noqa: E402

#: row -> (checkpoint, whether it adapts with the checkpoint's stored settings instead of the two lines, title)
ROWS = {"supervised": ("casmvsnet-cpu-baseline", False, "supervised CasMVSNet-cpu (shipped), the two lines"),
        "meta": ("casmvsnet-cpu-meta", False, "meta-trained CasMVSNet-cpu (shipped), the two lines"),
        "meta-stored": ("casmvsnet-cpu-meta", True, "meta-trained CasMVSNet-cpu, its stored settings "
                        "(`TTAWrapper.from_checkpoint`)")}
#: ``--mvsnet CKPT``: a supervised MVSNet-cpu, in the two lines and in the candidate single-stage recipes (each the
#: two lines with these fields given) among which choose_single_stage picks the MVSNet family's default
MVSNET_CANDIDATES = {"mvs-supervised": {}, "mvs-all": {"params": None}, "mvs-half": {"adapt_scale": 0.5},
                     "mvs-half-2": {"adapt_scale": 0.5, "steps": 2}, "mvs-1": {"steps": 1}}
MVSNET_TITLES = {"mvs-supervised": "supervised MVSNet-cpu (`--mvsnet`), the two lines",
                 "mvs-all": "the same, every parameter adapting (`params=None`): full adaptation",
                 "mvs-half": "the same, the steps at half resolution (`adapt_scale=0.5`)",
                 "mvs-half-2": "the same, 2 steps at half resolution (`adapt_scale=0.5, steps=2`)",
                 "mvs-1": "the same, 1 step (`steps=1`)"}
#: split -> (first seed, title); val3: fresh validation scenes, seeds no other benchmark renders (theirs: training
#: 1000+, validation 2000+, test 3000+, long scenes 3100+, fresh validation 4000+, the demo 4242, tests below 1000,
#: tune's validation 6000+ and 7000+, the own-scene page 9100); val4: fresh again, for a round chosen after val3;
#: val5: fresh again, for a round chosen after val4
SPLITS = {"val3": (5000, "Fresh validation scenes (seeds 5000+)"), "test": (3000, "Test scenes (seeds 3000+)"),
          "val4": (8000, "Fresh validation scenes of a later round (seeds 8000+)"),
          "val5": (8500, "Fresh validation scenes of a third size round (seeds 8500+)")}
#: seconds per sample on 2 cores of the shipped meta checkpoint, plain and with its 3 coarse steps
#: (docs/records/speed.md)
NOMINAL = {(96, 128): (0.14, 0.25), (192, 256): (0.60, 1.05)}
COMMANDS: list[str] = []


def parse_size(text: str) -> tuple[int, int]:
    """``"96x128"`` -> ``(96, 128)``."""
    h, _, w = text.partition("x")
    if not (h.isdigit() and w.isdigit()):
        raise argparse.ArgumentTypeError(f"{text!r}: expected HxW, e.g. 96x128")
    return int(h), int(w)


def size_name(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"


def order(i: int) -> tuple[str, str]:
    """Which pass of sample ``i`` runs first: plain on even samples, the wrapper on odd ones."""
    return ("plain", "adapted") if i % 2 == 0 else ("adapted", "plain")


def expected_minutes(rows: int, splits: int, sizes: list[tuple[int, int]], samples_per_split: int) -> float:
    """The run's timed calls in minutes from docs/records/speed.md's per-sample times (other sizes scaled by
    pixels), with each cell's untimed first pair: an estimate for a machine like that page's."""
    total = 0.0
    for s in sizes:
        plain, adapted = NOMINAL.get(s, tuple(t * s[0] * s[1] / (96 * 128) for t in NOMINAL[(96, 128)]))
        # every sample once each way, and each domain's cell its untimed first pair (with the steps=0 check)
        total += rows * splits * (samples_per_split * (plain + adapted) + len(SHIFTED) * (2 * plain + adapted))
    return total / 60


def checkpoint_file(ckpt: str) -> Path:
    return Path(ckpt) if Path(ckpt).exists() else shipped_checkpoint(ckpt)


#: the wrapper's default runtime before benchmarks/onednn_cost.py (2026-12-24): the steps' backward passes on
#: oneDNN, their forward passes PyTorch's; the rounds measured before it pin it, so their cells keep their keys
BACKWARD_ONLY = Runtime(onednn_forward=False)


#: the shipped checkpoints re-saved on 2026-12-24 with their training size added, and the meta one again with
#: ``steps_rows`` in its stored settings (benchmarks/ship_training_size.py, the weights unchanged) -> their earlier
#: files' ids: a cell measured before keeps its key where its setting does not read the training size (a setting
#: with ``max_step_rows="auto"`` has a key of its own, `setting_key`; one with a ``steps_rows`` above its images'
#: height the key it had without it, `keyed`)
RESAVED = {"7721f7cb": "4e3b1a09", "ea1de626": "9d664ed6", "578cdbc6": "9d664ed6"}


def weights_id(ckpt: str) -> str:
    """A short hash of the checkpoint's file, for the cache key: a re-shipped or other checkpoint is measured anew
    (but for `RESAVED`)."""
    digest = hashlib.sha1(checkpoint_file(ckpt).read_bytes()).hexdigest()[:8]
    return RESAVED.get(digest, digest)


def keyed(tta: TTAWrapper, backbone: str, rows: int) -> TTAConfig:
    """The setting a cell's key names: the wrapper's config before its first call, with ``max_step_rows="auto"``
    and ``steps_rows="auto"`` as the backbone's adapter resolves them (its recipe reads the model alone:
    `CascadeAdapter.recipe`), so that a setting whose bound does not scale with the size keeps the key it had
    before the field existed; and ``steps_rows`` above the cell's image height ``rows`` as ``None``, the same steps
    there (cells measured before the field existed keep their keys)."""
    config = tta.config
    if any(getattr(config, k) == AUTO for k in ROWS_FIELDS):
        b = get_backbone(backbone)
        adapter = tta.adapter or b.adapter() or (CascadeAdapter() if b.layout == "cascade" else ProjectionAdapter())
        recipe = adapter.recipe(tta.model, None)
        config = dataclasses.replace(config, **{k: recipe.get(k) for k in ROWS_FIELDS if getattr(config, k) == AUTO})
    if config.steps_rows is not None and rows < config.steps_rows:
        config = dataclasses.replace(config, steps_rows=None)
    return config


def wrapper(ckpt: str, stored: bool, fields: dict | None = None) -> tuple[TTAWrapper, str]:
    """The row's wrapper and the checkpoint's backbone: the two lines of the README with nothing else (or with the
    candidate's ``fields``), or the checkpoint's stored settings."""
    if stored:
        return TTAWrapper.from_checkpoint(ckpt), read_checkpoint(checkpoint_file(ckpt))["backbone"]
    model, ck = load_checkpoint(ckpt)
    return TTAWrapper(model, PhotometricConsistencyLoss(), **(fields or {})), ck["backbone"]


def given_views(config, stored: bool, views: int) -> tuple[int, int]:
    """(views, extra views) a row's samples are read with: the two lines get ``views`` (the model and the loss
    see what they are given); a stored setting its ``model_views`` (or ``views``) plus its ``photo_views``."""
    return ((config.model_views or views), config.photo_views) if stored else (views, 0)


def make_data(work: Path, size: tuple[int, int], split: str, scenes: int, render: bool = True) -> Path:
    """``mvstta synth`` of the split's scenes at ``size`` (rendered into a partial folder, renamed when done); the
    command is recorded for the page (`finish_page`) also with ``render=False``, which only returns the folder
    (``--page-only``)."""
    root = work / "data" / size_name(size) / f"{split}-{scenes}"
    args = ["synth", "--presets", *SHIFTED, "--scenes", str(scenes), "--views", "8", "--size", *map(str, size),
            "--seed", str(SPLITS[split][0])]
    COMMANDS.append(shlex.join(["mvstta", args[0], "--out", str(root), *args[1:]]))
    if render and not root.is_dir():
        partial = root.with_name(root.name + ".partial")
        print("$ " + COMMANDS[-1], file=sys.stderr, flush=True)
        cmd = [sys.executable, "-m", "mvstta.cli", args[0], "--out", str(partial), "--overwrite", *args[1:]]
        if subprocess.run(cmd, stdout=sys.stderr).returncode != 0:
            raise SystemExit(f"failed: {COMMANDS[-1]}")
        partial.rename(root)
    return root


def samples(root: Path, domain: str, layout: str, views: int, extra: int, refs: list[int]) -> list[tuple]:
    """``(batch, gt, mask)`` of reference views ``refs`` of each of the domain's scenes in ``root``."""
    scenes = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith(domain + "_"))
    ds = open_dataset(root, num_views=views, extra_views=extra, scenes=scenes, **DATA[layout])
    out = []
    for i, (_, ref) in enumerate(ds.samples):
        if ref in refs:
            batch = torch.utils.data.default_collate([ds[i]])
            out.append((batch, *ground_truth(batch)))
    return out


def measure(tta: TTAWrapper, backbone: str, batches: list[tuple], adapter=None) -> dict:
    """Per sample: metrics and seconds of plain inference and of the wrapper, side by side; with the setting the
    wrapper resolved at its first (untimed) call and whether plain inference is its output at ``steps=0`` (the
    same wrapper built with ``steps=0``: ``adapter`` is what it was built with, ``None`` for the two lines)."""
    def inputs(b: dict) -> tuple:
        return b["imgs"], b["proj_matrices"], b["depth_values"]

    def plain(b: dict) -> dict:
        return predict(tta.model, backbone, b, tta.config.model_views or b["imgs"].shape[1])

    before = flat_config(tta.config)  # the caches' form
    first = batches[0][0]
    zero = TTAWrapper.from_config(tta.model, dataclasses.replace(tta.config, steps=0), tta.photo_loss,
                                  adapter=adapter)
    same = bool(torch.equal(plain(first)["depth"], zero(*inputs(first))["depth"]))
    tta(*inputs(first))  # resolves the defaults (and warms up)
    if not tta.config.episodic:
        tta.reset()
    rows = []
    for i, (batch, gt, mask) in enumerate(batches):
        row = {"scene": batch["scene"][0], "ref_view": int(batch["ref_view"][0])}
        for name in order(i):
            t0 = time.perf_counter()
            out = plain(batch) if name == "plain" else tta(*inputs(batch))
            seconds = time.perf_counter() - t0
            m = depth_metrics(out["depth"].detach(), gt, mask)
            row[name] = {**{k: float(v[0]) for k, v in m.items()}, "seconds": seconds}
            if name == "adapted":
                row[name].update({k: int(out["tta"][k]) for k in ("steps", "rejected", "skipped")})
        rows.append(row)
    return {"config_before_call": before, "config": flat_config(tta.plan.config), "runtime": tta.runtime.to_dict(),
            "plain_is_steps0": same,
            "views": int(first["imgs"].shape[1]), "samples": rows}


def cell(path: Path, ckpt: str, stored: bool, fields: dict, root: Path, domain: str, views: int, refs: list[int]
         ) -> dict:
    """One (row, split, size, domain): measured, or read back from ``path``."""
    if path.is_file():
        return json.loads(path.read_text())
    tta, backbone = wrapper(ckpt, stored, fields)
    n, extra = given_views(tta.config, stored, views)
    batches = samples(root, domain, get_backbone(backbone).layout, n, extra, refs)
    adapter = get_backbone(backbone).adapter() if stored else None  # as from_checkpoint builds it
    res = {"checkpoint": ckpt, "stored": stored, "backbone": backbone, **measure(tta, backbone, batches, adapter)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, default=str))
    tmp.replace(path)
    return res


def add_cell_options(ap: argparse.ArgumentParser, sizes: list[tuple[int, int]], refs: list[int], out: Path,
                     splits: bool = True) -> None:
    """The options of a script measuring candidates with `candidate_cells`: the splits (unless ``splits`` is
    false: a script of one split), sizes, counts, page."""
    if splits:
        ap.add_argument("--splits", nargs="+", default=["val3"], choices=list(SPLITS))
    ap.add_argument("--sizes", nargs="+", type=parse_size, default=sizes, metavar="HxW")
    ap.add_argument("--scenes", type=int, default=6, help="scenes per domain and split")
    ap.add_argument("--refs", nargs="+", type=int, default=refs, help="reference views of each scene")
    ap.add_argument("--views", type=int, default=3, help="views the wrapper is given per sample")
    ap.add_argument("--page-only", action="store_true", help="write the page from the cache, run nothing new")
    ap.add_argument("--out", type=Path, default=out)


def candidate_key(ckpt: str, fields: dict, scenes: int, refs: list[int], views: int, rows: int) -> str:
    """The cache folder's name of a candidate's cells on images of ``rows`` rows: its setting (the two lines with
    ``fields``, `keyed`), the checkpoint's weights and the counts (`setting_key`, `weights_id`)."""
    w, backbone = wrapper(ckpt, False, fields)
    return (f"{setting_key(keyed(w, backbone, rows), w.runtime)}-{weights_id(ckpt)}-s{scenes}-"
            f"r{'.'.join(map(str, refs))}-v{views}")


def candidate_cells(runs: Path, label: str, ckpt: str, fields: dict, data: Path, views: int, refs: list[int],
                    measure_new: bool) -> dict[str, dict]:
    """The shifted domains' cells of one candidate at one split and size, cached in ``runs`` (one file per domain):
    measured where ``measure_new`` and not cached, else only what the cache holds; each said in one line (``label``
    first)."""
    cells = {}
    for d in SHIFTED:
        path = runs / f"{d}.json"
        if not path.is_file() and not measure_new:
            continue
        t0, cached = time.perf_counter(), path.is_file()
        cells[d] = cell(path, ckpt, False, fields, data, d, views, refs)
        s = cells[d]["samples"]
        print(f"{label} {d}: rel plain {statistics.fmean(x['plain']['rel'] for x in s):.3f}, adapted "
              f"{statistics.fmean(x['adapted']['rel'] for x in s):.3f}, time / plain "
              f"{sum(x['adapted']['seconds'] for x in s) / sum(x['plain']['seconds'] for x in s):.2f} "
              + ("(cached)" if cached else f"({time.perf_counter() - t0:.0f} s)"), file=sys.stderr, flush=True)
    return cells


def summary(cells: dict[str, dict]) -> dict:
    """Statistics of one (row, split, size) over its shifted domains' cells: mean rel (per sample, then per scene,
    then over scenes and domains), the paired per-scene change with its 95 % bootstrap interval over scenes, each
    domain's, the time ratio (sum of seconds over the plain pass's; and the median of the per-sample ratios), steps
    kept and rejected per sample."""
    rows = {d: cells[d]["samples"] for d in SHIFTED}
    every = [r for d in SHIFTED for r in rows[d]]
    plain, adapted = mean_rel(rows, "plain"), mean_rel(rows, "adapted")
    return {"plain": plain, "adapted": adapted, "ratio": adapted / plain,
            "change": paired(flat(rows, "adapted"), flat(rows, "plain")),
            "domains": {d: paired(flat(rows, "adapted"), flat(rows, "plain"), [d]) for d in SHIFTED},
            "time_ratio": time_ratio(rows, "adapted"),
            "median_ratio": statistics.median(r["adapted"]["seconds"] / r["plain"]["seconds"] for r in every),
            "plain_seconds": statistics.fmean(r["plain"]["seconds"] for r in every),
            "steps": statistics.fmean(r["adapted"]["steps"] for r in every),
            "rejected": statistics.fmean(r["adapted"]["rejected"] for r in every),
            "samples": len(every), "scenes": len({(d, r["scene"]) for d in SHIFTED for r in rows[d]})}


def verdicts(summaries: dict[tuple[str, str, str], dict]) -> list[str]:
    """The page's sentences on where the two lines gain nothing: per (row, split, size) a mean change of rel at or
    above zero (*no gain*) or an interval that reaches zero (*within the scene-to-scene spread*), the domains
    worse in mean, and each row, split or size that gains nothing (or nothing clear) in every one of its cells."""
    out = []
    for (row, split, size), s in summaries.items():
        m, _, hi = s["change"]
        worse = [f"{d} {s['domains'][d][0]:+.3f}" for d in SHIFTED if s["domains"][d][0] > 0]
        where = f"`{row}`, {split}, {size.replace('x', '×')}"
        if m >= 0:
            out.append(f"{where}: **no gain** (Δ {fmt(s['change'], 3)}).")
        elif hi >= 0:
            out.append(f"{where}: a gain within the scene-to-scene spread (Δ {fmt(s['change'], 3)}).")
        if worse:
            out.append(f"{where}: worse in mean on {', '.join(worse)}.")
    for i, what in enumerate(("row", "split", "size")):
        for v in dict.fromkeys(k[i] for k in summaries):
            group = [s["change"] for k, s in summaries.items() if k[i] == v]
            if all(c[0] >= 0 for c in group):
                out.append(f"The {what} `{v}` gains nothing in any of its {len(group)} cells.")
            elif all(c[2] >= 0 for c in group):
                out.append(f"The {what} `{v}` gains nothing beyond the scene-to-scene spread in any of its "
                           f"{len(group)} cells.")
    if summaries and not out:
        out.append("Every row gains at every split and size, with the interval below zero, and no domain is worse "
                   "in mean.")
    return out


#: the time budget and the share of full adaptation's gain of the single-stage rule (choose_single_stage)
SINGLE_STAGE_COST, SINGLE_STAGE_GAIN = 2.0, 0.9


def rule_failures(c: dict, ref: float, size: str, cost: float, share: float, ref_words: str, bound: int,
                  worse_words: str) -> list[str]:
    """Why the summary ``c`` of a candidate at ``size`` fails a single-stage rule: it costs more than ``cost``
    times plain inference; it keeps less than ``share`` of the reference gain ``ref`` (``ref_words`` names it; where
    ``ref`` is not a gain, it raises mean rel); a shifted domain's change has its ``bound`` (0: the mean, 1: the
    interval's lower end) above zero (``worse_words``)."""
    gain, failed = -c["change"][0], []
    if c["time_ratio"] > cost:
        failed.append(f"{c['time_ratio']:.2f}× plain at {size}")
    if (ref > 0 and gain < share * ref) or (ref <= 0 and gain < 0):
        failed.append(f"{gain / ref:.0%} of {ref_words} at {size}" if ref > 0 else f"mean rel raised at {size}")
    worse = [d for d in SHIFTED if c["domains"][d][bound] > 0]
    if worse:
        failed.append(f"{', '.join(worse)} {worse_words} at {size}")
    return failed


def choose_single_stage(summaries: dict, sizes: list[str], split: str = "val3") -> tuple[str | None, list[str]]:
    """The MVSNet family's default among MVSNET_CANDIDATES, by a rule fixed before any MVSNet cell was measured
    (2026-12-19, committed with this function): on the fresh validation scenes of ``split``, at every size of
    ``sizes``, a candidate must (1) cost at most SINGLE_STAGE_COST times plain inference (time / plain, sums of
    seconds); (2) keep at least SINGLE_STAGE_GAIN of full adaptation's gain (``mvs-all``, every parameter: the
    decrease of mean rel against plain inference; where ``mvs-all`` gains nothing, the candidate must not raise mean
    rel); (3) leave no shifted domain worse in mean. Among those, the cheapest (mean time / plain over the sizes).

    Returns the choice (``None`` when no candidate passes, or a cell is missing) and a line per candidate."""
    full = {z: summaries.get(("mvs-all", split, z)) for z in sizes}
    lines, passed = [], {}
    for row in MVSNET_CANDIDATES:
        cells = {z: summaries.get((row, split, z)) for z in sizes}
        if any(c is None for c in cells.values()) or any(f is None for f in full.values()):
            lines.append(f"`{row}`: not measured at every size on {split}.")
            continue
        failed = [f for z, c in cells.items()
                  for f in rule_failures(c, -full[z]["change"][0], z, SINGLE_STAGE_COST, SINGLE_STAGE_GAIN,
                                         "full adaptation's gain", 0, "worse in mean")]
        share = ", ".join(f"{-cells[z]['change'][0] / -full[z]['change'][0]:.0%}" if full[z]["change"][0] < 0
                          else "n/a" for z in sizes)
        cost = ", ".join(f"{cells[z]['time_ratio']:.2f}×" for z in sizes)
        lines.append(f"`{row}`: {cost} plain, {share} of full adaptation's gain ({' / '.join(sizes)}): "
                     + ("passes" if not failed else "fails: " + "; ".join(failed)) + ".")
        if not failed:
            passed[row] = statistics.fmean(cells[z]["time_ratio"] for z in sizes)
    return (min(passed, key=passed.get) if passed else None), lines


def resolved(before: dict, after: dict) -> dict:
    """The fields the first call changed (``"auto"`` resolved to what the adapter chose): name -> (before, after)."""
    return {k: (before.get(k), v) for k, v in after.items() if before.get(k) != v}


def settings_lines(row: str, cells: list[dict]) -> list[str]:
    """The setting(s) a row's cells were measured with, after the first call, in words and as ``to_dict()``."""
    distinct: dict[str, list[dict]] = {}
    for c in cells:
        distinct.setdefault(json.dumps(c["config"], sort_keys=True), []).append(c)
    out = [] if len(distinct) == 1 else [f"**`{row}`'s cells were measured with {len(distinct)} different "
                                         "settings** (the defaults changed during the run?):"]
    for text, group in distinct.items():
        cfg = json.loads(text)
        views = group[0]["views"]
        seen = cfg.get("model_views") or views
        try:  # the model's views for the describe's "N + M views" when the model sees all it is given
            words = describe(types.SimpleNamespace(**{**cfg, "model_views": seen, "photo_views": views - seen}),
                             group[0].get("runtime", cfg))  # cells cached before the options left the config
        except (AttributeError, TypeError, IndexError):
            words = "(see the dictionary)"
        first = resolved(group[0]["config_before_call"], cfg)
        out += [f"* `{row}` ({len(group)} cells): {words}; resolved at the first call: "
                + (", ".join(f"`{k}` {a!r} → {b!r}" for k, (a, b) in first.items()) or "nothing")
                + f"; given {views} views of each sample, the model sees {seen}; plain inference equal to the "
                f"wrapper at `steps=0` to the bit: {'yes' if all(c['plain_is_steps0'] for c in group) else 'NO'}.", "",
                f"  `{json.dumps(cfg, default=str)}`", ""]
    return out


def plot(path: Path, summaries: dict, rows: list[str], splits: list[str], sizes: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    shown = [s for s in splits if any(k[1] == s for k in summaries)]
    width = max(5.5, 0.9 * len(rows) * len(sizes) + 1.5)
    fig, axes = plt.subplots(1, len(shown), figsize=(width * len(shown), 4.2), squeeze=False, sharey=True)
    for ax, split in zip(axes[0], shown):
        x, ticks, labels = 0.0, [], []
        for row in rows:
            for size in sizes:
                s = summaries.get((row, split, size))
                if s is None:
                    continue
                m, lo, hi = s["change"]
                ax.errorbar([x], [m], yerr=[[m - lo], [hi - m]], fmt="ks", ms=5, capsize=3)
                for j, d in enumerate(SHIFTED):
                    ax.plot(x + 0.12 * (j - 1.5), s["domains"][d][0], "o", color=DOMAIN_COLOURS[d], ms=4)
                ax.text(x, 1.01, f"{s['time_ratio']:.2f}×", transform=ax.get_xaxis_transform(), ha="center",
                        fontsize=7)
                ticks.append(x)
                labels.append(f"{row}\n{size.replace('x', '×')}")
                x += 1
            x += 0.5
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(ticks, labels, fontsize=7)
        ax.set_title(SPLITS[split][1], fontsize=9, pad=14)
        ax.set_ylabel("Δ mean rel vs plain inference (%)", fontsize=8)
    handles = [Line2D([], [], color="k", marker="s", ls="", label="over the shifted domains, 95 % interval")]
    handles += [Line2D([], [], color=c, marker="o", ls="", label=d) for d, c in DOMAIN_COLOURS.items()]
    handles += [Line2D([], [], ls="", label="above each: time / plain")]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def table(split: str, summaries: dict, rows: list[str], sizes: list[str]) -> list[str]:
    lines = ["| row | size | plain rel | adapted rel | Δ rel vs plain | adapted / plain rel | "
             + " | ".join(f"Δ {d}" for d in SHIFTED) + " | domains worse in mean | time / plain (median per "
             "sample) | plain s / sample | kept / rejected steps per sample |", "|---" * (10 + len(SHIFTED)) + "|"]
    for row in rows:
        for size in sizes:
            s = summaries.get((row, split, size))
            if s is None:
                continue
            dom = {d: fmt(v, 3) if v[0] <= 0 else f"**{fmt(v, 3)}**" for d, v in s["domains"].items()}
            worse = [d for d in SHIFTED if s["domains"][d][0] > 0]
            lines.append(f"| {row} | {size.replace('x', '×')} | {s['plain']:.3f} | {s['adapted']:.3f} | "
                         f"{fmt(s['change'], 3)} | {s['ratio']:.3f} | " + " | ".join(dom[d] for d in SHIFTED)
                         + f" | {', '.join(worse) or 'none'} | {s['time_ratio']:.2f} ({s['median_ratio']:.2f}) | "
                         f"{s['plain_seconds']:.3f} | {s['steps']:.2f} / {s['rejected']:.2f} |")
    return lines


def generated(script: str, results: dict, seconds: float, minutes: bool = True) -> str:
    """A record page's first sentence: the command that made it (``--page-only`` left out), the date, the machine
    and (``minutes``) the minutes of timed calls over ``results``' cells (and of this run)."""
    command = f"python benchmarks/{script} " + shlex.join(a for a in sys.argv[1:] if a != "--page-only")
    timed = sum(r[n]["seconds"] for cells in results.values() for c in cells.values() for r in c["samples"]
                for n in ("plain", "adapted")) / 60
    said = (f"Generated by `{command.strip()}` on {datetime.date.today().isoformat()}, {platform.machine()}, "
            f"{os.cpu_count()} CPU cores (`torch.set_num_threads(2)`), torch {torch.__version__}, Python "
            f"{platform.python_version()}")
    return said + (f" ({timed:.0f} min of timed calls; {seconds / 60:.0f} min in this run, cached cells are "
                   "reused)." if minutes else "")


def measured_as(args: argparse.Namespace) -> str:
    """How a candidates page's cells were measured, in one clause (after "against plain inference, ")."""
    return (f"measured as docs/records/recipe.md measures (its columns): {args.views} views per sample, the four "
            f"shifted domains, {args.scenes} scenes per domain and split, reference views "
            f"{', '.join(map(str, args.refs))}")


def finish_page(out: Path, lines: list[str], work: Path) -> None:
    """Write a record page: ``lines``, then the commands that made its data (``work`` written as WORK)."""
    lines = [*lines, "Commands run for the data (WORK is `--work`):", "", "```",
             *dict.fromkeys(c.replace(str(work), "WORK") for c in COMMANDS), "```", ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    print(f"wrote {out}", file=sys.stderr)


def write_page(args, titles: dict, results: dict, seconds: float) -> None:
    sizes = [size_name(s) for s in args.sizes]
    summaries = {k: summary(v) for k, v in results.items()}
    rows = [r for r in titles if any(k[0] == r for k in summaries)]
    image = args.out.parent / "img" / f"{args.out.stem}.png"
    try:
        if summaries:
            plot(image, summaries, rows, args.splits, sizes)
        figure = [f"![the two lines against plain inference](img/{image.name})", ""] if summaries else []
    except ImportError:  # matplotlib: the bench extra
        print("matplotlib missing (pip install matplotlib): no figure", file=sys.stderr)
        figure = []
    L = [f"# {args.title}", "",
         generated("recipe.py", results, seconds)
         + " *The two lines*: `TTAWrapper(model, PhotometricConsistencyLoss())` with no other "
         "argument, around the model `mvstta.models.load_checkpoint` gives, so a row adapts with the library's "
         "defaults of the day it ran (the setting each cell used, read after its first call, is listed below); "
         "`meta-stored`: `TTAWrapper.from_checkpoint(\"casmvsnet-cpu-meta\")`, the settings stored in the "
         f"checkpoint. The two lines are given {args.views} views of each sample (the model and the loss see them "
         "all); a stored setting its `model_views` + `photo_views`. *Plain*: the model's own call on the views its "
         "wrapper's model sees, under `no_grad`. Scenes: the four shifted procedural domains "
         f"({', '.join(SHIFTED)}), {args.scenes} scenes per domain and split, each rendered at each size, 8 views "
         f"each, reference views {', '.join(map(str, args.refs))} ({args.scenes * len(args.refs)} samples per "
         "domain). rel: mean over a scene's samples, then over scenes and domains (%); Δ: change of rel against "
         "plain inference with a 95 % bootstrap interval over scenes of the paired change of each scene's mean "
         "(bold: a domain worse in mean); *time / plain*: the wrapper's seconds over plain inference's on the same "
         "samples, both run one after the other in one process, the order swapped from sample to sample (in "
         "brackets the median of the per-sample ratios); *kept / rejected*: steps the wrapper kept and candidate "
         "steps its guard rejected, per sample.", "", *figure]
    for split in args.splits:
        if any(k[1] == split for k in summaries):
            L += [f"## {SPLITS[split][1]}", "", *table(split, summaries, rows, sizes), ""]
    missing = [f"{r} {sp} {sz}" for r in titles for sp in args.splits for sz in sizes if (r, sp, sz) not in results]
    if missing:
        L += ["Not measured (no cached cell for every domain): " + "; ".join(missing) + ".", ""]
    if any(k[0] in MVSNET_CANDIDATES for k in summaries):
        choice, lines = choose_single_stage(summaries, sizes)
        L += ["## The single-stage default (MVSNet family)", "", choose_single_stage.__doc__.split("\n\n")[0]
              .replace("\n    ", " ").replace("``", "`"), "", *[f"* {x}" for x in lines], "",
              (f"Chosen: `{choice}`." if choice else "No candidate passes: the family keeps the structural "
               "default (the two lines' row), and the rule's targets are not met."), ""]
    L += ["## Where the two lines gain nothing", "", *[f"* {v}" for v in verdicts(summaries)], "",
          "## The settings used", "",
          "Each row's setting as `tta.config.to_dict()` after the first call of each cell, when the wrapper has "
          "resolved its defaults (`\"auto\"` fields replaced by what the model's adapter chose).", ""]
    for r in rows:
        L += [f"**`{r}`**: {titles[r]}.", "",
              *settings_lines(r, [c for k, cells in results.items() if k[0] == r for c in cells.values()])]
    if args.discussion.is_file():  # the reading, written by hand
        L += [args.discussion.read_text().strip(), ""]
    finish_page(args.out, L, args.work)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_recipe"))
    ap.add_argument("--cells", type=Path, default=HERE / "outputs" / "recipe_cells",
                    help="where the measured cells are cached (committed: the page is written again from them)")
    ap.add_argument("--rows", nargs="*", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--mvsnet", metavar="CKPT", help="also a supervised MVSNet-cpu checkpoint with the two lines "
                    "(e.g. WORK/runs/mvs_baseline/model.pt of benchmarks/adaptation_sweep.py --mvsnet)")
    ap.add_argument("--mvsnet-rows", nargs="+", default=list(MVSNET_CANDIDATES), choices=list(MVSNET_CANDIDATES),
                    help="with --mvsnet: the two lines (mvs-supervised) and the candidate single-stage recipes")
    ap.add_argument("--splits", nargs="+", default=list(SPLITS), choices=list(SPLITS))
    ap.add_argument("--sizes", nargs="+", type=parse_size, default=[(96, 128), (192, 256)], metavar="HxW")
    ap.add_argument("--scenes", type=int, default=6, help="scenes per domain and split")
    ap.add_argument("--refs", nargs="+", type=int, default=list(range(8)),
                    help="reference views of each scene (0-7; the default, every view once, takes about 40 min of "
                         "timed calls with the three default rows)")
    ap.add_argument("--views", type=int, default=3, help="views the two lines are given per sample")
    ap.add_argument("--page-only", action="store_true", help="write the page from the cache, run nothing new")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "records" / "recipe.md",
                    help="the page (its figure: img/<its name>.png beside it)")
    ap.add_argument("--discussion", type=Path, default=ROOT / "benchmarks" / "discussions" / "recipe_discussion.md",
                    help="the reading spliced into the page")
    ap.add_argument("--title", default="The two lines with the library's defaults against plain inference")
    args = ap.parse_args()
    if not set(args.refs) <= set(range(8)) or args.scenes < 1 or args.views < 2:
        ap.error("--refs must be views 0-7 of the 8-view scenes, --scenes at least 1, --views at least 2")
    warnings.simplefilter("ignore", UserWarning)  # the guard's rejection warning, counted in the tables instead
    torch.set_num_threads(2)
    started = time.perf_counter()
    titles = {r: ROWS[r][2] for r in args.rows}
    rows = {r: (*ROWS[r][:2], {}) for r in args.rows}
    if args.mvsnet:
        for r in args.mvsnet_rows:
            titles[r], rows[r] = MVSNET_TITLES[r], (str(Path(args.mvsnet).resolve()), False, MVSNET_CANDIDATES[r])
    per_split = len(SHIFTED) * args.scenes * len(args.refs)
    if not args.page_only:
        print(f"{len(rows)} rows x {len(args.splits)} splits x {len(args.sizes)} sizes, {per_split} samples each: "
              f"about {expected_minutes(len(rows), len(args.splits), args.sizes, per_split):.0f} min of timed "
              "calls on 2 cores (docs/records/speed.md's times), plus rendering", file=sys.stderr, flush=True)
    # the cache key: each row's setting before its first call (a changed default is measured anew), its checkpoint's
    # file and the counts
    wrappers = {r: wrapper(c, s, f) for r, (c, s, f) in rows.items()}
    keys = {(r, h): f"{setting_key(keyed(w, b, h), w.runtime)}-{weights_id(rows[r][0])}-s{args.scenes}-"
                    f"r{'.'.join(map(str, args.refs))}-v{args.views}"
            for r, (w, b) in wrappers.items() for h in {size[0] for size in args.sizes}}
    results: dict = {}
    todo = [(r, sp, sz) for sp in args.splits for sz in args.sizes for r in rows]
    for i, (r, split, size) in enumerate(todo, 1):
        data = make_data(args.work, size, split, args.scenes, render=not args.page_only)
        cells = {}
        for d in SHIFTED:
            path = args.cells / r / keys[r, size[0]] / f"{split}_{size_name(size)}" / f"{d}.json"
            if args.page_only and not path.is_file():
                continue
            t0, cached = time.perf_counter(), path.is_file()
            cells[d] = cell(path, *rows[r], data, d, args.views, args.refs)
            s = cells[d]["samples"]
            print(f"[{i}/{len(todo)}] {r} {split} {size_name(size)} {d}: rel plain "
                  f"{statistics.fmean(x['plain']['rel'] for x in s):.3f}, adapted "
                  f"{statistics.fmean(x['adapted']['rel'] for x in s):.3f}, time / plain "
                  f"{sum(x['adapted']['seconds'] for x in s) / sum(x['plain']['seconds'] for x in s):.2f} "
                  + ("(cached)" if cached else f"({time.perf_counter() - t0:.0f} s)"), file=sys.stderr, flush=True)
        if len(cells) == len(SHIFTED):
            results[(r, split, size_name(size))] = cells
    write_page(args, titles, results, time.perf_counter() - started)


if __name__ == "__main__":
    main()
