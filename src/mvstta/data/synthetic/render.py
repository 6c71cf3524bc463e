"""Procedural multi-view scenes: textured primitives ray-cast from calibrated cameras, exact depth."""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..._progress import Progress
from ..io import Camera, write_cam, write_image, write_pair, write_pfm
from ._primitives import Box, Cylinder, Plane, Sphere, intersect
from .plane import look_at
from .presets import DomainPreset, get_preset

__all__ = ["SyntheticScene", "generate_dataset", "render_scene", "write_scene"]

GENERATOR_VERSION = 1
NUM_DEPTH = 192


@dataclass
class _Texture:
    base: Tensor  # (3,) albedo
    dirs: Tensor  # (K, 3) unit wave directions
    freqs: Tensor  # (K,) cycles per scene unit
    phases: Tensor  # (K, 3)
    amps: Tensor  # (K,)
    contrast: float
    stripes: bool = False

    def __call__(self, X: Tensor) -> Tensor:
        """Albedo at world points ``X (N, 3)`` -> ``(N, 3)``: mostly luminance texture, a little chroma."""
        arg = 2 * math.pi * (X @ self.dirs.T) * self.freqs  # (N, K)
        if self.stripes:
            pattern = torch.tanh(4.0 * torch.sin(arg[:, :1] + self.phases[0, 0])).expand(-1, 3)
        else:
            waves = torch.sin(arg[:, :, None] + self.phases[None])  # (N, K, 3)
            w = self.amps[None, :, None] / self.amps.sum()
            lum = (waves[..., :1] * w).sum(1)  # shared by the channels
            chroma = (waves * w).sum(1)
            pattern = 1.8 * (0.85 * lum + 0.35 * chroma)  # sums of waves rarely reach +-1: spread them
        return (self.base * (1.0 + self.contrast * 0.6 * pattern)).clamp(0.0, 1.0)


@dataclass
class _Object:
    prim: object
    texture: _Texture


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


