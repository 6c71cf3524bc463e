"""Eval's depth maps back into COLMAP: a scene folder of eval's output layout written as a COLMAP dense workspace,
which COLMAP's own fusion (``colmap stereo_fusion --input_type geometric``, or ``pycolmap.stereo_fusion``) fuses::

    WORKSPACE/images/{view:08d}.jpg                          eval's reference images, at the depth maps' size
    WORKSPACE/sparse/                                        one PINHOLE camera per view (K and pose of eval's cams)
    WORKSPACE/stereo/depth_maps/{view:08d}.jpg.geometric.bin the depth maps, COLMAP's array format
    WORKSPACE/stereo/normal_maps/{view:08d}.jpg.geometric.bin normals from the depth maps (camera frame)
    WORKSPACE/stereo/fusion.cfg, patch-match.cfg             the views to fuse; each view's source views

COLMAP's array format: the text ``width&height&channels&``, then float32 little-endian values, channel by channel,
each row by row.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..data.io import PathLike, read_cam, read_pfm, write_atomic
from ..data.outputs import read_scene_pairs, view_paths

__all__ = ["export_workspace", "normals_from_depth", "read_colmap_array", "write_colmap_array"]


def write_colmap_array(path: PathLike, array: np.ndarray) -> None:
    """Write ``(H, W)`` or ``(H, W, C)`` values in COLMAP's dense array format (depth and normal maps)."""
    a = np.asarray(array, np.float32)
    a = a[..., None] if a.ndim == 2 else a
    h, w, c = a.shape
    header = f"{w}&{h}&{c}&".encode()
    write_atomic(path, header + np.ascontiguousarray(a.transpose(2, 0, 1)).astype("<f4").tobytes())


def read_colmap_array(path: PathLike) -> np.ndarray:
    """``(H, W)`` (one channel) or ``(H, W, C)`` values of a COLMAP dense array file.

    Raises:
        ValueError: the header or the size of the data is not the format's (the file named).
    """
    data = Path(path).read_bytes()
    parts = data.split(b"&", 3)
    try:
        w, h, c = (int(v) for v in parts[:3])
        values = np.frombuffer(parts[3], "<f4")
    except (ValueError, IndexError):
        raise ValueError(f"{path}: not a COLMAP array file (expected the header width&height&channels&)") from None
    if values.size != w * h * c:
        raise ValueError(f"{path}: the header says {w}x{h}x{c} values, the file holds {values.size}")
    a = values.reshape(c, h, w).transpose(1, 2, 0)
    return a[..., 0] if c == 1 else a


def normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit normals ``(H, W, 3)`` in the camera frame of a depth map ``(H, W)`` (K at its size), facing the camera:
    the cross product of the back-projected surface's differences along rows and columns (central inside, one-sided
    at the border); 0 where the depth or a neighbour it needs is not positive.

    Examples:
        >>> K = np.array([[50.0, 0, 8], [0, 50.0, 6], [0, 0, 1]])
        >>> n = normals_from_depth(np.full((12, 16), 3.0), K)  # a fronto-parallel plane
        >>> (np.round(n[6, 8], 6) + 0.0).tolist()  # + 0.0: no negative zeros
        [0.0, 0.0, -1.0]
    """
    depth = np.asarray(depth, np.float64)
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(np.asarray(K, np.float64)).T
    points = rays * depth[..., None]
    valid = np.isfinite(depth) & (depth > 0)
    points[~valid] = np.nan
    du = np.gradient(points, axis=1)
    dv = np.gradient(points, axis=0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    facing = np.sign(-(n * points).sum(-1, keepdims=True))
    n = n * np.where(facing == 0, 1.0, facing)
    n[~np.isfinite(n).all(-1)] = 0.0
    return n.astype(np.float32)


def export_workspace(scene_dir: PathLike, workspace: PathLike, min_confidence: float = 0.0,
                     overwrite: bool = False) -> dict:
    """Write an eval scene folder (``depth_est``, ``confidence``, ``cams``, ``images``, ``pair.txt``) as a COLMAP
    dense workspace (the module docstring's layout); returns what was written.

    Args:
        scene_dir: a scene folder of ``mvstta eval``'s output.
        workspace: the workspace folder to write (written beside it, then renamed: never half a workspace).
        min_confidence: pixels whose confidence is at most this get depth 0 (COLMAP's "no depth"); 0: every pixel
            with a positive depth.
        overwrite: replace an existing workspace.

    Raises:
        FileNotFoundError: a file of the scene folder is missing (named).
        FileExistsError: ``workspace`` exists and ``overwrite`` is False.
    """
    scene_dir, workspace = Path(scene_dir), Path(workspace)
    if workspace.exists() and not overwrite:
        raise FileExistsError(f"{workspace} exists; give another folder or overwrite it")
    pairs = {ref: [v for v, _ in src] for ref, src in read_scene_pairs(scene_dir).items()}
    partial = workspace.parent / f".{workspace.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    for sub in ("images", "sparse", "stereo/depth_maps", "stereo/normal_maps"):
        (partial / sub).mkdir(parents=True)
    names, kept, views = {}, {}, {}
    try:
        for view in sorted(pairs):
            paths = view_paths(scene_dir, view)
            cam, depth = read_cam(paths["cam"]), read_pfm(paths["depth"])
            depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
            if min_confidence > 0:
                depth = np.where(read_pfm(paths["confidence"]) > min_confidence, depth, 0.0)
            views[view] = (np.asarray(cam.intrinsic, np.float64), np.asarray(cam.extrinsic, np.float64), depth)
            name = names[view] = f"{view:08d}.jpg"
            shutil.copyfile(paths["image"], partial / "images" / name)
            write_colmap_array(partial / "stereo" / "depth_maps" / f"{name}.geometric.bin", depth)
            write_colmap_array(partial / "stereo" / "normal_maps" / f"{name}.geometric.bin",
                               normals_from_depth(depth, cam.intrinsic))
            kept[view] = int((depth > 0).sum())
        _sparse_model(views, pairs, names).write(str(partial / "sparse"))
        write_atomic(partial / "stereo" / "fusion.cfg", "".join(f"{names[v]}\n" for v in sorted(pairs)).encode())
        write_atomic(partial / "stereo" / "patch-match.cfg", "".join(
            f"{names[v]}\n{', '.join(names[s] for s in pairs[v] if s in names) or '__auto__, 20'}\n"
            for v in sorted(pairs)).encode())
        if workspace.exists():
            shutil.rmtree(workspace)
        partial.rename(workspace)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return {"views": len(names), "pixels": kept, "workspace": str(workspace)}


#: pixels per view (on a grid) that become sparse points, where the depth maps of its source views agree
SPARSE_PER_VIEW, AGREE = 400, 0.01


def _sparse_model(views: dict, pairs: dict, names: dict):
    """The workspace's sparse model: a PINHOLE camera per view (K's principal point moved by +0.5, COLMAP's pixel
    convention) at its pose, and sparse points from the depth maps (a grid of each view's pixels, observed by every
    source view whose depth agrees within `AGREE`), from which COLMAP's fusion learns which views overlap."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    ids = {v: k for k, v in enumerate(sorted(views), 1)}
    observed: dict[int, list[np.ndarray]] = {v: [] for v in views}
    tracks = []
    for ref, (K, E, depth) in views.items():
        rows, cols = np.nonzero(depth > 0)
        step = max(len(rows) // SPARSE_PER_VIEW, 1)
        rows, cols = rows[::step], cols[::step]
        z = depth[rows, cols]
        cam = np.linalg.inv(K) @ np.stack([cols * z, rows * z, z])
        world = (np.linalg.inv(E) @ np.vstack([cam, np.ones(len(z))]))[:3].T
        seen = {ref: np.stack([cols, rows], 1).astype(np.float64)}
        agree = np.zeros(len(z), bool)
        for src in pairs[ref]:
            if src not in views:
                continue
            Ks, Es, ds = views[src]
            x = (world @ Es[:3, :3].T + Es[:3, 3]) @ Ks.T
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = x[:, :2] / x[:, 2:]
            px = np.round(uv).astype(np.int64)
            h, w = ds.shape
            inside = (x[:, 2] > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
            d = np.where(inside, ds[np.clip(px[:, 1], 0, h - 1), np.clip(px[:, 0], 0, w - 1)], 0.0)
            ok = inside & (d > 0) & (np.abs(d - x[:, 2]) < AGREE * np.maximum(d, 1e-12))
            seen[src] = np.where(ok[:, None], uv, np.nan)
            agree |= ok
        for p in np.nonzero(agree)[0]:
            track = []
            for v, uv in seen.items():
                if np.isfinite(uv[p]).all():
                    track.append((ids[v], len(observed[v])))
                    observed[v].append(uv[p] + 0.5)
            tracks.append((world[p], track))
    for view, (K, E, depth) in views.items():
        h, w = depth.shape
        params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=w, height=h, params=params,
                                                        camera_id=ids[view]))
        image = pycolmap.Image(name=names[view], camera_id=ids[view], image_id=ids[view])
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in observed[view]])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(E[:3, :3]), E[:3, 3]))
    for xyz, track in tracks:
        t = pycolmap.Track()
        for image_id, idx in track:
            t.add_element(image_id, idx)
        rec.add_point3D(xyz, t)
    return rec
