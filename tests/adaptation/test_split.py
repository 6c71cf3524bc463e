"""What adaptation computes once per sample (the model's split), what its steps skip (truncation) and where the
prediction continues (resume): every output equal to running the whole model."""

import pytest
import torch

from mvstta import (
    CascadeAdapter,
    ExpectationDepth,
    PhotometricConsistencyLoss,
    ProjectionAdapter,
    TTAWrapper,
)
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import TinyMVSNet

from .._toys import config, wrapper
from ..test_tta import _run


class _NoSplit(CascadeAdapter):
    shortcuts = False  # nor the shortcuts found from the model's calls: every step runs the whole model

    def split(self, model, adapted):
        return None


class _NoSplitProjection(ProjectionAdapter):
    shortcuts = False

    def split(self, model, adapted):
        return None


def _counting(module):
    calls = []
    module.register_forward_pre_hook(lambda m, args: calls.append(1))
    return calls


@pytest.mark.parametrize("backbone,params", [("casmvsnet-cpu", r"^cost_regularization\.2\."),
                                             ("casmvsnet-cpu", r"^cost_regularization\.[12]\."),
                                             ("mvsnet-cpu", "cost_regularization")])
@pytest.mark.parametrize("guard", [True, False])
def test_prefix_computed_once_gives_the_uncached_result(backbone, params, guard):
    """With only later parameters adapting, the features (and, for the cascade, the earlier stages) are
    computed once per sample; the prediction and the losses equal those of running the whole model every step."""
    from mvstta.models import build_model, get_backbone

    torch.manual_seed(0)
    model = build_model(backbone).eval()
    layout = get_backbone(backbone).layout
    scene = textured_plane_scene(views=4, height=64, width=96, seed=2, layout=layout, num_depth=48)
    # (steps that lower the loss at all are kept: the untrained models are far from their first-order model)
    cfg = config(steps=2, lr=0.05, params=params, guard=guard, photo_stages=None, sufficient_decrease=0.0)
    feature_calls = _counting(model.feature)
    cached = _run(TTAWrapper.from_config(model, cfg), scene)
    with_split = len(feature_calls)
    feature_calls.clear()
    plain_adapter = _NoSplit() if layout == "cascade" else _NoSplitProjection()
    full = _run(TTAWrapper.from_config(model, cfg, adapter=plain_adapter), scene)
    assert cached["tta"]["steps"] == full["tta"]["steps"] > 0
    torch.testing.assert_close(cached["depth"], full["depth"], rtol=1e-5, atol=1e-5)
    assert cached["tta"]["loss"] == pytest.approx(full["tta"]["loss"], rel=1e-5)
    # 4 views, features once for the prefix, and once more for the prediction unless it is the last step's
    # accepted candidate; without the split, once per forward
    info = full["tta"]
    separate_prediction = not guard or info["steps"] < 2
    assert with_split == 4 * (1 + separate_prediction)
    forwards = 1 + info["steps"] + info["rejected"] + (info["steps"] < 2) if guard else info["steps"] + 1
    assert len(feature_calls) == 4 * forwards
    unadapted = _run(wrapper(model, PhotometricConsistencyLoss(), steps=0), scene)["depth"]
    assert (cached["depth"] - unadapted).abs().max() > 0


class _NoTruncation(CascadeAdapter):
    def truncation(self, model):
        return None


