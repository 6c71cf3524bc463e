import contextlib
import copy
import math
import re
import warnings

import pytest
import torch

from mvstta import ExpectationDepth, PhotometricConsistencyLoss, TTAWrapper
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import TinyMVSNet

from ._toys import ScaledDepthToy, assert_same_snapshot, snapshot, wrapper


def _toy(dtype=torch.float64, device="cpu", views=4, init=0.9):
    scene = textured_plane_scene(views=views, dtype=dtype, device=device, seed=3)
    model = ScaledDepthToy(scene["depth"]["stage3"], init_scale=init).to(device).eval()
    with torch.no_grad():  # give batch norm non-trivial running statistics
        model.bn.running_mean.fill_(0.1)
        model.bn.running_var.fill_(2.0)
    return model, scene


@contextlib.contextmanager
def _by_hand_adaptation_mode(toy):
    """The documented adaptation mode written out for the toy (independent of the library's helper): training
    mode, with its batch norm and dropout in eval mode; eval mode afterwards."""
    toy.train()
    toy.bn.eval()
    toy.drop.eval()
    try:
        yield
    finally:
        toy.eval()


def _run(tta, scene):
    return tta(scene["imgs"], scene["proj_matrices"], scene["depth_values"])


def test_adaptation_moves_depth_to_truth_and_lowers_loss(device, dtype):
    model, scene = _toy(dtype, device)
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=5, lr=1e-3)
    out = _run(tta, scene)
    info = out["tta"]
    assert out["depth"].dtype == dtype and out["depth"].device.type == device.type
    assert info["steps"] == 5 and len(info["loss"]) == 6 and not info["nonfinite"]
    assert all(b < a for a, b in zip(info["loss"], info["loss"][1:])), info["loss"]
    gt = scene["depth"]["stage3"]
    before = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    assert (out["depth"] - gt).abs().mean() < 0.5 * (before - gt).abs().mean()
    assert info["seconds"] > 0


def test_matches_an_independent_manual_update():
    model, scene = _toy()
    loss_fn = PhotometricConsistencyLoss()
    lr, steps = 1e-3, 2
    out = _run(wrapper(model, loss_fn, steps=steps, lr=lr, guard=False), scene)  # the paper's plain steps
    manual = copy.deepcopy(model)
    for _ in range(steps):
        with _by_hand_adaptation_mode(manual):
            d = manual(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
            loss = loss_fn(d, scene["imgs"], scene["intrinsics"], scene["extrinsics"])
        manual.zero_grad()
        loss.backward()
        with torch.no_grad():
            for p in manual.parameters():
                p -= lr * p.grad
    expected = manual(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    torch.testing.assert_close(out["depth"], expected)


def test_model_untouched_including_flags_grads_and_bn_stats():
    model, scene = _toy()
    model.conv.weight.grad = torch.full_like(model.conv.weight, 0.5)  # a stale .grad the user has
    model.bn.bias.requires_grad_(False)
    model.drop.train()  # mixed training flags
    before = snapshot(model)
    out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1e-3), scene)
    assert out["tta"]["steps"] == 3
    assert_same_snapshot(before, snapshot(model))
    # Non-vacuous: a training-mode forward of this model does change its BN statistics.
    probe = copy.deepcopy(model).train()
    probe(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
    assert not torch.equal(probe.bn.running_mean, model.bn.running_mean)


class _RaisesOnSecondCall(PhotometricConsistencyLoss):
    def __init__(self):
        super().__init__()
        self.n = 0

    def forward(self, *args, **kwargs):
        self.n += 1
        if self.n == 2:
            raise RuntimeError("boom")
        return super().forward(*args, **kwargs)


def test_model_untouched_when_loss_raises_mid_adaptation():
    model, scene = _toy()
    model.train()
    before = snapshot(model)
    with pytest.raises(RuntimeError, match="boom"):
        _run(wrapper(model, _RaisesOnSecondCall(), steps=3, lr=1e-3), scene)
    assert_same_snapshot(before, snapshot(model))


def test_steps_zero_returns_exactly_the_model_output():
    torch.manual_seed(0)
    scene = textured_plane_scene(views=3)
    model = TinyMVSNet().eval()
    expected = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
    out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=0), scene)
    for key in ("depth", "photometric_confidence", "prob_volume"):
        assert torch.equal(out[key], expected[key])
    for stage in ("stage1", "stage2", "stage3"):
        assert torch.equal(out[stage]["depth"], expected[stage]["depth"])
    assert out["tta"]["steps"] == 0 and len(out["tta"]["loss"]) == 1
    assert not out["depth"].requires_grad and out["depth"].grad_fn is None  # no graph: like every other output
    assert expected["depth"].requires_grad  # the bare model's call builds one


