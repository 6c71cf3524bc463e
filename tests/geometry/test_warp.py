import pytest
import torch

from mvstta.data.synthetic import look_at, textured_plane_scene
from mvstta.geometry import inverse_warp, relative_pose


def _K(f, cx, cy, dtype=torch.float64):
    return torch.tensor([[[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]], dtype=dtype)


def test_identity_pose_reproduces_image(device, dtype):
    img = torch.rand(2, 3, 6, 7, dtype=dtype, device=device)
    K = _K(5.0, 3.0, 2.5, dtype).to(device).expand(2, 3, 3)
    depth = torch.full((2, 1, 6, 7), 2.0, dtype=dtype, device=device)
    warped, valid = inverse_warp(img, depth, K, K, torch.eye(4, dtype=dtype, device=device).expand(2, 4, 4))
    assert warped.dtype == dtype and warped.device.type == device.type
    torch.testing.assert_close(warped, img)
    assert bool(valid.bool().all())


def test_translation_shifts_by_f_t_over_d():
    # Camera moved by tx: a reference pixel u sees source pixel u + f * tx / d; an image linear in x is
    # reproduced exactly by bilinear sampling.
    f, d, tx = 10.0, 4.0, 0.8  # shift = 2 pixels
    H, W = 5, 12
    x = torch.arange(W, dtype=torch.float64)
    src = (0.1 * x).expand(1, 1, H, W).clone()
    K = _K(f, 5.5, 2.0)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 0, 3] = tx  # source camera coordinates = reference + tx along x
    warped, valid = inverse_warp(src, torch.full((1, 1, H, W), d, dtype=torch.float64), K, K, T)
    expected = 0.1 * (x + f * tx / d)
    v = valid[0, 0].bool()
    assert v[:, : W - 2].all() and not v[:, W - 2 :].any()  # the last two columns fall outside the source
    torch.testing.assert_close(warped[0, 0][v], expected.expand(H, W)[v])


def test_points_behind_source_camera_are_invisible():
    K = _K(10.0, 3.0, 3.0)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 2, 3] = -5.0  # source camera 5 units in front of the reference: points at depth 2 are behind it
    _, valid = inverse_warp(torch.rand(1, 3, 7, 7, dtype=torch.float64), torch.full((1, 1, 7, 7), 2.0,
                            dtype=torch.float64), K, K, T)
    assert not valid.bool().any()


def test_nonpositive_and_nonfinite_depth_is_invisible_and_finite():
    K = _K(10.0, 3.0, 3.0)
    depth = torch.full((1, 1, 7, 7), 2.0, dtype=torch.float64)
    depth[0, 0, 0, 0] = 0.0
    depth[0, 0, 1, 1] = -1.0
    depth[0, 0, 2, 2] = float("nan")
    warped, valid = inverse_warp(torch.rand(1, 3, 7, 7, dtype=torch.float64), depth, K, K,
                                 torch.eye(4, dtype=torch.float64)[None])
    assert valid[0, 0, 0, 0] == 0 and valid[0, 0, 1, 1] == 0 and valid[0, 0, 2, 2] == 0
    assert valid.sum() == 49 - 3
    assert torch.isfinite(warped).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_true_depth_of_analytic_plane_reproduces_reference(seed):
    # Views with different K; rendered by ray casting, independent of the warp.
    scene = textured_plane_scene(views=3, height=48, width=64, seed=seed, dtype=torch.float64)
    imgs, K, E = scene["imgs"], scene["intrinsics"], scene["extrinsics"]
    assert not torch.allclose(K[0, 0], K[0, 1])
    depth = scene["depth"]["stage3"][:, None]
    for m in (1, 2):
        warped, valid = inverse_warp(imgs[:, m], depth, K[:, 0], K[:, m], relative_pose(E[:, 0], E[:, m]))
        v = valid.bool().expand_as(warped)
        assert valid.mean() > 0.6
        err = (warped - imgs[:, 0]).abs()[v]
        assert err.mean() < 4e-3 and err.max() < 0.03, (float(err.mean()), float(err.max()))
        # A wrong depth does not reproduce it.
        warped_bad, valid_bad = inverse_warp(imgs[:, m], depth * 1.1, K[:, 0], K[:, m],
                                             relative_pose(E[:, 0], E[:, m]))
        vb = valid_bad.bool().expand_as(warped_bad)
        assert (warped_bad - imgs[:, 0]).abs()[vb].mean() > 10 * err.mean()


