"""The steps' shortcuts for code that cannot be changed (`mvstta.adaptation.shortcuts`), against stand-ins with the
module structure of the five public repositories (`tests/_public_structure.py`): what each computes once per sample,
where its steps stop, where its prediction continues, and always the result of running the whole model."""

import threading

import pytest
import torch

from mvstta import (
    CascadeAdapter,
    ExpectationDepth,
    GeoMVSNetAdapter,
    MVSFormerPPAdapter,
    PhotometricConsistencyLoss,
    ProjectionAdapter,
    TTAWrapper,
)
from mvstta.adaptation.shortcuts import routes
from mvstta.data.synthetic import textured_plane_scene

from .. import _public_structure as ps
from .._toys import assert_same_snapshot, snapshot

FAMILIES = {  # structure, its adapter, image size, camera layout
    "casmvsnet": (ps.CascadeStructure, lambda: CascadeAdapter(), (64, 80), "cascade"),
    "transmvsnet": (ps.TransStructure, lambda: ExpectationDepth(CascadeAdapter()), (64, 80), "cascade"),
    "geomvsnet": (ps.GeoStructure, lambda: ExpectationDepth(GeoMVSNetAdapter()), (64, 64), "cascade"),
    "mvsformerpp": (ps.FormerStructure, lambda: MVSFormerPPAdapter(), (64, 64), "cascade"),
    "mvsnet": (ps.MVSNetStructure, lambda: ProjectionAdapter(), (64, 80), "projection"),
}
def _fn(*names):
    """The labels of the stand-ins' module-level functions (`mvstta.adaptation.shortcuts.calls.Function`)."""
    return tuple(f"tests._public_structure.{n}()" for n in names)


#: what each family's plan computes once (its modules, then the module-level functions called before the first
#: adapted module: the hypotheses, the projections, the warping, the variance) and where its steps stop
PLANS = {
    "casmvsnet": (("feature", *_fn("_hypotheses", "_combined", "homography_warp", "_variance")), ("DepthNet", 0, ())),
    "transmvsnet": (("feature", "FMT_with_pathway", *_fn("_hypotheses", "_combined", "homography_warp", "_variance")),
                    ("DepthNet", 0, (0,))),  # (stage dict, view weights)
    "geomvsnet": (("FeatureNet", "CoarestFeatureNet", *_fn("_combined", "homography_warp", "_variance")),
                  ("StageNet", 0, ())),
    "mvsformerpp": (("encoder", "decoder"), ("fusions.0", 0, ())),  # decoder.forward(...) called directly; the
    # warping inside fusions.0, which adapts
    "mvsnet": (("feature", *_fn("homography_warp", "_variance")), None),  # one stage: nothing after it to skip
}


def _family(name, seed=0):
    cls, adapter, (h, w), layout = FAMILIES[name]
    torch.manual_seed(seed)
    model = cls().eval()
    scene = textured_plane_scene(views=4, height=h, width=w, seed=1, layout=layout)
    return model, adapter, scene


def _without_shortcuts(adapter):
    (getattr(adapter, "inner", None) or adapter).shortcuts = False
    return adapter


def _run(tta, s):
    return tta(s["imgs"], s["proj_matrices"], s["depth_values"])


SETTINGS = dict(steps=3, lr=0.05, max_step=0.02)  # steps large enough to move these small models


@pytest.mark.parametrize("family", FAMILIES)
def test_the_two_lines_give_the_whole_models_result_to_the_bit(family):
    model, adapter, s = _family(family)
    before = snapshot(model)
    fast = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter(), **SETTINGS)
    slow = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=_without_shortcuts(adapter()), **SETTINGS)
    for _ in range(2):  # the first call finds the plan, the second uses it as found
        a, b = _run(fast, s), _run(slow, s)
        assert a["tta"]["steps"] == b["tta"]["steps"] > 0
        assert a["tta"]["loss"] == b["tta"]["loss"]
        for key in ("depth", "photometric_confidence"):
            assert torch.equal(a[key], b[key]), key
    with torch.no_grad():
        plain = adapter().call(model, s["imgs"], s["proj_matrices"], s["depth_values"])
    scored = (lambda o: o["stage1"]["depth"]) if "stage1" in a else (lambda o: o["depth"])
    assert not torch.equal(scored(a), scored(plain))  # it adapted
    assert_same_snapshot(before, snapshot(model))
    assert not any("forward" in vars(m) for m in model.modules())  # every forward restored


@pytest.mark.parametrize("family", FAMILIES)
def test_the_plan_names_what_is_computed_once_and_where_the_steps_stop(family):
    model, adapter, s = _family(family)
    _run(TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter(), **SETTINGS), s)
    (plan,) = routes(model)
    cached, stop = PLANS[family]
    assert plan.cached == cached
    assert [(name, n, path) for _, name, n, path in plan.stops] == ([stop] if stop else [])
    assert plan.resume == bool(stop)