@pytest.mark.parametrize("guard", [True, False])
@pytest.mark.parametrize("params", [r"^cost_regularization\.0\.", None])
def test_steps_scoring_early_stages_stop_there_and_give_the_whole_models_result(params, guard):
    """A loss that scores only stage 1 lets the steps stop after stage 1: the later regularisers run once per
    sample (the prediction), and the prediction and the losses equal those of running the whole model."""
    from mvstta.models import build_model

    torch.manual_seed(0)
    model = build_model("casmvsnet-cpu").eval()
    scene = textured_plane_scene(views=4, height=64, width=96, seed=2, layout="cascade", num_depth=48)
    cfg = config(steps=2, lr=0.05, params=params, guard=guard, photo_stages=None, sufficient_decrease=0.0)
    later = _counting(model.cost_regularization[2])
    early = _counting(model.cost_regularization[0])
    stopped = _run(TTAWrapper.from_config(model, cfg, adapter=CascadeAdapter(stages=["stage1"])), scene)
    assert len(later) == 1
    info = stopped["tta"]
    # theta, each candidate, and (guarded) the prediction, which the last candidate no longer is; with the split
    # (only stage 1's regulariser adapts) the prediction continues after the kept last candidate's stage 1
    resumed = guard and params is not None and info["steps"] == cfg.steps
    assert info["steps"] > 0 and len(early) == info["steps"] + info["rejected"] + 1 + (guard and not resumed)
    later.clear()
    whole = _run(TTAWrapper.from_config(model, cfg, adapter=_NoTruncation(stages=["stage1"])), scene)
    assert len(later) == 1 + info["steps"] + info["rejected"]  # every forward pass runs every stage
    assert whole["tta"]["steps"] == info["steps"] and whole["tta"]["rejected"] == info["rejected"]
    torch.testing.assert_close(stopped["depth"], whole["depth"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(stopped["stage1"]["depth"], whole["stage1"]["depth"], rtol=1e-5, atol=1e-5)
    assert stopped["tta"]["loss"] == pytest.approx(whole["tta"]["loss"], rel=1e-5)
    unadapted = _run(wrapper(model, PhotometricConsistencyLoss(), steps=0), scene)["depth"]
    assert (stopped["depth"] - unadapted).abs().max() > 0


@pytest.mark.parametrize("head", ["expectation", "argmax"])
def test_the_prediction_continuing_after_the_kept_candidates_stage_equals_the_whole_model(head, monkeypatch):
    """Coarse adaptation (stage 1's regulariser on stage 1's depth): the prefix holds the features and stage 1's
    cost volume, the prediction reuses the last kept candidate's stage 1 and runs stages 2-3 only; outputs and
    losses equal those of the whole model at the same parameters. With an argmax head the later stages must
    centre on the model's own (argmax) stage-1 depth, not on ExpectationDepth's."""
    from mvstta.models import CasMVSNet

    torch.manual_seed(0)
    model = CasMVSNet(ndepths=(16, 8, 8), interval_ratios=(8, 4, 2), base_channels=4, head=head).eval()
    scene = textured_plane_scene(views=4, height=64, width=96, seed=2, layout="cascade", num_depth=48)
    cfg = config(steps=2, lr=0.05, params=r"^cost_regularization\.0\.", photo_stages=None,
                    sufficient_decrease=0.0)
    wrap = (lambda a: ExpectationDepth(a)) if head == "argmax" else (lambda a: a)
    warps = []
    import mvstta.models.casmvsnet as cas_module

    original = cas_module.homography_warp
    monkeypatch.setattr(cas_module, "homography_warp", lambda *a, **k: warps.append(1) or original(*a, **k))
    fast = _run(TTAWrapper.from_config(model, cfg, adapter=wrap(CascadeAdapter(stages=["stage1"]))), scene)
    n_fast = len(warps)
    warps.clear()
    slow = _run(TTAWrapper.from_config(model, cfg, adapter=wrap(_NoSplit(stages=["stage1"]))), scene)
    assert fast["tta"]["steps"] == slow["tta"]["steps"] == 2 and fast["tta"]["rejected"] == slow["tta"]["rejected"]
    # 3 source views warped: stage 1 once (the prefix), stages 2 and 3 once (the prediction)
    assert n_fast == 3 * 3 and len(warps) == 3 * (1 + 2 + fast["tta"]["rejected"] + 3)
    for key in ("depth", "photometric_confidence"):
        torch.testing.assert_close(fast[key], slow[key], rtol=1e-5, atol=1e-5)
    for stage in ("stage1", "stage2"):
        torch.testing.assert_close(fast[stage]["depth"], slow[stage]["depth"], rtol=1e-5, atol=1e-5)
    assert fast["tta"]["loss"] == pytest.approx(slow["tta"]["loss"], rel=1e-5)
    with torch.no_grad():
        own = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
    assert (fast["stage1"]["depth"] - own["stage1"]["depth"]).abs().max() > 0  # the steps changed stage 1


def test_the_regulariser_resumes_after_any_layer_with_the_same_logits():
    from mvstta.models._common import CostRegNet

    torch.manual_seed(0)
    reg = CostRegNet(8, 4).eval()
    x = torch.rand(1, 8, 16, 8, 16)
    with torch.no_grad():
        whole = reg(x)
        for k in range(len(CostRegNet.LAYERS) + 1):
            state = reg.state(x, k)
            assert sorted(state) == sorted(CostRegNet.LAYERS[:k])
            assert torch.equal(reg(x, state), whole), k


@pytest.mark.parametrize("layers", ["prob", "conv11|prob", "conv7|conv9|conv11|prob"])
def test_adapting_the_regularisers_last_layers_computes_its_first_ones_once(layers):
    """Only the last layers of stage 1's regulariser adapt: its earlier layers run once per sample (in the
    prefix), and outputs and losses equal those of the whole model at every step."""
    from mvstta.models import load_checkpoint

    model, _ = load_checkpoint("casmvsnet-cpu-meta")  # trained: its stage-1 depth varies over the image
    scene = textured_plane_scene(views=4, height=64, width=96, seed=2, layout="cascade", num_depth=48)
    cfg = config(steps=2, lr=0.5, params=rf"^cost_regularization\.0\.({layers})\.", photo_stages=None,
                    sufficient_decrease=0.0)
    first = _counting(model.cost_regularization[0].conv0)
    fast = _run(TTAWrapper.from_config(model, cfg, adapter=CascadeAdapter(stages=["stage1"])), scene)
    assert len(first) == 1  # the prefix; the steps and the prediction (stages 2-3) resume after it
    first.clear()
    slow = _run(TTAWrapper.from_config(model, cfg, adapter=_NoSplit(stages=["stage1"])), scene)
    assert len(first) == 1 + slow["tta"]["steps"] + slow["tta"]["rejected"] + 1
    assert fast["tta"]["steps"] == slow["tta"]["steps"] == 2
    torch.testing.assert_close(fast["depth"], slow["depth"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fast["stage1"]["depth"], slow["stage1"]["depth"], rtol=1e-5, atol=1e-5)
    assert fast["tta"]["loss"] == pytest.approx(slow["tta"]["loss"], rel=1e-5)
    with torch.no_grad():
        own = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
    assert (fast["stage1"]["depth"] - own["stage1"]["depth"]).abs().max() > 0  # the steps changed stage 1


def test_mvsnets_prefix_with_its_cost_volume_and_any_regulariser_layers_gives_the_whole_models_output():
    from mvstta.models import build_model
    from mvstta.models._common import CostRegNet

    torch.manual_seed(0)
    mvs = build_model("mvsnet-cpu").eval()
    scene = textured_plane_scene(views=3, height=64, width=96, num_depth=48, layout="projection")
    args = scene["imgs"], scene["proj_matrices"], scene["depth_values"]
    with torch.no_grad():
        whole = mvs(*args)
        for layers in (None, *range(len(CostRegNet.LAYERS) + 1)):
            pre = mvs.compute_prefix(*args, layers=layers)
            assert ("cost" in pre) == (layers is not None) and sorted(pre.get("regulariser", {})) == sorted(
                CostRegNet.LAYERS[:layers or 0])
            part = mvs(*args, prefix=pre)
            assert all(torch.equal(part[k], whole[k]) for k in whole), layers


@pytest.mark.parametrize("layers", ["prob", "conv11|prob", "conv7|conv9|conv11|prob", "conv0"])
def test_mvsnet_adapting_its_regularisers_later_layers_computes_the_cost_volume_and_earlier_layers_once(layers):
    """The features, the cost volume and the regulariser's layers before the first adapted one run once per
    sample (in the prefix); the steps' losses and the prediction equal those of the whole model every step."""
    from mvstta.models import build_model
    from mvstta.models._common import CostRegNet

    torch.manual_seed(0)
    model = build_model("mvsnet-cpu").eval()
    scene = textured_plane_scene(views=4, height=64, width=96, seed=2, layout="projection", num_depth=48)
    cfg = config(steps=2, lr=0.05, params=rf"^cost_regularization\.({layers})\.", photo_stages=None, guard=False)
    first = CostRegNet.LAYERS.index(layers.split("|")[0])
    before = [_counting(getattr(model.cost_regularization, n)) for n in CostRegNet.LAYERS[:first]]
    at = _counting(getattr(model.cost_regularization, CostRegNet.LAYERS[first]))
    features = _counting(model.feature)
    fast = _run(TTAWrapper.from_config(model, cfg), scene)
    # the prefix, then the prediction (the whole model at the adapted parameters); the steps resume after it
    assert all(len(c) == 2 for c in before) and len(features) == 2 * 4
    assert len(at) == 2 + 1  # each step's forward and the prediction's
    slow = _run(TTAWrapper.from_config(model, cfg, adapter=_NoSplitProjection()), scene)
    assert fast["tta"]["steps"] == slow["tta"]["steps"] == 2
    torch.testing.assert_close(fast["depth"], slow["depth"], rtol=1e-5, atol=1e-5)
    assert fast["tta"]["loss"] == pytest.approx(slow["tta"]["loss"], rel=1e-5)
    with torch.no_grad():
        own = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
    assert (fast["depth"] - own["depth"]).abs().max() > 0  # the steps changed the depth


def test_truncation_is_offered_only_for_early_stages_of_a_model_that_can_stop():
    from mvstta.models import build_model

    cas = build_model("casmvsnet-cpu")
    assert CascadeAdapter(stages=["stage1"]).truncation(cas) == {"last_stage": 1}
    assert CascadeAdapter(stages=["stage2", "stage1"]).truncation(cas) == {"last_stage": 2}
    assert CascadeAdapter(stages=["stage1", "stage3"]).truncation(cas) is None
    assert CascadeAdapter().truncation(cas) is None  # the final depth is scored
    assert CascadeAdapter(stages=["stage1"]).truncation(TinyMVSNet()) is None  # a model that cannot stop
    assert ExpectationDepth(CascadeAdapter(stages=["stage1"])).truncation(cas) == {"last_stage": 1}
    assert ProjectionAdapter().truncation(build_model("mvsnet-cpu")) is None
    scene = textured_plane_scene(views=3, height=64, width=96, num_depth=48)
    with torch.no_grad():
        whole = cas(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
        part = cas(scene["imgs"], scene["proj_matrices"], scene["depth_values"], last_stage=1)
    assert sorted(part) == ["stage1"] and torch.equal(part["stage1"]["depth"], whole["stage1"]["depth"])
    with pytest.raises(ValueError, match="last_stage must be 1, 2 or 3, got 0"):
        cas(scene["imgs"], scene["proj_matrices"], scene["depth_values"], last_stage=0)


def test_splits_are_offered_only_when_nothing_before_them_adapts():
    from mvstta.models import build_model

    cas, mvs = build_model("casmvsnet-cpu"), build_model("mvsnet-cpu")
    assert CascadeAdapter().split(cas, [n for n, _ in cas.named_parameters()]) is None
    mixed = ["feature.conv0.0.conv.weight", "cost_regularization.2.conv0.conv.weight"]
    assert CascadeAdapter().split(cas, mixed) is None
    assert ProjectionAdapter().split(mvs, [n for n, _ in mvs.named_parameters()]) is None
    assert CascadeAdapter().split(TinyMVSNet(), ["anything"]) is None  # a model that offers none
    scene = textured_plane_scene(views=3, height=64, width=96, num_depth=48)
    with torch.no_grad():
        whole = cas(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
        for stages in (0, 1, 2):
            for cost in (False, True):  # with the next stage's cost volume or without
                pre = cas.compute_prefix(scene["imgs"], scene["proj_matrices"], scene["depth_values"], stages,
                                         cost=cost)
                assert sorted(pre.get("cost", {})) == ([f"stage{stages + 1}"] if cost else [])
                part = cas(scene["imgs"], scene["proj_matrices"], scene["depth_values"], prefix=pre)
                assert torch.equal(part["depth"], whole["depth"]) and torch.equal(part["stage1"]["depth"],
                                                                                   whole["stage1"]["depth"])


def test_a_split_wrapper_called_on_two_scenes_predicts_the_second_as_a_fresh_wrapper_does():
    """What the split computes once belongs to one call: nothing of the first scene is reused for the second."""
    import warnings

    from mvstta.models import load_checkpoint

    model, _ = load_checkpoint("casmvsnet-cpu-baseline")
    scenes = [textured_plane_scene(views=3, height=64, width=96, num_depth=48, seed=s) for s in (1, 2)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tta = TTAWrapper(model, PhotometricConsistencyLoss())
        outs = [tta(s["imgs"], s["proj_matrices"], s["depth_values"]) for s in scenes]
        fresh = TTAWrapper(model, PhotometricConsistencyLoss())(scenes[1]["imgs"], scenes[1]["proj_matrices"],
                                                                 scenes[1]["depth_values"])
    assert tta.adapter.split(model, tta.plan.param_names) is not None  # the split path ran
    assert torch.equal(outs[1]["depth"], fresh["depth"]) and not torch.equal(outs[0]["depth"], outs[1]["depth"])
