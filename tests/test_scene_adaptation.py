"""Per-scene adaptation (``TTAConfig.scene_samples``): a scene's first samples adapt, the rest reuse their
parameters at the cost of plain inference."""

import copy

import pytest
import torch

from mvstta import PhotometricConsistencyLoss, TTAConfig, TTAWrapper

from ._toys import assert_same_snapshot, snapshot
from .test_tta import _run as _run_episodic
from .test_tta import _toy


def _run(tta, scene, name="a"):
    if tta.config.scene_samples is None:
        return _run_episodic(tta, scene)
    return tta(scene["imgs"], scene["proj_matrices"], scene["depth_values"], scene=name)


class _CountingLoss(PhotometricConsistencyLoss):
    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, *args, **kwargs):
        self.calls += 1
        return super().forward(*args, **kwargs)


# the toy has no cost regulariser: the generic default, whose warning tests/adaptation/test_plan.py asserts
@pytest.mark.filterwarnings("ignore:mvstta. adapting all 5 parameter tensors of ScaledDepthToy:UserWarning")
def test_first_calls_adapt_as_continual_then_the_rest_predict_with_their_parameters():
    model, scene = _toy()
    before = snapshot(model)
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3, episodic=False, scene_samples=2)
    continual = TTAWrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3, episodic=False)
    for _ in range(2):  # the adapting calls are the continual mode's
        a, b = _run(tta, scene), _run(continual, scene)
        assert a["tta"]["adapted"] and a["tta"]["steps"] == 2
        assert a["tta"]["loss"] == pytest.approx(b["tta"]["loss"], rel=1e-12)
    carried = _run(tta, scene)
    assert not carried["tta"]["adapted"] and carried["tta"]["steps"] == 0 and carried["tta"]["loss"] == []
    # independently: a copy of the model holding the adapted parameters, in its own (eval) mode
    adapted = copy.deepcopy(model)
    with torch.no_grad():
        for name, value in continual.adapted_parameters().items():
            adapted.get_parameter(name).copy_(value)
    expected = adapted(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    torch.testing.assert_close(carried["depth"], expected, rtol=1e-12, atol=0)
    plain = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    assert not torch.allclose(carried["depth"], plain)  # the carried parameters are not theta
    assert _run(tta, scene)["tta"]["loss"] == []  # and stay so until reset
    again = _run(tta, scene, name="b")  # a new scene starts from theta and adapts again
    first = _run(TTAWrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3), scene)
    assert again["tta"]["adapted"] and again["tta"]["loss"] == pytest.approx(first["tta"]["loss"], rel=1e-12)
    assert_same_snapshot(before, snapshot(model))


# the toy has no cost regulariser: the generic default, whose warning tests/adaptation/test_plan.py asserts
@pytest.mark.filterwarnings("ignore:mvstta. adapting all 5 parameter tensors of ScaledDepthToy:UserWarning")
def test_a_carried_call_costs_one_forward_and_no_loss():
    model, scene = _toy()
    loss_fn = _CountingLoss()
    tta = TTAWrapper(model, loss_fn, steps=2, lr=1e-3, episodic=False, scene_samples=1)
    _run(tta, scene)
    model.calls.clear()
    loss_fn.calls = 0
    _run(tta, scene)
    assert len(model.calls) == 1 and loss_fn.calls == 0


def test_scene_samples_needs_the_adaptation_to_carry_over():
    with pytest.raises(ValueError, match="scene_samples=3 .* needs episodic=False"):
        TTAConfig(scene_samples=3)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="scene_samples must be None or an int >= 1"):
            TTAConfig(scene_samples=bad, episodic=False)
    cfg = TTAConfig(scene_samples=3, episodic=False)
    assert TTAConfig.from_dict(cfg.to_dict()) == cfg
    model, scene = _toy()
    with pytest.raises(ValueError, match="needs episodic=False"):
        TTAWrapper(model, PhotometricConsistencyLoss(), scene_samples=2)
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), episodic=False, scene_samples=2)
    with pytest.raises(ValueError, match=r"scene_samples=2 adapts on each scene's first samples: .*scene=<"):
        tta(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
