"""The guard's decisions and the report on hand-made cases that pin each rule: the boundaries of the loss and
coverage tests, a candidate whose gradient is not finite, and the step sizes reported after a fallback."""

import math
import warnings

import torch

from mvstta import Guard, PhotometricConsistencyLoss
from mvstta.adaptation.guard import judge

from .._toys import ScaledDepthToy, wrapper
from ..test_tta import _run, _toy


def test_a_candidate_at_the_same_loss_within_float_noise_is_kept_and_a_rise_beyond_it_rejected():
    """The guard promises never to raise the loss: an equal loss is not a rise (a step that moved parameters but
    not the loss at float resolution is kept; the honest report counts it as a step because it moved them), nor
    is a rise of a few float32 units in the last place, which another order of a reduction gives; a rise beyond
    NOISE of the loss is."""
    from mvstta.adaptation.guard import NOISE

    assert judge(Guard(), 1.0, 1.0, coverage=(None, None), needed=0.0) == (True, False)
    ulp = math.ulp(1.0) * 2 ** 29  # one float32 unit in the last place at 1.0
    assert judge(Guard(), 1.0, 1.0 + 8 * ulp, coverage=(None, None), needed=0.0) == (True, False)
    assert judge(Guard(), 2.5, 2.5 * (1 + 0.9 * NOISE), coverage=(None, None), needed=0.0) == (True, False)
    assert judge(Guard(), 2.5, 2.5 * (1 + 1.1 * NOISE), coverage=(None, None), needed=0.0) == (False, True)
    # sufficient decrease: a fall short of what is needed by more than the noise is rejected, but not harmful
    assert judge(Guard(), 1.0, 0.99, coverage=(None, None), needed=0.02) == (False, False)


def test_the_coverage_rule_is_an_absolute_drop_of_the_covered_share():
    """max_coverage_drop 0.01: 0.5 -> 0.492 (a drop of 0.008, 1.6 % of it) is kept; 0.5 -> 0.489 is rejected."""
    guard = Guard(max_coverage_drop=0.01)
    assert judge(guard, 1.0, 0.9, coverage=(0.5, 0.492), needed=0.0) == (True, False)
    assert judge(guard, 1.0, 0.9, coverage=(0.5, 0.489), needed=0.0) == (False, True)


class _NanGradient(torch.autograd.Function):
    """The identity, whose gradient is NaN unless ``x`` equals ``at``."""

    @staticmethod
    def forward(ctx, x, at):
        ctx.nan = bool(x.detach() != at)
        return x.clone()

    @staticmethod
    def backward(ctx, g):
        return (g * math.nan if ctx.nan else g), None


class _NanAwayFromStart(ScaledDepthToy):
    """A finite loss everywhere, a finite gradient only at the initial scale."""

    def forward(self, imgs, proj_matrices, depth_values):
        out = super().forward(imgs, proj_matrices, depth_values)
        start = torch.tensor(0.9, dtype=out["depth"].dtype)
        depth = out["depth"] / self.scale * _NanGradient.apply(self.scale, start)
        return {self.stage: {"depth": depth}, "depth": depth}


def test_the_guard_does_not_keep_a_candidate_whose_gradient_is_not_finite():
    """The first step's candidate has a finite loss but a NaN gradient (the next step could not start from it): it
    is rejected with every backtrack, so no step is taken; without the guard the step is taken and the run
    stops there."""
    _, scene = _toy()
    model = _NanAwayFromStart(scene["depth"]["stage3"]).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tta = wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3, params=["scale"], max_step=None,
                      guard=True)
        guarded = _run(tta, scene)
        plain = _run(wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3, params=["scale"],
                             max_step=None, guard=False), scene)
    tries = tta.config.guard.backtracks + 1
    assert guarded["tta"]["steps"] == 0 and guarded["tta"]["rejected"] == tries and guarded["tta"]["nonfinite"]
    assert plain["tta"]["steps"] == 1 and plain["tta"]["nonfinite"]


class _NanPrediction(ScaledDepthToy):
    """Finite while adapting (training mode); in eval mode, NaN depth anywhere but at the initial scale."""

    def forward(self, imgs, proj_matrices, depth_values):
        out = super().forward(imgs, proj_matrices, depth_values)
        if not self.training and float(self.scale) != 0.9:
            out = {k: ({"depth": v["depth"] * math.nan} if isinstance(v, dict) else v * math.nan)
                   for k, v in out.items()}
        return out


def test_the_step_sizes_reported_after_a_fallback_are_those_of_the_steps_kept():
    """Three plain steps whose every adapted prediction is NaN: the prediction falls back to theta, so no step
    counts and no step size is reported."""
    _, scene = _toy()
    model = _NanPrediction(scene["depth"]["stage3"]).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1e-3, params=["scale"], max_step=None,
                           guard=False), scene)
    info = out["tta"]
    assert info["nonfinite"] and info["steps"] == 0 and info["step_scales"] == []
    assert torch.isfinite(out["depth"]).all()