def test_first_loss_is_the_loss_of_the_unadapted_prediction():
    model, scene = _toy()
    loss_fn = PhotometricConsistencyLoss()
    out = _run(wrapper(model, loss_fn, steps=1, lr=1e-3), scene)
    d = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    ref = float(loss_fn(d, scene["imgs"], scene["intrinsics"], scene["extrinsics"]).detach())
    assert out["tta"]["loss"][0] == pytest.approx(ref, rel=1e-10)


def test_eval_mode_inplace_model_adapts_and_is_restored():
    torch.manual_seed(0)
    scene = textured_plane_scene(views=4, layout="projection", seed=1)
    model = TinyMVSNet(layout="projection").eval()
    with pytest.raises(RuntimeError, match="inplace"):  # the hazard is real for this model
        model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"].sum().backward()
    model.zero_grad(set_to_none=True)
    before = snapshot(model)
    out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=10.0), scene)
    assert out["tta"]["steps"] == 3 and out["tta"]["loss"][-1] < out["tta"]["loss"][0]
    assert_same_snapshot(before, snapshot(model))


def test_params_selects_what_adapts():
    model, scene = _toy()
    loss_fn = PhotometricConsistencyLoss()
    only_conv = _run(wrapper(model, loss_fn, steps=2, lr=1e-3, params=r"^conv\."), scene)
    scale_only = _run(wrapper(model, loss_fn, steps=2, lr=1e-3, params=["scale"]), scene)
    everything = _run(wrapper(model, loss_fn, steps=2, lr=1e-3), scene)
    manual = copy.deepcopy(model)  # reference: only `scale` moves
    for _ in range(2):
        with _by_hand_adaptation_mode(manual):
            d = manual(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
            loss = loss_fn(d, scene["imgs"], scene["intrinsics"], scene["extrinsics"])
        (g,) = torch.autograd.grad(loss, [manual.scale])
        with torch.no_grad():
            manual.scale -= 1e-3 * g
    torch.testing.assert_close(scale_only["depth"], manual(scene["imgs"], scene["proj_matrices"],
                                                           scene["depth_values"])["depth"])
    assert not torch.allclose(only_conv["depth"], scale_only["depth"])
    assert not torch.allclose(everything["depth"], scale_only["depth"])
    bn = wrapper(model, loss_fn, params=["bn"])
    bn(scene["imgs"], scene["proj_matrices"], scene["depth_values"])  # the plan: at the first call
    assert bn.plan.param_names == ("bn.weight", "bn.bias")
    with pytest.raises(ValueError, match="matches no parameter"):
        wrapper(model, loss_fn, params="nothing_like_this")
    with pytest.raises(ValueError, match="names no parameter"):
        wrapper(model, loss_fn, params=["conv.weightx"])
    with pytest.raises(ValueError, match="not a valid regular expression"):
        wrapper(model, loss_fn, params="(")


class _ViewSpyLoss(PhotometricConsistencyLoss):
    def __init__(self):
        super().__init__()
        self.views = []

    def compute(self, depth, imgs, *args, **kwargs):
        self.views.append(imgs.shape[1])
        return super().compute(depth, imgs, *args, **kwargs)


def test_model_views_model_sees_n_loss_sees_all():
    model, scene = _toy(views=5)
    loss_fn = _ViewSpyLoss()
    _run(wrapper(model, loss_fn, steps=2, lr=1e-3, model_views=3), scene)
    assert {c[1] for c in model.calls} == {3}
    assert set(loss_fn.views) == {5}
    with pytest.raises(ValueError, match="model_views=6"):
        _run(wrapper(model, loss_fn, steps=1, model_views=6), scene)


@pytest.mark.parametrize("ctx", [torch.no_grad, torch.inference_mode])
def test_adapts_inside_no_grad_and_inference_mode(ctx):
    model, scene = _toy()
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3)
    expected = _run(tta, scene)
    with ctx():
        out = _run(tta, scene)
    assert out["tta"]["steps"] == 2
    torch.testing.assert_close(out["depth"], expected["depth"])


