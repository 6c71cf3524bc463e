"""Task perturbations for meta-training (mvstta.data.augment)."""

import math

import pytest
import torch

from mvstta.data.augment import SHIFT_RANGES, photometric_shift


def test_a_grey_image_gets_the_contrast_and_gamma_drawn_from_the_generator():
    """Grey pixels keep no saturation or hue to change: the result is ((v - 0.5) c + 0.5) ** g, with c and g
    the exponentials of the generator's draws scaled by their ranges (worked out here by hand)."""
    v = torch.tensor([0.2, 0.5, 0.7])
    imgs = v.view(1, 3, 1, 1).expand(2, 3, 1, 3).permute(0, 3, 2, 1).contiguous()  # (2, 3, 1, 3), grey pixels
    assert torch.equal(imgs[:, 0], imgs[:, 1]) and torch.equal(imgs[:, 0], imgs[:, 2])
    u = torch.rand(4, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 2 - 1
    c, g = math.exp(0.5 * SHIFT_RANGES["contrast"] * float(u[1])), math.exp(0.5 * SHIFT_RANGES["gamma"] * float(u[0]))
    expected = ((imgs.double() - 0.5) * c + 0.5).clamp(0, 1) ** g
    out = photometric_shift(imgs, torch.Generator().manual_seed(5), strength=0.5)
    torch.testing.assert_close(out.double(), expected, atol=1e-5, rtol=0)


def test_every_view_gets_the_same_pixel_wise_change():
    """A view that is another view mirrored comes out as that view's result mirrored: one function of the
    colour, the same for every view (so the views stay photo-consistent)."""
    a = torch.rand(3, 16, 16, generator=torch.Generator().manual_seed(0))
    imgs = torch.stack([a, a.flip(-1), torch.rand(3, 16, 16)])
    out = photometric_shift(imgs, torch.Generator().manual_seed(1))
    torch.testing.assert_close(out[1], out[0].flip(-1), atol=1e-6, rtol=0)
    assert (out - imgs).abs().max() > 0.05  # it does change the look
    assert 0 <= float(out.min()) and float(out.max()) <= 1


def test_the_same_generator_state_gives_the_same_change_and_strength_zero_none():
    imgs = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(2))
    one, two = (photometric_shift(imgs, torch.Generator().manual_seed(7)) for _ in range(2))
    assert torch.equal(one, two)
    assert not torch.allclose(one, photometric_shift(imgs, torch.Generator().manual_seed(8)))
    torch.testing.assert_close(photometric_shift(imgs, torch.Generator().manual_seed(7), 0.0), imgs,
                               atol=1e-5, rtol=0)


@pytest.mark.parametrize("imgs, strength, match", [
    (torch.rand(3, 8, 8), 1.0, r"imgs must be \(V, 3, H, W\) RGB, got shape \(3, 8, 8\)"),
    (torch.rand(2, 1, 8, 8), 1.0, r"imgs must be \(V, 3, H, W\)"),
    (torch.rand(2, 3, 8, 8), -1.0, "strength must be a finite number >= 0, got -1.0"),
    (torch.rand(2, 3, 8, 8), math.nan, "strength must be a finite number >= 0, got nan"),
])
def test_bad_input_is_refused_by_name(imgs, strength, match):
    with pytest.raises(ValueError, match=match):
        photometric_shift(imgs, torch.Generator(), strength)
