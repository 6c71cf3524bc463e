"""What an adapting call computes once per sample instead of at every forward pass and every loss evaluation:
the tensors that do not adapt substituted once (``_functional.substituted``), and the parts of the photometric
loss that the depth cannot change (``PhotometricConsistencyLoss.fixed_parts``). Each must give the same bits as the
per-pass computation, and leave the model as it was."""

import pytest
import torch
from torch import nn
from torch.func import functional_call

import mvstta.adaptation.call as tta_module
from mvstta import PhotometricConsistencyLoss
from mvstta.adaptation import photometric_objective
from mvstta.adaptation.parameters import call_with, substituted
from mvstta.adapters import CascadeAdapter, PhotoTarget
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import TinyMVSNet

from .._toys import ScaledDepthToy, assert_same_snapshot, snapshot, wrapper


class _Counting(nn.Module):
    """Writes its buffer at every training-mode forward: what a module of a user's model may do."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(3, 3)
        self.register_buffer("seen", torch.zeros(()))

    def forward(self, x):
        if self.training:
            self.seen += 1
        return self.lin(x)


def test_substituted_puts_the_tensors_in_and_the_modules_own_back_also_after_an_error():
    model = _Counting()
    own = dict(model.named_parameters())
    zeros = {"lin.weight": torch.zeros(3, 3), "lin.bias": torch.ones(3), "seen": torch.zeros(())}
    x = torch.randn(2, 3)
    with substituted(model, zeros) as tied:
        assert tied is False
        assert torch.equal(model(x), torch.ones(2, 3))
    assert float(zeros["seen"]) == 1 and float(model.seen) == 0  # the write went to the substituted buffer
    assert all(p is own[k] for k, p in model.named_parameters())
    with pytest.raises(RuntimeError, match="inside"):
        with substituted(model, zeros):
            raise RuntimeError("inside")
    assert all(p is own[k] for k, p in model.named_parameters()) and float(model.seen) == 0


def test_substituted_reports_tied_tensors_and_a_call_inside_follows_the_tie():
    model = nn.Sequential(nn.Linear(3, 3), nn.ReLU(), nn.Linear(3, 3))
    model[2].weight = model[0].weight  # one weight under the names 0.weight and 2.weight
    x = torch.randn(4, 3)
    new = {"0.weight": torch.randn(3, 3), "0.bias": torch.randn(3)}
    expected = functional_call(model, new, (x,))  # functional_call substitutes both names
    assert not torch.equal(expected, model(x))

    class _Direct:
        def call(self, model_fn, imgs, proj, depth_values):
            return model_fn(imgs)

    with substituted(model, {}) as tied:
        assert tied is True
        got = call_with(model, _Direct(), new, x, None, None, {}, tie_weights=tied)
    assert torch.equal(got, expected)
    with substituted(nn.Sequential(nn.Linear(3, 3), nn.Linear(3, 3)), {}) as tied:
        assert tied is False


def _tiny_call(monkeypatch=None):
    torch.manual_seed(0)
    scene = textured_plane_scene(views=3, height=32, width=40, seed=1)
    model = TinyMVSNet().eval()
    before = snapshot(model)
    tta = wrapper(model, PhotometricConsistencyLoss(top_k=2), steps=3, lr=1e-3)
    out = tta(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
    assert_same_snapshot(before, snapshot(model))
    return out


def test_an_adapting_call_substituting_once_equals_substituting_at_every_pass_to_the_bit(monkeypatch):
    once = _tiny_call()
    # Nothing substituted for the whole call: every forward pass substitutes the adapted tensors only, and the
    # rest are the module's own (the same values as the detached copies).
    monkeypatch.setattr(tta_module, "substituted", lambda model, tensors: _nothing())
    every = _tiny_call()
    assert torch.equal(once["depth"], every["depth"])
    assert once["tta"]["loss"] == every["tta"]["loss"] and once["tta"]["steps"] == every["tta"]["steps"] == 3


class _nothing:
    def __enter__(self):
        return True

    def __exit__(self, *exc):
        return False


def test_an_adapting_call_leaves_a_buffer_the_model_writes_in_training_mode_as_it_was():
    """The adaptation runs in training mode (normalisation and dropout excepted): a module that writes a buffer
    then writes the call's copy."""
    scene = textured_plane_scene(views=3, height=16, width=20, seed=2)
    prior = scene["depth"]["stage3"].float()
    model = ScaledDepthToy(prior)
    model.counter = _Counting()
    inner_forward = ScaledDepthToy.forward

    def forward(self, imgs, proj_matrices, depth_values):
        self.counter(torch.zeros(1, 3))
        return inner_forward(self, imgs, proj_matrices, depth_values)

    model.forward = forward.__get__(model)
    model.eval()
    before = snapshot(model)
    tta = wrapper(model, PhotometricConsistencyLoss(top_k=2), steps=2, lr=0.1, params=["scale"],
                     adapter=CascadeAdapter(stages=["stage3"]))
    out = tta(scene["imgs"].float(), scene["proj_matrices"], scene["depth_values"].float())
    assert out["tta"]["steps"] >= 1
    assert_same_snapshot(before, snapshot(model))


