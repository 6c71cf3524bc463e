"""Domain presets of the procedural scene generator."""

from __future__ import annotations

from dataclasses import dataclass, replace

__all__ = ["PRESETS", "DomainPreset", "get_preset"]


@dataclass(frozen=True)
class DomainPreset:
    """How a procedural scene looks; one preset is one domain.

    Attributes:
        name: preset name.
        description: one line for people.
        scene: ``"object"`` (a few primitives on a table, DTU-like, millimetres) or ``"outdoor"`` (a city
            block of boxes and towers on a ground plane under a sky, BlendedMVS-like, metres).
        rig: ``"cap"`` (cameras on a spherical cap looking at the object, as DTU's robot arm) or
            ``"trajectory"`` (a free flight path around and above the scene).
        texture: ``"rich"`` (multi-scale solid noise), ``"weak"`` (the same at low contrast) or ``"mixed"``
            (weak on some surfaces, repetitive stripes on others).
        texture_contrast: multiplier of the texture's amplitude.
        lighting: ``"even"`` (soft, nearly uniform) or ``"directional"`` (a strong light with cast shadows).
        specular: Blinn-Phong strength (0: lambertian, photo-consistent across views).
        shininess: Blinn-Phong exponent.
        exposure_jitter: standard deviation of the per-view log exposure gain.
        color_jitter: standard deviation of the per-view, per-channel log gain (white balance).
        noise_std: standard deviation of additive Gaussian sensor noise (in [0, 1] units).
        blur_sigma: Gaussian blur in pixels (defocus / motion), before noise.
    """

    name: str
    description: str
    scene: str = "object"
    rig: str = "cap"
    texture: str = "rich"
    texture_contrast: float = 1.0
    lighting: str = "even"
    specular: float = 0.0
    shininess: float = 40.0
    exposure_jitter: float = 0.0
    color_jitter: float = 0.0
    noise_std: float = 0.0
    blur_sigma: float = 0.0

    @property
    def lambertian(self) -> bool:
        """True when a surface point looks the same from every view (before noise)."""
        return self.specular == 0 and self.exposure_jitter == 0 and self.color_jitter == 0


_TRAIN = DomainPreset("train", "training domain: richly textured objects under even light, DTU-like camera cap")

PRESETS: dict[str, DomainPreset] = {
    "train": _TRAIN,
    "weak_texture": replace(_TRAIN, name="weak_texture", texture="mixed", texture_contrast=0.25,
                            description="weak and repetitive texture: low-contrast surfaces and regular stripes"),
    "lighting": replace(_TRAIN, name="lighting", lighting="directional", specular=0.6, exposure_jitter=0.25,
                        color_jitter=0.08,
                        description="per-view exposure and colour changes, a strong light with shadows and "
                                    "specular highlights"),
    "outdoor": replace(_TRAIN, name="outdoor", scene="outdoor", rig="trajectory", lighting="directional",
                       description="outdoor-like city block, large depth range, free camera trajectory "
                                   "(BlendedMVS-like)"),
    "noisy": replace(_TRAIN, name="noisy", noise_std=0.04, blur_sigma=0.9,
                     description="sensor noise and blur"),
}


def get_preset(name: str | DomainPreset) -> DomainPreset:
    """The preset of that name (or the preset itself)."""
    if isinstance(name, DomainPreset):
        return name
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    return PRESETS[name]