def test_continual_mode_carries_adaptation_and_resets():
    model, scene = _toy()
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3, episodic=False)
    first = _run(tta, scene)["tta"]["loss"]
    second = _run(tta, scene)["tta"]["loss"]
    assert second[0] == pytest.approx(first[-1], rel=1e-9)  # starts where the first sample ended
    assert second[-1] < first[-1]
    assert tta.adapted_parameters() is not None
    tta.reset()
    assert _run(tta, scene)["tta"]["loss"][0] == pytest.approx(first[0], rel=1e-9)
    episodic = wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3)
    assert _run(episodic, scene)["tta"]["loss"] == pytest.approx(_run(episodic, scene)["tta"]["loss"])


class _NaNOnCall(PhotometricConsistencyLoss):
    def __init__(self, bad_call):
        super().__init__()
        self.bad_call, self.n = bad_call, 0

    def compute(self, *args, **kwargs):
        self.n += 1
        value = super().compute(*args, **kwargs)
        return value * math.nan if self.n == self.bad_call else value


def test_nonfinite_loss_skips_and_keeps_last_finite_parameters():
    model, scene = _toy()
    with pytest.warns(UserWarning, match="non-finite photometric loss or gradient"):
        out = _run(wrapper(model, _NaNOnCall(bad_call=2), steps=3, lr=1e-3, guard=False), scene)
    one_step = _run(wrapper(model, PhotometricConsistencyLoss(), steps=1, lr=1e-3, guard=False), scene)
    assert out["tta"]["nonfinite"] and out["tta"]["steps"] == 1 and out["tta"]["skipped"] == 2
    assert math.isnan(out["tta"]["loss"][1])
    torch.testing.assert_close(out["depth"], one_step["depth"])
    with pytest.warns(UserWarning, match="non-finite photometric loss or gradient"):
        first = _run(wrapper(model, _NaNOnCall(bad_call=1), steps=3, lr=1e-3, guard=False), scene)
    assert first["tta"]["steps"] == 0 and torch.isfinite(first["depth"]).all()
    torch.testing.assert_close(first["depth"], model(scene["imgs"], scene["proj_matrices"],
                                                     scene["depth_values"])["depth"])


class _InfGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, g):
        return g * math.inf


class _InfGradLoss(PhotometricConsistencyLoss):
    def compute(self, depth, *args, **kwargs):
        return super().compute(_InfGrad.apply(depth), *args, **kwargs)


def test_nonfinite_gradient_skips_step():
    model, scene = _toy()
    with pytest.warns(UserWarning, match="non-finite photometric loss or gradient"):
        out = _run(wrapper(model, _InfGradLoss(), steps=2, lr=1e-3), scene)
    assert out["tta"]["nonfinite"] and out["tta"]["steps"] == 0
    with torch.no_grad():  # no step taken: exactly the plain model's output
        plain = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    assert torch.equal(out["depth"], plain)


def test_huge_step_that_makes_depth_nan_falls_back():
    model, scene = _toy()

    class _Explode(PhotometricConsistencyLoss):
        def compute(self, depth, *a, **k):
            return super().compute(depth, *a, **k) + 1e300 * depth.mean() ** 2  # overflowing gradient

    with pytest.warns(UserWarning, match="non-finite photometric loss or gradient"):
        out = _run(wrapper(model, _Explode(), steps=2, lr=1.0), scene)
    assert out["tta"]["nonfinite"] and torch.isfinite(out["depth"]).all()
    assert out["tta"]["steps"] == 0  # every step fell back: the plain model's output, not merely a finite one
    with torch.no_grad():
        plain = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    assert torch.equal(out["depth"], plain)


def test_argmax_model_warns_without_expectation_adapter():
    torch.manual_seed(0)
    scene = textured_plane_scene(views=3)
    model = TinyMVSNet(head="argmax").eval()
    with pytest.warns(UserWarning, match="ExpectationDepth"):
        out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1.0), scene)
    assert out["tta"]["no_gradient"] and out["tta"]["steps"] == 0
    out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1.0, adapter=ExpectationDepth(),
                          guard=False), scene)
    assert out["tta"]["steps"] == 2 and not out["tta"]["no_gradient"]
    assert out["tta"]["loss"][-1] != out["tta"]["loss"][0]


