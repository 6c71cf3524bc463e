"""TTAWrapper(onednn_forward=True): inside an adapting call, the forward passes that build a graph (the steps') run
the eligible nn.Conv3d layers on oneDNN; those without a graph (plain inference, the guard's last candidate, the
prediction) stay PyTorch's to the bit; the steps equal onednn_backward's to float rounding."""

import pytest
import torch
from torch import nn

from mvstta import PhotometricConsistencyLoss, Runtime, TTAConfig, TTAWrapper
from mvstta.adapters import CascadeAdapter
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import CasMVSNet
from mvstta.onednn_conv3d import onednn_conv3d

from ._toys import config
from .test_onednn_backward import _counts, _ops, toy_runs


def test_graph_forward_runs_on_onednn_while_autograd_records_and_stays_pytorchs_without():
    torch.manual_seed(0)
    conv = nn.Conv3d(8, 4, 3, padding=1)
    x = torch.randn(1, 8, 8, 12, 16, requires_grad=True)  # PyTorch's slow path for one sample
    y = conv(x)
    gx, gw = torch.autograd.grad(y.square().sum(), [x, conv.weight])
    with torch.no_grad():
        plain = conv(x)
    with onednn_conv3d(conv, forward="graph"):
        with torch.no_grad():
            assert torch.equal(conv(x), plain)  # no graph: PyTorch's convolution, to the bit
            ops = _ops(lambda: conv(x))
        assert "aten::slow_conv3d_forward" in ops and "aten::mkldnn_convolution" not in ops
        recorded = _ops(lambda: conv(x).sum().backward())
        ours = conv(x)
        ogx, ogw = torch.autograd.grad(ours.square().sum(), [x, conv.weight])
    assert "aten::mkldnn_convolution" in recorded
    assert not recorded & {"aten::slow_conv3d_forward", "aten::convolution_backward"}
    torch.testing.assert_close(ours, y, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ogx, gx, rtol=1e-4, atol=1e-5 * float(gx.abs().max()))
    torch.testing.assert_close(ogw, gw, rtol=1e-4, atol=1e-5 * float(gw.abs().max()))
    assert "_conv_forward" not in vars(conv)
    with pytest.raises(ValueError, match="forward must be one of \\['graph', 'onednn', 'pytorch'\\], got 'yes'"), \
            onednn_conv3d(conv, forward="yes"):
        pass


def test_the_wrapper_moves_the_steps_forward_passes_and_takes_the_same_steps_to_rounding():
    # unguarded steps: with the guard, rounding can flip a decision near its threshold (measured on the pages)
    model, s, runs, by_name = toy_runs(config(steps=3, lr=0.05, model_views=3, guard=False),
                                       **{str(flag): {"onednn_backward": True, "onednn_forward": flag}
                                          for flag in (False, True)})
    outs, counts = {f: runs[str(f)] for f in (False, True)}, {f: by_name[str(f)] for f in (False, True)}
    # the steps' forward passes left PyTorch's slow path; the prediction's (and the guard's last candidate's)
    # stayed on it
    moved = counts[False]["aten::slow_conv3d_forward"] - counts[True]["aten::slow_conv3d_forward"]
    assert 0 < moved < counts[False]["aten::slow_conv3d_forward"]
    with torch.no_grad():
        plain = model(s["imgs"][:, :3] * 0.8, {k: v[:, :3] for k, v in s["proj_matrices"].items()},
                      s["depth_values"])
    assert counts[True]["aten::slow_conv3d_forward"] >= _counts(lambda: model(
        s["imgs"][:, :3], {k: v[:, :3] for k, v in s["proj_matrices"].items()}, s["depth_values"]))[
        "aten::slow_conv3d_forward"]
    fast, ref = outs[True], outs[False]
    assert fast["tta"]["steps"] == ref["tta"]["steps"] == 3
    assert fast["tta"]["loss"] == pytest.approx(ref["tta"]["loss"], rel=1e-4)
    torch.testing.assert_close(fast["depth"], ref["depth"], rtol=1e-4, atol=1e-3)
    assert not torch.equal(fast["depth"], plain["depth"])  # it did adapt


def test_steps_zero_predicts_as_plain_inference_to_the_bit():
    torch.manual_seed(0)
    model = CasMVSNet(ndepths=(8, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4)).eval()
    s = textured_plane_scene(views=4, height=32, width=64, seed=3)
    tta = TTAWrapper.from_config(model, TTAConfig(steps=0, model_views=3), PhotometricConsistencyLoss(top_k=2),
                                 adapter=CascadeAdapter(), runtime=Runtime(onednn_forward=True))
    out = tta(s["imgs"], s["proj_matrices"], s["depth_values"])
    with torch.no_grad():
        plain = model(s["imgs"][:, :3], {k: v[:, :3] for k, v in s["proj_matrices"].items()}, s["depth_values"])
    assert torch.equal(out["depth"], plain["depth"])


def test_eval_option():
    from mvstta.cli import build_parser
    from mvstta.cli._settings import describe_settings, runtime_options, tta_settings

    argv = ["eval", "--data", "D", "--checkpoint", "C", "--out", "O", "--onednn-forward"]
    args = build_parser().parse_args(argv)
    assert runtime_options(args) == Runtime(onednn_backward=True, onednn_forward=True)
    cfg, sources = tta_settings(args, {"tta": TTAConfig(steps=2).to_dict()})
    assert "onednn_forward=True (runtime)" in describe_settings(cfg, sources, runtime_options(args))
    with pytest.raises(ValueError, match="onednn_forward must be True or False, got 'no'"):
        Runtime(onednn_forward="no")


def test_a_settings_cache_key_is_the_same_as_before_the_options_left_the_config():
    import hashlib
    import json

    from ._toys import benchmark_module

    page = benchmark_module("adaptation_page")
    cfg = TTAConfig(steps=3, max_step=0.006)
    # the key of a setting cached while onednn_backward was a field, before onednn_forward, adapt_depths and
    # adapt_crop existed and while the guard's fields were fields of the config
    older = {**{k: v for k, v in cfg.to_dict().items() if k not in ("guard", "adapt_depths", "adapt_crop")},
             "guard": True,
             "backtracks": 3, "backtrack_factor": 0.5, "max_coverage_drop": 0.01, "sufficient_decrease": 0.0,
             "onednn_backward": True}
    key = hashlib.sha1(json.dumps(older, sort_keys=True).encode()).hexdigest()[:10]
    assert page.setting_key(cfg, {"onednn_backward": True}) == key
    assert page.setting_key(cfg, {"onednn_backward": True, "onednn_forward": True}) != key
    assert page.setting_key(cfg) != key  # no runtime options: PyTorch's backward passes
    assert page.describe(cfg, {"onednn_backward": True, "onednn_forward": True}).endswith(
        "the 3-D convolutions' backward passes on oneDNN, the steps' forward passes on oneDNN")


def test_the_benchmarks_flat_form_of_a_config_reads_back_as_the_config():
    from mvstta import Guard

    from ._toys import benchmark_module

    page = benchmark_module("adaptation_page")
    for cfg in (TTAConfig(), TTAConfig(steps=2, guard=None),
                TTAConfig(guard=Guard(backtracks=6, max_coverage_drop=None))):
        assert page.config_of(page.flat_config(cfg)) == cfg
    assert page.flat_config(TTAConfig(guard=None))["guard"] is False
    # a setting named flat, today's defaults for what it does not name
    assert page.config_of({"steps": 2, "backtracks": 6}) == TTAConfig(steps=2, guard=Guard(backtracks=6))
    assert page.config_of({"guard": False, "backtracks": 6}).guard is None
