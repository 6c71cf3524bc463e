"""``mvstta fuse``: the depth maps ``mvstta eval`` wrote (the public per-scene layout) fused into one PLY per scene,
scored against the ground truth where the layout has it."""

from __future__ import annotations

import argparse
import math
import statistics
import warnings
from pathlib import Path

from .._progress import Progress
from ..data.outputs import DEPTH, GT, PAIR
from ..fusion import FusionOptions, fuse_scene, ground_truth_cloud, ply_name, warn_if_empty, write_ply
from . import _dist
from ._errors import CLIError, leading_option
from ._files import remove_orphans, write_json
from ._records import OutputLock
from ._requires import require

#: metric distances, as shares of the scene's median ground-truth depth, where not given
F_THRESHOLD_SHARE, MAX_DIST_SHARE = 0.01, 0.1
RESULT = "fusion.json"


def add_fusion_options(p: argparse.ArgumentParser) -> None:
    """The filter's and the metrics' options (``mvstta fuse`` and ``mvstta eval --fuse``)."""
    d = FusionOptions()
    g = p.add_argument_group("fusion (the public code's defaults)")
    g.add_argument("--fusion", choices=("standard", "dynamic"), default=d.method,
                   help="standard: CasMVSNet's filter_depth; dynamic: the dynamic consistency of later public code")
    g.add_argument("--min-confidence", type=float, default=d.min_confidence,
                   help=f"keep pixels with confidence above this (default {d.min_confidence}; 0: every pixel)")
    g.add_argument("--min-views", type=int, default=d.min_views,
                   help=f"standard: agreeing source views needed (default {d.min_views})")
    g.add_argument("--pixel-error", type=float, default=d.max_pixel_error,
                   help=f"standard: reprojection error below this, in pixels (default {d.max_pixel_error})")
    g.add_argument("--depth-error", type=float, default=d.max_depth_error,
                   help=f"standard: relative depth error below this (default {d.max_depth_error})")
    g.add_argument("--dist-base", type=float, default=d.dist_base,
                   help=f"dynamic: pixels allowed per level (default {d.dist_base})")
    g.add_argument("--rel-diff-base", type=float, default=d.rel_diff_base,
                   help="dynamic: relative depth allowed per level (default 1/1300)")
    g.add_argument("--f-threshold", type=float, default=None,
                   help="distance of precision, recall and F-score, in scene units (default: "
                        f"{F_THRESHOLD_SHARE:g} of the scene's median ground-truth depth)")
    g.add_argument("--max-dist", type=float, default=None,
                   help="distances from this on are left out of accuracy and completeness (default: "
                        f"{MAX_DIST_SHARE:g} of the scene's median ground-truth depth)")
    g.add_argument("--density", type=float, default=None,
                   help="reduce both clouds to this point spacing before scoring (default: not reduced)")


#: FusionOptions field -> the option that sets it
_FUSION_OPTIONS = {"method": "--fusion", "min_confidence": "--min-confidence", "min_views": "--min-views",
                   "max_pixel_error": "--pixel-error", "max_depth_error": "--depth-error", "dist_base": "--dist-base",
                   "rel_diff_base": "--rel-diff-base"}


def fusion_options(args: argparse.Namespace) -> FusionOptions:
    """The filter's options of ``args``, and its metric distances checked, before any work; errors name the
    option."""
    for option in ("f_threshold", "max_dist", "density"):
        value = getattr(args, option, None)
        if value is not None and not (value > 0 and math.isfinite(value)):
            raise CLIError(f"--{option.replace('_', '-')} must be a distance > 0 in the scene's units, got {value}")
    try:
        return FusionOptions(method=args.fusion, min_confidence=args.min_confidence, min_views=args.min_views,
                             max_pixel_error=args.pixel_error, max_depth_error=args.depth_error,
                             dist_base=args.dist_base, rel_diff_base=args.rel_diff_base)
    except ValueError as e:
        raise CLIError(leading_option(str(e), _FUSION_OPTIONS) or f"fusion options: {e}") from None


