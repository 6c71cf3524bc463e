import pytest
import torch

from mvstta import PhotometricConsistencyLoss
from mvstta.data.synthetic import textured_plane_scene


def _scene(views=4, h=32, w=40, seed=0, dtype=torch.float64, device="cpu"):
    s = textured_plane_scene(views=views, height=h, width=w, seed=seed, dtype=dtype, device=device)
    return s["imgs"], s["depth"]["stage3"], s["intrinsics"], s["extrinsics"]


def test_smoke_shape_dtype_device(device, dtype):
    imgs, depth, K, E = _scene(dtype=dtype, device=device)
    loss = PhotometricConsistencyLoss()(depth, imgs, K, E)
    assert loss.shape == () and loss.dtype == dtype and loss.device.type == device.type
    assert torch.isfinite(loss)


def test_near_zero_at_true_depth_and_minimum_at_true_scale():
    imgs, depth, K, E = _scene()
    loss_fn = PhotometricConsistencyLoss()
    scales = torch.linspace(0.8, 1.2, 41, dtype=torch.float64)
    values = torch.stack([loss_fn(depth * s, imgs, K, E) for s in scales])
    assert int(values.argmin()) == 20  # scale 1.0
    assert values[20] < 0.05 * values[0] and values[20] < 0.05 * values[-1]
    assert values[20] < 0.02


def test_hand_value_constant_images():
    # Two identical cameras, constant images c1 and c2: everything visible, gradients zero, so
    # L = reproj_weight * huber(c1 - c2) (mean over channels), with one source view.
    c1, c2, delta = 0.7, 0.1, 0.25
    imgs = torch.empty(1, 2, 3, 6, 8, dtype=torch.float64)
    imgs[:, 0], imgs[:, 1] = c1, c2
    K = torch.tensor([[5.0, 0, 3.5], [0, 5.0, 2.5], [0, 0, 1]], dtype=torch.float64).expand(1, 2, 3, 3)
    E = torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4)
    loss = PhotometricConsistencyLoss(top_k=1, huber_delta=delta, reproj_weight=2.0, ssim_weight=0.0)
    diff = abs(c1 - c2)
    huber = delta * (diff - 0.5 * delta)  # linear branch since diff > delta
    torch.testing.assert_close(loss(torch.full((1, 6, 8), 3.0, dtype=torch.float64), imgs, K, E),
                               torch.tensor(2.0 * huber, dtype=torch.float64))


def test_ssim_term_zero_for_identical_views_and_positive_otherwise():
    imgs = torch.rand(1, 2, 3, 8, 8, dtype=torch.float64)
    imgs[:, 1] = imgs[:, 0]
    K = torch.tensor([[5.0, 0, 3.5], [0, 5.0, 3.5], [0, 0, 1]], dtype=torch.float64).expand(1, 2, 3, 3)
    E = torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4)
    only_ssim = PhotometricConsistencyLoss(top_k=1, reproj_weight=0.0, ssim_weight=1.0)
    d = torch.full((1, 8, 8), 2.0, dtype=torch.float64)
    assert float(only_ssim(d, imgs, K, E)) == pytest.approx(0.0, abs=1e-9)
    imgs2 = imgs.clone()
    imgs2[:, 1] = torch.rand(3, 8, 8, dtype=torch.float64)
    assert float(only_ssim(d, imgs2, K, E)) > 0.1


def test_top_k_ignores_a_corrupted_view():
    imgs, depth, K, E = _scene(views=4)
    bad = imgs.clone()
    seeded = torch.Generator().manual_seed(0)  # the same corruption alone or in any order of the suite
    bad[:, 2] = torch.rand(bad[:, 2].shape, dtype=bad.dtype, generator=seeded)  # one source view is wrong everywhere
    keep = [0, 1, 3]
    k1 = PhotometricConsistencyLoss(top_k=1, ssim_weight=0.0)
    kall = PhotometricConsistencyLoss(top_k=3, ssim_weight=0.0)
    _, maps = k1(depth, bad, K, E, return_maps=True)
    assert maps.selected[:, 1].sum() == 0  # the corrupted view (source index 1) is never chosen
    # ... so K = 1 gives exactly the loss of the scene without that view,
    torch.testing.assert_close(k1(depth, bad, K, E), k1(depth, imgs[:, keep], K[:, keep], E[:, keep]))
    # while K = M sums it in and the loss explodes.
    assert kall(depth, bad, K, E) > 20 * kall(depth, imgs, K, E)


