"""A COLMAP sparse model read through pycolmap: its registered views' cameras in the project's conventions, and its
sparse points with the views that see them.

Pixel convention: COLMAP puts the centre of an image's first pixel at ``(0.5, 0.5)``, the MVSNet cam files (and
this library) at ``(0, 0)``; `intrinsics` moves the principal point by half a pixel, so that a point lands on the
same pixel in both. pycolmap is imported only here, when a model is read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.io import PathLike, _natural_key

__all__ = ["PINHOLE_MODELS", "ColmapView", "intrinsics", "model_views", "read_model", "sparse_points"]

#: camera models whose K is the whole camera: converted directly, as are other models whose distortion is zero;
#: cameras with distortion are undistorted first
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
#: the files a sparse model folder holds (binary or text; rigs and frames only in COLMAP 3.12 and later)
MODEL_FILES = ("cameras", "images", "points3D")


@dataclass(frozen=True)
class ColmapView:
    """One registered image of a sparse model.

    Attributes:
        name: the image's name in the model (its path relative to the image folder).
        image_id, camera_id: its ids in the model.
        model: its camera model's name (``"PINHOLE"``, ``"SIMPLE_RADIAL"``, ...).
        distorted: whether the camera has lens distortion (its images must be undistorted first).
        K: ``(3, 3)`` float64 intrinsics, the first pixel's centre at ``(0, 0)`` (`intrinsics`).
        E: ``(4, 4)`` float64 world-to-camera.
        size: ``(H, W)`` of the camera's images.
    """

    name: str
    image_id: int
    camera_id: int
    model: str
    distorted: bool
    K: np.ndarray
    E: np.ndarray
    size: tuple[int, int]

    @property
    def centre(self) -> np.ndarray:
        """``(3,)`` the camera centre in world coordinates."""
        return -self.E[:3, :3].T @ self.E[:3, 3]


def read_model(path: PathLike):
    """The ``pycolmap.Reconstruction`` in a sparse model folder (binary or text; COLMAP 3.8's three files or
    today's with rigs and frames).

    Raises:
        FileNotFoundError: ``path`` is not a folder, or holds no model (named, with what it should hold).
        ValueError: the model's files cannot be read (COLMAP's message, with the folder).
    """
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"COLMAP model folder not found: {path}")
    have = [f"{name}{ext}" for name in MODEL_FILES for ext in (".bin", ".txt") if (path / f"{name}{ext}").is_file()]
    if not have:
        sub = sorted(p.name for p in path.iterdir()
                     if p.is_dir() and any((p / f"cameras{ext}").is_file() for ext in (".bin", ".txt")))
        hint = f"; its sub-folder(s) {', '.join(sub)} hold one (COLMAP writes sparse/0, sparse/1, ...)" if sub else ""
        raise FileNotFoundError(f"{path} holds no COLMAP sparse model (cameras, images and points3D as .bin or "
                                f".txt){hint}")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as e:  # pycolmap raises ValueError or RuntimeError with COLMAP's check message
        raise ValueError(f"{path}: not a readable COLMAP sparse model: {str(e).strip()}") from None


def intrinsics(camera) -> np.ndarray:
    """``(3, 3)`` K of a ``pycolmap.Camera`` without distortion (a pinhole model, or any model whose distortion
    parameters are zero) with the first pixel's centre at ``(0, 0)``: COLMAP's calibration matrix with the
    principal point moved by ``-0.5`` in both coordinates.

    Raises:
        ValueError: the camera has distortion.
    """
    name = camera.model.name
    if not camera.is_undistorted():
        distortion = [float(camera.params[i]) for i in camera.extra_params_idxs()]
        raise ValueError(f"camera {camera.camera_id} is {name} with distortion {distortion}, not a "
                         f"pinhole camera ({', '.join(PINHOLE_MODELS)}, or any model with zero distortion): "
                         "undistort its images first")
    K = np.array(camera.calibration_matrix(), np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def model_views(rec, pinhole_only: bool = True) -> list[ColmapView]:
    """The registered images of a reconstruction, in natural order of their names (the view ids of the
    conversion). ``pinhole_only=False``: distorted cameras are listed too, with their COLMAP calibration matrix
    (for deciding to undistort; their K is not a whole camera)."""
    views = []
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        camera = rec.cameras[image.camera_id]
        if pinhole_only:
            K = intrinsics(camera)
        else:
            K = np.array(camera.calibration_matrix(), np.float64)
        E = np.eye(4)
        E[:3] = np.array(image.cam_from_world().matrix(), np.float64)
        views.append(ColmapView(image.name, int(image_id), int(image.camera_id), camera.model.name,
                                not camera.is_undistorted(), K, E,
                                (int(camera.height), int(camera.width))))
    return sorted(views, key=lambda v: _natural_key(v.name))


def sparse_points(rec, views: list[ColmapView]) -> tuple[np.ndarray, list[list[int]]]:
    """The sparse points ``(P, 3)`` and, per point, the indices into ``views`` of the views that see it (points
    seen by no listed view are left out)."""
    index = {v.image_id: k for k, v in enumerate(views)}
    points, tracks = [], []
    for point in rec.points3D.values():
        track = sorted({index[e.image_id] for e in point.track.elements if e.image_id in index})
        if track:
            points.append(np.asarray(point.xyz, np.float64))
            tracks.append(track)
    return (np.stack(points) if points else np.zeros((0, 3))), tracks
