"""``nn.Conv3d`` on oneDNN for one sample on the CPU (``conv_backend.py``'s backends), switched in this process.

*default*: as PyTorch dispatches it. *oneDNN backward*: the forward pass as PyTorch dispatches it (plain inference
unchanged, to the bit), the backward pass of the stride-1 convolutions as in *oneDNN forward and backward* below:
what adaptation alone could use, since plain inference has no backward pass. *oneDNN forward*: the forward pass
through ``torch.mkldnn_convolution``, the backward pass as PyTorch dispatches it (``aten::convolution_backward``).
*oneDNN forward and backward*: besides, the convolutions of stride 1 (dilation 1, one group) differentiate through
oneDNN convolutions too (``mvstta.onednn_conv3d``): the input's gradient is the output's gradient convolved with the
flipped, transposed kernel, and the kernel's gradient is the input convolved with the output's gradient, the input's
channels taken as a batch, so that PyTorch sends it to oneDNN. Both are ordinary differentiable operations, so
second derivatives follow. Strided convolutions keep PyTorch's backward pass there; other devices, dtypes, padding
modes, batches of more than one sample and ``vmap``-batched inputs keep PyTorch's dispatch in every backend.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mvstta.onednn_conv3d import conv_forward, one_sample, stride1, stride1_conv3d

BACKENDS = ["default", "oneDNN backward", "oneDNN forward", "oneDNN forward and backward"]
_DEFAULT: list = []  # nn.Conv3d._conv_forward before use_backend replaced it


def _forward_only(self: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    if one_sample(self, input):
        return torch.mkldnn_convolution(input.contiguous(), weight.contiguous(), bias, self.padding, self.stride,
                                        self.dilation, self.groups)
    return _DEFAULT[0](self, input, weight, bias)


def _forward_and_backward(self: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    if stride1(self, input, weight):
        return stride1_conv3d(input, weight, bias, self.padding)
    return _forward_only(self, input, weight, bias)


def _backward_only(self: nn.Conv3d, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return conv_forward(self, input, weight, bias, _DEFAULT[0])  # the library's, falling back to PyTorch's


def use_backend(name: str) -> None:
    """Every ``nn.Conv3d`` of this process dispatched by the backend ``name`` of :data:`BACKENDS`."""
    if not _DEFAULT:
        _DEFAULT.append(nn.Conv3d._conv_forward)
    nn.Conv3d._conv_forward = dict(zip(BACKENDS, [_DEFAULT[0], _backward_only, _forward_only,
                                                  _forward_and_backward]))[name]