def test_pixels_without_visible_views_contribute_nothing():
    imgs, depth, K, E = _scene(views=3)
    loss_fn = PhotometricConsistencyLoss()
    d = depth.clone()
    d[:, :, : d.shape[-1] // 2] = -1.0  # left half: nothing visible
    loss, maps = loss_fn(d, imgs, K, E, return_maps=True)
    assert (maps.visibility[..., : d.shape[-1] // 2] == 0).all()
    assert (maps.per_pixel[..., : d.shape[-1] // 2] == 0).all()
    torch.testing.assert_close(loss, maps.per_pixel.mean())


def test_fewer_visible_views_than_k_uses_those_it_has():
    imgs, depth, K, E = _scene(views=4)
    loss_fn = PhotometricConsistencyLoss(top_k=3, ssim_weight=0.0)
    _, maps = loss_fn(depth, imgs, K, E, return_maps=True)
    n_vis = maps.visibility.sum(1)
    n_sel = maps.selected.sum(1)
    torch.testing.assert_close(n_sel, n_vis.clamp(max=3))
    # The per-pixel reprojection is the sum of the selected views' errors.
    manual = 12.0 * (maps.reprojection * maps.selected).sum(1)
    torch.testing.assert_close(maps.per_pixel, manual)


def test_maps_warped_views_match_reference_at_true_depth():
    imgs, depth, K, E = _scene(views=3)
    _, maps = PhotometricConsistencyLoss()(depth, imgs, K, E, return_maps=True)
    assert maps.warped.shape == (1, 2, 3, 32, 40) and maps.visibility.shape == (1, 2, 32, 40)
    v = maps.visibility[:, :, None].bool().expand_as(maps.warped)
    ref = maps.reference[:, None].expand_as(maps.warped)
    assert (maps.warped - ref).abs()[v].mean() < 5e-3
    assert set(maps.terms) == {"reprojection", "ssim", "smoothness"}


def test_images_resized_to_depth_resolution_consistently_with_scaled_K():
    scene = textured_plane_scene(views=3, height=64, width=80, seed=2, dtype=torch.float64)
    imgs, Kfull, E = scene["imgs"], scene["intrinsics"], scene["extrinsics"]
    Khalf = Kfull.clone()
    Khalf[..., :2, :] *= 0.5
    depth_half = scene["depth"]["stage2"]
    loss_fn = PhotometricConsistencyLoss()
    at_true = loss_fn(depth_half, imgs, Khalf, E)
    off = loss_fn(depth_half * 1.05, imgs, Khalf, E)
    assert at_true < 0.1 * off


def test_gradcheck_and_gradgradcheck_wrt_depth():
    imgs, depth, K, E = _scene(views=3, h=8, w=12)
    loss_fn = PhotometricConsistencyLoss(top_k=1, smooth_weight=0.1)
    d = (depth * 1.02).clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: loss_fn(x, imgs, K, E), (d,))
    assert torch.autograd.gradgradcheck(lambda x: loss_fn(x, imgs, K, E), (d,))


def test_gradient_points_towards_true_depth():
    imgs, depth, K, E = _scene()
    loss_fn = PhotometricConsistencyLoss()
    for s, sign in ((0.95, -1.0), (1.05, 1.0)):
        scale = torch.tensor(s, dtype=torch.float64, requires_grad=True)
        loss_fn(depth * scale, imgs, K, E).backward()
        assert torch.sign(scale.grad) == sign


def test_smoothness_zero_for_constant_depth():
    imgs, _, K, E = _scene(views=2)
    smooth_only = PhotometricConsistencyLoss(reproj_weight=0.0, ssim_weight=0.0, smooth_weight=1.0)
    assert float(smooth_only(torch.full((1, 32, 40), 3.0, dtype=torch.float64), imgs, K, E)) == 0.0
    ramp = 3.0 + torch.linspace(0, 1, 40, dtype=torch.float64).expand(1, 32, 40)
    assert float(smooth_only(ramp, imgs, K, E)) > 0.0


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d, i, k, e: (d, i, k[:, :2], e), "number of views"),
        (lambda d, i, k, e: (d, i, k, e[:, :, :3]), "extrinsics must have shape"),
        (lambda d, i, k, e: (d[0], i, k, e), r"depth must have shape \(B, h, w\)"),
        (lambda d, i, k, e: (d, i[:, :, :2], k, e), "3 colour channels"),
        (lambda d, i, k, e: (d, i * 255, k, e), r"expected raw colours in \[0, 1\]"),
        (lambda d, i, k, e: (d, i.index_fill(4, torch.tensor([0]), float("nan")), k, e), "imgs .* non-finite"),
        (lambda d, i, k, e: (d.index_fill(2, torch.tensor([3]), float("inf")), i, k, e), "depth .* non-finite"),
        (lambda d, i, k, e: (d, i, k * 0, e), "intrinsics .* singular"),
        (lambda d, i, k, e: (d[:1].expand(2, -1, -1), i, k, e), "batch size"),
    ],
)
def test_bad_input_raises_value_error_naming_tensor(mutate, match):
    imgs, depth, K, E = _scene(views=3)
    with pytest.raises(ValueError, match=match):
        PhotometricConsistencyLoss()(*mutate(depth, imgs, K, E))


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="top_k"):
        PhotometricConsistencyLoss(top_k=0)
    with pytest.raises(ValueError, match="huber_delta"):
        PhotometricConsistencyLoss(huber_delta=0)
    with pytest.raises(ValueError, match="ssim_window"):
        PhotometricConsistencyLoss(ssim_window=4)


