"""Procedural multi-view scenes: textured primitives ray-cast from calibrated cameras, exact depth."""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from kornia.filters import gaussian_blur2d
from torch import Tensor

from ..._progress import Progress
from ..io import Camera, write_cam, write_image, write_pfm
from ..pairs import write_pair
from ._primitives import camera_rays, cast, intersect
from ._scenes import SceneObject, camera_rig, object_scene, outdoor_scene
from .presets import DomainPreset, get_preset

__all__ = ["SyntheticScene", "check_new", "generate_dataset", "render_scene", "scene_folders", "write_scene"]

GENERATOR_VERSION = 1
NUM_DEPTH = 192


@dataclass
class SyntheticScene:
    """A rendered scene, in memory.

    Attributes:
        images: ``(V, H, W, 3)`` float32 in [0, 1].
        depths: ``(V, H, W)`` float32 z-depth, 0 where no surface (sky).
        intrinsics: ``(V, 3, 3)`` float64 at ``(H, W)``.
        extrinsics: ``(V, 4, 4)`` float64 world-to-camera.
        pairs: ``{ref: [(src, score), ...]}`` best first, as ``pair.txt``.
        depth_ranges: ``(V, 2)`` float64 per-view ``(depth_min, depth_max)`` of the hypotheses.
        preset: the preset's name; seed: the seed.
    """

    images: np.ndarray
    depths: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    pairs: dict[int, list[tuple[int, float]]]
    depth_ranges: np.ndarray
    preset: str
    seed: int
    meta: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------- rendering
def _shade(objs: list[SceneObject], preset: DomainPreset, light: Tensor, origin: Tensor, dirs: Tensor,
           unit: float) -> Tensor:
    """Radiance ``(N, 3)`` along rays ``dirs (N, 3)`` from ``origin (3,)``: textured, lit, shadowed, sky."""
    t, n, idx = cast([o.prim for o in objs], origin, dirs)
    hit = idx >= 0
    N = dirs.shape[0]
    X = origin + torch.where(hit, t, torch.zeros_like(t))[:, None] * dirs
    albedo = torch.zeros(N, 3, dtype=dirs.dtype)
    for k, o in enumerate(objs):
        sel = idx == k
        if bool(sel.any()):
            albedo[sel] = o.texture(X[sel])
    view = -dirs / dirs.norm(dim=1, keepdim=True)
    n = torch.where(((n * view).sum(1) < 0)[:, None], -n, n)  # normals face the camera
    ndl = (n @ light).clamp_min(0)
    if preset.lighting == "even":
        radiance = albedo * (0.8 + 0.2 * ndl[:, None])
    else:
        shadow_o = X + n * (1e-3 * unit)
        lit = torch.ones(N, dtype=torch.bool)
        if bool(hit.any()):
            hit_idx = hit.nonzero()[:, 0]
            rays = light.expand(hit_idx.shape[0], 3)
            ts = torch.stack([intersect(o.prim, shadow_o[hit_idx], rays)[0] for o in objs]).min(0).values
            lit[hit_idx] = ~torch.isfinite(ts)
        direct = ndl * lit.to(ndl.dtype)
        radiance = albedo * (0.3 + 0.75 * direct[:, None])
        if preset.specular > 0:
            h = light[None] + view
            h = h / h.norm(dim=1, keepdim=True)
            spec = preset.specular * (n * h).sum(1).clamp_min(0) ** preset.shininess * lit.to(ndl.dtype)
            radiance = radiance + spec[:, None]
    sky = torch.stack([0.55 + 0.3 * dirs[:, 2] / dirs.norm(dim=1), 0.7 + 0.2 * dirs[:, 2] / dirs.norm(dim=1),
                       torch.full_like(t, 0.95)], 1)
    return torch.where(hit[:, None], radiance, sky)


