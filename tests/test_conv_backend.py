"""The conv-backend benchmark's switch (benchmarks/conv_backend.py): oneDNN for 3-D convolutions computes the same
convolution, differentiably, and only where it is switched on."""

import pytest
import torch
from torch import nn
from torch.profiler import profile

from ._toys import benchmark_module


@pytest.fixture
def backend():
    module = benchmark_module("conv_backend")
    module.one_dnn_conv3d(False)
    original = nn.Conv3d._conv_forward
    yield module
    module.one_dnn_conv3d(False)
    assert nn.Conv3d._conv_forward is original


def _ops(fn) -> set[str]:
    with profile() as prof:
        fn()
    return {e.key for e in prof.key_averages()}


def test_one_dnn_is_the_same_convolution_with_the_same_gradients(backend):
    torch.manual_seed(0)
    conv = nn.Conv3d(8, 16, 3, stride=2, padding=1)
    x = torch.randn(1, 8, 16, 12, 16, requires_grad=True)
    results = []
    for on in (False, True):
        backend.one_dnn_conv3d(on)
        y = conv(x)
        gx, gw = torch.autograd.grad(y.square().sum(), [x, conv.weight], create_graph=True)
        (ggw,) = torch.autograd.grad(gx.square().sum(), [conv.weight])  # second order, as meta-training needs
        results.append([t.detach() for t in (y, gx, gw, ggw)])
    for default, one_dnn in zip(*results):
        assert torch.allclose(one_dnn, default, rtol=1e-4, atol=1e-4 * float(default.abs().max()))


def test_dispatch_where_switched_on_and_nowhere_else(backend):
    conv = nn.Conv3d(8, 8, 3, padding=1, bias=False)
    x = torch.randn(1, 8, 16, 12, 16)  # batch x channels x D x H = 1,536 < 20,480: PyTorch's unfold path
    with torch.no_grad():
        assert "aten::slow_conv3d_forward" in _ops(lambda: conv(x))
        backend.one_dnn_conv3d(True)
        on = _ops(lambda: conv(x))
        assert "aten::mkldnn_convolution" in on and "aten::slow_conv3d_forward" not in on
        circular = nn.Conv3d(8, 8, 3, padding=1, padding_mode="circular")
        assert "aten::mkldnn_convolution" not in _ops(lambda: circular(x))  # not "zeros": PyTorch's own path
        double = conv.double()
        assert "aten::mkldnn_convolution" not in _ops(lambda: double(x.double()))


def test_vmap_keeps_pytorch_dispatch(backend):
    conv = nn.Conv3d(4, 4, 3, padding=1)
    xs = torch.randn(3, 1, 4, 6, 6, 6)
    backend.one_dnn_conv3d(True)
    with torch.no_grad():
        batched = torch.func.vmap(conv)(xs)
        looped = torch.stack([conv(x) for x in xs])
    assert torch.allclose(batched, looped, atol=1e-5)