def add_fuse_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fuse", help="fuse eval's depth maps into point clouds (PLY)",
                       description="Filter the depth maps in OUT (the per-scene layout mvstta eval writes) by "
                                   "confidence and geometric consistency with each view's source views, and write "
                                   "one PLY per scene to OUT (mvsnetNNN_l3.ply for a DTU scanN, else SCENE.ply). "
                                   f"Scores each cloud where the layout has ground truth; results in OUT/{RESULT}.")
    p.add_argument("out", help="the eval output folder")
    p.add_argument("--scenes", nargs="+", default=None, help="the scenes to fuse (default: every scene folder)")
    add_fusion_options(p)
    p.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    p.set_defaults(func=run_fuse)


def scene_folders(out: Path, scenes: list[str] | None = None) -> list[Path]:
    """The scene folders of an eval output (those with ``pair.txt`` and depth maps), or the ``scenes`` named."""
    if scenes is not None:
        missing = [s for s in scenes if not (out / s / PAIR).is_file()]
        if missing:
            raise CLIError(f"--scenes {missing}: no {PAIR} in {', '.join(str(out / s) for s in missing)}")
        return [out / s for s in scenes]
    found = sorted(p for p in out.iterdir() if (p / PAIR).is_file() and (p / DEPTH).is_dir()) if out.is_dir() else []
    if not found:
        raise CLIError(f"{out} holds no scene folder with {PAIR} and {DEPTH}/ (write them with mvstta eval)")
    return found


def fuse_outputs(out: Path, options: FusionOptions, args: argparse.Namespace, scenes: list[str] | None = None,
                 quiet: bool = False) -> dict:
    """Fuse every scene folder of ``out`` (or ``scenes``), write the PLYs and ``out/fusion.json`` (with the metric
    options of ``args``); returns its content."""
    from ..metrics.pointcloud import cloud_metrics

    folders = scene_folders(out, scenes)
    (out / RESULT).unlink(missing_ok=True)  # retracted: a run stopped part way leaves no summary of another run
    results = {}
    for folder in folders:
        _warn_if_too_few_sources(folder, options)
        cloud = fuse_scene(folder, options, progress=_progress(f"fuse {folder.name}", enabled=not quiet))
        row = {"points": len(cloud.points), "views": len(cloud.views), "seconds": cloud.seconds,
               "seconds_per_view": cloud.seconds / max(len(cloud.views), 1), "per_view": cloud.views}
        if warn_if_empty(cloud, folder.name, options):
            write_ply(out / ply_name(folder.name), cloud.points, cloud.colors)
            row["ply"] = ply_name(folder.name)
            gt = ground_truth_cloud(folder, list(cloud.views))
            if gt is not None and len(gt):
                row["metrics"] = scene_metrics(cloud.points, gt, folder, list(cloud.views), args, cloud_metrics)
            row["picture"] = str(draw_cloud(folder, cloud, gt, row.get("metrics")).relative_to(out))
        results[folder.name] = row
        if not quiet:
            m = row.get("metrics")
            print(f"{folder.name}: {row['points']} points from {row['views']} views in {row['seconds']:.1f} s"
                  + (f"; accuracy {m['accuracy']:.4g}, completeness {m['completeness']:.4g}, F-score "
                     f"{m['fscore']:.1f} % at {m['threshold']:.4g}" if m else ""))
    summary = {}
    scored = [r["metrics"] for r in results.values() if "metrics" in r]
    if not scored and not quiet:
        print(f"no scene of {out} has ground truth ({GT}/): the clouds are not scored")
    if scored:
        summary = {k: statistics.fmean(m[k] for m in scored) for k in ("accuracy", "completeness", "overall",
                                                                       "precision", "recall", "fscore")}
    result = {"options": options.to_dict(), "scenes": results, "summary": summary}
    write_json(out / RESULT, result)
    return result


