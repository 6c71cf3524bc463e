"""The photometric loss's stencils (sums of shifted slices) against kornia's convolutions and a worked case."""

import pytest
import torch
from kornia.filters import spatial_gradient
from kornia.metrics import ssim as kornia_ssim

from mvstta.losses.stencils import central_differences, gaussian_window, ssim_map


def test_central_differences_of_a_ramp_by_hand():
    """x = 3 * column + row: d/dx = 3 and d/dy = 1 inside; half that on a border (the replicated pixel)."""
    h, w = 4, 5
    rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                                indexing="ij")
    g = central_differences((3 * cols + rows)[None, None])
    assert g.shape == (1, 1, 2, h, w)
    expect_x = torch.full((h, w), 3.0, dtype=torch.float64)
    expect_x[:, [0, -1]] = 1.5
    expect_y = torch.ones(h, w, dtype=torch.float64)
    expect_y[[0, -1]] = 0.5
    torch.testing.assert_close(g[0, 0, 0], expect_x)
    torch.testing.assert_close(g[0, 0, 1], expect_y)


def test_central_differences_equal_kornias_normalised_diff_gradient():
    x = torch.rand(3, 2, 7, 9, dtype=torch.float64)
    torch.testing.assert_close(central_differences(x), spatial_gradient(x, mode="diff"), rtol=0, atol=1e-15)


def test_gaussian_window_is_normalised_and_symmetric():
    w = gaussian_window(5)
    assert sum(w) == pytest.approx(1.0) and w == w[::-1] and w[2] == max(w)


@pytest.mark.parametrize("window", [3, 5, 7])
@pytest.mark.parametrize("size", [(6, 11), (16, 16)])
def test_ssim_map_equals_kornias_with_same_padding(window, size):
    torch.manual_seed(window)
    a = torch.rand(2, 3, *size, dtype=torch.float64)
    b = (a + 0.2 * torch.randn_like(a)).clamp(0, 1)
    ours = ssim_map(a, b, window)
    ref = kornia_ssim(a, b, window, max_val=1.0)
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-12)
    assert float(ssim_map(a, a, window).min()) == pytest.approx(1.0)  # an image is similar to itself


def test_gradients_through_the_stencils_equal_kornias_to_second_order():
    """The double backward pass of second-order meta-training goes through these filters."""
    torch.manual_seed(0)
    ref = torch.rand(2, 3, 8, 10, dtype=torch.float64)
    x0 = torch.rand(2, 3, 8, 10, dtype=torch.float64)

    def second(ssim_fn, grad_fn):
        x = x0.clone().requires_grad_()
        loss = ((1 - ssim_fn(ref, x)) / 2).mean() + grad_fn(ref - x).abs().mean()
        (g,) = torch.autograd.grad(loss, x, create_graph=True)
        (gg,) = torch.autograd.grad((g * g).sum(), x)
        return g.detach(), gg

    ours = second(lambda a, b: ssim_map(a, b, 3), central_differences)
    ref_ = second(lambda a, b: kornia_ssim(a, b, 3, max_val=1.0), lambda t: spatial_gradient(t, mode="diff"))
    for o, r in zip(ours, ref_):
        torch.testing.assert_close(o, r, rtol=1e-9, atol=1e-12)


def test_a_window_wider_than_the_image_falls_back_to_kornia():
    """Reflected borders of 2 pixels need 3 pixels; on a 2-pixel-high depth the loss uses kornia's SSIM."""
    from mvstta import PhotometricConsistencyLoss

    torch.manual_seed(0)
    imgs = torch.rand(1, 2, 3, 2, 3, dtype=torch.float64)
    K = torch.tensor([[3.0, 0, 1.0], [0, 3.0, 0.5], [0, 0, 1]], dtype=torch.float64).expand(1, 2, 3, 3)
    E = torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4)
    only_ssim = PhotometricConsistencyLoss(top_k=1, reproj_weight=0.0, ssim_window=5)
    loss, maps = only_ssim(torch.ones(1, 2, 3, dtype=torch.float64), imgs, K, E, return_maps=True)
    # identity cameras: the source lands on the reference unchanged and every pixel is visible
    assert bool((maps.visibility > 0).all())
    expect = 6.0 * ((1 - kornia_ssim(imgs[:, 0], imgs[:, 1], 5, max_val=1.0)) / 2).mean(1)
    torch.testing.assert_close(maps.per_pixel, expect)
    torch.testing.assert_close(loss, expect.mean())


def test_ssim_map_with_the_first_images_moments_given_is_the_same_to_the_bit():
    from mvstta.losses.stencils import first_moments

    torch.manual_seed(1)
    a, b = torch.rand(2, 3, 9, 12), torch.rand(2, 3, 9, 12)
    assert torch.equal(ssim_map(a, b, 5, first=first_moments(a, 5)), ssim_map(a, b, 5))
