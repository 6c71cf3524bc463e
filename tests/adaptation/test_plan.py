"""The two lines give the recipe: TTAConfig's defaults, the adapter's structural choice of what adapts, the one
migration of stored configs, and the checks made before any forward pass."""

import dataclasses
import re
import warnings

import pytest
import torch
from torch import nn

from mvstta import CascadeAdapter, ExpectationDepth, Guard, PhotometricConsistencyLoss, TTAConfig, TTAWrapper
from mvstta.adaptation import coarsest_regularizer, select_parameter_names
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import CasMVSNet, MVSNet, TinyMVSNet, build_model, load_checkpoint, tta_config
from mvstta.models.registry import read_checkpoint, shipped_checkpoint

from .._toys import ScaledDepthToy, assert_same_snapshot, snapshot


def _cascade(h=64, w=64, views=3, dtype=torch.float32):
    return textured_plane_scene(views=views, height=h, width=w, seed=1, dtype=dtype)


def _probe(model, batch, adapter=None):
    adapter = adapter or CascadeAdapter()
    return coarsest_regularizer(model.eval(), adapter, batch["imgs"], batch["proj_matrices"], batch["depth_values"],
                                {})[0]


def test_defaults_are_the_shipped_recipe():
    c = TTAConfig()
    assert (c.steps, c.lr, c.max_step) == (3, 1.0, 0.006)
    assert (c.guard.backtracks, c.guard.backtrack_factor, c.guard.sufficient_decrease, c.guard.max_coverage_drop) == \
        (3, 0.5, 0.0, 0.01)
    assert (c.params, c.photo_stages) == ("auto", "auto")


@pytest.mark.parametrize("model, batch, expected", [
    (CasMVSNet(ndepths=(16, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4)), "cascade", ["cost_regularization.0"]),
    (TinyMVSNet(), "cascade", ["regularizers.0"]),
    (TinyMVSNet(layout="projection"), "projection", ["regularizers.0"]),
    (MVSNet(base_channels=4, cr_base_channels=4), "projection", ["cost_regularization"]),
    (MVSNet(refine=True, base_channels=4, cr_base_channels=4), "projection", ["cost_regularization"]),
])
def test_the_probe_finds_the_coarsest_stage_regulariser(model, batch, expected):
    b = _cascade()
    if batch == "projection":
        b = {**b, "proj_matrices": textured_plane_scene(views=3, height=64, width=64, seed=1,
                                                        layout="projection")["proj_matrices"]}
    before = snapshot(model.eval())
    assert _probe(model, b, None if batch == "cascade" else _projection_adapter()) == expected
    assert_same_snapshot(before, snapshot(model))  # nothing written, every mode restored


def _projection_adapter():
    from mvstta import ProjectionAdapter

    return ProjectionAdapter()


def test_the_probe_reads_argmax_heads_through_expectation_depth():
    model = build_model("casmvsnet-argmax-cpu")
    assert _probe(model, _cascade(), ExpectationDepth()) == ["cost_regularization.0"]
    assert _probe(model, _cascade(), CascadeAdapter()) == []  # argmax depth: no gradient, nothing to find


def test_the_probe_runs_inside_the_callers_no_grad_and_inference_mode():
    b = _cascade(32, 40)
    for mode in (torch.no_grad, torch.inference_mode):
        tta = TTAWrapper(TinyMVSNet().eval(), PhotometricConsistencyLoss(top_k=2))
        with mode():
            tta(b["imgs"], b["proj_matrices"], b["depth_values"])
        assert tta.plan.config.params == ["regularizers.0"]


def test_the_probe_counts_frozen_parameters():
    model = TinyMVSNet().requires_grad_(False)  # inference code often freezes everything
    assert _probe(model, _cascade()) == ["regularizers.0"]


class SharedRegulariser(nn.Module):
    """Two stages that share one 3-D regulariser (CasMVSNet's share_cr): nothing belongs to the coarsest alone."""

    def __init__(self):
        super().__init__()
        self.reg = nn.Conv3d(3, 1, 3, padding=1)

    def forward(self, imgs, proj_matrices, depth_values):
        out = {}
        for k, f in ((1, 4), (2, 2)):
            x = nn.functional.avg_pool2d(imgs[:, 0], f)
            cost = x[:, :, None].expand(-1, -1, 4, -1, -1)
            prob = torch.softmax(self.reg(cost)[:, 0], 1)
            out[f"stage{k}"] = {"depth": (prob * torch.linspace(1, 2, 4).view(1, 4, 1, 1)).sum(1)}
        out["depth"] = out["stage2"]["depth"]
        return out


