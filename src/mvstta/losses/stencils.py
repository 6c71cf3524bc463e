"""Small-stencil image filters as sums of shifted slices.

The photometric loss filters every warped source view with 3-tap stencils (image gradients, SSIM's Gaussian
window). As depthwise convolutions they cost more on the CPU than the model's own convolutions, above all in
the double backward pass of second-order meta-training; as sums of shifted slices they are elementwise work.
They equal `kornia.filters.spatial_gradient` (``mode="diff"``) and `kornia.metrics.ssim`
(``padding="same"``) up to float rounding (``tests/losses/teststencils.py``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def central_differences(x: Tensor) -> Tensor:
    """``(N, C, h, w) -> (N, C, 2, h, w)``: x- and y-derivatives ``(x[i+1] - x[i-1]) / 2`` with replicated
    borders (kornia's normalised ``"diff"`` gradient)."""
    p = F.pad(x, (1, 1, 1, 1), mode="replicate")
    gx = p[..., 1:-1, 2:] - p[..., 1:-1, :-2]
    gy = p[..., 2:, 1:-1] - p[..., :-2, 1:-1]
    return torch.stack([gx, gy], 2) * 0.5


def gaussian_window(size: int, sigma: float = 1.5) -> list[float]:
    """The normalised 1-D Gaussian of ``size`` (odd) taps, as Python floats."""
    w = [math.exp(-((i - size // 2) ** 2) / (2 * sigma**2)) for i in range(size)]
    return [v / sum(w) for v in w]


def _filter_axis(p: Tensor, taps: list[float], dim: int, out: int) -> Tensor:
    """``sum_i taps[i] * p.narrow(dim, i, out)``: one separable pass over a padded tensor."""
    acc = p.narrow(dim, 0, out) * taps[0]
    for i in range(1, len(taps)):
        acc = acc + p.narrow(dim, i, out) * taps[i]
    return acc


def local_mean(x: Tensor, taps: list[float]) -> Tensor:
    """``(N, C, h, w)`` filtered with the separable window ``taps`` (odd length), borders reflected."""
    r = len(taps) // 2
    h, w = x.shape[-2:]
    p = F.pad(x, (r, r, r, r), mode="reflect")
    return _filter_axis(_filter_axis(p, taps, -2, h), taps, -1, w)


def first_moments(img1: Tensor, window: int) -> tuple[Tensor, Tensor]:
    """SSIM's local moments of the first image alone, ``(mean, mean of squares)``, each ``(N, C, h, w)``: what
    `ssim_map` of one image against several others can compute once (``first=``)."""
    taps = gaussian_window(window)
    return local_mean(img1, taps), local_mean(img1 * img1, taps)


def ssim_map(img1: Tensor, img2: Tensor, window: int, max_val: float = 1.0, eps: float = 1e-12,
             first: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Per-pixel SSIM ``(N, C, h, w)`` with a Gaussian window (sigma 1.5) of ``window`` taps, reflected borders
    (as `kornia.metrics.ssim` with ``padding="same"``). ``first``: `first_moments` of ``img1``, when
    already computed (the same numbers)."""
    taps = gaussian_window(window)
    c1, c2 = (0.01 * max_val) ** 2, (0.03 * max_val) ** 2
    mu1, mean11 = first if first is not None else first_moments(img1, window)
    mu2 = local_mean(img2, taps)
    mu1_sq, mu2_sq, mu12 = mu1 * mu1, mu2 * mu2, mu1 * mu2
    s1 = mean11 - mu1_sq
    s2 = local_mean(img2 * img2, taps) - mu2_sq
    s12 = local_mean(img1 * img2, taps) - mu12
    num = (2.0 * mu12 + c1) * (2.0 * s12 + c2)
    den = (mu1_sq + mu2_sq + c1) * (s1 + s2 + c2)
    return num / (den + eps)
