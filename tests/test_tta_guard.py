"""Guarded adaptation, step rules, per-tensor step sizes and building the wrapper from a checkpoint."""

import warnings

import pytest
import torch

from mvstta import PhotometricConsistencyLoss, TTAConfig, TTAWrapper
from mvstta.adaptation import adaptation_mode
from mvstta.models import TinyMVSNet, save_checkpoint

from ._toys import assert_same_snapshot, benchmark_module, config, snapshot, wrapper
from .test_tta import _run, _toy


def _photo(model, scene, loss_fn=None):
    loss_fn = loss_fn or PhotometricConsistencyLoss()
    with torch.no_grad(), adaptation_mode(model):
        d = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
        return float(loss_fn(d, scene["imgs"], scene["intrinsics"], scene["extrinsics"]))


def test_plain_steps_with_a_large_lr_raise_the_loss_and_guarded_ones_never_do():
    model, scene = _toy(init=0.97)
    before = _photo(model, scene)
    plain = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=0.3, guard=False), scene)["tta"]
    assert plain["loss"][-1] > before  # the failure the guard exists for
    with pytest.warns(UserWarning, match=r"kept [01] of the 3 steps asked over 1 call\(s\): the guard rejected"):
        out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=0.3), scene)
    info = out["tta"]
    assert info["loss"][0] == pytest.approx(before)
    assert info["loss"][-1] <= before + 1e-12 and info["rejected"] > 0
    assert all(b <= a for a, b in zip(info["loss"], info["loss"][1:]))
    assert len(info["step_scales"]) == info["steps"] and all(0 < s <= 1 for s in info["step_scales"])
    assert any(s < 1 for s in info["step_scales"]) or info["steps"] < 3


def test_guard_warns_once_per_wrapper_and_leaves_the_model_untouched():
    model, scene = _toy(init=0.97)
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=0.3)
    before = snapshot(model)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            _run(tta, scene)
    assert sum("the guard rejected" in str(w.message) for w in caught) == 1
    assert_same_snapshot(before, snapshot(model))


def test_guard_takes_the_same_steps_as_plain_when_the_loss_falls():
    torch.manual_seed(0)
    model, scene = _toy()
    plain = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1e-3, guard=False), scene)
    guarded = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1e-3), scene)
    assert guarded["tta"]["rejected"] == 0 and guarded["tta"]["step_scales"] == [1.0, 1.0, 1.0]
    torch.testing.assert_close(guarded["depth"], plain["depth"])
    assert guarded["tta"]["loss"] == pytest.approx(plain["tta"]["loss"])


def test_guard_costs_nothing_without_rejections_and_one_forward_per_rejection():
    model, scene = _toy()
    for guard in (False, True):
        model.calls.clear()
        _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1e-3, guard=guard), scene)
        # plain: one forward per step and the prediction; guarded: the last step's candidate is the prediction
        assert len(model.calls) == 3 + 1
    model, scene = _toy(init=0.97)
    model.calls.clear()
    with pytest.warns(UserWarning):
        info = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=0.3), scene)["tta"]
    assert info["rejected"] > 0
    # one forward at theta, one per candidate (accepted or rejected), and the prediction unless it was the
    # last step's accepted candidate
    assert len(model.calls) == 1 + info["steps"] + info["rejected"] + (info["steps"] < 3)


class _Scaled(PhotometricConsistencyLoss):
    def __init__(self, factor):
        super().__init__()
        self.factor = factor

    def compute(self, *args, **kwargs):
        return self.factor * super().compute(*args, **kwargs)


def test_relative_step_rule_does_not_depend_on_the_loss_scale():
    model, scene = _toy()
    kw = dict(steps=2, guard=False)
    rel = [_run(wrapper(model, _Scaled(f), lr=1e-3, step_rule="relative", **kw), scene)["depth"] for f in (1, 100)]
    torch.testing.assert_close(rel[0], rel[1])
    sgd = [_run(wrapper(model, _Scaled(f), lr=1e-5, **kw), scene)["depth"] for f in (1, 100)]
    assert (sgd[0] - sgd[1]).abs().max() > 1e-4


def test_relative_step_moves_each_tensor_by_lr_times_its_norm():
    model, scene = _toy()
    out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=1, lr=0.01, params=["scale"],
                          step_rule="relative", guard=False), scene)
    # one step on the scalar `scale`: |delta| = lr * |scale|, downhill (the toy starts below the truth, 0.9 < 1)
    with torch.no_grad():
        ratio = (out["depth"] / model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]).mean()
    assert float(ratio) == pytest.approx((0.9 + 0.01 * 0.9) / 0.9, rel=1e-3)


