"""3-D convolutions on oneDNN with backward passes of their own (``Runtime()``, the wrapper's default at test time;
``MetaAuxTrainer(runtime=Runtime(onednn_forward=True))`` in meta-training).

For one sample on the CPU, PyTorch sends most 3-D convolutions of a cost-volume regulariser with few channels to
its slow unfold path, forward (``aten::slow_conv3d_forward``) and backward (``aten::convolution_backward``); a
``vmap``-batched convolution with a kernel per sample becomes a grouped convolution, which oneDNN runs slowly
with few channels per group. Here a stride-1 convolution with zero padding ``p`` runs as a oneDNN convolution
(`Stride1Conv3d`), and so do its derivatives: the input's gradient is the output's gradient convolved with
the flipped, transposed kernel (the same convolution, padding ``k - 1 - p``), and the kernel's gradient
(`KernelGrad`) is the input convolved with the output's gradient, the input's channels taken as a batch;
the derivatives of that are convolutions again, so second derivatives (meta-training's) follow. Under
``torch.func.vmap`` the samples run one after another where the kernels differ, as one batch where they are
shared.

Test time (`onednn_conv3d`): with ``forward="graph"`` (``Runtime()``, the wrapper's default) each eligible
one-sample ``nn.Conv3d`` runs the forward passes that build a graph (the steps') and their backward passes on
oneDNN, while those without one (plain inference, the guard's last candidate, the prediction) stay PyTorch's,
their outputs equal to the bit; with ``forward="pytorch"`` (``Runtime(onednn_forward=False)``) every forward pass
is PyTorch's own and only the backward passes run through oneDNN (`BackwardOnly`). Meta-training
(``forward="onednn"``): forward and backward on oneDNN, for any batch and inside ``vmap``.

Eligible: CPU, float32, zero padding of at most the kernel's size - 1, stride and dilation 1, one group (at test
time also: one sample, not ``vmap``-batched); every other convolution keeps PyTorch's dispatch.
"""

from __future__ import annotations

import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _conv(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, ...]) -> Tensor:
    """A stride-1 convolution, zero padding ``p``: on oneDNN in float32 (the eligible dtype); PyTorch's in others
    (the same calculus, which the tests check in float64)."""
    if x.dtype != torch.float32:
        return F.conv3d(x, w, b, 1, p)
    return torch.mkldnn_convolution(x.contiguous(), w.contiguous(), b, p, (1, 1, 1), (1, 1, 1), 1)


def _flipped(w: Tensor) -> Tensor:
    """The kernel of the convolution that maps an output's gradient to the input's: ``(C, O, k, k, k)``."""
    return w.transpose(0, 1).flip(2, 3, 4)


def _full(w: Tensor, p: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(k - 1 - q for k, q in zip(w.shape[2:], p))


def _vmapped(fn: type[torch.autograd.Function], info, in_dims, *args, fold: bool = True) -> tuple[Tensor, int]:
    """``fn`` over a ``vmap`` batch of size ``info.batch_size``: with ``fold``, one call on the samples folded into
    the batch when only the first tensor is batched (a shared kernel); else one call per sample."""
    tensors, rest = args[:-1], args[-1:]
    dims = in_dims[:len(tensors)]
    if fold and all(d is None for d in dims[1:]):
        x = tensors[0].movedim(dims[0], 0)
        return fn.apply(x.flatten(0, 1), *tensors[1:], *rest).unflatten(0, (info.batch_size, -1)), 0
    outs = [fn.apply(*[t if d is None else t.select(d, i) for t, d in zip(tensors, dims)], *rest)
            for i in range(info.batch_size)]
    return torch.stack(outs), 0


class Stride1Conv3d(torch.autograd.Function):
    """``(x (N, C, D, H, W), w (O, C, k, k, k), b (O,) or None, p)``: a stride-1 3-D convolution with zero padding
    ``p``; forward and backward on oneDNN."""

    @staticmethod
    def forward(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, int, int]) -> Tensor:
        return _conv(x, w, b, p)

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
            gx = Stride1Conv3d.apply(g, _flipped(w), None, _full(w, ctx.p))
        if ctx.needs_input_grad[1]:
            gw = KernelGrad.apply(x, g, ctx.p)
        if ctx.bias and ctx.needs_input_grad[2]:
            gb = g.sum((0, 2, 3, 4))
        return gx, gw, gb, None

    @staticmethod
    def vmap(info, in_dims, x, w, b, p):
        return _vmapped(Stride1Conv3d, info, in_dims, x, w, b, p)


