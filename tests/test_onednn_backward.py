"""TTAWrapper(onednn_backward=True): inside an adapting call, the eligible nn.Conv3d layers keep PyTorch's forward
pass to the bit and differentiate through oneDNN convolutions, with the gradients of PyTorch's own path; outside
it (and after an error) every layer is as it was."""

import re

import pytest
import torch
from torch import nn

from mvstta import PhotometricConsistencyLoss, Runtime, TTAConfig, TTAWrapper
from mvstta.adapters import CascadeAdapter
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import CasMVSNet
from mvstta.onednn_conv3d import onednn_conv3d

from ._toys import config, op_counts


def _ops(fn) -> set[str]:
    return set(_counts(fn))


def _counts(fn) -> dict[str, int]:
    return op_counts(fn)


def _run(conv, x):
    y = conv(x)
    gx, gw, gb = torch.autograd.grad((y.square() * torch.linspace(0, 1, y.numel()).view_as(y)).sum(),
                                     [x, conv.weight, conv.bias])
    return y.detach(), gx, gw, gb


def test_forward_equal_to_the_bit_gradients_equal_to_rounding_backward_on_onednn():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv3d(8, 4, 3, padding=1), nn.ReLU(), nn.Conv3d(4, 4, 3, padding=1))
    conv = model[0]
    x = torch.randn(1, 8, 8, 12, 16, requires_grad=True)  # 1 x 8 x 8 x 12 < 20,480: PyTorch's slow path
    default = _run(conv, x)
    with onednn_conv3d(model):
        assert all("_conv_forward" in vars(m) for m in (model[0], model[2]))
        ours = _run(conv, x)
        with torch.no_grad():
            assert torch.equal(conv(x), default[0])  # plain inference: the same convolution
        ops = _ops(lambda: conv(x).sum().backward())
    assert torch.equal(ours[0], default[0])
    for a, b in zip(ours[1:], default[1:]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))
    assert "aten::slow_conv3d_forward" in ops and "aten::mkldnn_convolution" in ops
    assert "aten::convolution_backward" not in ops
    assert not any("_conv_forward" in vars(m) for m in model.modules())
    assert "aten::convolution_backward" in _ops(lambda: conv(x).sum().backward())  # as before, outside


def test_ineligible_layers_keep_pytorchs_backward_and_an_error_restores_every_layer():
    strided = nn.Conv3d(4, 4, 3, stride=2, padding=1)
    x = torch.randn(1, 4, 8, 8, 8, requires_grad=True)
    with onednn_conv3d(strided):
        assert "aten::convolution_backward" in _ops(lambda: strided(x).sum().backward())
        double = nn.Conv3d(4, 4, 3, padding=1).double()
        with onednn_conv3d(double):
            assert "aten::convolution_backward" in _ops(lambda: double(x.double()).sum().backward())
    with pytest.raises(RuntimeError, match="inside"), onednn_conv3d(strided):
        raise RuntimeError("inside")
    assert "_conv_forward" not in vars(strided)
    with onednn_conv3d(strided, enabled=False):
        assert "_conv_forward" not in vars(strided)


def toy_runs(cfg: TTAConfig, **runtimes: dict):
    """A small CasMVSNet's scene adapted with ``cfg`` and each set of the wrapper's runtime options: ``(model,
    scene, outputs, op counts)`` by name; every layer is as it was after each call."""
    torch.manual_seed(0)
    model = CasMVSNet(ndepths=(8, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4)).eval()
    s = textured_plane_scene(views=4, height=32, width=64, seed=3)
    args = (s["imgs"] * 0.8, s["proj_matrices"], s["depth_values"])
    outs, counts = {}, {}
    for name, runtime in runtimes.items():
        tta = TTAWrapper.from_config(model, cfg, PhotometricConsistencyLoss(top_k=2), adapter=CascadeAdapter(),
                                     runtime=Runtime(**runtime))
        counts[name] = _counts(lambda t=tta, n=name: outs.__setitem__(n, t(*args)))
        assert not any("_conv_forward" in vars(m) for m in model.modules())
    return model, s, outs, counts