def test_max_step_shortens_a_step_to_that_share_of_its_tensors_norm_before_backtracking():
    from mvstta.adaptation import InnerLoop

    loop = InnerLoop(torch.nn.Identity(), PhotometricConsistencyLoss(), None, lr=10.0, max_step=0.1)
    params = {"a": torch.tensor([3.0, 4.0]), "b": torch.tensor([1.0, 0.0]), "zero": torch.zeros(2)}
    grads = [torch.tensor([1.0, 0.0]), torch.tensor([0.001, 0.0]), torch.tensor([1.0, 1.0])]
    new = loop.update(params, grads)
    torch.testing.assert_close(new["a"], torch.tensor([2.5, 4.0]))  # 10 * |g| = 10 > 0.1 * |a| = 0.5: length 0.5
    torch.testing.assert_close(new["b"], torch.tensor([0.99, 0.0]))  # 10 * 0.001 = 0.01 < 0.1: the plain step
    torch.testing.assert_close(new["zero"], torch.zeros(2))  # a zero tensor does not move
    half = loop.update(params, grads, scale=0.5)  # the guard's backtracking shortens the shortened step
    torch.testing.assert_close(half["a"], torch.tensor([2.75, 4.0]))


def test_max_step_bounds_the_relative_change_whatever_the_lr():
    model, scene = _toy()

    def scale_after(lr, max_step):  # one step on the scalar `scale` (0.9, below the truth): its new value
        out = _run(TTAWrapper.from_config(model, config(steps=1, lr=lr, params=["scale"], guard=False,
                                                           max_step=max_step)), scene)
        with torch.no_grad():
            base = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
        return 0.9 * float((out["depth"] / base).mean())

    capped = scale_after(1e3, 0.01)
    assert capped == pytest.approx(0.9 * 1.01, rel=1e-3)  # a large lr: 1 % of |scale| (uphill, to the truth)
    assert scale_after(1e6, 0.01) == pytest.approx(capped, rel=1e-12)  # whatever the lr
    small = scale_after(1e-4, None)
    assert 0.9 < small < 0.9 * 1.01 and scale_after(1e-4, 0.01) == pytest.approx(small, rel=1e-9)  # not binding


def test_per_tensor_step_sizes_replace_lr_for_the_tensors_they_name():
    model, scene = _toy()
    a = _run(wrapper(model, PhotometricConsistencyLoss(), steps=1, lr=1e-3, params=["scale"], guard=False), scene)
    b = _run(wrapper(model, PhotometricConsistencyLoss(), steps=1, lr=5.0, params=["scale"], guard=False,
                        step_sizes={"scale": 1e-3}), scene)
    torch.testing.assert_close(a["depth"], b["depth"])


@pytest.mark.parametrize("kwargs, match", [
    ({"backtracks": 0}, "backtracks must be an int >= 1, got 0"),
    ({"guard": {"backtracks": 2, "retries": 1}}, r"guard: unknown field\(s\) \['retries'\]; known: \['backtracks', "),
    ({"backtrack_factor": 1.0}, "backtrack_factor"),
    ({"backtrack_factor": -0.5}, "backtrack_factor"),
    ({"step_rule": "adam"}, "step_rule"),
    ({"step_sizes": {"scale": 0.0}}, "step_sizes must be finite and > 0"),
    ({"step_sizes": {"scale": float("nan")}}, "step_sizes must be finite and > 0"),
    ({"guard": "yes"}, r"guard must be a Guard \(or a dict of its fields\), True \(Guard\(\)\) or None / False"),
    ({"sufficient_decrease": -0.1}, "sufficient_decrease must be a float in \\[0, 1\\)"),
    ({"sufficient_decrease": 1.0}, "sufficient_decrease must be a float in \\[0, 1\\)"),
    ({"sufficient_decrease": float("nan")}, "sufficient_decrease"),
    ({"sufficient_decrease": True}, "sufficient_decrease"),
    ({"max_step": 0.0}, "max_step must be None or a finite float > 0"),
    ({"max_step": -0.01}, "max_step must be None or a finite float > 0"),
    ({"max_step": float("inf")}, "max_step must be None or a finite float > 0"),
])
def test_bad_guard_and_step_settings_raise_when_built(kwargs, match):
    with pytest.raises(ValueError, match=match):
        config(**kwargs)