def test_a_model_without_a_coarsest_regulariser_adapts_everything_and_says_so():
    b = _cascade()
    proj = {k: b["proj_matrices"][k] for k in ("stage1", "stage2")}
    # guard=False: the guard's decisions at float-noise level can flip with the thread schedule, and its warning is
    # not what this test is about
    tta = TTAWrapper(SharedRegulariser(), PhotometricConsistencyLoss(top_k=2), guard=False)
    with pytest.warns(UserWarning, match="adapting all 2 parameter tensors of SharedRegulariser.*no coarsest"):
        tta(b["imgs"], proj, b["depth_values"])
    assert tta.plan.config.params is None and tta.plan.config.photo_stages is None
    assert tta.plan.param_names == ("reg.weight", "reg.bias")
    asked = TTAWrapper(SharedRegulariser(), PhotometricConsistencyLoss(top_k=2), params="coarsest-regularizer",
                       guard=False)
    with pytest.warns(UserWarning, match="no coarsest"):  # asked for by name: said as well
        asked(b["imgs"], proj, b["depth_values"])
    assert asked.plan.param_names == ("reg.weight", "reg.bias")


def test_two_lines_make_their_plan_once_and_leave_the_config_as_given():
    model = TinyMVSNet().eval()
    b = _cascade(32, 40)
    tta = TTAWrapper(model, PhotometricConsistencyLoss(top_k=2))
    given = tta.config
    assert given.params == "auto" and tta.plan is None
    out = tta(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert tta.config == given and tta.config.params == "auto"  # as the user gave it
    plan = tta.plan
    assert plan.config.params == ["regularizers.0"] and plan.config.photo_stages == ["stage1"]
    assert plan.param_names == tuple(n for n, _ in model.named_parameters() if n.startswith("regularizers.0."))
    assert isinstance(tta.adapter, CascadeAdapter) and tta.adapter.stages == ["stage1"]
    assert plan.config.steps == 3 and out["tta"]["steps"] >= 1  # the defaults' steps, some of them taken
    tta(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert tta.plan is plan and tta.config == given  # made once; a call changes neither
    # the plan's config, saved and read back, adapts the same parameters without a probe
    again = TTAWrapper.from_config(model, TTAConfig.from_dict(plan.config.to_dict()))
    assert again.plan.param_names == plan.param_names and again.config == plan.config


def test_any_argument_overrides_one_field():
    tta = TTAWrapper(TinyMVSNet(), PhotometricConsistencyLoss(), max_step=0.01, steps=2)
    expected = dataclasses.replace(TTAConfig(), max_step=0.01, steps=2)
    assert tta.config == expected
    tta = TTAWrapper(TinyMVSNet(), PhotometricConsistencyLoss(), TTAConfig(steps=1), lr=0.5)
    assert (tta.config.steps, tta.config.lr) == (1, 0.5)
    with pytest.raises(ValueError, match=r"unknown TTA config key\(s\) \['max_steps'\]"):
        TTAWrapper(TinyMVSNet(), PhotometricConsistencyLoss(), max_steps=0.01)
    with pytest.raises(ValueError, match="max_step must be None or a finite float > 0"):
        TTAWrapper(TinyMVSNet(), PhotometricConsistencyLoss(), max_step=-1.0)


def test_the_loss_top_k_fills_the_config():
    assert TTAWrapper(TinyMVSNet(), PhotometricConsistencyLoss(top_k=2)).config.top_k == 2
    assert TTAWrapper(TinyMVSNet()).photo_loss.top_k == TTAConfig().top_k


def test_the_defaults_reproduce_the_shipped_meta_checkpoints_settings():
    """What the two lines give the supervised model equals what the meta checkpoint stores, but for the views eval
    reads (model_views, photo_views: data settings, documented in src/mvstta/checkpoints/README.md)."""
    model, _ = load_checkpoint("casmvsnet-cpu-baseline")
    b = textured_plane_scene(views=3, height=96, width=128, seed=2)
    tta = TTAWrapper(model, PhotometricConsistencyLoss())
    tta(b["imgs"], b["proj_matrices"], b["depth_values"])
    stored = tta_config(read_checkpoint(shipped_checkpoint("casmvsnet-cpu-meta")))
    assert set(select_parameter_names(model, stored.params)) == set(tta.plan.param_names)
    data_fields = {"model_views", "photo_views", "params"}
    mine = {k: v for k, v in tta.plan.config.to_dict().items() if k not in data_fields}
    theirs = {k: v for k, v in stored.to_dict().items() if k not in data_fields}
    assert mine == theirs


def test_one_migration_for_stored_configs():
    """A config saved before a field existed adapts as it did then, whichever way it is read."""
    old = {"steps": 2, "lr": 0.01, "params": None, "model_views": 3, "episodic": True, "top_k": 3, "photo_views": 1,
           "guard": True, "backtracks": 6, "backtrack_factor": 0.5, "max_coverage_drop": 0.01}
    for config in (TTAConfig.from_dict(old), tta_config({"tta": old})):
        # the guard's fields, stored flat then, nested in one setting
        assert config.guard == Guard(backtracks=6, max_coverage_drop=0.01, sufficient_decrease=0.0)
        assert (config.max_step, config.photo_stages) == (None, None)
        assert config.params is None  # all parameters, as when it was saved
    assert TTAConfig.from_dict({"steps": 2}).guard is None  # saved before the guard existed: plain steps
    # stored flat without a guard (its fields then held values that did nothing): plain steps
    assert TTAConfig.from_dict({**old, "guard": False, "backtracks": 0}).guard is None
    # saved before max_coverage_drop existed: the loss alone decided
    older = {k: v for k, v in old.items() if k != "max_coverage_drop"}
    assert TTAConfig.from_dict(older).guard.max_coverage_drop is None
    assert TTAConfig.from_dict(TTAConfig().to_dict()) == TTAConfig()
    assert TTAConfig().to_dict()["guard"] == {"backtracks": 3, "backtrack_factor": 0.5, "max_coverage_drop": 0.01,
                                              "sufficient_decrease": 0.0}
    assert TTAConfig.from_dict(TTAConfig(guard=None).to_dict()).guard is None
    with pytest.raises(ValueError, match="either as one setting or as its fields"):
        TTAConfig.from_dict({**TTAConfig().to_dict(), "backtracks": 6})
    with pytest.raises(ValueError, match=re.escape("backtracks: a field of the guard; give guard=Guard(backtracks")):
        TTAConfig.from_dict({}, backtracks=6)


def test_image_sizes_are_checked_before_any_forward_pass():
    model = CasMVSNet(ndepths=(16, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4)).eval()
    calls = []
    model.register_forward_pre_hook(lambda m, a: calls.append(1))
    b = _cascade(32, 40)
    with pytest.raises(ValueError) as e:
        TTAWrapper(model, PhotometricConsistencyLoss())(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert str(e.value).count("\n") == 0
    assert "divisible by 32" in str(e.value) and "32x40" in str(e.value)
    assert calls == []


class _Rising(nn.Module):
    """A photometric loss that every candidate raises: each evaluation returns a larger value (with a gradient)."""

    top_k = 3

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, depth, imgs, intrinsics, extrinsics):
        self.calls += 1
        return self.calls + 1e-3 * depth.mean()


def test_a_step_rejected_with_all_its_backtracks_ends_the_adaptation():
    prior = torch.full((1, 16, 16), 2.0)
    loss = _Rising()
    tta = TTAWrapper(ScaledDepthToy(prior), loss, params=None, photo_stages=None, guard=Guard(max_coverage_drop=None))
    b = _cascade(16, 16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = tta(b["imgs"], b["proj_matrices"], b["depth_values"])
    c = tta.config
    assert out["tta"]["steps"] == 0 and out["tta"]["rejected"] == c.guard.backtracks + 1
    assert loss.calls == 1 + (c.guard.backtracks + 1)  # the first gradient, then one step's candidates: no second step


class _Recipe(CascadeAdapter):
    """A family whose recipe also sets a step count and a reduced adaptation resolution."""

    def recipe(self, model, proj_matrices):
        return {"params": "coarsest-regularizer", "steps": 1, "adapt_scale": 0.5}


def test_a_familys_recipe_sets_the_fields_the_user_did_not_give():
    b = _cascade(64, 64)
    tta = TTAWrapper(TinyMVSNet().eval(), PhotometricConsistencyLoss(top_k=2), adapter=_Recipe(), steps=2)
    out = tta(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert (tta.plan.config.steps, tta.plan.config.adapt_scale, tta.plan.config.params) == (2, 0.5, ["regularizers.0"])
    assert (tta.config.steps, tta.config.adapt_scale, tta.config.params) == (2, 1.0, "auto")  # as given
    assert len(out["tta"]["loss"]) == out["tta"]["steps"] + 1 and out["tta"]["steps"] >= 1
    whole = TTAWrapper(TinyMVSNet().eval(), PhotometricConsistencyLoss(top_k=2), TTAConfig(), adapter=_Recipe())
    whole(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert (whole.plan.config.steps, whole.plan.config.adapt_scale) == (3, 1.0)  # a whole config: taken as it is


def test_the_recipe_is_resolved_once_per_model_not_once_per_wrapper(monkeypatch):
    import mvstta.adaptation.structure as recipe

    calls = []
    real = recipe._find_coarsest_regularizer
    monkeypatch.setattr(recipe, "_find_coarsest_regularizer", lambda *a: calls.append(1) or real(*a))
    model, other = TinyMVSNet().eval(), TinyMVSNet().eval()
    b = _cascade(32, 40)
    first = TTAWrapper(model, PhotometricConsistencyLoss(top_k=2), guard=False)
    first(b["imgs"], b["proj_matrices"], b["depth_values"])
    second = TTAWrapper(model, PhotometricConsistencyLoss(top_k=2), guard=False, steps=1)  # as tune's candidates
    second(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert len(calls) == 1 and second.plan.config.params == first.plan.config.params == ["regularizers.0"]
    TTAWrapper(other, PhotometricConsistencyLoss(top_k=2), guard=False)(b["imgs"], b["proj_matrices"],
                                                                       b["depth_values"])
    assert len(calls) == 2  # another model is searched anew
    small = _cascade(16, 24)  # another input layout of the same model: searched anew too
    TTAWrapper(model, PhotometricConsistencyLoss(top_k=2), guard=False)(small["imgs"], small["proj_matrices"],
                                                                       small["depth_values"])
    assert len(calls) == 3


def _relative_steps(model, batch, **fields):
    """``(plan's max_step_rows, {tensor: |step| / |tensor|})`` of one unguarded step long enough for every bound to
    bind (``lr=1e6``), for the tensors it moved."""
    tta = TTAWrapper(model, PhotometricConsistencyLoss(top_k=2), guard=False, steps=1, lr=1e6, episodic=False,
                     steps_rows=None, **fields)
    out = tta(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
    assert out["tta"]["max_step"] == tta.plan.config.bound(batch["imgs"].shape[-2])  # the report says the bound
    theta = dict(model.named_parameters())
    theta = {k: v.detach() for k, v in theta.items()}
    moved = {k: float((v - theta[k]).norm() / theta[k].norm()) for k, v in tta.adapted_parameters().items()
             if float(theta[k].norm()) > 0 and not torch.equal(v, theta[k])}
    assert moved
    return tta.plan.config.max_step_rows, moved


@pytest.mark.parametrize("trained, rows, bound", [
    (None, None, 0.006),  # no training size declared: the bound at every size
    ((64, 80), 128, 0.006 * (32 / 128) ** 0.5),  # 32-row images, below twice the training height: shorter
    ((8, 10), 16, 0.006 * 2 ** 0.5),  # above it: longer
])
def test_the_cascade_recipe_scales_the_bound_from_twice_the_training_height(trained, rows, bound):
    torch.manual_seed(0)
    model = TinyMVSNet().eval()
    if trained:
        model.training_size = trained
    got, moved = _relative_steps(model, _cascade(32, 40))
    assert got == rows
    assert max(moved.values()) == pytest.approx(bound, rel=1e-4)  # the tensors whose step the bound shortened
    assert all(r <= bound * (1 + 1e-4) for r in moved.values())
    assert TTAConfig(max_step_rows=rows).bound(32) == pytest.approx(bound, rel=1e-12)


def test_the_bound_stays_fixed_where_the_user_says_or_the_family_does_not_scale():
    torch.manual_seed(0)
    model = TinyMVSNet().eval()
    model.training_size = (64, 80)
    rows, moved = _relative_steps(model, _cascade(32, 40), max_step_rows=None)  # given: taken as it is
    assert rows is None and max(moved.values()) == pytest.approx(0.006, rel=1e-4)
    flat = TinyMVSNet(layout="projection").eval()  # the MVSNet family's recipe does not scale it
    flat.training_size = (64, 80)
    b = {**_cascade(32, 40), "proj_matrices": textured_plane_scene(views=3, height=32, width=40, seed=1,
                                                                   layout="projection")["proj_matrices"]}
    tta = TTAWrapper(flat, PhotometricConsistencyLoss(top_k=2), adapter=_projection_adapter())
    tta(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert tta.plan.config.max_step_rows is None
    model.training_size = (64, 0)
    with pytest.raises(ValueError, match=r"TinyMVSNet.training_size must be \(H, W\), two ints >= 1"):
        TTAWrapper(model, PhotometricConsistencyLoss(top_k=2))(b["imgs"], _cascade(32, 40)["proj_matrices"],
                                                              b["depth_values"])
    with pytest.raises(ValueError, match="max_step_rows must be None, 'auto' or an int >= 1"):
        TTAConfig(max_step_rows=0)
    with pytest.raises(ValueError, match="max_step_rows='auto' is the adapter's choice"):
        TTAConfig().bound(96)


def test_the_shipped_models_scale_their_bound_from_192_rows_and_double_their_steps_from_384():
    """Trained at 96x128 and saying so: the two lines and the meta checkpoint's stored settings both give 192 (the
    bound's rows) and 384 (the steps')."""
    model, ckpt = load_checkpoint("casmvsnet-cpu-baseline")
    assert model.training_size == (96, 128) and ckpt["training_size"] == [96, 128]
    b = textured_plane_scene(views=3, height=64, width=64, seed=2)
    tta = TTAWrapper(model, PhotometricConsistencyLoss())
    tta(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert tta.plan.config.max_step_rows == 192 and tta.config.max_step_rows == "auto"
    assert tta.plan.config.steps_rows == 384 and tta.config.steps_rows == "auto"  # 6 steps from 384 rows
    stored = TTAWrapper.from_checkpoint("casmvsnet-cpu-meta").config
    assert stored.max_step_rows == 192 and stored.steps_rows == 384
    assert TTAConfig.from_dict({"steps": 3}).max_step_rows is None  # stored before the field: the bound fixed


@pytest.mark.parametrize("trained, given, rows, asked", [
    (None, {}, None, 3),  # no training size declared: the steps at every size
    ((8, 10), {}, 32, 6),  # 32-row images, four times the training height: twice the steps
    ((9, 10), {}, 36, 3),  # below it
    ((8, 10), {"steps_rows": None}, None, 3),  # given: taken as it is
    ((64, 80), {"steps": 2, "steps_rows": 32}, 32, 4),
])
def test_the_cascade_recipe_doubles_the_steps_from_four_times_the_training_height(trained, given, rows, asked):
    torch.manual_seed(0)
    model = TinyMVSNet().eval()
    if trained:
        model.training_size = trained
    b = _cascade(32, 40)
    tta = TTAWrapper(model, PhotometricConsistencyLoss(top_k=2), guard=False, **given)
    out = tta(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert tta.plan.config.steps_rows == rows and tta.plan.config.steps_at(32) == asked
    assert out["tta"]["steps"] == asked and out["tta"]["skipped"] == 0 and len(out["tta"]["loss"]) == asked + 1


def test_the_steps_rows_field_is_checked_and_resolved_before_use():
    assert TTAConfig(steps_rows=384).steps_at(383) == 3 and TTAConfig(steps=2, steps_rows=384).steps_at(576) == 4
    assert TTAConfig(steps=0, steps_rows=1).steps_at(576) == 0
    with pytest.raises(ValueError, match="steps_rows must be None, 'auto' or an int >= 1"):
        TTAConfig(steps_rows=0)
    with pytest.raises(ValueError, match="steps_rows='auto' is the adapter's choice"):
        TTAConfig().steps_at(96)
    assert TTAConfig.from_dict({"steps": 3}).steps_rows is None  # stored before the field: the steps at every size