def _depth_map(objs: list[SceneObject], K: Tensor, E: Tensor, height: int, width: int) -> Tensor:
    """z-depth ``(height, width)`` at pixel centres, 0 where no surface (sky)."""
    origin, dirs = camera_rays(K, E, height, width)
    t, _, idx = cast([o.prim for o in objs], origin, dirs.reshape(-1, 3))
    return torch.where(idx >= 0, t, torch.zeros_like(t)).reshape(height, width)


def _gaussian_blur(img: Tensor, sigma: float) -> Tensor:
    """``img (H, W, 3)`` blurred by a Gaussian of ``sigma`` pixels (kernel radius ``ceil(3 sigma)``, replicate
    border)."""
    k = 2 * max(1, math.ceil(3 * sigma)) + 1
    out = gaussian_blur2d(img.permute(2, 0, 1)[None], (k, k), (sigma, sigma), border_type="replicate")
    return out[0].permute(1, 2, 0)


def _view_selection(depths: Tensor, Ks: Tensor, Es: Tensor, rng: np.random.Generator, max_src: int = 10,
                    samples: int = 400) -> dict[int, list[tuple[int, float]]]:
    """MVSNet's view-selection score: sum over co-visible points of a Gaussian in the triangulation angle
    (peak at 5 degrees; sigma 1 below, 10 above)."""
    V, H, W = depths.shape
    centres = torch.stack([-E[:3, :3].T @ E[:3, 3] for E in Es])
    pairs = {}
    for i in range(V):
        ys, xs = torch.nonzero(depths[i] > 0, as_tuple=True)
        if ys.numel() == 0:
            pairs[i] = []
            continue
        pick = torch.as_tensor(rng.choice(ys.numel(), size=min(samples, ys.numel()), replace=False))
        ys, xs = ys[pick], xs[pick]
        d = depths[i, ys, xs]
        pix = torch.stack((xs.to(d.dtype), ys.to(d.dtype), torch.ones_like(d)), 1)
        cam = (pix @ torch.linalg.inv(Ks[i]).T) * d[:, None]
        world = (cam - Es[i][:3, 3]) @ Es[i][:3, :3]  # R^T (x - t)
        scores = []
        for j in range(V):
            if j == i:
                continue
            pc = world @ Es[j][:3, :3].T + Es[j][:3, 3]
            z = pc[:, 2]
            uv = pc @ Ks[j].T
            u, v = uv[:, 0] / z.clamp_min(1e-9), uv[:, 1] / z.clamp_min(1e-9)
            inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
            ui = u.round().long().clamp(0, W - 1)
            vi = v.round().long().clamp(0, H - 1)
            seen = inside & ((depths[j, vi, ui] - z).abs() < 0.01 * z)
            a = world[seen] - centres[i]
            b = world[seen] - centres[j]
            cos = (a * b).sum(1) / (a.norm(dim=1) * b.norm(dim=1))
            theta = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
            sigma = torch.where(theta <= 5.0, torch.full_like(theta, 1.0), torch.full_like(theta, 10.0))
            score = float(torch.exp(-((theta - 5.0) ** 2) / (2 * sigma**2)).sum())
            scores.append((j, score))
        scores.sort(key=lambda js: -js[1])
        pairs[i] = [(j, round(s, 4)) for j, s in scores[:max_src]]
    return pairs


