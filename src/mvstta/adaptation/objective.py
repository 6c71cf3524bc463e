"""The photometric objective of a model output (private): what the adaptation's steps minimise.

`photometric_objective` scores the depth(s) an adapter names over *all* views of a task (of
`mvstta.adaptation.task`), through the loss's public protocol (`PhotometricConsistencyLoss`'s
``fixed_parts`` / ``evaluate_parts``) where the loss offers it, and measures the covered share the guard checks.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from .._checks import input_checks
from ..adapters.base import ModelAdapter, PhotoTarget
from ..geometry.cameras import resize_images
from ..geometry.warp import covered_share
from ..losses.photometric import PhotometricConsistencyLoss


def default_photo_loss(top_k: int) -> nn.Module:
    """The auxiliary loss of a wrapper given none: `PhotometricConsistencyLoss` with ``top_k``."""
    return PhotometricConsistencyLoss(top_k=top_k)


def objective_cache(photo_loss: nn.Module) -> dict[tuple, Any] | None:
    """An empty cache for `photometric_objective` over the steps of one sample, or ``None`` where the loss
    is not the library's (its inputs are then prepared by the loss itself)."""
    return {} if isinstance(photo_loss, PhotometricConsistencyLoss) else None


def photometric_objective(
    photo_loss: nn.Module, adapter: ModelAdapter, outputs: Mapping, imgs: Tensor, proj_matrices: Any,
    coverage: list[float] | None = None, cache: dict[tuple, Any] | None = None, check_finite: bool = True,
) -> Tensor | None:
    """The photometric loss of a model output over all views; ``None`` when a scored depth is non-finite.

    The loss runs with input checks off (`input_checks`): `prepare` validated the images
    and cameras once, and the depth's finiteness is checked here.

    Args:
        photo_loss: e.g. `PhotometricConsistencyLoss`, called as
            ``photo_loss(depth, imgs, intrinsics, extrinsics)``.
        adapter: says which depth(s) to score and with which cameras.
        outputs: the model's output dict.
        imgs: ``(B, V, 3, H, W)`` all views (reference first), including those the model did not see.
        proj_matrices: the cameras of all ``V`` views, in the adapter's layout.
        coverage: when given, receives per scored depth the share of its pixels that at least one source view
            sees (`scored`).
        cache: when given (only for `PhotometricConsistencyLoss`), what the loss of each scored
            depth uses that the depth's values cannot change, filled on first use, for the steps of one sample:
            the images resized to its size (the loss's first step), and for the library's own ``compute`` the
            rest of its parts (``PhotometricConsistencyLoss.fixed_parts``; the same numbers). Not where a graph would
            need them: images (or, for the loss's parts, cameras) that require grad.
        check_finite: ``False`` skips the finiteness check (a data-dependent branch, which ``torch.func.vmap``
            cannot take): a non-finite depth then gives a non-finite loss.
    """
    total = None
    with input_checks(False):
        for i, target in enumerate(adapter.photo_targets(outputs, proj_matrices)):
            if target.depth.dim() != 3:
                raise ValueError(f"the scored depth has shape {tuple(target.depth.shape)}; expected (B, h, w) "
                                 "(a (B, 1, h, w) output needs an adapter that squeezes the channel)")
            if check_finite and not bool(torch.isfinite(target.depth).all()):
                return None
            views, static = imgs, None
            if cache is not None and not imgs.requires_grad:
                size = tuple(target.depth.shape[-2:])
                if size not in cache:
                    B, V, C, H, W = imgs.shape
                    cache[size] = resize_images(imgs.reshape(B * V, C, H, W), size).view(B, V, C, *size)
                views = cache[size]
                if _keeps_parts(photo_loss, target):
                    if (i, size) not in cache:
                        cache[i, size] = photo_loss.fixed_parts(target.depth, views, target.intrinsics,
                                                                target.extrinsics)
                    static = cache[i, size]
            value = target.weight * scored(photo_loss, target, views, coverage, static)
            total = value if total is None else total + value
    return total


def scored(photo_loss: nn.Module, target: PhotoTarget, views: Tensor, coverage: list[float] | None,
           static: Any = None) -> Tensor:
    """``photo_loss`` of one scored depth over ``views`` (at its resolution), with ``static``, its parts that the
    depth cannot change, where computed before (the library's own loss only); appends its `covered_share`
    to ``coverage`` when given, read from the loss's own visibility mask for a
    `PhotometricConsistencyLoss` called and computed as the library's (the same mask, without
    warping again; a subclass that changes ``forward`` or ``compute`` may not return it)."""
    if _own_compute(photo_loss) and (coverage is not None or static is not None):
        if static is None:
            static = photo_loss.fixed_parts(target.depth, views, target.intrinsics, target.extrinsics)
        value, visibility, _ = photo_loss.evaluate_parts(target.depth, static)
        if coverage is not None:
            coverage.append(float(visibility.amax(1).mean()))
        return value
    if coverage is not None:
        coverage.append(covered_share(target.depth, target.intrinsics, target.extrinsics))
    return photo_loss(target.depth, views, target.intrinsics, target.extrinsics)


def _keeps_parts(photo_loss: nn.Module, target: PhotoTarget) -> bool:
    """Whether the parts of ``photo_loss`` for ``target`` may serve the sample's later evaluations: the library's
    own loss, and cameras without a graph."""
    return _own_compute(photo_loss) and not (target.intrinsics.requires_grad or target.extrinsics.requires_grad)


def _own_compute(photo_loss: nn.Module) -> bool:
    """Whether ``photo_loss`` may be evaluated from its parts without calling the module: it says so
    (`parts_protocol`) and has no forward hooks."""
    return bool(getattr(photo_loss, "parts_protocol", False)) and not (photo_loss._forward_hooks
                                                                        or photo_loss._forward_pre_hooks)