def _warn_if_too_few_sources(folder: Path, options: FusionOptions) -> None:
    """Warn before fusing when the standard filter asks for more agreeing views than ``pair.txt`` lists for any
    reference view (no pixel could pass)."""
    from ..data.outputs import read_scene_pairs

    most = max((len(src) for src in read_scene_pairs(folder).values()), default=0)
    if options.method == "standard" and most < options.min_views:
        warnings.warn(f"{folder / PAIR}: each view has at most {most} source view(s), fewer than the "
                      f"{options.min_views} agreeing ones --min-views asks for, so no pixel can pass; give "
                      f"--min-views {max(most, 1)} or fewer (or evaluate more views per scene)", stacklevel=3)


def draw_cloud(folder: Path, cloud, gt, metrics: dict | None) -> Path:
    """``<scene>/vis/cloud.png``: the fused cloud seen from its first reference view, in its colours and, where
    there is ground truth, coloured by each point's distance to it (0 to twice the F-score's threshold, with a
    colour bar in the cams' units)."""
    from ..data.io import read_cam, read_pfm_shape
    from ..data.outputs import view_paths
    from . import _figures as fig_

    first = next(iter(cloud.views))
    cam = read_cam(view_paths(folder, first)["cam"])
    size = read_pfm_shape(view_paths(folder, first)["depth"])  # the cam's K is at the depth map's size
    fig, axes = fig_.figure(1, 1 if metrics is None else 2, (4.0, 4.0 * size[0] / size[1] + 0.45))
    fig_.image_panel(axes[0][0], fig_.cloud_rgb(cloud.points, cloud.colors / 255.0, cam.intrinsic, cam.extrinsic,
                                                size), f"{len(cloud.points)} points, seen from view {first}")
    if metrics is not None:
        from scipy.spatial import cKDTree

        distance, _ = cKDTree(gt).query(cloud.points)
        image = fig_.cloud_image(cloud.points, distance, cam.intrinsic, cam.extrinsic, size)
        im = fig_.error_panel(axes[0][1], image, 2 * metrics["threshold"],
                              f"distance to the ground truth (F-score {metrics['fscore']:.1f} %)")
        fig_.colour_bar(fig, im, axes[0][1], "distance (cam units)")
    fig.suptitle(folder.name, fontsize=11)
    return fig_.save(fig, folder / "vis" / "cloud.png")


def _progress(desc: str, enabled: bool):
    """A ``(done, total)`` callback drawing a progress line (made at the first call, when the total is known)."""
    bars: list[Progress] = []

    def update(done: int, total: int) -> None:
        if not bars:
            bars.append(Progress(total, desc, enabled=enabled, every=10))
        bars[0].update(done)

    return update


def scene_metrics(points, gt, folder: Path, views: list[int], args: argparse.Namespace, cloud_metrics) -> dict:
    """The cloud's metrics against ``gt``, with the distances of ``args`` or the defaults relative to the median
    of the scene's ground-truth depths (those of ``views``; recorded beside them)."""
    import numpy as np

    from ..data.io import read_pfm
    from ..data.outputs import view_paths

    depths = np.concatenate([d[np.isfinite(d) & (d > 0)] for d in (read_pfm(view_paths(folder, v)["gt"])
                                                                     for v in views)])
    scale = float(np.median(depths))
    threshold = args.f_threshold if args.f_threshold is not None else F_THRESHOLD_SHARE * scale
    max_dist = args.max_dist if args.max_dist is not None else MAX_DIST_SHARE * scale
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m = cloud_metrics(points, gt, threshold, max_dist=max_dist, density=args.density)
    return {**m, "threshold": threshold, "max_dist": max_dist, "density": args.density,
            "median_gt_depth": scale}


def run_fuse(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if not out.is_dir():
        raise CLIError(f"eval output folder not found: {out}")
    require("mvstta fuse", "fusion")
    options = fusion_options(args)
    if not _dist.is_main():  # under torchrun one process fuses (the scenes' files are shared)
        return 0
    with OutputLock(out):  # one run writes a folder at a time
        remove_orphans(out)  # what a killed fuse or eval left (temporary PLY, depth and picture files)
        print(f"fusion: {options.describe()}")
        fuse_outputs(out, options, args, args.scenes)
    return 0
