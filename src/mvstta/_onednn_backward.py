"""The adaptation steps' backward passes through 3-D convolutions on oneDNN (private; ``TTAConfig.onednn_backward``).

For one sample on the CPU, PyTorch sends most 3-D convolutions of a cost-volume regulariser with few channels to
its slow unfold path, forward (``aten::slow_conv3d_forward``) and backward (``aten::convolution_backward``). Plain
inference has no backward pass, so inside an adapting call each eligible ``nn.Conv3d`` keeps PyTorch's own forward
pass (its outputs equal to the bit) and differentiates through oneDNN convolutions instead: the input's gradient
is the output's gradient convolved with the flipped, transposed kernel (a stride-1 convolution on oneDNN), and the
kernel's gradient is the input convolved with the output's gradient, the input's channels taken as a batch, so that
PyTorch sends it to oneDNN. Both are ordinary differentiable operations, so second derivatives follow.

Eligible: CPU, float32, one sample, zero padding of at most the kernel's size - 1, stride and dilation 1, one
group, not ``vmap``-batched; every other convolution keeps PyTorch's dispatch.
"""

from __future__ import annotations

import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Stride1Conv3d(torch.autograd.Function):
    """A stride-1 3-D convolution of one sample with zero padding ``p``; forward and backward on oneDNN."""

    @staticmethod
    def forward(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, int, int]) -> Tensor:
        return torch.mkldnn_convolution(x, w, b, p, (1, 1, 1), (1, 1, 1), 1)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, w, b, p = inputs
        ctx.save_for_backward(x, w)
        ctx.p, ctx.bias = p, b is not None

    @staticmethod
    def backward(ctx, g: Tensor):
        x, w = ctx.saved_tensors
        g = g.contiguous()
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            flipped = w.transpose(0, 1).flip(2, 3, 4)
            gx = stride1_conv3d(g, flipped, None, tuple(k - 1 - p for k, p in zip(w.shape[2:], ctx.p)))
        if ctx.needs_input_grad[1]:  # (C, 1, ...) convolved with (O, 1, ...): (C, O, k, k, k)
            gw = F.conv3d(x.transpose(0, 1), g.transpose(0, 1), padding=ctx.p).transpose(0, 1)
        if ctx.bias and ctx.needs_input_grad[2]:
            gb = g.sum((0, 2, 3, 4))
        return gx, gw, gb, None


class BackwardOnly(Stride1Conv3d):
    """The same convolution with its forward pass as PyTorch dispatches it and :class:`Stride1Conv3d`'s backward."""

    @staticmethod
    def forward(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, int, int]) -> Tensor:
        return F.conv3d(x, w, b, 1, p)


def stride1_conv3d(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, ...]) -> Tensor:
    return Stride1Conv3d.apply(x.contiguous(), w.contiguous(), b, tuple(p))


def one_sample(conv: nn.Conv3d, x: Tensor) -> bool:
    """Whether ``x`` is one float32 sample on the CPU, not ``vmap``-batched, for a zero-padded ``conv``."""
    return (x.device.type == "cpu" and x.dtype == torch.float32 and x.dim() == 5 and x.shape[0] == 1
            and conv.padding_mode == "zeros" and not isinstance(conv.padding, str)
            and not torch._C._functorch.is_batchedtensor(x))


def stride1(conv: nn.Conv3d, x: Tensor, w: Tensor) -> bool:
    """Whether ``conv`` at ``x`` is eligible (see the module's docstring)."""
    return (one_sample(conv, x) and tuple(conv.stride) == (1, 1, 1) and tuple(conv.dilation) == (1, 1, 1)
            and conv.groups == 1 and all(p <= k - 1 for p, k in zip(conv.padding, w.shape[2:])))


def conv_forward(conv: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None,
                 otherwise: Callable | None = None) -> Tensor:
    """``nn.Conv3d._conv_forward`` with its backward pass on oneDNN where eligible; elsewhere ``otherwise``
    (default: ``nn.Conv3d``'s own)."""
    if stride1(conv, input, weight):
        return BackwardOnly.apply(input.contiguous(), weight.contiguous(), bias, tuple(conv.padding))
    return (otherwise or nn.Conv3d._conv_forward)(conv, input, weight, bias)


@contextmanager
def onednn_backward(model: nn.Module, enabled: bool = True) -> Iterator[None]:
    """Inside: every ``nn.Conv3d`` of ``model`` that runs ``nn.Conv3d``'s own convolution differentiates through
    oneDNN where eligible; afterwards (also after an exception) each is as it was."""
    patched = [m for m in model.modules() if enabled and isinstance(m, nn.Conv3d)
               and type(m)._conv_forward is nn.Conv3d._conv_forward and "_conv_forward" not in vars(m)]
    for m in patched:
        m._conv_forward = types.MethodType(conv_forward, m)
    try:
        yield
    finally:
        for m in patched:
            del m._conv_forward