def _loss_case(h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    imgs = torch.rand(2, 4, 3, 2 * h, 2 * w, generator=g, dtype=torch.float64)
    K = torch.tensor([[w * 1.0, 0, w / 2], [0, w * 1.0, h / 2], [0, 0, 1]], dtype=torch.float64)
    K = K.expand(2, 4, 3, 3).clone()
    E = torch.eye(4, dtype=torch.float64).expand(2, 4, 4, 4).clone()
    E[:, 1:, 0, 3] = torch.tensor([0.1, -0.2, 0.15], dtype=torch.float64)
    depths = [2 + torch.rand(2, h, w, generator=g, dtype=torch.float64) for _ in range(2)]
    return imgs, K, E, depths


@pytest.mark.parametrize("kwargs", [{}, {"top_k": 1, "ssim_window": 5, "smooth_weight": 0.3},
                                    {"ssim_weight": 0.0}, {"grad_weight": 0.0}])
@pytest.mark.parametrize("size", [(12, 16), (2, 3)])  # (2, 3): SSIM's window is wider than the image (kornia's)
def test_the_loss_with_its_static_parts_computed_once_equals_the_loss_computed_afresh_to_the_bit(kwargs, size):
    loss_fn = PhotometricConsistencyLoss(**kwargs)
    imgs, K, E, depths = _loss_case(*size)
    static = loss_fn.fixed_parts(depths[0], imgs, K, E)
    for depth in depths:  # the same parts serve every depth of the sample
        a = depth.clone().requires_grad_(True)
        b = depth.clone().requires_grad_(True)
        value, maps = loss_fn.compute(a, imgs, K, E, return_maps=True)
        cached, visibility, _ = loss_fn.evaluate_parts(b, static)
        assert torch.equal(value, cached) and torch.equal(maps.visibility, visibility)
        assert torch.equal(torch.autograd.grad(value, a)[0], torch.autograd.grad(cached, b)[0])


def test_the_objectives_cache_is_filled_once_and_left_alone_when_the_images_need_a_gradient():
    loss_fn = PhotometricConsistencyLoss()
    imgs, K, E, depths = _loss_case(12, 16)
    proj = {"stage1": None}

    class _Targets(CascadeAdapter):
        def photo_targets(self, outputs, proj_matrices):
            return [PhotoTarget(outputs["depth"], K, E)]

    adapter = _Targets(stages=["stage1"])
    cache: dict = {}
    for depth in depths:
        value = photometric_objective(loss_fn, adapter, {"depth": depth}, imgs, proj, cache=cache)
        assert torch.equal(value, loss_fn(depth, imgs, K, E))
    assert len(cache) == 2  # the resized images and the loss's parts, once
    # Images that require grad: nothing of theirs is kept between evaluations, and each gradient is right.
    imgs_g = imgs.clone().requires_grad_(True)
    cache = {}
    for depth in depths:
        value = photometric_objective(loss_fn, adapter, {"depth": depth}, imgs_g, proj, cache=cache)
        (g,) = torch.autograd.grad(value, imgs_g)
        (expected,) = torch.autograd.grad(loss_fn(depth, imgs_g, K, E), imgs_g)
        torch.testing.assert_close(g, expected, rtol=0, atol=1e-12)
    assert cache == {}  # nothing kept: each evaluation's graph reaches the images


def test_the_cost_benchmarks_once_per_sample_switch_adapts_to_the_same_bits_and_leaves_the_library_as_it_was():
    """benchmarks/tta_cost.py times the substitution at every pass and the loss's parts at every evaluation beside
    the default: both must adapt to the same numbers, and the switch must put the library back."""
    import mvstta.adaptation.objective as objective
    import mvstta.adaptation.steps as inner

    from .._toys import benchmark_module

    switches = benchmark_module("_cost_switches")
    before = (tta_module.substituted, inner.InnerLoop.outputs, objective._keeps_parts)
    outs = []
    for on in (True, False):
        switches._once_levers(on)
        try:
            outs.append(_tiny_call())
        finally:
            switches._once_levers(True)
    assert outs[0]["tta"]["loss"] == outs[1]["tta"]["loss"] and outs[0]["tta"]["steps"] == 3
    assert torch.equal(outs[0]["depth"], outs[1]["depth"])
    assert (tta_module.substituted, inner.InnerLoop.outputs, objective._keeps_parts) == before