def test_bad_input_raises_before_any_work():
    model, scene = _toy()
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=2)
    bad_proj = {k: v[:, :2] for k, v in scene["proj_matrices"].items()}
    with pytest.raises(ValueError, match=re.escape("imgs (1, 4, 3, 32, 40) has 4 views but")):
        tta(scene["imgs"], bad_proj, scene["depth_values"])
    with pytest.raises(ValueError, match="depth_values"):
        tta(scene["imgs"], scene["proj_matrices"], scene["depth_values"].flip(1))
    assert model.calls == []
    with pytest.raises(ValueError, match="steps"):
        wrapper(model, PhotometricConsistencyLoss(), steps=-1)
    with pytest.raises(ValueError, match="lr"):
        wrapper(model, PhotometricConsistencyLoss(), lr=float("nan"))
    with pytest.raises(ValueError, match="model_views"):
        wrapper(model, PhotometricConsistencyLoss(), model_views=1)


class _NaNInEvalAboveScale(ScaledDepthToy):
    """Eval-mode path that breaks (NaN) once ``scale`` passes a threshold; training mode is fine."""

    def forward(self, imgs, proj_matrices, depth_values):
        out = super().forward(imgs, proj_matrices, depth_values)
        if not self.training and float(self.scale.detach()) > 0.95:
            out = {k: (v * math.nan if torch.is_tensor(v) else v) for k, v in out.items()}
        return out


def test_nonfinite_final_prediction_falls_back_to_last_finite_parameters():
    scene = textured_plane_scene(views=4, dtype=torch.float64, seed=3)
    model = _NaNInEvalAboveScale(scene["depth"]["stage3"], init_scale=0.9).eval()
    loss_fn = PhotometricConsistencyLoss()
    with pytest.warns(UserWarning, match="non-finite photometric loss or gradient"):  # the runs past the threshold
        runs = [_run(wrapper(model, loss_fn, steps=k, lr=1e-3, guard=False), scene) for k in range(6)]
    finite_steps = [k for k, r in enumerate(runs) if r["tta"]["steps"] == k]
    assert finite_steps and finite_steps[-1] < 5  # eval NaN hits before 5 steps
    last_ok = finite_steps[-1]
    out = runs[5]
    assert out["tta"]["nonfinite"] and out["tta"]["steps"] == last_ok
    assert torch.isfinite(out["depth"]).all()
    torch.testing.assert_close(out["depth"], runs[last_ok]["depth"])
    # guarded: the last step's candidate is the prediction itself (own mode), so its NaN is a rejected step
    with pytest.warns(UserWarning, match="non-finite photometric loss or gradient"):
        guarded = _run(wrapper(model, loss_fn, steps=last_ok + 1, lr=1e-3), scene)
    assert guarded["tta"]["nonfinite"] and guarded["tta"]["rejected"] >= 1
    assert torch.isfinite(guarded["depth"]).all() and math.isfinite(guarded["tta"]["loss"][-1])


class _ModeDependent(ScaledDepthToy):
    """Depth 10 % larger in training mode: tells the model's own (eval) mode from the adaptation mode."""

    def forward(self, imgs, proj_matrices, depth_values):
        out = super().forward(imgs, proj_matrices, depth_values)
        if self.training:
            out = {k: v * 1.1 if torch.is_tensor(v) else {kk: vv * 1.1 for kk, vv in v.items()} for k, v in out.items()}
        return out


def test_steps_zero_runs_in_the_models_own_mode():
    """A model whose training-mode output differs: steps=0 must give its eval-mode output (not the adaptation
    mode's)."""
    scene = textured_plane_scene(views=4, dtype=torch.float64, seed=3)
    model = _ModeDependent(scene["depth"]["stage3"], init_scale=0.9).eval()
    out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=0), scene)
    with torch.no_grad():
        own = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    assert torch.equal(out["depth"], own)


def _zero_bias_model(zero_weights=False):
    """TinyMVSNet whose last regulariser's biases are zero, as a freshly initialised public model's are (and,
    with ``zero_weights``, its weights too)."""
    torch.manual_seed(0)
    model = TinyMVSNet().eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("regularizers.2.") and (name.endswith(".bias") or zero_weights):
                p.zero_()
    return model


BIASES = r"^regularizers\.2\..*\.bias$"


