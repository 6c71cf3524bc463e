"""The per-scene output layout of the public MVSNet-family test scripts (CasMVSNet's ``test.py``), the one their
fusion scripts read, and what ``mvstta eval`` writes::

    OUT/<scene>/depth_est/{view:08d}.pfm    the predicted depth map (h, w)
    OUT/<scene>/confidence/{view:08d}.pfm   its confidence (h, w), in [0, 1]
    OUT/<scene>/cams/{view:08d}_cam.txt     the camera of that depth map: K at (h, w), after every resize and crop
    OUT/<scene>/images/{view:08d}.jpg       the reference image at (h, w)
    OUT/<scene>/pair.txt                    the views written, each with its source views among them
    OUT/<scene>/depth_gt/{view:08d}.pfm     where the data has it, the ground-truth depth at (h, w) (0: none)

A scene folder is also a scene of `FolderDataset` (``images``, ``cams``, ``pair.txt``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import (
    Camera,
    MVSFormatError,
    PathLike,
    read_cam,
    read_image,
    read_pfm,
    write_cam,
    write_image,
    write_pfm,
)
from .pairs import read_pair, write_pair

__all__ = ["ViewOutput", "read_scene_pairs", "read_view", "view_paths", "write_scene_pairs", "write_view",
           "written_views"]

DEPTH, CONFIDENCE, CAMS, IMAGES, PAIR, GT = "depth_est", "confidence", "cams", "images", "pair.txt", "depth_gt"


@dataclass
class ViewOutput:
    """One reference view's outputs.

    Attributes:
        view: the view's id.
        depth: ``(h, w)`` float32 depth map.
        confidence: ``(h, w)`` float32 in [0, 1], or ``None`` where not written (or not read).
        camera: the depth map's camera (K at ``(h, w)``).
        image: ``(h, w, 3)`` float32 in [0, 1], the reference image at the depth map's size.
        gt_depth: ``(h, w)`` ground-truth depth (0 where none), or ``None``.
    """

    view: int
    depth: np.ndarray
    confidence: np.ndarray | None
    camera: Camera
    image: np.ndarray
    gt_depth: np.ndarray | None = None


def view_paths(scene_dir: PathLike, view: int) -> dict[str, Path]:
    """The files of ``view`` in a scene folder: ``depth``, ``confidence``, ``cam``, ``image``, ``gt``.

    Examples:
        >>> sorted(str(p) for p in view_paths("out/scan1", 3).values())  # doctest: +NORMALIZE_WHITESPACE
        ['out/scan1/cams/00000003_cam.txt', 'out/scan1/confidence/00000003.pfm',
         'out/scan1/depth_est/00000003.pfm', 'out/scan1/depth_gt/00000003.pfm', 'out/scan1/images/00000003.jpg']
    """
    d = Path(scene_dir)
    return {"depth": d / DEPTH / f"{view:08d}.pfm", "confidence": d / CONFIDENCE / f"{view:08d}.pfm",
            "cam": d / CAMS / f"{view:08d}_cam.txt", "image": d / IMAGES / f"{view:08d}.jpg",
            "gt": d / GT / f"{view:08d}.pfm"}


def write_view(scene_dir: PathLike, out: ViewOutput) -> None:
    """Write one view's depth, confidence (where given), camera, image and ground truth (where given) into a scene
    folder.

    Raises:
        ValueError: the depth is not ``(h, w)``, or the confidence or image is not at its size.
    """
    _check_shapes(out, str(scene_dir), f"view {out.view}")
    paths = view_paths(scene_dir, out.view)
    given = {"confidence": out.confidence is not None, "gt": out.gt_depth is not None}
    for key, p in paths.items():
        if given.get(key, True):
            p.parent.mkdir(parents=True, exist_ok=True)
    write_pfm(paths["depth"], out.depth)
    if out.confidence is not None:
        write_pfm(paths["confidence"], out.confidence)
    if out.gt_depth is not None:
        write_pfm(paths["gt"], out.gt_depth)
    write_cam(paths["cam"], out.camera)
    write_image(paths["image"], out.image, quality=95)


def read_view(scene_dir: PathLike, view: int, *, confidence: bool = True, gt: bool = False) -> ViewOutput:
    """One view's outputs from a scene folder (``confidence=False``: not read; ``gt=True``: the ground truth
    read too).

    Raises:
        FileNotFoundError: a file is missing (named).
        MVSFormatError: a file breaks its format, or the confidence or image is not at the depth map's size
            (the file and both sizes named).
    """
    paths = view_paths(scene_dir, view)
    out = ViewOutput(view, read_pfm(paths["depth"]), read_pfm(paths["confidence"]) if confidence else None,
                     read_cam(paths["cam"]), read_image(paths["image"]), read_pfm(paths["gt"]) if gt else None)
    if out.depth.ndim != 2:
        raise MVSFormatError(paths["depth"], f"a depth map must have one channel, got shape {out.depth.shape}")
    (h, w), (cx, cy) = out.depth.shape, out.camera.intrinsic[:2, 2]
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise MVSFormatError(paths["cam"], f"the principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} depth map "
                                           f"{paths['depth']}: its K is for another size (K must be at the depth "
                                           "map's size, as eval writes it)")
    for key, arr in (("confidence", out.confidence), ("image", out.image), ("gt", out.gt_depth)):
        if arr is not None and arr.shape[:2] != out.depth.shape:
            raise MVSFormatError(paths[key], f"{key} is {arr.shape[1]}x{arr.shape[0]} but the depth map "
                                             f"{paths['depth']} is {out.depth.shape[1]}x{out.depth.shape[0]}")
    return out


def written_views(scene_dir: PathLike) -> list[int]:
    """The views with a depth map in a scene folder, in increasing order."""
    folder = Path(scene_dir) / DEPTH
    return sorted(int(p.stem) for p in folder.glob("*.pfm") if p.stem.isdigit()) if folder.is_dir() else []


def write_scene_pairs(scene_dir: PathLike, pairs: Mapping[int, Sequence[tuple[int, float]]],
                      views: Sequence[int] | None = None) -> dict[int, list[tuple[int, float]]]:
    """Write ``pair.txt`` for the views written (``views``, default `written_views`): each with the source
    views of ``pairs`` (the dataset's, best first) that were written too; returns what it wrote."""
    have = set(written_views(scene_dir) if views is None else views)
    kept = {ref: [(v, s) for v, s in pairs[ref] if v in have and v != ref] for ref in sorted(have) if ref in pairs}
    write_pair(Path(scene_dir) / PAIR, kept)
    return kept


def read_scene_pairs(scene_dir: PathLike) -> dict[int, list[tuple[int, float]]]:
    """A scene folder's ``pair.txt``."""
    return read_pair(Path(scene_dir) / PAIR)


def _check_shapes(out: ViewOutput, where: str, what: str) -> tuple[int, int]:
    depth = np.asarray(out.depth)
    if depth.ndim != 2:
        raise ValueError(f"{where}: {what}: depth must be (h, w), got shape {depth.shape}")
    if out.confidence is not None and np.shape(out.confidence) != depth.shape:
        raise ValueError(f"{where}: {what}: confidence {np.shape(out.confidence)} is not at the depth map's size "
                         f"{depth.shape}")
    if out.gt_depth is not None and np.shape(out.gt_depth) != depth.shape:
        raise ValueError(f"{where}: {what}: gt_depth {np.shape(out.gt_depth)} is not at the depth map's size "
                         f"{depth.shape}")
    if np.shape(out.image) != (*depth.shape, 3):
        raise ValueError(f"{where}: {what}: image {np.shape(out.image)} is not (h, w, 3) at the depth map's size "
                         f"{depth.shape}")
    return depth.shape
