"""The conv-backend benchmark's backends (benchmarks/_one_dnn.py): each computes the same convolution with the same
first and second derivatives as PyTorch's own path, on the ops it names, and only where it is switched on."""

import pytest
import torch
from torch import nn

from ._toys import benchmark_module, op_counts


@pytest.fixture
def one_dnn():
    module = benchmark_module("_one_dnn")
    module.use_backend("default")
    original = nn.Conv3d._conv_forward
    yield module
    module.use_backend("default")
    assert nn.Conv3d._conv_forward is original


def _ops(fn) -> set[str]:
    return set(op_counts(fn))


def _derivatives(conv: nn.Conv3d, x: torch.Tensor) -> list[torch.Tensor]:
    y = conv(x)
    gx, gw, gb = torch.autograd.grad((y.square() * torch.linspace(0, 1, y.numel()).view_as(y)).sum(),
                                     [x, conv.weight, conv.bias], create_graph=True)
    (ggw,) = torch.autograd.grad(gx.square().sum() + gw.square().sum(), [conv.weight])  # as meta-training needs
    return [t.detach() for t in (y, gx, gw, gb, ggw)]


@pytest.mark.parametrize("stride", [1, 2])
def test_every_backend_is_the_same_convolution_with_the_same_derivatives(one_dnn, stride):
    torch.manual_seed(0)
    conv = nn.Conv3d(8, 4, 3, stride=stride, padding=1)
    x = torch.randn(1, 8, 8, 12, 16, requires_grad=True)
    results = {}
    for name in one_dnn.BACKENDS:
        one_dnn.use_backend(name)
        results[name] = _derivatives(conv, x)
    for name in one_dnn.BACKENDS[1:]:
        for default, other in zip(results["default"], results[name]):
            assert torch.allclose(other, default, rtol=1e-4, atol=1e-5 * float(default.abs().max()))


def test_each_backend_runs_on_the_ops_it_names(one_dnn):
    conv = nn.Conv3d(8, 8, 3, padding=1)
    x = torch.randn(1, 8, 16, 12, 16, requires_grad=True)  # batch x channels x D x H = 1,536 < 20,480

    def forward_backward():
        conv(x).sum().backward()

    ops = {}
    for name in one_dnn.BACKENDS:
        one_dnn.use_backend(name)
        ops[name] = _ops(forward_backward)
    assert {"aten::slow_conv3d_forward", "aten::convolution_backward"} <= ops["default"]
    assert "aten::mkldnn_convolution" not in ops["default"]
    assert "aten::mkldnn_convolution" in ops["oneDNN forward"] and "aten::slow_conv3d_forward" not in ops[
        "oneDNN forward"]
    assert "aten::convolution_backward" in ops["oneDNN forward"]  # its backward stays PyTorch's
    backward = ops["oneDNN backward"]  # PyTorch's forward, oneDNN's backward
    assert "aten::slow_conv3d_forward" in backward and "aten::mkldnn_convolution" in backward
    assert "aten::convolution_backward" not in backward
    both = ops["oneDNN forward and backward"]
    assert "aten::mkldnn_convolution" in both
    assert not both & {"aten::slow_conv3d_forward", "aten::convolution_backward"}


def test_what_is_not_eligible_keeps_pytorch_dispatch(one_dnn):
    one_dnn.use_backend("oneDNN forward and backward")
    x = torch.randn(1, 4, 6, 8, 8)
    with torch.no_grad():
        circular = nn.Conv3d(4, 4, 3, padding=1, padding_mode="circular")
        assert "aten::mkldnn_convolution" not in _ops(lambda: circular(x))
        double = nn.Conv3d(4, 4, 3, padding=1).double()
        assert "aten::mkldnn_convolution" not in _ops(lambda: double(x.double()))
        conv = nn.Conv3d(4, 4, 3, padding=1)
        xs = torch.randn(3, 1, 4, 6, 6, 6)
        assert torch.allclose(torch.func.vmap(conv)(xs), torch.stack([conv(v) for v in xs]), atol=1e-5)


def test_onednn_backward_leaves_every_forward_pass_equal_to_the_bit(one_dnn):
    """Plain inference (no graph) and the forward pass of an adapting step are PyTorch's own."""
    torch.manual_seed(1)
    conv = nn.Conv3d(8, 4, 3, padding=1)
    x = torch.randn(1, 8, 8, 12, 16, requires_grad=True)
    outs = {}
    for name in ("default", "oneDNN backward"):
        one_dnn.use_backend(name)
        with torch.no_grad():
            outs[name, "no graph"] = conv(x)
        outs[name, "graph"] = conv(x).detach()
    for mode in ("no graph", "graph"):
        assert torch.equal(outs["oneDNN backward", mode], outs["default", mode])