def test_a_zero_bias_steps_within_its_modules_weight_scale():
    """The relative bound max_step * |p| would give a tensor of zero norm no step: for one, the bound is relative
    to its module's weight scale instead, the RMS of the module's other parameters times sqrt(its size). One
    plain step of lr 1e6 (far beyond the bound) moves each bias by exactly that bound."""
    scene = textured_plane_scene(views=3)
    model = _zero_bias_model()
    with torch.no_grad():
        plain = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=1, lr=1e6, params=BIASES, max_step=0.006, guard=False,
                  episodic=False)
    out = _run(tta, scene)
    assert out["tta"]["steps"] == 1 and not out["tta"]["no_change"]
    assert not torch.equal(out["depth"], plain)
    own = dict(model.named_parameters())
    moved = tta.adapted_parameters()
    for name, b in moved.items():
        module = name.rpartition(".")[0]
        weights = torch.cat([t.detach().reshape(-1) for k, t in own.items()
                             if k != name and k.rpartition(".")[0] == module])
        bound = 0.006 * float(weights.pow(2).mean().sqrt()) * b.numel() ** 0.5
        assert float(b.norm()) == pytest.approx(bound, rel=1e-5), name


def test_a_step_that_moves_no_parameter_is_not_counted_and_says_why():
    """Biases whose modules are all zero: the bound gives them no step, so no step is taken, and one warning per
    wrapper says why; without the bound (max_step=None) they take steps of lr * g."""
    scene = textured_plane_scene(views=3)
    model = _zero_bias_model(zero_weights=True)
    with torch.no_grad():
        plain = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1.0, params=BIASES, max_step=0.006)
    with pytest.warns(UserWarning, match="moved no adapted parameter.*zero norm"):
        out = _run(tta, scene)
    assert out["tta"]["steps"] == 0 and out["tta"]["no_change"] and out["tta"]["skipped"] == 3
    assert torch.equal(out["depth"], plain)  # nothing moved: the plain prediction, to the bit
    with warnings.catch_warnings(record=True) as caught:  # warned once per wrapper
        warnings.simplefilter("always")
        assert _run(tta, scene)["tta"]["steps"] == 0
    assert not [w for w in caught if "moved no adapted parameter" in str(w.message)]
    out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1.0, params=BIASES, guard=False), scene)
    assert out["tta"]["steps"] == 3 and not out["tta"]["no_change"]  # the biases moved (the zero weights after
    # them keep the depth where it was)


def test_steps_below_the_parameters_resolution_are_not_counted():
    scene = textured_plane_scene(views=3)
    model = _zero_bias_model()
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-30, params=r"^regularizers\.2\..*\.weight$")
    with pytest.warns(UserWarning, match="below the floating-point resolution"):
        out = _run(tta, scene)
    assert out["tta"]["steps"] == 0 and out["tta"]["no_change"]


def test_a_wrapper_around_a_wrapper_is_refused_naming_the_remedy():
    tta = wrapper(TinyMVSNet().eval(), PhotometricConsistencyLoss())
    with pytest.raises(ValueError, match=r"model is already a TTAWrapper: wrap the model itself"):
        wrapper(tta, PhotometricConsistencyLoss())


def test_a_batch_adapts_as_one_with_the_mean_loss_and_says_so_once():
    """Two copies of one sample in a batch: the loss is their mean, so it equals the sample's own, and the steps
    are those of the sample alone; the wrapper warns once that a batch shares its adaptation."""
    model, scene = _toy()
    pair = {k: (v.expand(2, *v.shape[1:]) if torch.is_tensor(v) else {s: t.expand(2, *t.shape[1:])
                                                                       for s, t in v.items()})
            for k, v in scene.items() if k in ("imgs", "proj_matrices", "depth_values")}
    alone = _run(wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3), scene)
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3)
    with pytest.warns(UserWarning, match="adapts a batch of 2 samples as one"):
        both = _run(tta, pair)
    assert both["tta"]["loss"] == pytest.approx(alone["tta"]["loss"], rel=1e-9)
    torch.testing.assert_close(both["depth"][1], alone["depth"][0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _run(tta, pair)  # once per wrapper


@pytest.mark.parametrize("name", ["casmvsnet-cpu-meta", "casmvsnet-cpu-baseline"])
def test_no_tensor_the_shipped_checkpoints_adapt_has_zero_norm(name):
    """The bound relative to a module's weight scale applies only to tensors of zero norm: none of the shipped
    checkpoints' adapted tensors is one, so their results (and every record measured with them) are unchanged."""
    scene = textured_plane_scene(views=3, height=64, width=96)
    tta = TTAWrapper.from_checkpoint(name)
    _run(tta, scene)  # the first call resolves what adapts
    named = dict(tta.model.named_parameters())
    assert tta.plan.param_names and all(float(named[n].detach().norm()) > 0 for n in tta.plan.param_names)