def test_gradcheck_and_gradgradcheck_wrt_depth():
    torch.manual_seed(0)
    eye = torch.tensor([0.3, -0.1, -2.0], dtype=torch.float64)
    E_src = look_at(eye, torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))
    E_ref = look_at(torch.tensor([0.0, 0.0, -2.0], dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
                    torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))
    T = relative_pose(E_ref[None], E_src[None])
    K = _K(6.0, 2.5, 2.0)
    src = torch.rand(1, 3, 5, 6, dtype=torch.float64)
    depth = (2.0 + 0.3 * torch.rand(1, 1, 5, 6, dtype=torch.float64)).requires_grad_()

    def f(d):
        warped, valid = inverse_warp(src, d, K, K, T)
        return warped * valid

    assert torch.autograd.gradcheck(f, (depth,))
    assert torch.autograd.gradgradcheck(f, (depth,))


def test_bad_input_names_the_tensor():
    K = _K(10.0, 3.0, 3.0)
    T = torch.eye(4, dtype=torch.float64)[None]
    img = torch.rand(1, 3, 7, 7, dtype=torch.float64)
    d = torch.ones(1, 1, 7, 7, dtype=torch.float64)
    with pytest.raises(ValueError, match="depth must have shape"):
        inverse_warp(img, d[0], K, K, T)
    with pytest.raises(ValueError, match="intrinsics_src"):
        inverse_warp(img, d, K, K[0], T)
    with pytest.raises(ValueError, match="batch size"):
        inverse_warp(img.expand(2, 3, 7, 7), d, K, K, T)
    with pytest.raises(ValueError, match="src_from_ref"):
        inverse_warp(img, d, K, K, torch.eye(3, dtype=torch.float64)[None])


def test_resize_samples_full_resolution_pixel_x_times_the_ratio():
    """The MVSNet convention for scaling K (pixel x at full resolution is x * w / W): on a linear ramp, which
    blurring and bilinear sampling keep exact away from the border, resized pixel (x, y) must hold the ramp
    at (x * W / w, y * H / h), not at the half-pixel-shifted position."""
    from mvstta.geometry import resize_images

    H, W, h, w = 64, 80, 16, 20
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    ramp = (0.01 * xs + 0.003 * ys + 0.1)[None, None]
    out = resize_images(ramp, (h, w))[0, 0]
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    expected = 0.01 * xx * (W / w) + 0.003 * yy * (H / h) + 0.1
    inner = (slice(2, h - 2), slice(2, w - 2))
    torch.testing.assert_close(out[inner], expected[inner], rtol=0, atol=1e-12)
    shifted = 0.01 * ((xx + 0.5) * (W / w) - 0.5) + 0.003 * ((yy + 0.5) * (H / h) - 0.5) + 0.1
    assert (out[inner] - shifted[inner]).abs().min() > 0.01  # the half-pixel convention is told apart


def test_pixel_coordinates_with_the_rays_given_are_the_same_to_the_bit():
    from kornia.geometry.depth import depth_to_3d_v2

    from mvstta.geometry import pixel_coordinates_in_source

    torch.manual_seed(2)
    K = torch.tensor([[[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]]]).expand(2, 3, 3)
    depth = 1 + torch.rand(2, 1, 12, 16)
    pose = torch.eye(4).expand(2, 4, 4).clone()
    pose[:, 0, 3] = 0.1
    rays = depth_to_3d_v2(torch.ones(2, 12, 16), K)
    for a, b in zip(pixel_coordinates_in_source(depth, K, K, pose, rays=rays),
                    pixel_coordinates_in_source(depth, K, K, pose)):
        assert torch.equal(a, b)
