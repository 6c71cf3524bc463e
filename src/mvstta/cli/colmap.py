"""``mvstta colmap``: a COLMAP sparse model, or a folder of photos through structure from motion, as a scene of the
folder layout ``mvstta eval`` reads."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from . import _dist
from ._errors import CLIError, leading_option
from ._options import add_common, positive_int
from ._records import check_apart
from ._requires import require


def add_colmap_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("colmap", help="a COLMAP model, or photos (structure from motion), as a scene for eval",
                       description="Write OUT/SCENE in the folder layout mvstta eval reads (images, cams, pair.txt; "
                                   "the model in sparse/, what each view is in colmap.json) from a COLMAP sparse "
                                   "model (--model, binary or text, COLMAP 3.8 or later) or from photos alone "
                                   "(--photos: features, matching and incremental mapping with pycolmap, resumable). "
                                   "Cameras with lens distortion are undistorted through pycolmap. Each view's "
                                   "depth range comes from the sparse points it sees (1st and 99th percentiles, "
                                   "times 0.75 and 1.25); pair.txt ranks source views by the public converters' "
                                   "triangulation-angle score. Needs pycolmap: pip install \"mvstta[colmap]\".")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", help="a COLMAP sparse model folder (cameras, images, points3D; .bin or .txt)")
    source.add_argument("--photos", help="a folder of photos (jpg, png, tif): structure from motion first")
    source.add_argument("--export", metavar="EVAL",
                        help="the other way: eval's output folder EVAL as one COLMAP dense workspace per scene in "
                             "OUT/SCENE (images, sparse, stereo/depth_maps and normal_maps, fusion.cfg), for COLMAP's "
                             "own fusion (colmap stereo_fusion --workspace_path OUT/SCENE --input_type geometric)")
    p.add_argument("--images", help="with --model: the folder its image names are relative to")
    p.add_argument("--out", required=True, help="where to write: the dataset folder of the scene (eval's --data) "
                                                 "for --model and --photos, the workspaces' folder for --export")
    p.add_argument("--scene", help="the scene's name (default: the name of the image folder, or of its parent where "
                                   "it is called 'images')")
    p.add_argument("--num-depth", type=positive_int, default=192,
                   help="depth hypotheses the cams' interval is for (give eval the same --num-depth)")
    p.add_argument("--depth-range", type=float, nargs=2, metavar=("LOW", "HIGH"),
                   help="every view's depth range, in the model's units, in place of the sparse points' (default: "
                        "from the points)")
    p.add_argument("--views-per-ref", type=positive_int, default=10, help="source views listed per view in pair.txt")
    p.add_argument("--no-undistort", action="store_true",
                   help="refuse cameras with lens distortion instead of undistorting their images")
    g = p.add_argument_group("structure from motion (--photos)")
    g.add_argument("--matcher", choices=("auto", "exhaustive", "sequential", "vocabtree"), default="auto",
                   help="how photos are paired: auto is exhaustive up to 200 photos, sequential above")
    g.add_argument("--vocab-tree", help="a COLMAP vocabulary tree file, for --matcher vocabtree")
    g.add_argument("--camera-model", default="SIMPLE_RADIAL",
                   help="COLMAP camera model of the photos (PINHOLE for known undistorted intrinsics)")
    g.add_argument("--camera-params", help="known intrinsics, comma-separated in COLMAP's order and pixel "
                                           "convention (e.g. PINHOLE: fx,fy,cx,cy), one camera for every photo, "
                                           "kept fixed (default: estimated)")
    g.add_argument("--camera-per-photo", action="store_true",
                   help="estimate one camera per photo (several devices or zooms) instead of one for all")
    g = p.add_argument_group("into COLMAP (--export)")
    g.add_argument("--scenes", nargs="+", help="the scenes of EVAL to export (default: every scene folder)")
    g.add_argument("--min-confidence", type=float, default=0.0,
                   help="pixels of confidence at most this get no depth in the workspace (0: every pixel)")
    g.add_argument("--fuse", action="store_true",
                   help="then fuse each workspace with COLMAP's fusion (pycolmap.stereo_fusion) into "
                        "OUT/SCENE/fused.ply")
    p.add_argument("--overwrite", action="store_true", help="replace OUT/SCENE (and start structure from motion "
                                                            "anew)")
    add_common(p)
    p.set_defaults(func=run_colmap)


def run_colmap(args: argparse.Namespace) -> int:
    if _dist.world() > 1:
        raise CLIError("mvstta colmap runs in one process (COLMAP uses every core itself): run it without torchrun",
                       quiet=not _dist.is_main())
    require("mvstta colmap", "colmap")
    from ..colmap import ConversionOptions, SfMOptions, convert_model, reconstruct

    _check_mode(args)
    if args.export:
        return _export(args)
    if args.model and not args.images:
        raise CLIError("--model needs --images, the folder its image names are relative to")
    images = Path(args.images or args.photos)
    scene = args.scene or (images.resolve().parent.name if images.name == "images" else images.resolve().name)
    out = Path(args.out)
    scene_dir = out / scene
    check_apart(images, scene_dir, "--images" if args.model else "--photos", "the scene folder (--out/--scene)")
    if args.model:
        check_apart(Path(args.model), scene_dir, "--model", "the scene folder (--out/--scene)")
    if scene_dir.exists() and not args.overwrite:
        raise CLIError(f"{scene_dir} exists; give --overwrite to replace it, or another --scene or --out")
    try:
        options = ConversionOptions(num_depth=args.num_depth, views_per_ref=args.views_per_ref,
                                    depth_range=tuple(args.depth_range) if args.depth_range else None,
                                    undistort=not args.no_undistort)
        sfm = None
        if args.photos:
            params = _camera_params(args.camera_params)
            sfm = SfMOptions(matcher=args.matcher, camera_model=args.camera_model, camera_params=params,
                             single_camera=not args.camera_per_photo, vocab_tree=args.vocab_tree, seed=args.seed)
            sfm.check_camera()
    except (ValueError, FileNotFoundError) as e:
        raise CLIError(leading_option(str(e), _OPTIONS) or str(e)) from None
    _quiet_colmap(args.debug)
    log = _log
    model, work = Path(args.model) if args.model else None, out / f".{scene}.sfm"
    try:
        if sfm is not None:
            if args.overwrite:
                shutil.rmtree(work, ignore_errors=True)
            model = reconstruct(images, work, sfm, log)
        record = convert_model(model, images, scene_dir, options, overwrite=args.overwrite, log=log)
        if sfm is not None:
            shutil.rmtree(scene_dir / "sfm", ignore_errors=True)
            work.rename(scene_dir / "sfm")
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        raise CLIError(str(e)) from None
    views = record["views"]
    if sfm is not None:
        from ..colmap import photo_names

        registered = {v["name"] for v in views}
        missing = [n for n in photo_names(images) if n not in registered]
        if missing:
            log(f"{len(missing)} of {len(missing) + len(views)} photos did not register and are left out: "
                + ", ".join(missing[:10]) + (", ..." if len(missing) > 10 else ""))
    if len(views) < 3:
        log(f"only {len(views)} views: eval's default of 3 views per sample needs 3; give eval --views {len(views)}")
    ranges = [v["depth_range"] for v in views]
    print(f"wrote {scene_dir}: {len(views)} views, depth {min(r[0] for r in ranges):.4g} to "
          f"{max(r[1] for r in ranges):.4g} ({sum(v['range_from'] == 'points' for v in views)} views' ranges from "
          f"their sparse points); next: mvstta eval --data {out} --checkpoint CKPT --out EVAL --fuse")
    return 0


#: the options of one way in (or out), with their defaults: given with another, they would do nothing
_MODE_OPTIONS = {
    "photos": {"matcher": "auto", "vocab_tree": None, "camera_model": "SIMPLE_RADIAL", "camera_params": None,
               "camera_per_photo": False},
    "model": {"images": None},
    "export": {"scenes": None, "min_confidence": 0.0, "fuse": False},
}
_CONVERSION_OPTIONS = {"scene": None, "num_depth": 192, "depth_range": None, "views_per_ref": 10,
                       "no_undistort": False}


def _check_mode(args: argparse.Namespace) -> None:
    """Refuse options that do nothing with the way chosen (--photos, --model or --export), naming them."""
    mode = next(m for m in ("photos", "model", "export") if getattr(args, m))
    idle = {k: v for m, opts in _MODE_OPTIONS.items() if m != mode for k, v in opts.items()}
    if mode == "export":
        idle.update(_CONVERSION_OPTIONS)
    given = sorted("--" + k.replace("_", "-") for k, default in idle.items() if getattr(args, k) != default)
    if given:
        raise CLIError(f"{', '.join(given)} do(es) nothing with --{mode}")


def _export(args: argparse.Namespace) -> int:
    """``--export``: each scene folder of eval's output as a COLMAP dense workspace, and with ``--fuse`` COLMAP's
    fusion of it."""
    from ..colmap import export_workspace
    from .fuse import scene_folders

    evaluated, out = Path(args.export), Path(args.out)
    if not evaluated.is_dir():
        raise CLIError(f"--export {evaluated}: eval output folder not found")
    check_apart(evaluated, out, "--export")
    if not args.min_confidence >= 0:
        raise CLIError(f"--min-confidence must be >= 0, got {args.min_confidence}")
    folders = scene_folders(evaluated, args.scenes)
    busy = [str(out / f.name) for f in folders if (out / f.name).exists()] if not args.overwrite else []
    if busy:
        raise CLIError(f"{', '.join(busy)} exist(s); give --overwrite to replace, or another --out")
    _quiet_colmap(args.debug)
    for folder in folders:
        try:
            record = export_workspace(folder, out / folder.name, args.min_confidence, overwrite=args.overwrite)
        except (ValueError, FileNotFoundError) as e:
            raise CLIError(str(e)) from None
        line = f"wrote {out / folder.name}: {record['views']} views"
        if args.fuse:
            import pycolmap

            fused = pycolmap.stereo_fusion(str(out / folder.name / "fused.ply"), str(out / folder.name),
                                           input_type="geometric", output_type="ply")
            line += f"; COLMAP's fusion: {fused.num_points3D()} points in {out / folder.name / 'fused.ply'}"
        print(line)
    return 0


def _camera_params(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise CLIError(f"--camera-params {text!r}: expected comma-separated numbers, e.g. 500,500,320,240") from None


#: ConversionOptions' and SfMOptions' fields -> the options that set them
_OPTIONS = {f: "--" + f.replace("_", "-") for f in ("num_depth", "views_per_ref", "depth_range", "vocab_tree",
                                                    "matcher", "camera_model", "camera_params")}


def _log(line: str) -> None:
    sys.stderr.write(f"colmap: {line}\n")
    sys.stderr.flush()


def _quiet_colmap(debug: bool) -> None:
    """COLMAP's own log (every image of every stage) only with --debug; its warnings and errors always."""
    import pycolmap

    pycolmap.logging.minloglevel = 0 if debug else 1