# --------------------------------------------------------------------------------------------- sampling
def _texture(rng: np.random.Generator, preset: DomainPreset, unit: float, force: str | None = None) -> _Texture:
    kind = force or preset.texture
    stripes = False
    contrast = preset.texture_contrast
    if kind == "mixed":
        stripes = rng.random() < 0.5
        contrast = 1.0 if stripes else contrast
    K = 12
    dirs = rng.normal(size=(K, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    periods = np.exp(rng.uniform(np.log(unit / 10), np.log(unit), size=K))
    if stripes:
        periods[0] = unit / 5
    amps = periods**0.5
    base = rng.uniform(0.25, 0.85, size=3)
    phases = rng.uniform(0, 2 * np.pi, size=(K, 3))

    def t(x: np.ndarray) -> Tensor:
        return torch.tensor(x, dtype=torch.float64)

    return _Texture(t(base), t(dirs), t(1.0 / periods), t(phases), t(amps), float(contrast), stripes)


def _object_scene(rng: np.random.Generator, preset: DomainPreset) -> tuple[list[_Object], float]:
    """A few primitives on a table (millimetres)."""
    t = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    objs = [_Object(Plane(t(0.0, 0.0, 1.0), 0.0), _texture(rng, preset, 100.0))]
    for _ in range(int(rng.integers(3, 6))):
        r = rng.uniform(0, 110)
        a = rng.uniform(0, 2 * np.pi)
        x, y = r * np.cos(a), r * np.sin(a)
        kind = rng.choice(["sphere", "box", "cylinder"])
        size = rng.uniform(30, 80)
        if kind == "sphere":
            prim = Sphere(t(x, y, size), float(size))
        elif kind == "box":
            half = rng.uniform(0.5, 1.0, size=3) * size
            prim = Box(t(x, y, half[2]), torch.tensor(half, dtype=torch.float64), float(rng.uniform(0, np.pi)))
        else:
            prim = Cylinder(t(x, y, 0.0), float(size * rng.uniform(0.4, 0.8)), float(size * rng.uniform(1.2, 2.5)))
        objs.append(_Object(prim, _texture(rng, preset, 60.0)))
    return objs, 100.0


def _outdoor_scene(rng: np.random.Generator, preset: DomainPreset) -> tuple[list[_Object], float]:
    """A city block: boxes and towers on a ground plane (metres)."""
    t = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    # A finite ground (beyond it: sky), so depth stays bounded as in real outdoor captures.
    ground = Box(t(0.0, 0.0, -0.5), t(110.0, 110.0, 0.5), 0.0)
    objs = [_Object(ground, _texture(rng, preset, 40.0))]
    for _ in range(int(rng.integers(14, 22))):
        x, y = rng.uniform(-40, 40, size=2)
        if rng.random() < 0.75:
            half = np.array([rng.uniform(2, 7), rng.uniform(2, 7), rng.uniform(2, 14)])
            prim = Box(t(x, y, half[2]), torch.tensor(half, dtype=torch.float64), float(rng.uniform(0, np.pi)))
        elif rng.random() < 0.5:
            prim = Cylinder(t(x, y, 0.0), float(rng.uniform(1.5, 4)), float(rng.uniform(6, 30)))
        else:
            r = rng.uniform(2, 5)
            prim = Sphere(t(x, y, r), float(r))
        objs.append(_Object(prim, _texture(rng, preset, 20.0)))
    return objs, 10.0


def _cameras(rng: np.random.Generator, preset: DomainPreset, views: int, height: int, width: int
             ) -> tuple[Tensor, Tensor]:
    f64 = torch.float64
    up = torch.tensor([0.0, 0.0, 1.0], dtype=f64)
    Ks, Es = [], []
    base_az = rng.uniform(0, 2 * np.pi)
    for v in range(views):
        if preset.rig == "cap":
            rows = 2 if views > 4 else 1
            row = v % rows
            per_row = math.ceil(views / rows)
            az = base_az + np.radians(-40 + 80 * ((v // rows) + 0.5 * row) / max(per_row - 0.5, 1))
            el = np.radians(38 + 14 * row + rng.uniform(-2, 2))
            dist = rng.uniform(560, 640)
            eye = torch.tensor([dist * np.cos(el) * np.cos(az), dist * np.cos(el) * np.sin(az), dist * np.sin(el)],
                               dtype=f64)
            target = torch.tensor(rng.uniform(-15, 15, size=3) + [0, 0, 30], dtype=f64)
            focal = 2.2 * width
        else:
            s = v / max(views - 1, 1)
            az = base_az + np.radians(-35 + 70 * s)
            radius = 80 + 6 * np.sin(3 * s + rng.uniform(0, 1))
            eye = torch.tensor([radius * np.cos(az), radius * np.sin(az), 36 + 8 * np.sin(2 * np.pi * s)], dtype=f64)
            target = torch.tensor([rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(0, 6)], dtype=f64)
            focal = 1.2 * width
        focal *= 1.0 + rng.uniform(-0.02, 0.02)
        K = torch.tensor([[focal, 0.0, (width - 1) / 2 + rng.uniform(-2, 2)],
                          [0.0, focal * (1.0 + rng.uniform(-0.01, 0.01)), (height - 1) / 2 + rng.uniform(-2, 2)],
                          [0.0, 0.0, 1.0]], dtype=f64)
        Ks.append(K)
        Es.append(look_at(eye, target, up))
    return torch.stack(Ks), torch.stack(Es)


# --------------------------------------------------------------------------------------------- rendering
def _rays(K: Tensor, E: Tensor, height: int, width: int, ss: int) -> tuple[Tensor, Tensor]:
    """Camera centre (3,) and world ray directions (H*ss, W*ss, 3) with camera-z component 1."""
    offs = (torch.arange(ss, dtype=K.dtype) + 0.5) / ss - 0.5
    ys = (torch.arange(height, dtype=K.dtype)[:, None] + offs[None]).reshape(-1)
    xs = (torch.arange(width, dtype=K.dtype)[:, None] + offs[None]).reshape(-1)
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    pix = torch.stack((x, y, torch.ones_like(x)), -1)
    cam = pix @ torch.linalg.inv(K).T
    R, t = E[:3, :3], E[:3, 3]
    return -R.T @ t, cam @ R


def _cast(objs: list[_Object], origin: Tensor, dirs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Nearest hit of each ray: (t (N,), normal (N, 3), object index (N,), -1 for none)."""
    ts, ns = zip(*(intersect(o.prim, origin, dirs) for o in objs))
    T = torch.stack(ts)  # (P, N)
    t, idx = T.min(0)
    n = torch.stack(ns)[idx, torch.arange(dirs.shape[0])]
    idx = torch.where(torch.isfinite(t), idx, torch.full_like(idx, -1))
    return t, n, idx


def _shade(objs, preset: DomainPreset, light: Tensor, origin: Tensor, dirs: Tensor, unit: float) -> Tensor:
    t, n, idx = _cast(objs, origin, dirs)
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


def _depth_map(objs, K: Tensor, E: Tensor, height: int, width: int) -> Tensor:
    origin, dirs = _rays(K, E, height, width, 1)
    t, _, idx = _cast(objs, origin, dirs.reshape(-1, 3))
    # Rays have camera-z = 1, so the ray parameter is the z-depth.
    return torch.where(idx >= 0, t, torch.zeros_like(t)).reshape(height, width)


def _gaussian_blur(img: Tensor, sigma: float) -> Tensor:
    """img (H, W, 3), separable Gaussian with replicate padding."""
    r = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-r, r + 1, dtype=img.dtype)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    t = img.permute(2, 0, 1)[:, None]
    t = F.conv2d(F.pad(t, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    t = F.conv2d(F.pad(t, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return t[:, 0].permute(1, 2, 0)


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
        preset: a name from :data:`~mvstta.data.synthetic.PRESETS` or a :class:`DomainPreset`.
        seed: the scene's seed.
        views: number of cameras.
        height, width: image size.
        supersample: rays per pixel along each axis for the colours (anti-aliasing); depth is exact at
            pixel centres.

    Returns:
        a :class:`SyntheticScene`.

    Example:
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
    objs, unit = _object_scene(rng, p) if p.scene == "object" else _outdoor_scene(rng, p)
    Ks, Es = _cameras(rng, p, views, height, width)
    light = torch.tensor(rng.normal(size=3) * [0.6, 0.6, 0.2] + [0, 0, 1.0], dtype=torch.float64)
    light = light / light.norm()
    images, depths = [], []
    for v in range(views):
        origin, dirs = _rays(Ks[v], Es[v], height, width, supersample)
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
) -> list[Path]:
    """Write ``scenes`` procedural scenes per preset to ``out_dir/{preset}_{seed + i:05d}``.

    Seeds ``seed, seed + 1, ...`` are used for each preset; use disjoint seed ranges for training, validation
    and test sets. Existing scenes are kept and skipped only with ``overwrite=False`` raising instead.

    Returns:
        the written scene folders.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = [presets] if isinstance(presets, str) else list(presets)
    for n in names:
        get_preset(n)
    jobs = [(n, seed + i) for n in names for i in range(scenes)]
    if not overwrite:
        clash = [out / f"{n}_{s:05d}" for n, s in jobs if (out / f"{n}_{s:05d}").exists()]
        if clash:
            raise FileExistsError(f"{len(clash)} scene folder(s) already exist, e.g. {clash[0]}; pass overwrite=True "
                                  "(--overwrite) to replace them")
    paths = []
    bar = Progress(len(jobs), "synth", enabled=progress, every=1)
    for i, (n, s) in enumerate(jobs):
        scene = render_scene(n, seed=s, views=views, height=height, width=width)
        paths.append(write_scene(scene, out, f"{n}_{s:05d}", overwrite=overwrite))
        bar.update(i + 1)
    return paths
