"""The adaptation inner loop (private): the one place for what test-time adaptation and meta-training share.

* :func:`prepare`: the input prologue: the adapter, one validation of the inputs, the model's first ``N`` views;
  :func:`at_scale`: the same task at a reduced resolution;
* :func:`with_shared_prefix`: the task with the part of the model that the adapted parameters cannot change
  computed once and passed to every forward pass (test-time steps: without a graph; meta-training: with it, so
  that the inner and the outer forwards share it);
* :func:`photometric_objective`: the auxiliary loss of a model output over *all* views;
* :class:`InnerLoop`: the model called with substituted parameters, and one adaptation step
  ``step(params, create_graph) -> (new params, loss, status)``, ``phi <- phi - lr * grad L_photo(phi)``.

:class:`~mvstta.TTAWrapper` (detached steps from a copy of ``theta``) and :class:`~mvstta.MetaAuxTrainer`
(steps that keep the graph back to ``theta``) are siblings over these pieces, in the manner of functorch's
MAML example with its one ``loss_for_task``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor, nn

from ._checks import check_model_inputs, checks_enabled, input_checks
from ._functional import call_with
from ._nested import map_nested
from .adapters import CascadeAdapter, ExpectationDepth
from .adapters.base import ModelAdapter, ModelSplit, PhotoTarget, auto_adapter
from .geometry.cameras import resize_images
from .geometry.warp import pixel_coordinates_in_source, relative_pose, visible_in_source
from .losses.photometric import PhotometricConsistencyLoss

#: Step outcomes: the step was taken; the loss or a gradient was non-finite; the loss does not depend on the
#: adapted parameters. Only ``OK`` returns new parameters.
OK, NONFINITE, NO_GRADIENT = "ok", "nonfinite", "no_gradient"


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
    :func:`~mvstta.set_input_checks` turned checks off), select the model's first ``model_views`` views.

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
    """The task with its images resized by about ``scale`` (:func:`adaptation_size` with the adapter's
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


def with_shared_prefix(task: Task, split: ModelSplit | None) -> Task:
    """``task`` with ``split``'s prefix computed now, with the module's own parameters, and passed to every call
    of the model (the prefix uses no adapted parameter, so every forward pass of the steps, and of meta-training's
    outer loss, would recompute the same tensors); the task itself for ``split=None``. Under ``torch.no_grad``
    (test-time steps) the prefix has no graph; otherwise its graph reaches the module's parameters."""
    if split is None:
        return task
    prefix = split.prefix(task.model_imgs, task.model_proj, task.depth_values)
    return replace(task, kwargs={**task.kwargs, split.keyword: prefix})


def with_photo_stages(adapter: ModelAdapter | None, stages: list[str] | None) -> ModelAdapter | None:
    """The adapter that scores ``stages`` (a config's ``photo_stages``): a :class:`CascadeAdapter` (a copy of the
    given one, e.g. :class:`~mvstta.GeoMVSNetAdapter`, with those stages), inside :class:`ExpectationDepth` where
    the backbone needs one."""
    if stages is None:
        return adapter
    if adapter is None:
        return CascadeAdapter(stages=stages)
    if isinstance(adapter, ExpectationDepth):
        return ExpectationDepth(with_photo_stages(adapter.inner, stages))
    if isinstance(adapter, CascadeAdapter) and (adapter.stages is None or adapter.stages == list(stages)):
        staged = copy.copy(adapter)
        staged.stages, staged.stage_weights = list(stages), None
        return staged
    have = f"scores {adapter.stages}" if getattr(adapter, "stages", None) else "has no stages"
    raise ValueError(f"photo_stages={stages}: the adapter ({type(adapter).__name__}) {have}; set the stages on it "
                     "and leave photo_stages None")


def photometric_objective(
    photo_loss: nn.Module, adapter: ModelAdapter, outputs: Mapping, imgs: Tensor, proj_matrices: Any,
    coverage: list[float] | None = None, cache: dict[tuple, Any] | None = None, check_finite: bool = True,
) -> Tensor | None:
    """The photometric loss of a model output over all views; ``None`` when a scored depth is non-finite.

    The loss runs with input checks off (:func:`~mvstta.input_checks`): :func:`prepare` validated the images
    and cameras once, and the depth's finiteness is checked here.

    Args:
        photo_loss: e.g. :class:`~mvstta.PhotometricConsistencyLoss`, called as
            ``photo_loss(depth, imgs, intrinsics, extrinsics)``.
        adapter: says which depth(s) to score and with which cameras.
        outputs: the model's output dict.
        imgs: ``(B, V, 3, H, W)`` all views (reference first), including those the model did not see.
        proj_matrices: the cameras of all ``V`` views, in the adapter's layout.
        coverage: when given, receives per scored depth the share of its pixels that at least one source view
            sees (:func:`scored`).
        cache: when given (only for :class:`~mvstta.PhotometricConsistencyLoss`), what the loss of each scored
            depth uses that the depth's values cannot change, filled on first use, for the steps of one sample:
            the images resized to its size (the loss's first step), and for the library's own ``compute`` the
            rest of its parts (``PhotometricConsistencyLoss._static``; the same numbers). Not where a graph would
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
                        cache[i, size] = photo_loss._static(target.depth, views, target.intrinsics, target.extrinsics)
                    static = cache[i, size]
            value = target.weight * scored(photo_loss, target, views, coverage, static)
            total = value if total is None else total + value
    return total


def scored(photo_loss: nn.Module, target: PhotoTarget, views: Tensor, coverage: list[float] | None,
           static: Any = None) -> Tensor:
    """``photo_loss`` of one scored depth over ``views`` (at its resolution), with ``static``, its parts that the
    depth cannot change, where computed before (the library's own loss only); appends its :func:`covered_share`
    to ``coverage`` when given, read from the loss's own visibility mask for a
    :class:`~mvstta.PhotometricConsistencyLoss` called and computed as the library's (the same mask, without
    warping again; a subclass that changes ``forward`` or ``compute`` may not return it)."""
    if _own_compute(photo_loss) and (coverage is not None or static is not None):
        if static is None:
            static = photo_loss._static(target.depth, views, target.intrinsics, target.extrinsics)
        value, visibility, _ = photo_loss._evaluate(target.depth, static)
        if coverage is not None:
            coverage.append(float(visibility.amax(1).mean()))
        return value
    if coverage is not None:
        coverage.append(covered_share(target))
    return photo_loss(target.depth, views, target.intrinsics, target.extrinsics)


def _keeps_parts(photo_loss: nn.Module, target: PhotoTarget) -> bool:
    """Whether the parts of ``photo_loss`` for ``target`` may serve the sample's later evaluations: the library's
    own loss, and cameras without a graph."""
    return _own_compute(photo_loss) and not (target.intrinsics.requires_grad or target.extrinsics.requires_grad)


def _own_compute(photo_loss: nn.Module) -> bool:
    """Whether ``photo_loss`` is a :class:`~mvstta.PhotometricConsistencyLoss` called and computed as the
    library's (no ``forward`` or ``compute`` of a subclass, no forward hooks): what may be evaluated from its
    parts without calling the module."""
    kind = type(photo_loss)
    return (getattr(kind, "compute", None) is PhotometricConsistencyLoss.compute
            and getattr(kind, "forward", None) is PhotometricConsistencyLoss.forward
            and not (photo_loss._forward_hooks or photo_loss._forward_pre_hooks))


def covered_share(target: PhotoTarget) -> float:
    """The share of the reference pixels of ``target.depth`` ``(B, h, w)`` that land in front of and inside at
    least one source view (``target.intrinsics`` are at ``(h, w)``): what the masked photometric loss scores."""
    with torch.no_grad():
        depth, K, E = target.depth.detach(), target.intrinsics, target.extrinsics
        B, h, w = depth.shape
        M = K.shape[1] - 1
        d = depth[:, None, None].expand(B, M, 1, h, w).reshape(B * M, 1, h, w)
        rel = relative_pose(E[:, :1].expand(B, M, 4, 4).reshape(-1, 4, 4), E[:, 1:].reshape(-1, 4, 4))
        u, v, z = pixel_coordinates_in_source(d, K[:, :1].expand(B, M, 3, 3).reshape(-1, 3, 3),
                                              K[:, 1:].reshape(-1, 3, 3), rel)
        seen = visible_in_source(u, v, z, d, (h, w))  # the loss's visibility, sources resized to (h, w)
        return float(seen.view(B, M, h, w).any(1).to(depth.dtype).mean())


def all_finite(tensors: Sequence[Tensor]) -> bool:
    """Whether every element of every tensor is finite (one reduction per tensor: the largest magnitude, which is
    NaN or infinite exactly when some element is)."""
    if not tensors:
        return True
    if not _plain(tensors) or any(t.is_complex() or not t.is_floating_point() or t.numel() == 0 for t in tensors):
        return bool(torch.stack([torch.isfinite(t).all() for t in tensors]).all())
    return bool(torch.isfinite(torch.stack(torch._foreach_norm(list(tensors), math.inf))).all())


def _plain(tensors: Sequence[Tensor]) -> bool:
    """Tensors of one dtype on one device, none ``vmap``-batched nor needing a graph: what ``torch._foreach`` ops
    take at once (they have no batching rule, and their results are stacked)."""
    return len({(t.dtype, t.device) for t in tensors}) == 1 and not any(
        t.requires_grad or torch._C._functorch.is_batchedtensor(t) for t in tensors)


class InnerLoop:
    """The model on one task with substituted parameters, and one photometric gradient step.

    Args:
        model: the user's module (never written to: parameters are substituted with ``functional_call``).
        photo_loss: the auxiliary loss.
        task: from :func:`prepare`.
        lr: the step size ``alpha``.
        fixed: tensors substituted besides the adapted ones (e.g. detached copies of the other parameters and
            buffers); missing names fall back to the module's own.
        step_sizes: per-tensor step sizes (floats, or tensors that meta-training differentiates) in place of
            ``lr`` for the names they hold.
        rule: ``"sgd"`` (``p - a g``) or ``"relative"`` (``p - a |p| g / |g|``, norms per tensor).
        max_step: each tensor's step is shortened to at most ``max_step * |p|`` before the guard's backtracking
            scale (``None``: not shortened).
        tie_weights: substitute a tied tensor under all its names (``False`` only for a model known to tie
            none: :func:`substituted`).

    What a split of the model lets the steps compute once travels in ``task.kwargs``
    (:func:`with_shared_prefix`).
    """

    def __init__(self, model: nn.Module, photo_loss: nn.Module, task: Task, lr: float,
                 fixed: Mapping[str, Tensor] | None = None, step_sizes: Mapping[str, Any] | None = None,
                 rule: str = "sgd", max_step: float | None = None, tie_weights: bool = True) -> None:
        self.model, self.photo_loss, self.task, self.lr = model, photo_loss, task, float(lr)
        self.tie_weights = tie_weights
        self.max_step = max_step
        self.fixed = dict(fixed or {})
        self.step_sizes = dict(step_sizes or {})
        self.rule = rule
        self.track_coverage = False
        self.check_finite = True  # False under vmap (see photometric_objective)
        self._cache: dict[tuple, Any] | None = {} if isinstance(photo_loss, PhotometricConsistencyLoss) \
            else None
        self.coverage: float | None = None  # of the last evaluation, with track_coverage (see photometric_objective)

    def outputs(self, params: Mapping[str, Tensor]) -> dict:
        """The model's output on the task's first ``N`` views with ``params`` substituted."""
        t = self.task
        return call_with(self.model, t.adapter, {**self.fixed, **params}, t.model_imgs, t.model_proj,
                         t.depth_values, t.kwargs, self.tie_weights)

    def loss(self, outputs: Mapping) -> Tensor | None:
        """The photometric objective of ``outputs`` over every view of the task."""
        cov: list[float] | None = [] if self.track_coverage else None
        loss = photometric_objective(self.photo_loss, self.task.adapter, outputs, self.task.imgs,
                                     self.task.proj_matrices, cov, self._cache, self.check_finite)
        self.coverage = sum(cov) / len(cov) if cov else None
        return loss

    def evaluate(self, params: dict[str, Tensor]) -> tuple[Tensor | None, float, str]:
        """``(loss, its value, status)`` at ``params``: one forward; the loss is ``None`` (value NaN) and the
        status :data:`NONFINITE` when it was non-finite. Keep the loss for :meth:`backward`."""
        loss = self.loss(self.outputs(params))
        if loss is None or not bool(torch.isfinite(loss)):
            return None, math.nan, NONFINITE
        return loss, float(loss.detach()), OK

    def backward(self, loss: Tensor, params: dict[str, Tensor], *, create_graph: bool = False
                 ) -> tuple[list[Tensor] | None, str]:
        """``(gradient of loss, status)``: one tensor per entry of ``params`` (zero where unused), or ``None``
        with :data:`NO_GRADIENT` / :data:`NONFINITE`."""
        if not loss.requires_grad:
            return None, NO_GRADIENT
        grads = torch.autograd.grad(loss, list(params.values()), create_graph=create_graph, allow_unused=True)
        grads = [torch.zeros_like(p) if g is None else g for p, g in zip(params.values(), grads)]
        if not all_finite([g.detach() for g in grads]):
            return None, NONFINITE
        return (grads if create_graph else [g.detach() for g in grads]), OK

    def gradient(self, params: dict[str, Tensor], *, create_graph: bool = False
                 ) -> tuple[float, list[Tensor] | None, str]:
        """``(loss, gradient, status)`` at ``params``: :meth:`evaluate` then :meth:`backward`. The loss is NaN
        when it was non-finite; the gradient is ``None`` unless ``status`` is :data:`OK`."""
        loss, value, status = self.evaluate(params)
        if status != OK:
            return value, None, status
        grads, status = self.backward(loss, params, create_graph=create_graph)
        return value, grads, status

    def update(self, params: Mapping[str, Tensor], grads: Sequence[Tensor], scale: float = 1.0
               ) -> dict[str, Tensor]:
        """``params`` moved against ``grads`` by the step rule (each step at most ``max_step`` of its tensor's
        norm), times ``scale``."""
        if self.rule == "sgd" and not self.step_sizes and _plain([*params.values(), *grads]):
            return self._update_foreach(params, grads, scale)
        new = {}
        for (name, p), g in zip(params.items(), grads):
            tiny = torch.finfo(g.dtype).tiny
            if self.rule == "relative":
                g_norm = g.norm()
                g = torch.where(g_norm > 0, g * (p.norm() / g_norm.clamp_min(tiny)), g)
            step = self.step_sizes.get(name, self.lr) * g
            if self.max_step is not None:  # a trust region relative to the tensor: differentiable, no branch
                step = step * (self.max_step * p.norm() / step.norm().clamp_min(tiny)).clamp(max=1.0)
            new[name] = p - scale * step
        return new

    def _update_foreach(self, params: Mapping[str, Tensor], grads: Sequence[Tensor], scale: float
                        ) -> dict[str, Tensor]:
        """:meth:`update`'s plain steps as the same operations on every tensor at once (equal to the last bit):
        for test-time steps, where nothing needs a graph."""
        p, step = list(params.values()), torch._foreach_mul(list(grads), self.lr)
        if self.max_step is not None:
            tiny = torch.finfo(step[0].dtype).tiny
            norms = torch.stack(torch._foreach_norm(p)), torch.stack(torch._foreach_norm(step))
            step = torch._foreach_mul(step, (self.max_step * norms[0] / norms[1].clamp_min(tiny)).clamp(max=1.0)
                                      .tolist())
        return dict(zip(params, torch._foreach_sub(p, torch._foreach_mul(step, scale))))

    def step(self, params: dict[str, Tensor], *, create_graph: bool
             ) -> tuple[dict[str, Tensor] | None, float, str]:
        """One plain step ``update(params, grad L_photo(params))``.

        Args:
            params: the adapted tensors, each requiring grad (leaves, or functions of ``theta`` for meta-training).
            create_graph: keep the graph of the gradient (second-order meta-gradients).

        Returns:
            ``(new params, loss before the step, status)``: ``new`` is ``None`` unless ``status`` is :data:`OK`;
            the loss is NaN when it was non-finite. Unused parameters get a zero gradient.
        """
        value, grads, status = self.gradient(params, create_graph=create_graph)
        return (self.update(params, grads) if status == OK else None), value, status
