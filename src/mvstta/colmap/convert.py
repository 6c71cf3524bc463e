"""A COLMAP sparse model and its images as one scene of the folder layout `mvstta.data.FolderDataset` reads::

    SCENE/images/{view:08d}.jpg|png   the model's registered images, in natural order of their names
    SCENE/cams/{view:08d}_cam.txt     world-to-camera, K (first pixel's centre at (0, 0)), the depth range
    SCENE/pair.txt                    each view's source views by the public converters' score
    SCENE/sparse/                     the (undistorted) model the cams come from, binary
    SCENE/colmap.json                 which image each view is, its range and where the range came from

The scene is written into a hidden folder beside ``SCENE`` and renamed onto it when complete, so that an
interrupted or refused conversion leaves nothing half written.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..data.io import Camera, PathLike, write_atomic, write_cam
from ..data.pairs import write_pair
from .model import ColmapView, model_views, read_model, sparse_points
from .selection import MIN_POINTS, DepthRange, depth_range, pair_scores, select_sources

__all__ = ["ConversionOptions", "convert_model"]

#: image files copied as they are; others are converted to PNG
COPIED = {".jpg": ".jpg", ".jpeg": ".jpg", ".png": ".png"}
RECORD = "colmap.json"


@dataclass(frozen=True)
class ConversionOptions:
    """How a model becomes a scene.

    Attributes:
        num_depth: the depth hypotheses the cam files' interval is for (``(high - low) / (num_depth - 1)``: eval
            with the same ``--num-depth``, 192 by default, spans each view's range).
        views_per_ref: source views listed per view in ``pair.txt`` (the public converters: 10).
        depth_range: ``(low, high)`` for every view in place of the sparse points' ranges.
        undistort: undistort the images of non-pinhole cameras through pycolmap (else refuse them).
    """

    num_depth: int = 192
    views_per_ref: int = 10
    depth_range: tuple[float, float] | None = None
    undistort: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.num_depth, int) and self.num_depth >= 2):
            raise ValueError(f"num_depth must be an int >= 2, got {self.num_depth!r}")
        if not (isinstance(self.views_per_ref, int) and self.views_per_ref >= 1):
            raise ValueError(f"views_per_ref must be an int >= 1, got {self.views_per_ref!r}")
        if self.depth_range is not None:
            low, high = self.depth_range
            if not (0 < low < high < float("inf")):
                raise ValueError(f"depth_range must be (low, high) with 0 < low < high, got {self.depth_range!r}")


def convert_model(model: PathLike, images: PathLike, scene_dir: PathLike, options: ConversionOptions | None = None,
                  overwrite: bool = False, log: Callable[[str], None] | None = None) -> dict:
    """Write the scene of a COLMAP sparse model (the module docstring's layout) and return its record
    (``colmap.json``'s content).

    Args:
        model: the sparse model folder (``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``).
        images: the folder the model's image names are relative to.
        scene_dir: the scene folder to write (its parent is the ``--data`` of ``mvstta eval``).
        options: `ConversionOptions` (``None``: the defaults).
        overwrite: replace an existing ``scene_dir``.
        log: called with a line for the user at each stage.

    Raises:
        FileNotFoundError: the model, an image it names, or the image folder is missing (named).
        FileExistsError: ``scene_dir`` exists and ``overwrite`` is False.
        ValueError: an unreadable or empty model, a camera model that cannot be used, an image whose size is not
            its camera's, a range that cannot be found (each naming the file or view).
    """
    options = options or ConversionOptions()
    log = log or (lambda line: None)
    model, images, scene_dir = Path(model), Path(images), Path(scene_dir)
    if scene_dir.exists() and not overwrite:
        raise FileExistsError(f"{scene_dir} exists; give another scene name or overwrite it")
    if not images.is_dir():
        raise FileNotFoundError(f"image folder not found: {images}")
    rec = read_model(model)
    partial = scene_dir.parent / f".{scene_dir.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    try:
        rec, pinhole_images, undistorted = _pinhole(rec, model, images, partial, options, log)
        record = {"model": str(model.resolve()), "images": str(images.resolve()), "undistorted": undistorted,
                  **_write_scene(rec, model, pinhole_images, partial, options, log)}
        shutil.rmtree(partial / "undistorted", ignore_errors=True)
        write_atomic(partial / RECORD, (json.dumps(record, indent=2) + "\n").encode())
        if scene_dir.exists():
            shutil.rmtree(scene_dir)
        partial.rename(scene_dir)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return record


def _pinhole(rec, model: Path, images: Path, work: Path, options: ConversionOptions, log):
    """The reconstruction with pinhole cameras and its image folder: as given, or undistorted into
    ``work/undistorted`` where a camera has distortion."""
    views = model_views(rec, pinhole_only=False)
    if not views:
        raise ValueError(f"{model}: the model has no registered image")
    distorted = sorted({v.model for v in views if v.distorted})
    if not distorted:
        return rec, images, False
    if not options.undistort:
        raise ValueError(f"{model}: cameras of model {', '.join(distorted)} have lens distortion; undistort them "
                         f"first (colmap image_undistorter --input_path {model} --image_path {images} "
                         "--output_path DENSE, then convert DENSE/sparse with DENSE/images)")
    _check_images(views, images, model)
    log(f"undistorting {len(views)} images of {', '.join(distorted)} cameras (pycolmap.undistort_images)")
    import pycolmap

    out = work / "undistorted"
    pycolmap.undistort_images(str(out), str(model), str(images))
    return read_model(out / "sparse"), out / "images", True


def _check_images(views: list[ColmapView], images: Path, model: Path) -> None:
    """Every view's image exists at its camera's size (read from the header)."""
    from PIL import Image

    for v in views:
        path = images / v.name
        if not path.is_file():
            raise FileNotFoundError(f"{path}: image {v.name!r} of {model} is missing from {images}")
        with Image.open(path) as im:
            size = (im.height, im.width)
        if size != v.size:
            raise ValueError(f"{path} is {size[1]}x{size[0]} (WxH) but its COLMAP camera {v.camera_id} is "
                             f"{v.size[1]}x{v.size[0]}: the model was made from other images")


def _write_scene(rec, model: Path, images: Path, out: Path, options: ConversionOptions, log) -> dict:
    """The scene's files in ``out`` from the pinhole reconstruction ``rec`` (of ``model``) and its ``images``; the
    record's per-view part."""
    views = model_views(rec)
    if len(views) < 2:
        raise ValueError(f"{model}: the model has {len(views)} registered image(s); a scene needs at least 2 views")
    _check_images(views, images, model)
    points, tracks = sparse_points(rec, views)
    centres = np.stack([v.centre for v in views])
    log(f"{len(views)} views, {len(points)} sparse points: scoring view pairs")
    sources = select_sources(pair_scores(points, tracks, centres), centres, options.views_per_ref)
    ranges = _ranges(views, points, tracks, options)
    (out / "images").mkdir()
    (out / "cams").mkdir()
    for vid, (v, r) in enumerate(zip(views, ranges)):
        _copy_image(images / v.name, out / "images", vid)
        interval = (r.high - r.low) / (options.num_depth - 1)
        write_cam(out / "cams" / f"{vid:08d}_cam.txt", Camera(v.E, v.K, r.low, interval, options.num_depth, r.high))
    write_pair(out / "pair.txt", dict(enumerate(sources)))
    (out / "sparse").mkdir()
    rec.write(str(out / "sparse"))
    fallback = [vid for vid, r in enumerate(ranges) if r.source == "fallback"]
    if fallback:
        log(f"views {fallback} see fewer than {MIN_POINTS} sparse points: they take the scene's widest range")
    return {"pixel_convention": "cams: the first pixel's centre at (0, 0) (COLMAP's at (0.5, 0.5): cx and cy "
                                "moved by -0.5)",
            "options": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(options).items()},
            "views": [{"view": vid, "name": v.name, "image_id": v.image_id, "camera_id": v.camera_id,
                       "points": r.points, "depth_range": [r.low, r.high], "range_from": r.source,
                       "sources": len(sources[vid]), "sharing_points": sum(s > 0 for _, s in sources[vid])}
                      for vid, (v, r) in enumerate(zip(views, ranges))]}



def _ranges(views: list[ColmapView], points: np.ndarray, tracks: list[list[int]],
            options: ConversionOptions) -> list[DepthRange]:
    """Each view's range: given, from its own points, or (too few) the widest range of the others."""
    if options.depth_range is not None:
        return [DepthRange(*options.depth_range, 0, "given")] * len(views)
    seen: list[list[int]] = [[] for _ in views]
    for p, track in enumerate(tracks):
        for v in track:
            seen[v].append(p)
    ranges = []
    for v, idx in zip(views, seen):
        z = points[idx] @ v.E[:3, :3].T[:, 2] + v.E[2, 3] if idx else np.zeros(0)
        ranges.append(depth_range(z))
    found = [r for r in ranges if r is not None]
    if not found:
        raise ValueError(f"no view sees {MIN_POINTS} sparse points in front of it, so no depth range can be "
                         "found: give the range (--depth-range LOW HIGH)")
    widest = DepthRange(min(r.low for r in found), max(r.high for r in found), 0, "fallback")
    return [r if r is not None else widest for r in ranges]


def _copy_image(src: Path, folder: Path, vid: int) -> Path:
    """``src`` as ``folder/{vid:08d}.jpg|png``: JPEG and PNG files copied, others converted to PNG."""
    suffix = COPIED.get(src.suffix.lower())
    if suffix is not None:
        dst = folder / f"{vid:08d}{suffix}"
        shutil.copyfile(src, dst)
        return dst
    from ..data.io import read_image, write_image

    dst = folder / f"{vid:08d}.png"
    write_image(dst, read_image(src))
    return dst
