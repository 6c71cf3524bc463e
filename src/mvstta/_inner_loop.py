"""The adaptation inner loop (private): the one place for what test-time adaptation and meta-training share.

* :func:`photometric_objective`: the auxiliary loss of a model output over *all* views (of a task of
  :mod:`mvstta._task`);
* :class:`InnerLoop`: the model called with substituted parameters, one adaptation step
  ``step(params, create_graph) -> (new params, loss, status)``, ``phi <- phi - lr * grad L_photo(phi)``, and the
  plain steps' loop ``run(start, steps) -> Steps``.

:class:`~mvstta.TTAWrapper` (detached steps from a copy of ``theta``) and :class:`~mvstta.MetaAuxTrainer`
(steps that keep the graph back to ``theta``) are siblings over these pieces, in the manner of functorch's
MAML example with its one ``loss_for_task``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import torch
from torch import Tensor, nn
from torch.func import grad as func_grad

from ._checks import input_checks
from ._functional import call_with
from ._task import Task
from .adapters.base import ModelAdapter, PhotoTarget
from .geometry.cameras import resize_images
from .geometry.warp import covered_share
from .losses.photometric import PhotometricConsistencyLoss


class Status(str, Enum):
    """How a step (or a run of steps) ended: taken; the loss or a gradient was non-finite; the loss does not depend
    on the adapted parameters. Only ``OK`` gives new parameters."""

    OK = "ok"
    NONFINITE = "nonfinite"
    NO_GRADIENT = "no_gradient"


OK, NONFINITE, NO_GRADIENT = Status.OK, Status.NONFINITE, Status.NO_GRADIENT


@dataclass
class Steps:
    """What a run of adaptation steps did (:meth:`InnerLoop.run`, :func:`~mvstta._guard.guarded_steps`).

    Attributes:
        params: the iterates kept, ``params[0]`` the start.
        losses: the photometric loss at each iterate a step was tried from (NaN where it was non-finite).
        status: how the run ended (``OK``: every step taken, or the guard stopped at its best iterate).
        rejected: candidate steps the guard rejected; ``harmful``: whether one of them raised the loss or shrank
            the covered area (not only lowered the loss too little).
        nonfinite: whether some loss or gradient was non-finite (also a rejected candidate's).
        scales: the step-size factor of each kept step.
        final: the loss at ``params[-1]`` where the run computed it, else ``None``.
        prediction: the model's output at ``params[-1]`` in its own modes where the run computed it, else ``None``.
    """

    params: list[dict[str, Tensor]]
    losses: list[float] = field(default_factory=list)
    status: Status = OK
    rejected: int = 0
    harmful: bool = False
    nonfinite: bool = False
    scales: list[float] = field(default_factory=list)
    final: float | None = None
    prediction: dict | None = None

    @property
    def taken(self) -> int:
        return len(self.params) - 1


def leaves(params: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Detached copies that require grad: the leaves of one step's graph."""
    return {k: v.detach().requires_grad_(True) for k, v in params.items()}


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
    depth cannot change, where computed before (the library's own loss only); appends its :func:`covered_share`
    to ``coverage`` when given, read from the loss's own visibility mask for a
    :class:`~mvstta.PhotometricConsistencyLoss` called and computed as the library's (the same mask, without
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
    (:attr:`~mvstta.PhotometricConsistencyLoss.parts_protocol`) and has no forward hooks."""
    return bool(getattr(photo_loss, "parts_protocol", False)) and not (photo_loss._forward_hooks
                                                                        or photo_loss._forward_pre_hooks)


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
        track_coverage: each :meth:`loss` also sets ``coverage``, the share of the scored reference pixels some
            source view sees (the guard's check).
        check_finite: ``False`` skips the finiteness check of the scored depth (a data-dependent branch, which
            ``torch.func.vmap`` cannot take; :func:`photometric_objective`).

    What a split of the model lets the steps compute once travels in ``task.kwargs``
    (:func:`with_shared_prefix`).
    """

    def __init__(self, model: nn.Module, photo_loss: nn.Module, task: Task, lr: float,
                 fixed: Mapping[str, Tensor] | None = None, step_sizes: Mapping[str, Any] | None = None,
                 rule: str = "sgd", max_step: float | None = None, tie_weights: bool = True,
                 track_coverage: bool = False, check_finite: bool = True) -> None:
        self.model, self.photo_loss, self.task, self.lr = model, photo_loss, task, float(lr)
        self.tie_weights = tie_weights
        self.max_step = max_step
        self.fixed = dict(fixed or {})
        self.step_sizes = dict(step_sizes or {})
        self.rule = rule
        self.track_coverage, self.check_finite = track_coverage, check_finite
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

    def run(self, start: dict[str, Tensor], steps: int, *, create_graph: bool = False, graph: bool = False) -> Steps:
        """Up to ``steps`` plain steps from ``start``, stopping at the first that fails.

        Args:
            start: the first iterate.
            create_graph: keep the graph of each gradient (second-order meta-gradients).
            graph: the iterates keep their graph back to ``start`` (meta-training: ``start`` is ``theta``);
                ``False``: each step starts from detached leaves and keeps detached iterates (test time).
        """
        res = Steps([start])
        for _ in range(steps):
            params = res.params[-1] if graph else leaves(res.params[-1])
            new, loss, res.status = self.step(params, create_graph=create_graph)
            res.losses.append(loss)
            if res.status != OK:
                res.nonfinite = res.status == NONFINITE
                break
            res.params.append(new if graph else {k: v.detach() for k, v in new.items()})
            res.scales.append(1.0)
        return res

    def run_masked(self, start: dict[str, Tensor], steps: int, *, first_order: bool = False
                   ) -> tuple[dict[str, Tensor], list[Tensor], list[Tensor]]:
        """:meth:`run`'s steps without a data-dependent branch, for ``torch.func.vmap`` (meta-training's
        vectorised samples; build the loop with ``check_finite=False``): the gradient by ``torch.func.grad``, and
        a step that is not finite, or follows one, leaves the parameters where they are instead of ending the run.

        Returns ``(the last parameters, the loss before each step, whether each step was taken)``, the last two
        as tensors.
        """

        def objective(params: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
            loss = self.loss(self.outputs(params))
            return loss, loss.detach()

        phi, values, taken = start, [], []
        for _ in range(steps):
            g, value = func_grad(objective, has_aux=True)(phi)
            grads = [g[k].detach() if first_order else g[k] for k in phi]
            ok = torch.isfinite(value) & torch.stack([torch.isfinite(x).all() for x in grads]).all()
            if taken:
                ok = ok & taken[-1]  # the loop stops at the first step it cannot take
            new = self.update(phi, grads)
            phi = {k: torch.where(ok, new[k], phi[k]) for k in phi}
            values.append(value)
            taken.append(ok)
        return phi, values, taken
