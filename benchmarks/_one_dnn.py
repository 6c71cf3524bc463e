"""``nn.Conv3d`` on oneDNN for one sample on the CPU (``conv_backend.py``'s backends), switched in this process.

*default*: as PyTorch dispatches it. *oneDNN backward*: the forward pass as PyTorch dispatches it (plain inference
unchanged, to the bit), the backward pass of the stride-1 convolutions as in *oneDNN forward and backward* below:
what adaptation alone could use, since plain inference has no backward pass. *oneDNN forward*: the forward pass
through ``torch.mkldnn_convolution``, the backward pass as PyTorch dispatches it (``aten::convolution_backward``).
*oneDNN forward and backward*: besides, the convolutions of stride 1 (dilation 1, one group) differentiate through
oneDNN convolutions too (:class:`_Stride1Conv3d`): the input's gradient is the output's gradient convolved with the
flipped, transposed kernel, and the kernel's gradient is the input convolved with the output's gradient, the input's
channels taken as a batch, so that PyTorch sends it to oneDNN. Both are ordinary differentiable operations, so
second derivatives follow. Strided convolutions keep PyTorch's backward pass there; other devices, dtypes, padding
modes, batches of more than one sample and ``vmap``-batched inputs keep PyTorch's dispatch in every backend.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

BACKENDS = ["default", "oneDNN backward", "oneDNN forward", "oneDNN forward and backward"]
_DEFAULT: list = []  # nn.Conv3d._conv_forward before use_backend replaced it


class _Stride1Conv3d(torch.autograd.Function):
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


class _BackwardOnly(_Stride1Conv3d):
    """The same convolution with its forward pass as PyTorch dispatches it and :class:`_Stride1Conv3d`'s backward."""

    @staticmethod
    def forward(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, int, int]) -> Tensor:
        return F.conv3d(x, w, b, 1, p)


def stride1_conv3d(x: Tensor, w: Tensor, b: Tensor | None, p: tuple[int, ...]) -> Tensor:
    return _Stride1Conv3d.apply(x.contiguous(), w.contiguous(), b, tuple(p))


def _eligible(conv: nn.Conv3d, x: Tensor) -> bool:
    return (x.device.type == "cpu" and x.dtype == torch.float32 and x.dim() == 5 and x.shape[0] == 1
            and conv.padding_mode == "zeros" and not isinstance(conv.padding, str)
            and not torch._C._functorch.is_batchedtensor(x))


def _forward_only(self: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    if _eligible(self, input):
        return torch.mkldnn_convolution(input.contiguous(), weight.contiguous(), bias, self.padding, self.stride,
                                        self.dilation, self.groups)
    return _DEFAULT[0](self, input, weight, bias)


def _stride1(conv: nn.Conv3d, x: Tensor, w: Tensor) -> bool:
    return (_eligible(conv, x) and tuple(conv.stride) == (1, 1, 1) and tuple(conv.dilation) == (1, 1, 1)
            and conv.groups == 1 and all(p <= k - 1 for p, k in zip(conv.padding, w.shape[2:])))


def _forward_and_backward(self: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    if _stride1(self, input, weight):
        return stride1_conv3d(input, weight, bias, self.padding)
    return _forward_only(self, input, weight, bias)


def _backward_only(self: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    if _stride1(self, input, weight):
        return _BackwardOnly.apply(input.contiguous(), weight.contiguous(), bias, tuple(self.padding))
    return _DEFAULT[0](self, input, weight, bias)


def use_backend(name: str) -> None:
    """Every ``nn.Conv3d`` of this process dispatched by the backend ``name`` of :data:`BACKENDS`."""
    if not _DEFAULT:
        _DEFAULT.append(nn.Conv3d._conv_forward)
    nn.Conv3d._conv_forward = dict(zip(BACKENDS, [_DEFAULT[0], _backward_only, _forward_only,
                                                  _forward_and_backward]))[name]