def test_features_run_once_per_sample_and_later_stages_once_for_the_prediction():
    """The public CasMVSNet's structure, after the first call: the 4 views' features once (the cache) where the
    whole model computes them in every forward pass; stage 1's regulariser as often as the whole model runs
    (the kept last candidate, stopped after stage 1, gives the prediction its stage 1: without the resume it
    would run once more); stages 2-3 once (the prediction)."""
    counts, settings = [], {**SETTINGS, "steps": 2}  # both steps kept: the prediction continues from the last
    for shortcuts in (True, False):
        model, adapter, s = _family("casmvsnet")
        tta = TTAWrapper(model, PhotometricConsistencyLoss(),
                         adapter=adapter() if shortcuts else _without_shortcuts(adapter()), **settings)
        _run(tta, s)
        regs = model.cost_regularization
        model.feature.calls = regs[0].calls = regs[1].calls = regs[2].calls = 0
        info = _run(tta, s)["tta"]
        counts.append((model.feature.calls, regs[0].calls, regs[1].calls, regs[2].calls))
    (features, first, second, third), whole = counts
    forwards = whole[0] // 4
    assert whole == (4 * forwards, forwards, forwards, forwards)
    assert info["steps"] == 2 and forwards == 1 + 2 + info["rejected"]  # the last candidate is the prediction
    assert (features, first, second, third) == (4, forwards, 1, 1)


def test_stage_ones_warping_runs_once_per_sample_and_the_module_functions_are_restored(monkeypatch):
    """The public code warps with a module-level function (``homo_warping``), not a module: stage 1's warps of
    the 3 source views run once per sample (the cache), where the whole model runs them in every forward pass;
    stages 2-3 warp once, for the prediction. Afterwards the module's functions are its own again."""
    warps = []
    original = ps.homography_warp

    def counting(*args, **kwargs):
        warps.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(ps, "homography_warp", counting)
    functions = {n: getattr(ps, n) for n in ("homography_warp", "_variance", "_combined", "_hypotheses")}
    counts, settings = [], {**SETTINGS, "steps": 2}
    for shortcuts in (True, False):
        model, adapter, s = _family("casmvsnet")
        tta = TTAWrapper(model, PhotometricConsistencyLoss(),
                         adapter=adapter() if shortcuts else _without_shortcuts(adapter()), **settings)
        _run(tta, s)
        warps.clear()
        info = _run(tta, s)["tta"]
        counts.append(len(warps))
    forwards = 1 + 2 + info["rejected"]
    assert info["steps"] == 2 and counts == [3 + 3 + 3, 9 * forwards]
    assert {n: getattr(ps, n) for n in functions} == functions


def test_a_call_from_another_thread_during_the_steps_is_not_answered_from_the_cache():
    model, adapter, s = _family("casmvsnet")
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter(), **SETTINGS)
    _run(tta, s)
    ran_in = []
    original = ps.Features.forward

    def counting(self, img):
        ran_in.append(threading.get_ident())
        return original(self, img)

    other, started = [], []

    def during_a_step(module, args):
        if not started and torch.is_grad_enabled():
            started.append(1)
            t = threading.Thread(target=lambda: other.append(model(s["imgs"], s["proj_matrices"],
                                                                  s["depth_values"])))
            t.start()
            t.join()

    ps.Features.forward = counting
    hook = model.cost_regularization[0].register_forward_pre_hook(during_a_step)
    try:
        _run(tta, s)
    finally:
        hook.remove()
        ps.Features.forward = original
    assert other and "depth" in other[0]
    me = threading.get_ident()
    assert sum(t != me for t in ran_in) == 4  # the other thread computed its own features
    assert sum(t == me for t in ran_in) == 4  # this one: the cache, once


