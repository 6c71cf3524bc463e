"""``mvstta eval``: depth metrics of a checkpoint on a dataset, with or without test-time adaptation."""

from __future__ import annotations

import argparse
import csv
import io
import math
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

from .._checkpoint import ForeignCheckpoint, weights_hash
from .._progress import Progress
from ..config import TTAConfig
from ..data import ground_truth
from ..data.outputs import DEPTH
from ..metrics import depth_metrics
from ..models.public import load_public_checkpoint
from ..models.registry import get_backbone, load_checkpoint, predict
from ..tta import TTAWrapper
from . import _dist
from ._data import batch_of, data_layout
from ._errors import CLIError, fail, reraise
from ._files import write_json, write_text_atomic
from ._options import add_common, add_data_options, device_of, non_negative_int, positive_int
from ._outputs import PER_SAMPLE, check_complete, depth_file, warn_without_confidence, write_pairs, write_sample
from ._records import OutputLock, SampleRecord, changed_input, check_apart, input_fingerprint, run_locked
from ._requires import require
from ._settings import (
    TunedSizes,
    add_rows_options,
    check_stages,
    dataset_for,
    describe_settings,
    in_option_words,
    runtime_options,
    tta_settings,
)
from .fuse import add_fusion_options, fuse_outputs, fusion_options


def add_eval_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint, with or without test-time adaptation",
                       description="Depth metrics (rel, tau_1.03, tau_1.10) per sample and on average. Writes "
                                   "OUT/metrics.json, OUT/metrics.csv and, per scene, the layout of the public "
                                   "CasMVSNet test script: OUT/SCENE/depth_est, confidence, cams, images, pair.txt "
                                   "(and depth_gt where the data has ground truth, vis with pictures); --fuse fuses "
                                   "them into point clouds (mvstta fuse). "
                                   "Adapts with the settings stored in the checkpoint (its 'tta' entry), or "
                                   "without them with the library's defaults (the validated recipe); each option "
                                   "below overrides one of them; --tta-steps 0 gives the plain model.")
    p.add_argument("--data", required=True, help="dataset folder (any layout the readers support)")
    p.add_argument("--checkpoint", required=True, help="model.pt of mvstta train / meta-train, or a shipped name")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--backbone", help="refuse a checkpoint of another backbone; for a checkpoint of the public "
                                      "CasMVSNet or MVSNet code, the backbone to load it into (casmvsnet, mvsnet)")
    p.add_argument("--tta-steps", type=non_negative_int,
                   help="adaptation steps; 0: the plain model (checkpoint's; 3 without one)")
    p.add_argument("--tta-lr", type=float, help="adaptation step size alpha (checkpoint's; 1 without one)")
    p.add_argument("--top-k", type=int, help="top-K source views of the photometric loss (checkpoint's)")
    p.add_argument("--params", help="regex of the parameters that adapt, or 'auto' (the adapter's choice: the "
                                     "coarsest stage's cost regulariser) (checkpoint's; auto without one)")
    p.add_argument("--guard", action=argparse.BooleanOptionalAction, default=None,
                   help="keep only steps that do not raise the photometric loss (checkpoint's; on without one)")
    p.add_argument("--step-rule", choices=["sgd", "relative"], help="step rule (checkpoint's)")
    p.add_argument("--tta-max-step", type=float, metavar="T",
                   help="shorten each tensor's step to at most T times the tensor's norm; 0: not shortened "
                        "(checkpoint's; 0.006 without one)")
    add_rows_options(p)
    p.add_argument("--sufficient-decrease", type=float, metavar="C",
                   help="with the guard, keep a step only if it lowers the loss by at least C times the decrease "
                        "its gradient predicts (Armijo), in [0, 1) (checkpoint's; 0 without one)")
    p.add_argument("--backtracks", type=non_negative_int, metavar="R",
                   help="with the guard, retries of a rejected step, each at the config's backtrack_factor (0.5) "
                        "times the last step size (checkpoint's; 3 without one)")
    p.add_argument("--photo-stages", nargs="+", metavar="STAGE",
                   help="cascade stages the photometric loss scores, e.g. stage1 stage2 stage3, or auto (checkpoint's; "
                        "the coarsest stage without one: the adapter's choice)")
    p.add_argument("--tta-adapt-scale", type=float, metavar="S",
                   help="adapt on images resized by about S in (0, 1], predict at full resolution (checkpoint's; "
                        "1 without one)")
    p.add_argument("--tta-adapt-depths", type=float, metavar="F",
                   help="adapt with about F in (0, 1] of the depth hypotheses (evenly spaced, the range kept), "
                        "predict with all of them: cheaper steps for the MVSNet family (checkpoint's; 1 without one)")
    p.add_argument("--tta-adapt-crop", type=float, metavar="C",
                   help="adapt on the images' top-left window of about C in (0, 1] of each side, predict on the "
                        "whole images (checkpoint's; 1 without one)")
    p.add_argument("--onednn-backward", action=argparse.BooleanOptionalAction, default=None,
                   help="on the CPU, run the steps' backward passes through stride-1 3-D convolutions on oneDNN "
                        "(forward passes unchanged; how this machine runs, not a setting of the checkpoint; on by "
                        "default; the passes --onednn-forward moves differentiate through oneDNN whatever this says)")
    p.add_argument("--onednn-forward", action=argparse.BooleanOptionalAction, default=None,
                   help="on the CPU, run the steps' forward passes through those convolutions on oneDNN too (plain "
                        "inference and the prediction unchanged; on by default)")
    p.add_argument("--continual", action="store_true", help="carry adaptation from sample to sample")
    p.add_argument("--scene-samples", type=non_negative_int, metavar="K",
                   help="per-scene adaptation: adapt on each scene's first K samples (each continuing from the "
                        "last) and predict its other samples with their parameters at the cost of plain "
                        "inference; 0: every sample adapts (checkpoint's; 0 without one)")
    p.add_argument("--max-samples", type=positive_int, help="evaluate only the first samples")
    p.add_argument("--refs", type=int, nargs="+", help="only these reference view ids of every scene")
    p.add_argument("--no-files", action="store_true", help="write only the metrics, no depth maps or pictures")
    p.add_argument("--no-pictures", action="store_true",
                   help="no per-sample picture in OUT/<scene>/vis (about 0.5 s each at DTU's size)")
    p.add_argument("--fuse", action="store_true", help="then fuse the depth maps into one PLY per scene and score "
                                                       "the clouds where there is ground truth (mvstta fuse)")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted eval in OUT (its samples.jsonl), skipping the samples it holds")
    p.add_argument("--overwrite", action="store_true", help="start anew in an OUT that holds an earlier eval")
    add_data_options(p, views=None, photo_views=None, default_help="checkpoint's; without one 3 and 1, on DTU 5 and 2")
    add_fusion_options(p)
    add_common(p)
    p.set_defaults(func=run_eval)