class KernelGrad(torch.autograd.Function):
    """``(x (N, C, D, H, W), g (N, O, D', H', W'), p)``: the gradient ``(O, C, k, k, k)`` of a stride-1 convolution's
    kernel, ``x`` correlated with ``g`` summed over the batch, on oneDNN; differentiable (second derivatives)."""

    @staticmethod
    def forward(x: Tensor, g: Tensor, p: tuple[int, int, int]) -> Tensor:
        return _conv(x.transpose(0, 1), g.transpose(0, 1), None, p).transpose(0, 1)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, g, p = inputs
        ctx.save_for_backward(x, g)
        ctx.p = p

    @staticmethod
    def backward(ctx, gw: Tensor):
        x, g = ctx.saved_tensors
        dx = dg = None
        if ctx.needs_input_grad[0]:  # the input's gradient of the convolution with kernel gw
            dx = Stride1Conv3d.apply(g, _flipped(gw), None, _full(gw, ctx.p))
        if ctx.needs_input_grad[1]:
            dg = Stride1Conv3d.apply(x, gw, None, ctx.p)
        return dx, dg, None

    @staticmethod
    def vmap(info, in_dims, x, g, p):  # never folded: the kernel's gradient sums over its batch
        return _vmapped(KernelGrad, info, in_dims, x, g, p, fold=False)


class BackwardOnly(Stride1Conv3d):
    """The same convolution with its forward pass as PyTorch dispatches it and `Stride1Conv3d`'s backward."""

    @staticmethod
    def forward(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, int, int]) -> Tensor:
        return F.conv3d(x, w, b, 1, p)

    @staticmethod
    def vmap(info, in_dims, x, w, b, p):
        return _vmapped(BackwardOnly, info, in_dims, x, w, b, p)


def stride1_conv3d(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, ...]) -> Tensor:
    return Stride1Conv3d.apply(x, w, b, tuple(p))


def _on_cpu(conv: nn.Conv3d, x: Tensor) -> bool:
    """Whether ``x`` is a float32 5-D input on the CPU for a zero-padded ``conv``."""
    return (x.device.type == "cpu" and x.dtype == torch.float32 and x.dim() == 5
            and conv.padding_mode == "zeros" and not isinstance(conv.padding, str))


def _stride1_kernel(conv: nn.Conv3d, w: Tensor) -> bool:
    return (tuple(conv.stride) == (1, 1, 1) and tuple(conv.dilation) == (1, 1, 1) and conv.groups == 1
            and all(p <= k - 1 for p, k in zip(conv.padding, w.shape[2:])))


def one_sample(conv: nn.Conv3d, x: Tensor) -> bool:
    """Whether ``x`` is one float32 sample on the CPU, not ``vmap``-batched, for a zero-padded ``conv``."""
    return _on_cpu(conv, x) and x.shape[0] == 1 and not torch._C._functorch.is_batchedtensor(x)


def stride1(conv: nn.Conv3d, x: Tensor, w: Tensor) -> bool:
    """Whether ``conv`` at ``x`` is eligible at test time (see the module's docstring)."""
    return one_sample(conv, x) and _stride1_kernel(conv, w)


def conv_forward(conv: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None,
                 otherwise: Callable | None = None, graph_forward: bool = False) -> Tensor:
    """``nn.Conv3d._conv_forward`` with its backward pass on oneDNN where eligible at test time, and with
    ``graph_forward`` its forward pass too while autograd records; elsewhere ``otherwise`` (default:
    ``nn.Conv3d``'s own)."""
    if stride1(conv, input, weight):
        fn = Stride1Conv3d if graph_forward and torch.is_grad_enabled() else BackwardOnly
        return fn.apply(input.contiguous(), weight.contiguous(), bias, tuple(conv.padding))
    return (otherwise or nn.Conv3d._conv_forward)(conv, input, weight, bias)


def graph_conv_forward(conv: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """`conv_forward` with the forward passes that build a graph on oneDNN."""
    return conv_forward(conv, input, weight, bias, graph_forward=True)


def forward_and_backward(conv: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """``nn.Conv3d._conv_forward`` forward and backward on oneDNN where eligible (any batch, ``vmap`` too)."""
    if _on_cpu(conv, input) and _stride1_kernel(conv, weight):
        return Stride1Conv3d.apply(input, weight, bias, tuple(conv.padding))
    return nn.Conv3d._conv_forward(conv, input, weight, bias)


#: where the forward passes of the convolutions `onednn_conv3d` patches run
Forward = Literal["pytorch", "graph", "onednn"]
_FORWARDS = {"pytorch": conv_forward, "graph": graph_conv_forward, "onednn": forward_and_backward}


@contextmanager
def onednn_conv3d(model: nn.Module, enabled: bool = True, forward: Forward = "pytorch") -> Iterator[None]:
    """Inside: every ``nn.Conv3d`` of ``model`` that runs ``nn.Conv3d``'s own convolution differentiates through
    oneDNN where eligible, its forward pass as ``forward`` says: ``"pytorch"`` as PyTorch dispatches it,
    ``"graph"`` on oneDNN while autograd records (one sample), ``"onednn"`` on oneDNN (any batch, ``vmap`` too);
    afterwards (also after an exception) each is as it was."""
    if forward not in _FORWARDS:
        raise ValueError(f"forward must be one of {sorted(_FORWARDS)}, got {forward!r}")
    patched = [m for m in model.modules() if enabled and isinstance(m, nn.Conv3d)
               and type(m)._conv_forward is nn.Conv3d._conv_forward and "_conv_forward" not in vars(m)]
    for m in patched:
        m._conv_forward = types.MethodType(_FORWARDS[forward], m)
    try:
        yield
    finally:
        for m in patched:
            del m._conv_forward
