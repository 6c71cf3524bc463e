"""The steps' small operations at test time: the update of every tensor at once (`StepRule`) and the one-reduction
finiteness check give exactly what the per-tensor code gives; the adaptation mode is set again from its flags."""

import math

import pytest
import torch
from torch import nn

from mvstta.adaptation import StepRule, adaptation_mode, set_adaptation_mode
from mvstta.adaptation.steps import all_finite


def _loop(**kw) -> StepRule:
    return StepRule(nn.Identity(), kw.pop("lr", 0.7), **kw)


def _per_tensor(loop: StepRule, params, grads, scale):
    """The per-tensor path of StepRule.update (the one meta-training differentiates and vmap batches)."""
    leaves = {k: v.clone().requires_grad_(True) for k, v in params.items()}
    return {k: v.detach() for k, v in loop.update(leaves, grads, scale).items()}


@pytest.mark.parametrize("max_step", [None, 0.003, 1e6])
@pytest.mark.parametrize("scale", [1.0, 0.25])
def test_the_update_of_every_tensor_at_once_equals_the_per_tensor_update_to_the_bit(max_step, scale):
    torch.manual_seed(0)
    shapes = [(8, 16, 3, 3, 3), (8,), (1, 8, 3, 3, 3), (1,), (4, 4)]
    params = {f"p{i}": torch.randn(s) for i, s in enumerate(shapes)}
    grads = [torch.randn(s) * 10 ** (i - 3) for i, s in enumerate(shapes)]
    grads[3] = torch.zeros(1)  # a tensor the loss does not reach
    loop = _loop(max_step=max_step)
    fast = loop.update(params, grads, scale)
    slow = _per_tensor(loop, params, grads, scale)
    assert all(torch.equal(fast[k], slow[k]) for k in params)
    for k, g in zip(params, grads):  # each step lr |g|, shortened to max_step |p| where that is less
        bound = math.inf if max_step is None else max_step * float(params[k].norm())
        expected = min(loop.lr * float(g.norm()), bound) * scale
        assert float((params[k] - fast[k]).norm()) == pytest.approx(expected, rel=1e-4, abs=1e-7)


def test_the_update_keeps_the_per_tensor_path_where_a_graph_or_per_tensor_sizes_are_needed():
    params = {"a": torch.ones(3, requires_grad=True), "b": torch.ones(2)}
    grads = [torch.ones(3), torch.ones(2)]
    out = _loop().update(params, grads)
    assert out["a"].requires_grad and out["a"].grad_fn is not None  # differentiable, for meta-training
    sized = _loop(step_sizes={"b": 0.1}).update({k: v.detach() for k, v in params.items()}, grads)
    assert torch.allclose(sized["b"], torch.full((2,), 0.9)) and torch.allclose(sized["a"], torch.full((3,), 0.3))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_all_finite_finds_a_single_bad_element_and_not_large_finite_ones(bad):
    good = [torch.randn(5, 5), torch.full((3,), 3e38), torch.zeros(0), torch.tensor([1, 2])]
    assert all_finite(good) and all_finite(good[:2]) and all_finite([])
    spoilt = torch.randn(4, 4)
    spoilt[2, 3] = bad
    assert not all_finite([*good[:2], spoilt]) and not all_finite([spoilt])
    assert not all_finite([torch.randn(3, requires_grad=True), spoilt])  # the per-tensor path agrees


def test_the_adaptation_mode_set_again_from_its_flags_is_set_adaptation_modes():
    model = nn.Sequential(nn.Conv2d(1, 2, 3), nn.BatchNorm2d(2), nn.Dropout(0.5), nn.Sequential(nn.BatchNorm1d(2)))
    expected = [m.training for m in set_adaptation_mode(model).modules()]
    assert expected == [True, True, False, False, True, False]  # training mode, normalisation and dropout eval
    model.eval()
    with adaptation_mode(model) as modes:
        assert [m.training for m in model.modules()] == expected
        with modes.own():
            assert not any(m.training for m in model.modules())  # the model's own (eval) modes
        assert [m.training for m in model.modules()] == expected  # set again from the recorded flags
    assert not any(m.training for m in model.modules())


@pytest.mark.parametrize("max_step", [None, 0.01])
def test_the_cost_benchmarks_small_op_switch_adapts_to_the_same_bits(max_step):
    """benchmarks/tta_cost.py times the small operations tensor by tensor beside the default: both must adapt to the
    same numbers, bit for bit, and the switch must leave the library as it was."""
    import mvstta.adaptation.modes as functional
    import mvstta.adaptation.steps as inner
    import mvstta.adaptation.update as update
    from mvstta import TTAConfig, TTAWrapper
    from mvstta.data.synthetic import textured_plane_scene
    from mvstta.models import TinyMVSNet

    from .._toys import benchmark_module

    switches = benchmark_module("_cost_switches")
    before = (update.plain, inner.plain, functional.Modes.adapt)
    torch.manual_seed(0)
    scene = textured_plane_scene(views=3)
    tta = TTAWrapper.from_config(TinyMVSNet().eval(), TTAConfig(steps=3, lr=1e-2, max_step=max_step))
    outs = []
    for on in (True, False):
        switches._small_op_levers(on)
        try:
            outs.append(tta(scene["imgs"], scene["proj_matrices"], scene["depth_values"]))
        finally:
            switches._small_op_levers(True)
    assert outs[0]["tta"]["steps"] == outs[1]["tta"]["steps"] >= 2 and outs[0]["tta"]["loss"] == outs[1]["tta"]["loss"]
    assert outs[0]["tta"]["rejected"] == outs[1]["tta"]["rejected"]
    assert torch.equal(outs[0]["depth"], outs[1]["depth"])
    assert (update.plain, inner.plain, functional.Modes.adapt) == before