def evaluate(args: argparse.Namespace, quiet: bool = False, config: TTAConfig | None = None,
             need_gt: str | None = None) -> dict:
    """Run the evaluation described by ``args`` (the ``eval`` options); returns the metrics dict. ``config``: the
    adaptation to run in place of the one the options and the checkpoint give (``mvstta tune``'s candidates).
    Scenes without ground truth are predicted and written, without metrics, unless ``need_gt`` says why the
    caller needs them (then they are refused before any work). The output folder is locked for the run
    (`OutputLock`, rank 0 under torchrun)."""
    check_apart(Path(args.data), Path(args.out))
    return run_locked(Path(args.out), lambda: _evaluate(args, quiet, config, need_gt))


def _evaluate(args: argparse.Namespace, quiet: bool, config: TTAConfig | None, need_gt: str | None) -> dict:
    device = device_of(args.device)
    out = Path(args.out)
    main = _dist.is_main()  # under torchrun, rank 0 writes the record and the summaries
    if args.resume and args.overwrite:
        raise CLIError("--resume continues the eval in --out, --overwrite starts anew: give one of them")
    model, ckpt = _load(args, device)
    backbone = ckpt["backbone"]
    if config is None:
        layout = data_layout(Path(args.data)) if Path(args.data).exists() else "folder"
        config, sources = tta_settings(args, ckpt, layout)
    else:
        sources = dict.fromkeys(config.to_dict(), "given")
    ds, config = dataset_for(args, backbone, config, sources, need_gt)
    check_stages(config, ds, sources)
    torch.manual_seed(args.seed)
    tta = None
    if config.steps > 0:
        try:
            tta = TTAWrapper.from_config(model, config, adapter=get_backbone(backbone).adapter(),
                                         runtime=runtime_options(args))
        except ValueError as e:
            raise CLIError(in_option_words(str(e), [k for k, v in sources.items() if v == "option"])) from None
    if main and not quiet:
        print(describe_settings(config, sources, runtime_options(args)))
    order = list(range(len(ds)))
    if getattr(args, "refs", None):
        order = [i for i, (_, ref) in enumerate(ds.samples) if ref in set(args.refs)]
        if not order:
            raise CLIError(f"--refs {args.refs}: no scene of {args.data} has these reference views")
    if args.max_samples is not None:
        order = order[: args.max_samples]
    settings = record_settings(args, ckpt, model)
    record = None
    if main:
        record = SampleRecord(out, {"settings": settings, "tta": config.to_dict()}, resume=args.resume,
                              overwrite=args.overwrite, summaries=("metrics.json", "metrics.csv"),
                              per_sample=PER_SAMPLE)
    if record is not None and not args.no_files:  # a recorded sample whose depth map is gone runs again
        _run_again(record, [(k, depth_file(out, *k)) for k in sorted(record.finished)
                            if not depth_file(out, *k).is_file()], "lack their depth map", quiet)
    if record is not None:  # a recorded sample whose input files changed since runs again
        _run_again(record, _changed_inputs(record, ds), "read input files that changed since", quiet)
    done = _dist.broadcast(record.finished if record else None)
    bar = Progress(len(order), "eval", enabled=main and not quiet, every=20)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    n, rank = _dist.world(), _dist.rank()
    work = _work_lists(ds, order, done, config.scene_samples, n)
    finished = len(order) - sum(record for items in work for _, record in items)
    mine = work[rank]
    sizes = TunedSizes(args.checkpoint, ckpt.get("tuned_on"), enabled=not quiet)
    for j in range(max(map(len, work))):  # a round: one sample per rank, gathered by rank 0 as it finishes
        result, failure = None, None
        if j < len(mine):
            i, keep = mine[j]
            try:
                result = _sample_or_error(args, ds, i, device, model, backbone, tta, config, out, write=keep)
            except (ValueError, OSError, RuntimeError) as e:  # its files could not be written (a full disk)
                reraise(e)
                failure = (f"rank {rank}: " if n > 1 else "") + f"{type(e).__name__}: {e}"
            result = result if keep else None
        gathered = _dist.gather((result, failure))
        failures = [f for _, f in gathered if f is not None]
        for row, _ in gathered:
            if row is None or record is None:
                continue
            record.add(row)
            sizes.check(row)
            finished += 1
            if "error" in row and not quiet:
                sys.stderr.write(f"mvstta: sample {row['scene']} view {row['ref_view']} skipped: {row['error']}\n")
            bar.update(finished, **({"rel": row.get("rel", math.nan)} if ds.has_ground_truth else {}))
        if failures:  # every rank stops after the same round, whose finished samples are recorded
            raise CLIError("; ".join(failures) + "; the samples finished before it are recorded in "
                           f"{out / 'samples.jsonl'}: --resume continues", quiet=not main)
    if record is None:  # another rank: rank 0 writes the results
        return {}
    rows = [{k: v for k, v in record.done[ds.samples[i]].items() if k != INPUTS} for i in order]
    if not args.no_files:
        write_pairs(out, ds, rows)
    samples = [r for r in rows if "error" not in r]
    errors = [r for r in rows if "error" in r]
    valid = [s for s in samples if s["rel"] == s["rel"]]
    if not samples:
        raise CLIError(f"every sample failed; the first: {errors[0]['scene']} view {errors[0]['ref_view']}: "
                       f"{errors[0]['error']}")
    if not valid and ds.has_ground_truth:
        raise CLIError(f"no sample of {args.data} has valid ground truth (a ground-truth pixel > 0 inside the "
                       "depth range)")
    check_complete(out, record, samples, args.no_files)
    summary = {k: statistics.fmean(s[k] for s in valid) for k in METRICS} if valid else {}
    summary["seconds_per_sample"] = statistics.fmean(s["seconds"] for s in samples)
    summary["predicted"] = len(samples)
    summary["samples"] = len(valid)
    summary["failed"] = len(errors)
    summary["without_ground_truth"] = len(samples) - len(valid)
    try:
        import resource

        summary["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    except ImportError:  # not on Windows
        pass
    if device.type == "cuda":
        summary["peak_cuda_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    result = {"summary": summary, "samples": samples, "errors": errors, "complete": True,
              "config": {k: v for k, v in vars(args).items() if k != "func"},
              "data": {"layout": type(ds).__name__, "interval_scale": ds.interval_scale, "num_depth": ds.num_depth,
                       "views": config.model_views, "photo_views": config.photo_views,
                       "ground_truth": ds.has_ground_truth},
              "tta": {"settings": config.to_dict(), "sources": sources}}
    buf = io.StringIO()
    fields = list(dict.fromkeys(k for s in samples for k in s))
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    w.writerows(samples)
    write_text_atomic(out / "metrics.csv", buf.getvalue())
    write_json(out / "metrics.json", result)  # last: its presence means a finished run
    return result


#: the depth metrics of a sample (`depth_metrics`), averaged in the summary
METRICS = ("rel", "tau_1.03", "tau_1.10")
#: the record's key of a sample's input files' signatures (`input_fingerprint`), kept out of metrics.json
INPUTS = "inputs"


def record_settings(args: argparse.Namespace, ckpt: dict, model: torch.nn.Module) -> dict:
    """What a resumed eval must share with the record it continues: the options that change a result, with the
    paths made absolute (``--data ./d`` and ``--data d`` are one folder) and the weights' hash (a checkpoint file
    replaced by another model is another run). Not the output folder's place: an interrupted OUT moved or copied
    elsewhere continues there."""
    settings = {k: v for k, v in vars(args).items() if k not in _NOT_SETTINGS}
    for key in ("data", "checkpoint"):
        if settings.get(key) is not None and Path(settings[key]).exists():
            settings[key] = str(Path(settings[key]).resolve())
    settings["weights_sha256"] = ckpt.get("model_sha256") or weights_hash(model.state_dict())
    return settings


def _load(args: argparse.Namespace, device: torch.device) -> tuple[torch.nn.Module, dict]:
    """An mvstta checkpoint; with ``--backbone``, also a checkpoint of the public CasMVSNet / MVSNet code."""
    backbone = getattr(args, "backbone", None)
    try:
        return load_checkpoint(args.checkpoint, backbone=backbone, map_location=device)
    except ForeignCheckpoint as e:
        if backbone is None:
            raise CLIError(f"{e}; for a checkpoint of the public CasMVSNet or MVSNet code give --backbone "
                           "casmvsnet or mvsnet") from None
        try:
            return load_public_checkpoint(args.checkpoint, backbone, map_location=device)
        except (FileNotFoundError, ValueError) as e2:
            raise CLIError(str(e2)) from None
    except (FileNotFoundError, ValueError) as e:
        raise CLIError(str(e)) from None


#: eval options that do not change a sample's result (a resumed run may differ in them)
_NOT_SETTINGS = ("func", "resume", "overwrite", "max_samples", "device", "debug", "no_pictures", "out")


def _work_lists(ds, order: list[int], done, scene_samples: int | None, n: int) -> list[list[tuple[int, bool]]]:
    """Per rank, the ``(sample index, record it)`` pairs to run, in order. Samples are dealt out one by one;
    with per-scene adaptation whole scenes are, and a scene partly done in an interrupted run runs its first
    ``scene_samples`` samples again (not recorded again) so that its adaptation is the uninterrupted run's."""
    if scene_samples is None:
        todo = [(i, True) for i in order if ds.samples[i] not in done]
        return [todo[r::n] for r in range(n)]
    scenes: dict[str, list[int]] = {}
    for i in order:
        scenes.setdefault(ds.samples[i][0], []).append(i)
    pending = lambda i: ds.samples[i] not in done  # noqa: E731
    runs = [[(i, pending(i)) for j, i in enumerate(idx) if j < scene_samples or pending(i)]
            for idx in scenes.values() if any(map(pending, idx))]
    return [[item for run in runs[r::n] for item in run] for r in range(n)]


def _changed_inputs(record: SampleRecord, ds) -> list[tuple[tuple[str, int], Path]]:
    """The recorded samples whose input files (images, cams, pair file, ground truth) changed since they were
    recorded, each with the first changed file: a resumed run computes them again instead of mixing old and new
    inputs."""
    index = {k: i for i, k in enumerate(ds.samples)}
    return [(k, ds.root / f) for k in sorted(record.finished) if k in index and (f := changed_input(
        record.done[k].get(INPUTS), input_fingerprint(ds.input_files(index[k]), ds.root)))]


def _run_again(record: SampleRecord, stale: list[tuple[tuple[str, int], Path]], why: str, quiet: bool) -> None:
    """Forget the recorded samples of ``stale`` (each with the file that makes it stale), saying so on stderr."""
    for k, _ in stale:
        del record.done[k]
    if stale and not quiet:
        sys.stderr.write(f"mvstta: {len(stale)} recorded sample(s) {why} (the first: {stale[0][1]}): they run "
                         "again\n")


def _sample_or_error(args, ds, i, device, model, backbone, tta, config, out, write=True) -> dict:
    """One sample's row, or ``{scene, ref_view, error}`` when it cannot be read or run."""
    scene, ref = ds.samples[i]
    n = config.model_views
    try:
        batch = batch_of(ds, [i], device)
        t0 = time.perf_counter()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if tta is None:
            pred, info = predict(model, backbone, batch, n), {}
        else:
            per_scene = {"scene": scene} if config.scene_samples is not None else {}
            pred = tta(batch["imgs"], batch["proj_matrices"], batch["depth_values"], **per_scene)
            info = pred["tta"]
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        seconds = time.perf_counter() - t0
        m = dict.fromkeys(METRICS, math.nan)  # without ground truth: no metrics (NaN, as a sample without valid gt)
        if "depth" in batch:
            gt, mask = ground_truth(batch)
            m = {k: float(v[0]) for k, v in depth_metrics(pred["depth"].detach(), gt, mask).items()}
    except (ValueError, OSError, RuntimeError) as e:  # MVSFormatError is a ValueError
        reraise(e)
        return {"scene": scene, "ref_view": int(ref), "error": f"{type(e).__name__}: {e}"}
    row = {"scene": scene, "ref_view": int(ref), **m, "seconds": seconds,
           "height": int(batch["imgs"].shape[-2]), "width": int(batch["imgs"].shape[-1]),
           INPUTS: input_fingerprint(ds.input_files(i), ds.root)}
    if info:
        losses = info["loss"] or [math.nan]  # a sample predicted with a scene's carried parameters has none
        row.update(tta_steps=info["steps"], tta_loss_first=losses[0], tta_loss_last=losses[-1],
                   tta_nonfinite=info["nonfinite"], tta_rejected=info.get("rejected", 0),
                   tta_adapted=info.get("adapted", True), tta_max_step=info.get("max_step"))
    if write and not args.no_files and not write_sample(out, row, pred, batch, backbone,
                                                        pictures=not getattr(args, "no_pictures", False)):
        warn_without_confidence()
    return row


def run_eval(args: argparse.Namespace) -> int:
    if args.fuse and args.no_files:
        raise CLIError("--fuse fuses the depth maps eval writes: drop --no-files")
    if args.fuse:
        require("mvstta eval --fuse", "fusion")
    options = fusion_options(args) if args.fuse else None
    res = evaluate(args)
    if not res:  # not rank 0 under torchrun
        return 0
    s = res["summary"]
    if res["data"]["ground_truth"]:
        print(f"{'samples':>8s}{'rel':>9s}{'tau_1.03':>10s}{'tau_1.10':>10s}{'s/sample':>10s}")
        print(f"{s['samples']:8d}{s['rel']:9.3f}{s['tau_1.03']:10.2f}{s['tau_1.10']:10.2f}"
              f"{s['seconds_per_sample']:10.3f}")
    else:
        print(f"{s['predicted']} samples predicted in {s['seconds_per_sample']:.3f} s each; {args.data} has no "
              "ground-truth depth, so no depth metrics")
    print(f"wrote {Path(args.out) / 'metrics.json'}" + ("" if args.no_files else
                                                        f" and the depth maps in {Path(args.out)}/<scene>/{DEPTH}"))
    blind = [r for r in res["samples"] if r["rel"] != r["rel"]]
    if blind and res["data"]["ground_truth"]:
        warnings.warn(f"{len(blind)} sample(s) have no valid ground-truth pixel and are left out of the summary "
                      f"(the first: {blind[0]['scene']} view {blind[0]['ref_view']})", stacklevel=2)
    if options is not None:
        print(f"fusion: {options.describe()}")
        with OutputLock(Path(args.out)):
            fuse_outputs(Path(args.out), options, args)
    if res["errors"]:
        return fail(f"{len(res['errors'])} sample(s) failed and are left out of the summary (listed under "
                    f"'errors' in {Path(args.out) / 'metrics.json'}); --resume tries them again", code=1)
    return 0


