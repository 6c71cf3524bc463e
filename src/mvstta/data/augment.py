"""Task perturbations for meta-training: one random change of a sample's look, the same in every view."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["SHIFT_RANGES", "photometric_shift"]

#: the largest change of each kind at strength 1: gamma and contrast and saturation factors within
#: ``exp(+-r)``, the hue rotation within ``+-r`` radians
SHIFT_RANGES = {"gamma": 0.4, "contrast": 0.35, "saturation": 0.5, "hue": 0.3}


def check_strength(strength: float, name: str = "strength") -> None:
    """Raise ``ValueError`` naming ``name`` unless ``strength`` is a finite number >= 0."""
    if isinstance(strength, bool) or not (isinstance(strength, (int, float)) and math.isfinite(strength)
                                          and strength >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {strength!r}")


def photometric_shift(imgs: Tensor, generator: torch.Generator, strength: float = 1.0) -> Tensor:
    """``imgs`` under one random global change of saturation, hue, contrast (about mid-grey) and gamma, each a
    function of the pixel's colour alone and applied alike to every view, so that the views stay photo-consistent
    with one another while the sample looks like another domain.

    Each factor is drawn uniformly on the log scale within ``strength`` times its `SHIFT_RANGES` entry
    (the hue rotation uniformly in radians). A global gain (exposure, white balance) and per-view changes are
    deliberately absent: they are what the ``lighting`` domain of the procedural scenes does.

    Args:
        imgs: ``(V, 3, H, W)``, RGB in [0, 1]: the views of one sample.
        generator: the source of the draw (a CPU ``torch.Generator``): the same state gives the same change.
        strength: multiplier of the ranges, >= 0 (0: ``imgs`` unchanged).

    Returns:
        ``(V, 3, H, W)`` in [0, 1].

    Examples:
        >>> imgs = torch.rand(3, 3, 8, 8)
        >>> out = photometric_shift(imgs, torch.Generator().manual_seed(0))
        >>> out.shape, bool(out.min() >= 0), bool(out.max() <= 1)
        (torch.Size([3, 3, 8, 8]), True, True)
    """
    import kornia.enhance as ke

    if imgs.ndim != 4 or imgs.shape[1] != 3:
        raise ValueError(f"imgs must be (V, 3, H, W) RGB, got shape {tuple(imgs.shape)}")
    check_strength(strength)
    u = torch.rand(4, generator=generator, dtype=torch.float64) * 2 - 1
    r = SHIFT_RANGES
    gamma, contrast, saturation = (math.exp(strength * r[k] * float(x))
                                   for k, x in zip(("gamma", "contrast", "saturation"), u[:3]))
    hue = strength * r["hue"] * float(u[3])
    out = ke.adjust_saturation(imgs, saturation)
    out = ke.adjust_hue(out, hue)
    out = ((out - 0.5) * contrast + 0.5).clamp(0, 1)  # about mid-grey: pixel-wise, the same in every view
    return ke.adjust_gamma(out, gamma).clamp(0, 1)
