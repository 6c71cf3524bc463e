"""Sparse models built in code from a procedural scene's true cameras and depth maps (a real COLMAP model, written
by pycolmap), and a COLMAP 3.8 binary model written byte by byte."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pycolmap

from mvstta.data import read_cam, read_image, read_pair, read_pfm


def true_views(scene: Path) -> list[dict]:
    """Per view of a procedural scene folder: its cam, image and ground-truth depth."""
    views = []
    for vid in sorted(read_pair(scene / "pair.txt")):
        image = next(p for p in (scene / "images").glob(f"{vid:08d}.*"))
        views.append({"vid": vid, "cam": read_cam(scene / "cams" / f"{vid:08d}_cam.txt"), "image": image,
                      "size": read_image(image).shape[:2], "depth": read_pfm(scene / "depths" / f"{vid:08d}.pfm")})
    return views


def _project(K, E, X):
    cam = X @ E[:3, :3].T + E[:3, 3]
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:], cam[:, 2]


def reconstruction_of(scene: Path, points_per_view: int = 150, seed: int = 0, model: str = "PINHOLE",
                      k: float = 0.0):
    """A ``pycolmap.Reconstruction`` of the scene's true cameras (COLMAP's pixel convention: K's principal point
    moved by +0.5) with sparse points sampled from the depth maps, each observed by every view where it is
    inside the image and agrees with that view's depth within 0.5 % (observed where the COLMAP camera puts it).
    ``model``: PINHOLE, or SIMPLE_RADIAL with radial distortion ``k`` (f the mean of the true fx and fy)."""
    rng = np.random.default_rng(seed)
    views = true_views(scene)
    rec = pycolmap.Reconstruction()
    cameras = {}
    for v in views:
        K, (h, w) = v["cam"].intrinsic, v["size"]
        if model == "PINHOLE":
            params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
        else:
            params = [(K[0, 0] + K[1, 1]) / 2, K[0, 2] + 0.5, K[1, 2] + 0.5, k]
        cameras[v["vid"]] = pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=v["vid"] + 1)
        rec.add_camera_with_trivial_rig(cameras[v["vid"]])
    points = []
    for v in views:
        K, E, depth = v["cam"].intrinsic, v["cam"].extrinsic, v["depth"]
        rows, cols = np.nonzero(depth > 0)
        pick = rng.choice(len(rows), size=min(points_per_view, len(rows)), replace=False)
        u, w, z = cols[pick].astype(float), rows[pick].astype(float), depth[rows[pick], cols[pick]].astype(float)
        cam = np.linalg.inv(K) @ np.stack([u * z, w * z, z])
        points.append((np.linalg.inv(E) @ np.vstack([cam, np.ones(len(z))]))[:3].T)
    points = np.concatenate(points)
    observations = {v["vid"]: [] for v in views}
    tracks = [[] for _ in points]
    for v in views:
        K, E, depth = v["cam"].intrinsic, v["cam"].extrinsic, v["depth"]
        (h, w), (uv, z) = v["size"], _project(K, E, points)
        px = np.round(uv).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h) & (z > 0)
        in_cam = points @ E[:3, :3].T + E[:3, 3]
        seen = cameras[v["vid"]].img_from_cam(in_cam)  # COLMAP's image coordinates (distorted where k != 0)
        for p in np.nonzero(inside)[0]:
            d = depth[px[p, 1], px[p, 0]]
            if d > 0 and abs(d - z[p]) < 0.005 * d:
                tracks[p].append((v["vid"], len(observations[v["vid"]])))
                observations[v["vid"]].append(seen[p])
    for v in views:
        image = pycolmap.Image(name=v["image"].name, camera_id=v["vid"] + 1, image_id=v["vid"] + 1)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(np.asarray(xy)) for xy in observations[v["vid"]]])
        E = v["cam"].extrinsic
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(E[:3, :3]), E[:3, 3]))
    for xyz, track in zip(points, tracks):
        if len(track) >= 2:
            t = pycolmap.Track()
            for vid, idx in track:
                t.add_element(vid + 1, idx)
            rec.add_point3D(xyz, t)
    return rec


def write_colmap_38_binary(rec, folder: Path) -> None:
    """``rec`` in COLMAP 3.8's binary layout (cameras.bin, images.bin, points3D.bin; no rigs or frames), written
    byte by byte from COLMAP's format description."""
    folder.mkdir(parents=True, exist_ok=True)
    models = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2}
    with open(folder / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", len(rec.cameras)))
        for cid, c in sorted(rec.cameras.items()):
            f.write(struct.pack("<iiQQ", cid, models[c.model.name], c.width, c.height))
            f.write(struct.pack(f"<{len(c.params)}d", *c.params))
    with open(folder / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(rec.images)))
        for iid, im in sorted(rec.images.items()):
            pose = im.cam_from_world()
            x, y, z, w = pose.rotation.quat  # pycolmap: xyzw; COLMAP's files: wxyz
            f.write(struct.pack("<I4d3dI", iid, w, x, y, z, *pose.translation, im.camera_id))
            f.write(im.name.encode() + b"\0")
            f.write(struct.pack("<Q", len(im.points2D)))
            for p in im.points2D:
                f.write(struct.pack("<ddq", *p.xy, p.point3D_id if p.has_point3D() else -1))
    with open(folder / "points3D.bin", "wb") as f:
        f.write(struct.pack("<Q", len(rec.points3D)))
        for pid, p in sorted(rec.points3D.items()):
            f.write(struct.pack("<Q3d3Bd", pid, *p.xyz, *p.color, p.error))
            f.write(struct.pack("<Q", len(p.track.elements)))
            for e in p.track.elements:
                f.write(struct.pack("<II", e.image_id, e.point2D_idx))