def render_scene(preset: str | DomainPreset = "train", seed: int = 0, views: int = 10, height: int = 128,
                 width: int = 160, supersample: int = 2) -> SyntheticScene:
    """Render one procedural scene.

    The same ``(preset, seed, views, height, width, supersample)`` always gives the same scene, bit for bit.

    Args:
        preset: a name from `PRESETS` or a `DomainPreset`.
        seed: the scene's seed.
        views: number of cameras.
        height, width: image size.
        supersample: rays per pixel along each axis for the colours (anti-aliasing); depth is exact at
            pixel centres.

    Returns:
        a `SyntheticScene`.

    Examples:
        >>> scene = render_scene("train", seed=1, views=3, height=32, width=40)
        >>> scene.images.shape, scene.depths.shape, len(scene.pairs[0])
        ((3, 32, 40, 3), (3, 32, 40), 2)
    """
    p = get_preset(preset)
    if views < 2:
        raise ValueError(f"views must be >= 2, got {views}")
    if height < 8 or width < 8:
        raise ValueError(f"height and width must be >= 8, got {height}x{width}")
    rng = np.random.default_rng([seed, GENERATOR_VERSION, sum(map(ord, p.name))])
    objs, unit = object_scene(rng, p) if p.scene == "object" else outdoor_scene(rng, p)
    Ks, Es = camera_rig(rng, p, views, height, width)
    light = torch.tensor(rng.normal(size=3) * [0.6, 0.6, 0.2] + [0, 0, 1.0], dtype=torch.float64)
    light = light / light.norm()
    images, depths = [], []
    for v in range(views):
        origin, dirs = camera_rays(Ks[v], Es[v], height, width, supersample)
        rad = _shade(objs, p, light, origin, dirs.reshape(-1, 3), unit)
        img = rad.reshape(height, supersample, width, supersample, 3).mean(dim=(1, 3))
        if p.exposure_jitter or p.color_jitter:
            gain = math.exp(rng.normal(0, p.exposure_jitter)) * np.exp(rng.normal(0, p.color_jitter, size=3))
            img = img * torch.tensor(gain, dtype=img.dtype)
        if p.blur_sigma > 0:
            img = _gaussian_blur(img, p.blur_sigma)
        if p.noise_std > 0:
            img = img + torch.tensor(rng.normal(0, p.noise_std, size=img.shape), dtype=img.dtype)
        images.append(img.clamp(0, 1))
        depths.append(_depth_map(objs, Ks[v], Es[v], height, width))
    D = torch.stack(depths)
    pairs = _view_selection(D, Ks, Es, rng, max_src=min(10, views - 1))
    ranges = []
    for v in range(views):
        valid = D[v][D[v] > 0]
        lo, hi = (float(valid.min()), float(valid.max())) if valid.numel() else (1.0, 2.0)
        ranges.append((0.9 * lo, 1.1 * hi))
    return SyntheticScene(
        images=torch.stack(images).numpy().astype(np.float32),
        depths=D.numpy().astype(np.float32),
        intrinsics=Ks.numpy(),
        extrinsics=Es.numpy(),
        pairs=pairs,
        depth_ranges=np.array(ranges),
        preset=p.name,
        seed=int(seed),
        meta={"generator_version": GENERATOR_VERSION, "supersample": supersample, "unit": "mm" if
              p.scene == "object" else "m", "objects": len(objs)},
    )


# --------------------------------------------------------------------------------------------- writing
def _check_inside(root: Path, path: Path) -> None:
    if root.resolve() not in path.resolve().parents:
        raise ValueError(f"refusing to write {path}: outside the output folder {root}")