def test_top_k_chooses_per_pixel_not_per_image():
    """Two source views identical to the reference (same camera: the warp is the identity), each corrupted in a
    different half: only a per-pixel choice finds a clean view everywhere; a per-image choice keeps a corrupted
    half whichever view it picks."""
    imgs, depth, K, E = _scene(views=3)
    h, w = depth.shape[-2:]
    same = imgs[:, :1].expand_as(imgs).clone()
    K, E = K[:, :1].expand_as(K).clone(), E[:, :1].expand_as(E).clone()
    noise = torch.rand(same[:, 1].shape, dtype=same.dtype, generator=torch.Generator().manual_seed(0))
    same[:, 1, ..., : w // 2] = noise[..., : w // 2]  # source 1 wrong on the left
    same[:, 2, ..., w // 2:] = noise[..., w // 2:]  # source 2 wrong on the right
    k1 = PhotometricConsistencyLoss(top_k=1, ssim_weight=0.0, grad_weight=0.0)
    one_view = [k1(depth, same[:, [0, v]], K[:, [0, v]], E[:, [0, v]]) for v in (1, 2)]
    assert min(one_view) > 0.05  # each source alone sees a corrupted half
    torch.testing.assert_close(k1(depth, same, K, E), torch.zeros((), dtype=depth.dtype), rtol=0, atol=1e-12)


def test_a_subclass_that_changes_the_loss_says_whether_its_parts_still_compute_it():
    class Plain(PhotometricConsistencyLoss):  # the library's loss with other defaults
        pass

    class OtherCompute(PhotometricConsistencyLoss):
        def compute(self, depth, imgs, intrinsics, extrinsics, return_maps=False):
            return super().compute(depth, imgs, intrinsics, extrinsics, return_maps) * 2

    class Below(OtherCompute):
        pass

    class OwnParts(PhotometricConsistencyLoss):  # a changed loss that gives its parts too
        def compute(self, depth, imgs, intrinsics, extrinsics, return_maps=False):
            return self.evaluate_parts(depth, self.fixed_parts(depth, imgs, intrinsics, extrinsics))[0]

        def fixed_parts(self, *args):
            return super().fixed_parts(*args)

        def evaluate_parts(self, depth, parts, return_maps=False):
            loss, vis, maps = super().evaluate_parts(depth, parts, return_maps)
            return loss * 2, vis, maps

    assert PhotometricConsistencyLoss.parts_protocol and Plain.parts_protocol and OwnParts.parts_protocol
    assert not OtherCompute.parts_protocol and not Below.parts_protocol
    # the parts give the loss itself: the same number as the call
    torch.manual_seed(0)
    imgs = torch.rand(1, 3, 3, 16, 16)
    K = torch.tensor([[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]]).expand(1, 3, 3, 3)
    E = torch.eye(4).repeat(1, 3, 1, 1)
    E[0, 1, 0, 3], E[0, 2, 1, 3] = 0.05, -0.05
    depth = torch.full((1, 16, 16), 2.0)
    for loss_fn in (PhotometricConsistencyLoss(top_k=2), OwnParts(top_k=2)):
        value, visibility, _ = loss_fn.evaluate_parts(depth, loss_fn.fixed_parts(depth, imgs, K, E))
        assert float(value) == float(loss_fn(depth, imgs, K, E))
        assert visibility.shape == (1, 2, 16, 16) and 0 < float(visibility.amax(1).mean()) <= 1
