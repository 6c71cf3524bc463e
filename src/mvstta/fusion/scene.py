"""Fusing a scene folder of the public output layout (`mvstta.data.outputs`) into one coloured point cloud."""

from __future__ import annotations

import io
import re
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..data.io import MVSFormatError, PathLike, read_cam, read_pfm, read_pfm_shape, write_atomic
from ..data.outputs import PAIR, ViewOutput, read_scene_pairs, read_view, view_paths
from .filter import FusionOptions, filter_view, points_of

__all__ = ["FusedCloud", "fuse_scene", "fuse_views", "ground_truth_cloud", "ply_name", "read_ply", "warn_if_empty",
           "write_ply"]


@dataclass
class FusedCloud:
    """A scene's fused points.

    Attributes:
        points: ``(N, 3)`` float32 world coordinates.
        colors: ``(N, 3)`` uint8 RGB, from each point's reference image.
        view_of: ``(N,)`` int32, the reference view each point comes from.
        views: per reference view, ``{"pixels", "confident", "kept"}`` counts.
        seconds: the wall time of the fusion.
    """

    points: np.ndarray
    colors: np.ndarray
    view_of: np.ndarray
    views: dict[int, dict[str, int]] = field(default_factory=dict)
    seconds: float = 0.0


def fuse_scene(scene_dir: PathLike, options: FusionOptions | None = None,
               progress: Callable[[int, int], None] | None = None) -> FusedCloud:
    """Filter every reference view of a scene folder's ``pair.txt`` against its source views and back-project what
    survives (`fuse_views` over the folder's files).

    Args:
        scene_dir: a scene folder with ``pair.txt``, ``depth_est/``, ``confidence/``, ``cams/`` and ``images/``.
        options: the filter's thresholds (``None``: the public code's defaults).
        progress: called with ``(views done, views)`` after each reference view.

    Raises:
        FileNotFoundError / MVSFormatError: a missing or malformed file, named; a source view listed in
            ``pair.txt`` whose files are missing is named with the reference view that lists it.
    """
    options = options or FusionOptions()
    scene_dir = Path(scene_dir)
    if not (scene_dir / PAIR).is_file():
        raise FileNotFoundError(f"missing pair file: {scene_dir / PAIR} (mvstta eval writes it per scene)")
    pairs = {ref: [v for v, _ in src] for ref, src in read_scene_pairs(scene_dir).items()}
    return fuse_views(pairs, lambda v: read_view(scene_dir, v, confidence=options.min_confidence > 0), options,
                      progress, where=str(scene_dir / PAIR))


def fuse_views(pairs: Mapping[int, Sequence[int]], load: Callable[[int], ViewOutput],
               options: FusionOptions | None = None, progress: Callable[[int, int], None] | None = None,
               where: str = "the pairs") -> FusedCloud:
    """Filter each reference view of ``pairs`` (``{ref: [source views]}``) against its source views and
    back-project what survives; ``load(view)`` gives a view's outputs, each read once. A reference view without
    source views is skipped (as the public fusion does)."""
    start = time.perf_counter()
    options = options or FusionOptions()
    cache: dict[int, tuple[ViewOutput, dict[str, torch.Tensor]]] = {}

    def view(v: int, listed_by: int | None = None) -> tuple[ViewOutput, dict[str, torch.Tensor]]:
        if v not in cache:
            try:
                out = load(v)
            except FileNotFoundError as e:
                if listed_by is None:
                    raise
                raise FileNotFoundError(f"{e} (source view {v} of reference view {listed_by} in {where})") from None
            cache[v] = out, {"depth": torch.as_tensor(out.depth, dtype=torch.float32),
                             "confidence": None if out.confidence is None else torch.as_tensor(out.confidence),
                             "K": torch.as_tensor(np.asarray(out.camera.intrinsic, np.float32)),
                             "E": torch.as_tensor(np.asarray(out.camera.extrinsic, np.float32))}
        return cache[v]

    todo = {ref: list(src) for ref, src in pairs.items() if src}
    points, colors, view_of, stats = [], [], [], {}
    for done, (ref, sources) in enumerate(todo.items(), 1):
        out, r = view(ref)
        srcs = [view(s, ref)[1] for s in sources]
        shapes = {tuple(s["depth"].shape) for s in srcs}
        if len(shapes) > 1:
            raise MVSFormatError(where, f"the source views of reference view {ref} have depth maps of different "
                                        f"sizes {sorted(shapes)}")
        with torch.no_grad():
            mask, fused = filter_view(r["depth"], r["confidence"], r["K"], r["E"],
                                      torch.stack([s["depth"] for s in srcs]), torch.stack([s["K"] for s in srcs]),
                                      torch.stack([s["E"] for s in srcs]), options)
            points.append(points_of(fused, mask, r["K"], r["E"]).numpy())
        colors.append(np.round(np.asarray(out.image)[mask.numpy()] * 255).astype(np.uint8))
        view_of.append(np.full(len(colors[-1]), ref, np.int32))
        confident = int((r["confidence"] > options.min_confidence).sum()) if r["confidence"] is not None \
            else r["depth"].numel()
        stats[ref] = {"pixels": int(r["depth"].numel()), "confident": confident, "kept": int(mask.sum())}
        if progress is not None:
            progress(done, len(todo))
    cloud = FusedCloud(np.concatenate(points) if points else np.zeros((0, 3), np.float32),
                       np.concatenate(colors) if colors else np.zeros((0, 3), np.uint8),
                       np.concatenate(view_of) if view_of else np.zeros(0, np.int32), stats)
    cloud.seconds = time.perf_counter() - start
    return cloud