def write_scene(scene: SyntheticScene, root: str | Path, name: str, overwrite: bool = False,
                image_ext: str = "png") -> Path:
    """Write a scene in the DTU test-tree layout plus ground truth (the folder format of the readers).

    ``root/name/images/{vid:08}.png``, ``root/name/cams/{vid:08}_cam.txt`` (``depth_min interval 192
    depth_max``), ``root/name/pair.txt``, ``root/name/depths/{vid:08}.pfm`` and ``root/name/scene.json``
    (preset, seed, generator version).

    Raises:
        FileExistsError: ``root/name`` exists and ``overwrite`` is False.
        ValueError: ``name`` would leave ``root``.
    """
    root = Path(root)
    if not name or Path(name).name != name or name in (".", ".."):
        raise ValueError(f"scene name {name!r} must be a plain folder name")
    out = root / name
    _check_inside(root, out)
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} already exists; pass overwrite=True (--overwrite) to replace it")
        shutil.rmtree(out)
    tmp = root / f".{name}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    for sub in ("images", "cams", "depths"):
        (tmp / sub).mkdir(parents=True)
    for v in range(scene.images.shape[0]):
        write_image(tmp / "images" / f"{v:08d}.{image_ext}", scene.images[v])
        lo, hi = scene.depth_ranges[v]
        write_cam(tmp / "cams" / f"{v:08d}_cam.txt",
                  Camera(scene.extrinsics[v], scene.intrinsics[v], float(lo), float((hi - lo) / (NUM_DEPTH - 1)),
                         NUM_DEPTH, float(hi)))
        write_pfm(tmp / "depths" / f"{v:08d}.pfm", scene.depths[v])
    write_pair(tmp / "pair.txt", scene.pairs)
    info = {"preset": scene.preset, "seed": scene.seed, "views": int(scene.images.shape[0]),
            "height": int(scene.images.shape[1]), "width": int(scene.images.shape[2]), **scene.meta}
    (tmp / "scene.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    tmp.rename(out)  # a scene folder appears whole or not at all
    return out


def scene_folders(out_dir: str | Path, presets: Sequence[str] | str = ("train",), scenes: int = 10,
                  seed: int = 0) -> list[tuple[str, int, Path]]:
    """The ``(preset, seed, folder)`` of each scene `generate_dataset` writes with these arguments, in the order it
    writes them (the presets in turn)."""
    names = [presets] if isinstance(presets, str) else list(presets)
    return [(n, seed + i, Path(out_dir) / f"{n}_{seed + i:05d}") for i in range(scenes) for n in names]


def check_new(folders: Sequence[Path]) -> None:
    """Raise `FileExistsError` naming how many of ``folders`` exist and the first (`generate_dataset` without
    ``overwrite``)."""
    clash = [path for path in folders if path.exists()]
    if clash:
        raise FileExistsError(f"{len(clash)} scene folder(s) already exist, e.g. {clash[0]}; pass overwrite=True "
                              "(--overwrite) to replace them")


def generate_dataset(
    out_dir: str | Path,
    presets: Sequence[str] | str = ("train",),
    scenes: int = 10,
    views: int = 10,
    height: int = 128,
    width: int = 160,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = False,
    share: tuple[int, int] = (0, 1),
) -> list[Path]:
    """Write ``scenes`` procedural scenes per preset to ``out_dir/{preset}_{seed + i:05d}``.

    Seeds ``seed, seed + 1, ...`` are used for each preset; use disjoint seed ranges for training, validation
    and test sets. Existing scenes raise unless ``overwrite`` is given. ``share=(k, n)`` writes only the k-th of
    every n scenes (`scene_folders`' order): one process's part when n processes write one dataset; the check for
    existing scenes then covers that part only.

    Returns:
        the written scene folders, preset by preset.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = [presets] if isinstance(presets, str) else list(presets)
    for n in names:
        get_preset(n)
    k, parts = share
    if not 0 <= k < parts:
        raise ValueError(f"share {share}: expected (k, n) with 0 <= k < n")
    jobs = scene_folders(out, names, scenes, seed)[k::parts]  # presets in turn: each one is timed early
    if not overwrite:
        check_new([path for _, _, path in jobs])
    paths = {}
    bar = Progress(len(jobs), "synth", enabled=progress, every=1)
    took: dict[str, list[float]] = {}
    for i, (n, s, path) in enumerate(jobs):
        t0 = time.perf_counter()
        scene = render_scene(n, seed=s, views=views, height=height, width=width)
        paths[n, s] = write_scene(scene, out, path.name, overwrite=overwrite)
        took.setdefault(n, []).append(time.perf_counter() - t0)
        bar.update(i + 1, left=_time_left(took, [m for m, _, _ in jobs[i + 1:]]))
    return [paths[n, seed + i] for n in names for i in range(scenes) if (n, seed + i) in paths]


def _time_left(took: dict[str, list[float]], pending: list[str]) -> float:
    """Seconds the ``pending`` scenes take at their presets' mean times so far (presets differ several-fold);
    ``nan`` while a pending preset has not been timed."""
    if any(n not in took for n in pending):
        return math.nan
    return sum(sum(took[n]) / len(took[n]) for n in pending)
