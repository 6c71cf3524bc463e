"""The adapter of MVSFormer++ (Cao et al., ICLR 2024: ``DINOv2MVSNet``), so that its public model adapts
unmodified."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from .base import ModelFn, PhotoTarget
from .cascade import CascadeAdapter
from .geomvsnet import four_stage_cameras

__all__ = ["MVSFormerPPAdapter"]

#: the per-stage temperatures of MVSFormer++'s eval-mode expectation (``DINOv2MVSNet.forward``'s default ``tmp``)
DEFAULT_TMP = (5.0, 5.0, 5.0, 1.0)
#: the ImageNet statistics MVSFormer++'s loaders normalise images with (its model does not normalise)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class MVSFormerPPAdapter(CascadeAdapter):
    """Calls an MVSFormer++-style model from the library's standard inputs.

    MVSFormer++ is called with the cascade contract, ``model(imgs, proj_matrices, depth_values, tmp=...)``,
    but with four stages (``stage1`` … ``stage4`` at 1/8, 1/4, 1/2 and full resolution) and with images
    normalised by the ImageNet mean and standard deviation, which its data loaders do (the model and its
    DINOv2 ViT see normalised images). Each stage returns ``depth``, ``prob_volume`` and per-pixel
    ``depth_values``; in training mode ``depth`` is argmax + gather (no gradient), in eval mode a
    temperature-softmax expectation, differentiable: the steps run the model in the mode it predicts in
    (``adapt_in_own_mode``), so a model in eval mode adapts as it is, with no `ExpectationDepth`.
    (For meta-training in training mode, wrap the adapter in `ExpectationDepth`: it takes the
    expectation with the model's temperatures, ``stage_temperatures``, the eval-mode depth.) Its regularisers'
    gradient checkpointing runs as plain calls inside an adapting call (the wrapper's and the meta-trainer's).

    This adapter normalises the raw ``[0, 1]`` images for the model only (the photometric loss keeps the raw
    colours), builds the four stages' cameras from the finest stage of the given cascade cameras, and checks
    that H and W are divisible by 64 (its README's requirement). The photometric loss scores the final depth
    with the finest stage's cameras.

    Args:
        tmp: the per-stage temperatures of its eval-mode expectation (``None``: the model's default).

    Examples:
        >>> from mvstta import ExpectationDepth
        >>> adapter = MVSFormerPPAdapter()  # TTAWrapper(mvsformerpp.eval(), adapter=adapter)
        >>> ExpectationDepth(adapter).adapt_in_own_mode, adapter.stage_temperatures["stage4"]
        (True, 1.0)
    """

    size_multiple = 64
    adapt_in_own_mode = True

    def __init__(self, tmp: list[float] | None = None) -> None:
        super().__init__()
        self.tmp = tmp

    @property
    def stage_temperatures(self) -> dict[str, float]:
        """The temperature of each stage's eval-mode expectation (``tmp``, or the model's default)."""
        return {f"stage{k}": float(t) for k, t in enumerate(self.tmp or DEFAULT_TMP, 1)}

    def call(self, model: ModelFn, imgs: Tensor, proj_matrices: Any, depth_values: Tensor, **kwargs: Any) -> dict:
        H, W = imgs.shape[-2:]
        if H % 64 or W % 64:
            raise ValueError(f"MVSFormer++ needs H and W divisible by 64, got imgs {tuple(imgs.shape)}; resize or "
                             "crop the images (the readers' divisible_by=64)")
        mean = torch.tensor(IMAGENET_MEAN, dtype=imgs.dtype, device=imgs.device).view(1, 1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=imgs.dtype, device=imgs.device).view(1, 1, 3, 1, 1)
        if self.tmp is not None:
            kwargs.setdefault("tmp", list(self.tmp))
        return super().call(model, (imgs - mean) / std, four_stage_cameras(proj_matrices), depth_values, **kwargs)

    def photo_targets(self, outputs: Mapping, proj_matrices: Any) -> list[PhotoTarget]:
        """The scored depths with the cameras of MVSFormer++'s own four stages (`four_stage_cameras`): its
        ``stage1`` is at 1/8 of the image, whatever stages the given cameras hold."""
        return super().photo_targets(outputs, four_stage_cameras(proj_matrices))