def test_two_threads_patching_one_module_end_in_either_order_and_leave_it_as_it_was():
    """Thread A patches, thread B patches, A ends first: B's calls still go through B's patch, and once both
    have ended the module is its own again (no stale patch left, which a later thread given A's identity would
    run into); each thread sees only its own patch, a third thread neither."""
    from mvstta.adaptation.shortcuts.calls import patched

    module = torch.nn.Linear(2, 2)
    x = torch.ones(1, 2)
    want = module(x)
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def tagged(tag):
        return lambda original, args, kwargs: (tag, original(*args, **kwargs))

    def a():
        with patched({module: tagged("a")}):
            a_in.set()
            b_in.wait()
            seen["a"] = module(x)[0]
        a_out.set()

    def b():
        a_in.wait()
        with patched({module: tagged("b")}):
            b_in.set()
            a_out.wait()
            seen["b"] = module(x)[0]  # after A has ended
            t = threading.Thread(target=lambda: seen.setdefault("third", module(x)))
            t.start()
            t.join()

    threads = [threading.Thread(target=a), threading.Thread(target=b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen["a"] == "a" and seen["b"] == "b" and torch.equal(seen["third"], want)
    assert "forward" not in module.__dict__ and torch.equal(module(x), want)
    with patched({module: tagged("outer")}), patched({module: tagged("inner")}):  # nested in one thread
        tag, (inner_tag, out) = module(x)
    assert (tag, inner_tag) == ("inner", "outer") and torch.equal(out, want)
    assert "forward" not in module.__dict__


class _Failing(ps.Regulariser):
    fail = False

    def forward(self, x):
        if self.fail:
            raise RuntimeError("failing on purpose")
        return super().forward(x)


def test_every_forward_is_restored_when_the_model_raises_during_the_steps():
    model, adapter, s = _family("casmvsnet")
    failing = _Failing()
    failing.load_state_dict(model.cost_regularization[0].state_dict())
    model.cost_regularization[0] = failing
    model.eval()
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter(), **SETTINGS)
    first = _run(tta, s)
    failing.fail = True
    with pytest.raises(RuntimeError, match="failing on purpose"):
        _run(tta, s)
    assert not any("forward" in vars(m) for m in model.modules())
    failing.fail = False
    assert torch.equal(_run(tta, s)["depth"], first["depth"])


class _TiedFeatures(ps.Features):
    """Features scaled by the stage-1 regulariser's last bias, read directly (not through a call)."""

    def forward(self, img):
        out = super().forward(img)
        return {k: v * (1 + self.tied.prob.bias.sum()) for k, v in out.items()}


class _ModeFeatures(ps.Features):
    """Features that differ between training mode (the steps') and eval mode (the prediction's)."""

    def forward(self, img):
        out = super().forward(img)
        return {k: v * 1.01 for k, v in out.items()} if self.training else out


class _CopiedStages(ps.CascadeStructure):
    """Each stage's output copied into a new dict before it is returned: no module call returns it."""

    def forward(self, imgs, proj_matrices, depth_values):
        out = super().forward(imgs, proj_matrices, depth_values)
        return {k: dict(v) if k.startswith("stage") else v for k, v in out.items()}


# the toys' steps change the loss by about 1e-6 of it, the guard's tolerance, so float rounding (the steps' forward
# passes on oneDNN) can decide whether the guard keeps them and warns; what is held is that both wrappers agree
@pytest.mark.filterwarnings("ignore:test-time adaptation kept:UserWarning")
@pytest.mark.parametrize("variant,cached,stops", [
    ("tied", (), True), ("mode", None, None),
    ("copied", ("feature", *_fn("_hypotheses", "_combined", "homography_warp", "_variance")), False)])
def test_a_shortcut_that_would_change_the_result_is_not_taken(variant, cached, stops):
    """A feature module reading an adapted parameter is not cached (the stops remain); features that differ in
    the model's own mode give no shortcuts at all; stage outputs that no module call returns give no stops. The
    result is always the whole model's."""
    torch.manual_seed(0)
    model = (_CopiedStages if variant == "copied" else ps.CascadeStructure)()
    if variant == "tied":
        model.feature = _TiedFeatures()
        object.__setattr__(model.feature, "tied", model.cost_regularization[0])  # not a submodule
    if variant == "mode":
        model.feature = _ModeFeatures()
    model.eval()
    s = textured_plane_scene(views=4, height=64, width=80, seed=1)
    fast = TTAWrapper(model, PhotometricConsistencyLoss(), **SETTINGS)
    slow = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=_without_shortcuts(CascadeAdapter()),
                      **SETTINGS)
    a, b = _run(fast, s), _run(slow, s)
    (plan,) = routes(model)
    if cached is None:
        assert plan is None
    else:
        assert plan.cached == cached and bool(plan.stops) == stops
    assert a["tta"]["steps"] == b["tta"]["steps"] > 0
    assert torch.equal(a["depth"], b["depth"])


def test_a_model_with_its_own_split_keeps_it():
    """The reference models offer ``adaptation_split``: no shortcuts are looked for."""
    from mvstta.models import CasMVSNet

    torch.manual_seed(0)
    model = CasMVSNet(ndepths=(16, 8, 8), interval_ratios=(8, 4, 2), base_channels=4).eval()
    s = textured_plane_scene(views=4, height=64, width=96, seed=2, num_depth=48)
    _run(TTAWrapper(model, PhotometricConsistencyLoss(), max_step=None, lr=1e-3), s)
    assert routes(model) == []


def test_no_search_where_every_parameter_adapts_on_the_final_depth():
    """Nothing can be computed once and nothing skipped: the first call costs what it costs without shortcuts."""
    calls = []
    for shortcuts in (True, False):
        model, adapter, s = _family("casmvsnet")
        a = adapter() if shortcuts else _without_shortcuts(adapter())
        _run(TTAWrapper(model, PhotometricConsistencyLoss(), adapter=a, params=None, photo_stages=None, guard=False,
                        **SETTINGS), s)  # (plain steps: the guard's decisions are beside the point)
        calls.append(model.feature.calls)
    assert calls[0] == calls[1]