class _MeanDepthLoss(torch.nn.Module):
    """A stand-in loss exactly quadratic in the toy's ``scale``: ``(mean depth - target)^2``."""

    def __init__(self, target):
        super().__init__()
        self.target = target

    def forward(self, depth, imgs, intrinsics, extrinsics):
        return (depth.mean() - self.target) ** 2


@pytest.mark.parametrize("c, scale, ratio", [(0.0, 1.0, -0.6), (0.5, 0.5, 0.2), (0.3, 0.5, 0.2), (0.1, 1.0, -0.6)])
def test_sufficient_decrease_backtracks_a_step_that_overshoots_the_minimum(c, scale, ratio):
    # L(s) = (m (s + corr) - t)^2 has curvature h = 2 m^2 in s; an SGD step of lr = 1.6 / h moves the residual
    # r = m (s + corr) - t to (1 - 1.6) r = -0.6 r: the loss falls (0.36 L), so the plain guard keeps it, but it
    # falls by less than c lr g^2 = 3.2 c L for c > 0.2; at half the step the residual is 0.2 r, the loss 0.04 L
    # <= L - 1.6 c L for c <= 0.6. Armijo with c = 0.5 keeps steps up to the minimum along the step.
    model, scene = _toy()
    with torch.no_grad():
        d0 = float(model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"].mean())
    m, t = float(model.prior.mean()), float(scene["depth"]["stage3"].mean())
    tta = TTAWrapper.from_config(model, config(steps=1, lr=1.6 / (2 * m * m), params=["scale"],
                                                  max_coverage_drop=None, sufficient_decrease=c), _MeanDepthLoss(t))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the loss fell: backtracking for too little decrease is not warned about
        out = _run(tta, scene)
    assert out["tta"]["step_scales"] == [scale] and out["tta"]["rejected"] == (scale < 1)
    assert float(out["depth"].mean()) == pytest.approx(t + ratio * (d0 - t), rel=1e-9)
    assert out["tta"]["loss"] == pytest.approx([(d0 - t) ** 2, (ratio * (d0 - t)) ** 2], rel=1e-9)


def test_step_sizes_naming_unknown_parameters_raise_when_the_wrapper_is_built():
    model, _ = _toy()
    with pytest.raises(ValueError, match=r"step_sizes names \['nope'\]"):
        wrapper(model, PhotometricConsistencyLoss(), step_sizes={"nope": 1e-3})
    with pytest.raises(ValueError, match=r"step_sizes names \['conv.weight'\]"):  # exists, but does not adapt
        wrapper(model, PhotometricConsistencyLoss(), params=["scale"], step_sizes={"conv.weight": 1e-3})


def test_from_config_and_from_checkpoint_use_the_stored_settings(tmp_path):
    model, scene = _toy()
    direct = TTAWrapper.from_config(model, config(steps=3, lr=1e-3, params=["scale"], top_k=2))
    assert direct.photo_loss.top_k == 2 and direct.plan.param_names == ("scale",)
    assert _run(direct, scene)["tta"]["steps"] == 3
    save_checkpoint(tmp_path / "t.pt", TinyMVSNet(), "tiny", {}, tta=config(steps=1, lr=1e-3, guard=False))
    tta = TTAWrapper.from_checkpoint(tmp_path / "t.pt", steps=2)
    assert tta.config.steps == 2 and tta.config.lr == 1e-3 and tta.config.guard is None and not tta.model.training
    save_checkpoint(tmp_path / "bare.pt", TinyMVSNet(), "tiny", {})
    assert TTAWrapper.from_checkpoint(tmp_path / "bare.pt").config == TTAConfig()  # no settings: the defaults


def test_sufficient_decrease_is_off_by_default_and_settings_saved_without_it_read_back_off():
    from mvstta.models import tta_config

    assert TTAConfig().guard.sufficient_decrease == 0.0 and config().guard.sufficient_decrease == 0.5
    new = config(steps=2, lr=0.03).to_dict()
    assert tta_config({"tta": new}).guard.sufficient_decrease == 0.5
    # as mvstta wrote it before the field, and before the guard's fields were nested in one setting
    old = {**{k: v for k, v in new.items() if k != "guard"}, "guard": True,
           **{k: v for k, v in new["guard"].items() if k != "sufficient_decrease"}}
    assert tta_config({"tta": old}) == config(steps=2, lr=0.03, sufficient_decrease=0.0)
    # the shipped meta checkpoint was validated with the plain guard and reads back with it
    assert TTAWrapper.from_checkpoint("casmvsnet-cpu-meta").config.guard.sufficient_decrease == 0.0


def test_photo_stages_score_every_stage_so_every_stage_adapts():
    from mvstta import CascadeAdapter
    from mvstta.data.synthetic import textured_plane_scene

    torch.manual_seed(0)
    model, scene = TinyMVSNet().eval(), textured_plane_scene(views=3, height=32, width=40)
    changed = {}
    for stages in (None, ["stage1", "stage2", "stage3"]):
        tta = TTAWrapper.from_config(model, config(steps=1, lr=1e-2, guard=False, episodic=False,
                                                      photo_stages=stages))
        assert (stages is None) == (tta.adapter is None)
        if stages:
            assert isinstance(tta.adapter, CascadeAdapter) and tta.adapter.stages == stages
        _run(tta, scene)
        theta = dict(model.named_parameters())
        changed[bool(stages)] = {k for k, v in tta.adapted_parameters().items() if not torch.equal(v, theta[k])}
    assert changed[False] < changed[True]  # the earlier stages' regularisers adapt only with their own loss
    with pytest.raises(ValueError, match="photo_stages"):
        config(photo_stages="stage3")
    given = CascadeAdapter()
    staged = TTAWrapper.from_config(model, config(photo_stages=["stage3"]), adapter=given)
    assert staged.adapter.stages == ["stage3"] and given.stages is None  # a copy of the given adapter, staged
    from mvstta import ProjectionAdapter

    with pytest.raises(ValueError, match=r"photo_stages=\['stage3'\]: the adapter \(ProjectionAdapter\) has no stages"):
        TTAWrapper.from_config(model, config(photo_stages=["stage3"]), adapter=ProjectionAdapter())
    with pytest.raises(ValueError, match=r"scores \['stage1'\]"):
        TTAWrapper.from_config(model, config(photo_stages=["stage3"]), adapter=CascadeAdapter(stages=["stage1"]))


class _PullsDepthIn(PhotometricConsistencyLoss):
    """A loss that falls as depth shrinks: it rewards pushing the scene out of the source views."""

    def compute(self, depth, *args, return_maps=False, **kwargs):
        out = super().compute(depth, *args, return_maps=return_maps, **kwargs)
        return (0 * out[0] + depth.mean(), out[1]) if return_maps else 0 * out + depth.mean()


def _coverage(depth, scene):
    _, maps = PhotometricConsistencyLoss()(depth, scene["imgs"], scene["intrinsics"], scene["extrinsics"],
                                           return_maps=True)
    return float(maps.visibility.amax(1).mean())


def test_coverage_guard_rejects_steps_that_push_depth_out_of_the_source_views():
    model, scene = _toy()
    with torch.no_grad():
        start = _coverage(model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"], scene)
    kw = dict(steps=3, lr=0.1, params=["scale"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loss_only = _run(TTAWrapper.from_config(model, config(**kw, max_coverage_drop=None), _PullsDepthIn()), scene)
        guarded = _run(TTAWrapper.from_config(model, config(**kw), _PullsDepthIn()), scene)
    assert loss_only["tta"]["rejected"] == 0 and _coverage(loss_only["depth"], scene) < start - 0.1
    assert guarded["tta"]["rejected"] > 0 and _coverage(guarded["depth"], scene) >= start - 3 * 0.01 - 1e-9


def test_coverage_read_from_the_loss_equals_the_separate_visibility_warp():
    """The guard's covered share comes from the loss's own visibility mask; it must equal covered_share (which
    warps again), and the loss must be the one computed without it, for depths that leave part of the scene out
    of the source views and in a batch of two."""
    from mvstta.adaptation import photometric_objective
    from mvstta.adapters import CascadeAdapter
    from mvstta.adapters.base import PhotoTarget
    from mvstta.geometry.warp import covered_share

    _, scene = _toy()
    imgs, K, E = scene["imgs"], scene["intrinsics"], scene["extrinsics"]
    imgs, K, E = torch.cat([imgs, imgs]), torch.cat([K, K]), torch.cat([E, E])
    depth = scene["depth"]["stage3"]
    depth = torch.cat([depth, depth * 0.4])  # the second sample pulled in: part of it leaves the sources
    loss_fn = PhotometricConsistencyLoss()

    class _One(CascadeAdapter):
        def photo_targets(self, outputs, proj_matrices):
            return [PhotoTarget(outputs["depth"], K, E)]

    coverage = []
    with_cov = photometric_objective(loss_fn, _One(), {"depth": depth}, imgs, None, coverage)
    without = photometric_objective(loss_fn, _One(), {"depth": depth}, imgs, None)
    expected = covered_share(depth, K, E)
    assert 0.3 < expected < 0.99  # neither everything nor nothing seen: the case that tells them apart
    assert coverage == [expected]
    assert float(with_cov) == float(without)
    for other_loss in (lambda d, v, k, e: d.mean(), _PullsDepthIn()):  # another loss, or another compute: the
        other = []  # separate warp
        photometric_objective(other_loss, _One(), {"depth": depth}, imgs, None, other)
        assert other == [expected]


def test_the_cost_benchmarks_separate_coverage_warp_gives_the_same_adaptation(monkeypatch):
    """benchmarks/tta_cost.py times the guard with the covered share from a warp of its own beside the default;
    both must adapt identically (the lever changes the cost, not the result), and the switch must take effect."""
    import mvstta.adaptation.objective as objective

    switches = benchmark_module("_cost_switches")
    calls = []
    real = objective.covered_share
    monkeypatch.setattr(objective, "covered_share", lambda *a: calls.append(1) or real(*a))
    model, scene = _toy(init=0.97)
    outs = []
    try:
        for separate in (False, True):
            switches._coverage_warp(separate)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                outs.append(_run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=0.3), scene))
            outs[-1]["calls"] = len(calls)
    finally:
        switches._coverage_warp(False)
    assert outs[0]["calls"] == 0 < outs[1]["calls"]
    assert outs[0]["tta"]["rejected"] == outs[1]["tta"]["rejected"] > 0
    assert outs[0]["tta"]["loss"] == outs[1]["tta"]["loss"]
    assert torch.equal(outs[0]["depth"], outs[1]["depth"])


def test_a_step_rejected_with_all_its_backtracks_ends_the_adaptation():
    """The next step would start from the same point with the same gradient: it is not tried."""
    model, scene = _toy(init=0.97)
    before = _photo(model, scene)
    with pytest.warns(UserWarning, match=r"kept 0 of the 5 steps asked over 1 call\(s\)"):
        info = _run(wrapper(model, PhotometricConsistencyLoss(), steps=5, lr=1e4, backtracks=2), scene)["tta"]
    # one step's candidate and its 2 retries, each rejected; not 5 x 3
    assert info["rejected"] == 3 and info["steps"] == 0 and info["skipped"] == 5
    assert info["loss"] == pytest.approx([before])  # no step taken: the loss of the prediction, the plain model


def test_backtracking_follows_the_configured_factor_and_count():
    """Each try of a step is the last one's size times backtrack_factor, backtracks times at most."""
    import math

    from mvstta import Guard

    assert list(TTAConfig(guard=Guard(backtracks=2, backtrack_factor=0.3)).guard.scales()) == pytest.approx(
        [1, 0.3, 0.09])
    assert TTAConfig(guard=False).guard is None
    model, scene = _toy(init=0.97)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        info = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=0.01, backtrack_factor=0.3), scene)["tta"]
    powers = [round(math.log(s, 0.3), 9) for s in info["step_scales"]]
    assert info["steps"] == 3 and any(p > 0 for p in powers)  # some steps were backtracked
    assert all(p == int(p) and 0 <= p <= 6 for p in powers)  # each a power of 0.3 (not of 0.5), at most 6 tries


def test_the_rejection_warning_counts_the_steps_kept_over_the_calls_and_needs_most_of_them_lost():
    """Calls that keep most of their steps (a step rejected now and then is the guard at work) do not warn; once
    fewer than half the steps asked so far were kept, one warning says how many of how many, over how many calls."""
    model, scene = _toy(init=0.97)
    gentle = wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        infos = [_run(gentle, scene)["tta"] for _ in range(2)]
    assert all(i["steps"] == 3 for i in infos) and sum(i["rejected"] for i in infos) > 0  # rejected, kept smaller
    harsh = wrapper(model, PhotometricConsistencyLoss(), steps=5, lr=1e4, backtracks=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            assert _run(harsh, scene)["tta"]["steps"] == 0
    said = [str(w.message) for w in caught if "the guard" in str(w.message)]
    assert len(said) == 1 and said[0].startswith("test-time adaptation kept 0 of the 5 steps asked over 1 call(s)")
    assert "lower max_step" in said[0]
