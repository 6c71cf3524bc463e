"""One adaptation task: a batch's validated inputs, the views the model and the loss see, at full or
reduced resolution, with what the adapted parameters cannot change computed once.

* `prepare`: the input prologue: the adapter, one validation of the inputs, the model's first ``N`` views;
* `at_scale`: the same task at a reduced resolution; `at_crop`: on a window of the images; `at_depths`: with fewer
  depth hypotheses;
* `with_shared_prefix`: the task with the part of the model that the adapted parameters cannot change
  computed once and passed to every forward pass (test-time steps: without a graph; meta-training: with it, so
  that the inner and the outer forwards share it).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor, nn

from .._checks import check_model_inputs, checks_enabled
from .._nested import map_nested
from ..adapters import ModelAdapter, ModelSplit, auto_adapter
from ..geometry.cameras import resize_images

__all__ = ["Task", "adaptation_size", "at_crop", "at_depths", "at_scale", "autograd_copies", "prepare",
           "with_shared_prefix"]


@dataclass
class Task:
    """One batch's inputs, validated, with the views the model sees and the views the loss sees.

    Attributes:
        adapter: how to call the model and where its depth and cameras are.
        imgs: ``(B, V, 3, H, W)`` every view (the photometric loss's).
        proj_matrices: the cameras of every view, in the adapter's layout.
        depth_values: the model's hypotheses.
        kwargs: further keyword arguments of the model.
        model_imgs: ``(B, N, 3, H, W)``, the first ``N`` views; ``model_proj``: their cameras.
    """

    adapter: ModelAdapter
    imgs: Tensor
    proj_matrices: Any
    depth_values: Tensor
    kwargs: dict[str, Any]
    model_imgs: Tensor
    model_proj: Any

    def for_autograd(self) -> Task:
        """A copy whose inference-mode tensors are cloned into ordinary ones that autograd may use."""
        fix = lambda t: t.clone() if t.is_inference() else t  # noqa: E731
        return Task(self.adapter, fix(self.imgs), map_nested(fix, self.proj_matrices), fix(self.depth_values),
                    map_nested(fix, self.kwargs), fix(self.model_imgs), map_nested(fix, self.model_proj))


def prepare(adapter: ModelAdapter | None, imgs: Tensor, proj_matrices: Any, depth_values: Tensor,
            kwargs: Mapping[str, Any] | None, model_views: int | None, model: nn.Module | None = None) -> Task:
    """The input prologue of every adaptation: choose the adapter, validate the inputs once (unless
    `set_input_checks` turned checks off), select the model's first ``model_views`` views.

    Raises:
        ValueError: malformed inputs (naming the tensor), or ``model_views`` above the views given.
    """
    adapter = adapter if adapter is not None else auto_adapter(proj_matrices)
    if checks_enabled():
        if isinstance(imgs, Tensor) and imgs.dim() == 5 and imgs.shape[0] == 0:
            raise ValueError(f"imgs {tuple(imgs.shape)} is an empty batch (B = 0)")
        adapter.validate(imgs, proj_matrices, depth_values)
        if model is not None:
            check_model_inputs(model, imgs, getattr(model, "size_multiple", None))
    V = imgs.shape[1]
    n = model_views if model_views is not None else V
    if n > V:
        raise ValueError(f"model_views={n} but imgs {tuple(imgs.shape)} holds only {V} views")
    return Task(adapter, imgs, proj_matrices, depth_values, dict(kwargs or {}), imgs[:, :n],
                adapter.select_views(proj_matrices, n))


def adaptation_size(size: tuple[int, int], scale: float, multiple: int) -> tuple[int, int]:
    """``(h, w)`` of reduced-resolution adaptation: each side times ``scale``, rounded to a multiple of
    ``multiple`` (at least one)."""
    h, w = (max(multiple, int(round(n * scale / multiple)) * multiple) for n in size)
    return h, w


def at_scale(task: Task, scale: float) -> Task:
    """The task with its images resized by about ``scale`` (`adaptation_size` with the adapter's
    ``size_multiple``) and its cameras rescaled by the exact ratios per axis (reduced-resolution adaptation).
    ``scale == 1``, or a size that rounds back to the original, gives the task itself."""
    H, W = task.imgs.shape[-2:]
    h, w = adaptation_size((H, W), scale, int(task.adapter.size_multiple))
    if scale >= 1 or (h, w) == (H, W):
        return task
    B, V, C = task.imgs.shape[:3]
    imgs = resize_images(task.imgs.reshape(B * V, C, H, W), (h, w)).view(B, V, C, h, w)
    proj = task.adapter.rescale(task.proj_matrices, w / W, h / H)
    n = task.model_imgs.shape[1]
    return Task(task.adapter, imgs, proj, task.depth_values, task.kwargs, imgs[:, :n],
                task.adapter.select_views(proj, n))


def at_crop(task: Task, share: float) -> Task:
    """The task on the images' top-left window of about ``share`` of each side (`adaptation_size` with the
    adapter's ``size_multiple``): every view cut to ``[:h, :w]``, the cameras as they are (a pixel of the window is
    the same pixel of the image, at every resolution a camera is given at), ``depth_values`` cut too where it is
    per pixel at the images' size. ``share == 1``, or a size that rounds back to the original, gives the task
    itself.

    Examples:
        >>> import torch
        >>> from mvstta.adapters import ProjectionAdapter
        >>> imgs = torch.rand(1, 3, 3, 96, 128)
        >>> t = Task(ProjectionAdapter(), imgs, None, torch.ones(1, 8), {}, imgs[:, :2], None)
        >>> tuple(at_crop(t, 0.5).imgs.shape), tuple(at_crop(t, 0.5).model_imgs.shape)
        ((1, 3, 3, 64, 64), (1, 2, 3, 64, 64))
    """
    H, W = task.imgs.shape[-2:]
    h, w = adaptation_size((H, W), share, int(task.adapter.size_multiple))
    if share >= 1 or (h, w) == (H, W):
        return task
    dv = task.depth_values
    if dv.dim() == 4 and tuple(dv.shape[-2:]) == (H, W):
        dv = dv[..., :h, :w]
    n = task.model_imgs.shape[1]
    imgs = task.imgs[..., :h, :w]
    return Task(task.adapter, imgs, task.proj_matrices, dv, task.kwargs, imgs[:, :n], task.model_proj)


def at_depths(task: Task, share: float) -> Task:
    """The task with about ``share`` of its ``D`` depth hypotheses (``depth_values``' dim 1): ``share * D``
    rounded to a multiple of ``gcd(D, 8)`` (a 3-D U-Net halves the hypotheses up to three times, so a ``D`` the
    model takes stays one it takes; at least one multiple, and at least 2), evenly spaced by index with the first
    and the last kept: the same range, a coarser spacing. ``share == 1``, or a count that rounds back to ``D``,
    gives the task itself.

    Examples:
        >>> import torch
        >>> from mvstta.adapters import ProjectionAdapter
        >>> t = Task(ProjectionAdapter(), None, None, torch.arange(10.).view(1, 10), {}, None, None)
        >>> at_depths(t, 0.5).depth_values  # gcd(10, 8) = 2: 5 rounds to 4
        tensor([[0., 3., 6., 9.]])
        >>> t = Task(ProjectionAdapter(), None, None, torch.arange(48.).view(1, 48), {}, None, None)
        >>> at_depths(t, 0.25).depth_values.shape[1], at_depths(t, 0.5).depth_values.shape[1]
        (16, 24)
    """
    D = task.depth_values.shape[1]
    multiple = math.gcd(D, 8)
    n = max(2, multiple, int(round(share * D / multiple)) * multiple)
    if share >= 1 or n >= D:
        return task
    index = torch.linspace(0, D - 1, n, device=task.depth_values.device).round().long()
    return replace(task, depth_values=task.depth_values.index_select(1, index))


def with_shared_prefix(task: Task, split: ModelSplit | None) -> Task:
    """``task`` with ``split``'s prefix computed now, with the module's own parameters, and passed to every call
    of the model (the prefix uses no adapted parameter, so every forward pass of the steps, and of meta-training's
    outer loss, would recompute the same tensors); the task itself for ``split=None``. Under ``torch.no_grad``
    (test-time steps) the prefix has no graph; otherwise its graph reaches the module's parameters."""
    if split is None:
        return task
    prefix = split.prefix(task.model_imgs, task.model_proj, task.depth_values)
    return replace(task, kwargs={**task.kwargs, split.keyword: prefix})


def autograd_copies() -> contextlib.AbstractContextManager:
    """Leave inference mode if the caller is in it, so that copies made inside are ordinary tensors."""
    return torch.inference_mode(False) if torch.is_inference_mode_enabled() else contextlib.nullcontext()
