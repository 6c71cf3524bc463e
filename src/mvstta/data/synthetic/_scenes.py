"""Random scene content (private): textured primitives on a ground plane, and the camera rig, per preset.

Every function draws from the given ``numpy`` generator in a fixed order, so a seed gives the same scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ._primitives import Box, Cylinder, Plane, Sphere
from .plane import look_at
from .presets import DomainPreset

__all__ = ["SceneObject", "Texture", "camera_rig", "object_scene", "outdoor_scene", "sample_texture"]


@dataclass
class Texture:
    """A procedural albedo: sums of ``K`` plane waves in world space (or, with ``stripes``, one sharp wave)."""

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
class SceneObject:
    """A primitive of `._primitives` and its texture."""

    prim: object
    texture: Texture


def sample_texture(rng: np.random.Generator, preset: DomainPreset, unit: float, force: str | None = None) -> Texture:
    """A texture whose wave periods span ``unit / 10 .. unit``, in the preset's style and contrast."""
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

    return Texture(t(base), t(dirs), t(1.0 / periods), t(phases), t(amps), float(contrast), stripes)


def object_scene(rng: np.random.Generator, preset: DomainPreset) -> tuple[list[SceneObject], float]:
    """A few primitives on a table (millimetres)."""
    t = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    objs = [SceneObject(Plane(t(0.0, 0.0, 1.0), 0.0), sample_texture(rng, preset, 100.0))]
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
        objs.append(SceneObject(prim, sample_texture(rng, preset, 60.0)))
    return objs, 100.0


def outdoor_scene(rng: np.random.Generator, preset: DomainPreset) -> tuple[list[SceneObject], float]:
    """A city block: boxes and towers on a ground plane (metres)."""
    t = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    # A finite ground (beyond it: sky), so depth stays bounded as in real outdoor captures.
    ground = Box(t(0.0, 0.0, -0.5), t(110.0, 110.0, 0.5), 0.0)
    objs = [SceneObject(ground, sample_texture(rng, preset, 40.0))]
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
        objs.append(SceneObject(prim, sample_texture(rng, preset, 20.0)))
    return objs, 10.0


def camera_rig(rng: np.random.Generator, preset: DomainPreset, views: int, height: int, width: int
               ) -> tuple[Tensor, Tensor]:
    """``views`` cameras of the preset's rig (a DTU-like cap, or a free trajectory): K ``(V, 3, 3)`` at
    ``(height, width)`` and world-to-camera E ``(V, 4, 4)``, float64."""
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