def test_the_wrapper_takes_the_same_steps_and_predicts_the_same_depth_to_rounding():
    _, _, runs, by_name = toy_runs(config(steps=3, lr=0.05, model_views=3),
                                   **{str(flag): {"onednn_backward": flag, "onednn_forward": False}
                                      for flag in (False, True)})
    outs, counts = {f: runs[str(f)] for f in (False, True)}, {f: by_name[str(f)] for f in (False, True)}
    # each stride-1 3-D layer's backward pass became two oneDNN convolutions (the input's and the kernel's
    # gradients), as many as PyTorch's backward passes fewer; the forward passes stayed on PyTorch's path
    moved = counts[False]["aten::convolution_backward"] - counts[True]["aten::convolution_backward"]
    onednn = counts[True]["aten::mkldnn_convolution"] - counts[False].get("aten::mkldnn_convolution", 0)
    assert moved > 0 and onednn == 2 * moved and counts[True]["aten::conv3d"] == counts[False]["aten::conv3d"]
    assert counts[True]["aten::slow_conv3d_forward"] == counts[False]["aten::slow_conv3d_forward"]
    plain, fast = outs[False], outs[True]
    assert fast["tta"]["steps"] == plain["tta"]["steps"] >= 1
    assert fast["tta"]["rejected"] == plain["tta"]["rejected"]
    assert fast["tta"]["loss"] == pytest.approx(plain["tta"]["loss"], rel=1e-4)
    torch.testing.assert_close(fast["depth"], plain["depth"], rtol=1e-4, atol=1e-3)


def test_a_runtime_option_of_the_wrapper_not_a_field_of_the_recipe():
    model = CasMVSNet(ndepths=(8, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4)).eval()
    # the defaults; nothing changes off the CPU
    assert TTAWrapper(model).runtime == Runtime(onednn_backward=True, onednn_forward=True)
    off = Runtime(onednn_backward=False, onednn_forward=False)
    assert TTAWrapper(model, runtime=off).runtime.onednn_backward is False
    assert TTAWrapper.from_checkpoint("casmvsnet-cpu-meta", runtime=off).runtime.onednn_backward is False
    assert "onednn_backward" not in TTAConfig().to_dict()
    with pytest.raises(ValueError, match="Runtime: onednn_backward must be True or False, got 1"):
        Runtime(onednn_backward=1)
    with pytest.raises(ValueError, match="runtime must be a Runtime, got dict"):
        TTAWrapper(model, runtime={"onednn_backward": False})
    # given where the recipe's fields go, a runtime option is named with where it belongs
    for where in (lambda: TTAConfig.from_dict({}, onednn_backward=True),
                  lambda: TTAWrapper(model, onednn_backward=False)):
        with pytest.raises(ValueError, match=re.escape("onednn_backward: how the steps run, not part of the recipe "
                                                       "a TTAConfig holds; pass runtime=Runtime(onednn_backward=")):
            where()
    # a config saved while it was a field (the shipped meta checkpoint's) reads back without it
    stored = {**TTAConfig(steps=2).to_dict(), "onednn_backward": True, "onednn_forward": False}
    assert TTAConfig.from_dict(stored) == TTAConfig(steps=2)


def test_eval_option_sets_the_wrappers_runtime_option():
    from mvstta.cli import build_parser
    from mvstta.cli._settings import describe_settings, runtime_options, tta_settings

    ckpt = {"tta": config(steps=2).to_dict()}
    argv = ["eval", "--data", "D", "--checkpoint", "C", "--out", "O"]
    args = build_parser().parse_args(argv)
    assert runtime_options(args) == Runtime(onednn_backward=True, onednn_forward=True)
    off = build_parser().parse_args([*argv, "--no-onednn-backward", "--no-onednn-forward"])
    assert runtime_options(off) == Runtime(onednn_backward=False, onednn_forward=False)
    stored, sources = tta_settings(off, ckpt)
    assert stored == TTAConfig.from_dict(ckpt["tta"])  # the recipe is the checkpoint's
    assert "onednn_backward=False (runtime)" in describe_settings(stored, sources, runtime_options(off))