def ground_truth_cloud(scene_dir: PathLike, views: list[int] | None = None) -> np.ndarray | None:
    """The ground-truth points ``(N, 3)`` of a scene folder: every pixel with ground-truth depth (``depth_gt/``)
    of ``views`` (default: those of ``pair.txt``) back-projected with its camera; ``None`` where a view has no
    ground truth."""
    scene_dir = Path(scene_dir)
    views = list(read_scene_pairs(scene_dir)) if views is None else views
    clouds = []
    for v in views:
        paths = view_paths(scene_dir, v)
        if not paths["gt"].is_file():
            return None
        gt, cam = read_pfm(paths["gt"]), read_cam(paths["cam"])  # the image is not needed
        size = read_pfm_shape(paths["depth"])  # the size the camera's K is for
        if gt.shape != size:
            raise MVSFormatError(paths["gt"], f"gt is {gt.shape[1]}x{gt.shape[0]} but the depth map {paths['depth']} "
                                              f"is {size[1]}x{size[0]}")
        gt = torch.from_numpy(gt)
        valid = torch.isfinite(gt) & (gt > 0)
        clouds.append(points_of(gt, valid, torch.from_numpy(cam.intrinsic.astype(np.float32)),
                                torch.from_numpy(cam.extrinsic.astype(np.float32))).numpy())
    return np.concatenate(clouds) if clouds else None


def ply_name(scene: str) -> str:
    """The file name of a scene's cloud: the public CasMVSNet's ``mvsnet{N:03d}_l3.ply`` for a DTU ``scanN``
    (what the DTU evaluation reads), else ``<scene>.ply``.

    Examples:
        >>> ply_name("scan4"), ply_name("Family")
        ('mvsnet004_l3.ply', 'Family.ply')
    """
    m = re.fullmatch(r"scan(\d+)", scene)
    return f"mvsnet{int(m.group(1)):03d}_l3.ply" if m else f"{scene}.ply"


def write_ply(path: PathLike, points: np.ndarray, colors: np.ndarray) -> None:
    """Write a binary PLY of vertices ``x, y, z`` (float32) and ``red, green, blue`` (uint8), as the public fusion
    does, atomically (`write_atomic`: an interrupted write leaves no half file). Refuses an
    empty cloud (``ValueError``) rather than writing one silently."""
    from plyfile import PlyData, PlyElement

    points, colors = np.asarray(points, np.float32), np.asarray(colors, np.uint8)
    if points.ndim != 2 or points.shape[1] != 3 or colors.shape != points.shape:
        raise ValueError(f"write_ply: points must be (N, 3) with colors (N, 3), got {points.shape} and "
                         f"{colors.shape}")
    if len(points) == 0:
        raise ValueError(f"write_ply: no points to write to {path}")
    vertex = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
                                          ("blue", "u1")])
    for i, k in enumerate("xyz"):
        vertex[k] = points[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        vertex[k] = colors[:, i]
    buf = io.BytesIO()
    PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(buf)
    write_atomic(path, buf.getvalue())


def read_ply(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(points (N, 3) float32, colors (N, 3) uint8)`` of a PLY's vertices (colours 0 where it has none)."""
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    points = np.stack([v[k] for k in "xyz"], 1).astype(np.float32)
    names = v.dtype.names or ()
    colors = np.stack([v[k] if k in names else np.zeros(len(v), np.uint8) for k in ("red", "green", "blue")], 1)
    return points, colors.astype(np.uint8)


def warn_if_empty(cloud: FusedCloud, scene: str, options: FusionOptions) -> bool:
    """Warn (naming the scene and the thresholds) when the filter kept no point; returns whether it kept any."""
    if len(cloud.points):
        return True
    why = ("It has no reference view with source views to fuse (check its pair.txt and depth maps)" if not cloud.views
           else "Lower --min-confidence or --min-views, or check the cameras")
    warnings.warn(f"fusion of scene {scene!r} kept no point ({options.describe()}); no PLY written for it. {why}",
                  stacklevel=2)
    return False
