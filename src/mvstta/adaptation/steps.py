"""The adaptation inner loop: the one place for what test-time adaptation and meta-training share.

* `photometric_objective` (re-exported): the auxiliary loss of a model output over *all*
  views;
* `InnerLoop`: the model called with substituted parameters and the one steps loop
  ``run(start, steps) -> Steps``, ``phi <- phi - lr * grad L_photo(phi)``, plain or under a
  `Guard` (its settings; `guard.judge` keeps a step only if it does not raise the loss).

`TTAWrapper` (detached steps from a copy of ``theta``) and `MetaAuxTrainer`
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

from ..config import Guard, TTAConfig
from .guard import judge, needed
from .modes import Modes
from .objective import default_photo_loss, objective_cache, photometric_objective
from .parameters import call_with
from .task import Task
from .update import UNMOVED, StepRule, plain

__all__ = ["NONFINITE", "NO_CHANGE", "NO_GRADIENT", "OK", "UNMOVED", "InnerLoop", "Status", "Steps", "all_finite",
           "default_photo_loss", "leaves", "photometric_objective"]

class Status(str, Enum):
    """How a step (or a run of steps) ended: taken; the loss or a gradient was non-finite; the loss does not depend
    on the adapted parameters; the step would move no adapted parameter (not a step: `Steps.unmoved` says why).
    Only ``OK`` gives new parameters."""

    OK = "ok"
    NONFINITE = "nonfinite"
    NO_GRADIENT = "no_gradient"
    NO_CHANGE = "no_change"


OK, NONFINITE, NO_GRADIENT, NO_CHANGE = Status.OK, Status.NONFINITE, Status.NO_GRADIENT, Status.NO_CHANGE
@dataclass
class Steps:
    """What a run of adaptation steps did (`InnerLoop.run`).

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
        unmoved: where the run ended because a step would move no adapted parameter (``status`` `NO_CHANGE`),
            why (one of `UNMOVED`); such a step is not taken and not counted.
        bound: the bound of each step relative to its tensor's norm (``None``: not shortened, or no run).
        asked: the steps the run was asked for (`TTAConfig.steps_at` the images' height).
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
    unmoved: str | None = None
    bound: float | None = None
    asked: int = 0

    @property
    def taken(self) -> int:
        return len(self.params) - 1


@dataclass
class _Candidate:
    """One try of a step (`InnerLoop.run`): its parameters, step-size factor and, where computed, its loss
    value and status, the loss and the leaves it was computed at (for the backward pass), its gradient, and its
    output in the model's own modes."""

    params: dict[str, Tensor]
    scale: float
    value: float | None = None
    status: Status = OK
    loss: Tensor | None = None
    at: dict[str, Tensor] | None = None
    grads: list[Tensor] | None = None
    output: dict | None = None


def leaves(params: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Detached copies that require grad: the leaves of one step's graph."""
    return {k: v.detach().requires_grad_(True) for k, v in params.items()}


def all_finite(tensors: Sequence[Tensor]) -> bool:
    """Whether every element of every tensor is finite (one reduction per tensor: the largest magnitude, which is
    NaN or infinite exactly when some element is)."""
    if not tensors:
        return True
    if not plain(tensors) or any(t.is_complex() or not t.is_floating_point() or t.numel() == 0 for t in tensors):
        return bool(torch.stack([torch.isfinite(t).all() for t in tensors]).all())
    return bool(torch.isfinite(torch.stack(torch._foreach_norm(list(tensors), math.inf))).all())


class InnerLoop:
    """The model on one task with substituted parameters, and one photometric gradient step.

    Args:
        model: the user's module (never written to: parameters are substituted with ``functional_call``).
        photo_loss: the auxiliary loss.
        task: from `prepare`.
        lr: the step size ``alpha``.
        fixed: tensors substituted besides the adapted ones (e.g. detached copies of the other parameters and
            buffers); missing names fall back to the module's own.
        step_sizes: per-tensor step sizes (floats, or tensors that meta-training differentiates) in place of
            ``lr`` for the names they hold.
        rule: ``"sgd"`` (``p - a g``) or ``"relative"`` (``p - a |p| g / |g|``, norms per tensor).
        max_step: each tensor's step is shortened to at most ``max_step * |p|`` before the guard's backtracking
            scale (``None``: not shortened).
        tie_weights: substitute a tied tensor under all its names (``False`` only for a model known to tie
            none: `substituted`).
        guard: the settings by which `run` keeps or rejects a step (a `Guard`, judged by `guard.judge`;
            ``None``: every step is taken). Where it checks coverage, each `loss` also sets ``coverage``, the
            share of the scored reference pixels some source view sees.
        check_finite: ``False`` skips the finiteness check of the scored depth (a data-dependent branch, which
            ``torch.func.vmap`` cannot take; `photometric_objective`).

    What a split of the model lets the steps compute once travels in ``task.kwargs``
    (`with_shared_prefix`).
    """

    def __init__(self, model: nn.Module, photo_loss: nn.Module, task: Task, lr: float,
                 fixed: Mapping[str, Tensor] | None = None, step_sizes: Mapping[str, Any] | None = None,
                 rule: str = "sgd", max_step: float | None = None, tie_weights: bool = True,
                 guard: Guard | None = None, check_finite: bool = True) -> None:
        self.model, self.photo_loss, self.task, self.tie_weights = model, photo_loss, task, tie_weights
        self.step_rule = StepRule(model, lr, step_sizes, rule, max_step)
        self.fixed = dict(fixed or {})
        self.guard, self.check_finite = guard, check_finite
        self.track_coverage = guard is not None and guard.max_coverage_drop is not None
        self._cache = objective_cache(photo_loss)
        self.coverage: float | None = None  # of the last evaluation, with track_coverage (see photometric_objective)

    @classmethod
    def from_config(cls, model: nn.Module, photo_loss: nn.Module, task: Task, config: TTAConfig, *,
                    guarded: bool = True, step_sizes: Mapping[str, Any] | None = None, **kwargs: Any) -> InnerLoop:
        """The loop of ``config``'s steps, the one constructor of test-time adaptation and meta-training: its step
        size, step rule, bound, per-tensor step sizes (``step_sizes``: in place of the config's, e.g. the
        trainer's learned ones) and, with ``guarded``, its guard (meta-training's inner steps are plain);
        ``kwargs``: the other arguments. The bound is the config's at the height of the task's images
        (`TTAConfig.bound`)."""
        return cls(model, photo_loss, task, config.lr, step_sizes=config.step_sizes if step_sizes is None
                   else step_sizes, rule=config.step_rule, max_step=config.bound(task.imgs.shape[-2]),
                   guard=config.guard if guarded else None, **kwargs)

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
        status `NONFINITE` when it was non-finite. Keep the loss for `backward`."""
        loss = self.loss(self.outputs(params))
        if loss is None or not bool(torch.isfinite(loss)):
            return None, math.nan, NONFINITE
        return loss, float(loss.detach()), OK

    def backward(self, loss: Tensor, params: dict[str, Tensor], *, create_graph: bool = False
                 ) -> tuple[list[Tensor] | None, str]:
        """``(gradient of loss, status)``: one tensor per entry of ``params`` (zero where unused), or ``None``
        with `NO_GRADIENT` / `NONFINITE`."""
        if not loss.requires_grad:
            return None, NO_GRADIENT
        grads = torch.autograd.grad(loss, list(params.values()), create_graph=create_graph, allow_unused=True)
        grads = [torch.zeros_like(p) if g is None else g for p, g in zip(params.values(), grads)]
        if not all_finite([g.detach() for g in grads]):
            return None, NONFINITE
        return (grads if create_graph else [g.detach() for g in grads]), OK

    def gradient(self, params: dict[str, Tensor], *, create_graph: bool = False
                 ) -> tuple[float, list[Tensor] | None, str]:
        """``(loss, gradient, status)`` at ``params``: `evaluate` then `backward`. The loss is NaN
        when it was non-finite; the gradient is ``None`` unless ``status`` is `OK`."""
        loss, value, status = self.evaluate(params)
        if status != OK:
            return value, None, status
        grads, status = self.backward(loss, params, create_graph=create_graph)
        return value, grads, status

    def update(self, params: Mapping[str, Tensor], grads: Sequence[Tensor], scale: float = 1.0
               ) -> dict[str, Tensor]:
        """``params`` moved against ``grads`` by the loop's `StepRule`, times ``scale``."""
        return self.step_rule.update(params, grads, scale)

    def run(self, start: dict[str, Tensor], steps: int, *, modes: Modes | None = None, create_graph: bool = False,
            graph: bool = False) -> Steps:
        """Up to ``steps`` steps ``phi <- update(phi, grad L_photo(phi))`` from ``start``: the one steps loop of
        test-time adaptation and meta-training.

        Without a guard every step is taken; the run stops at the first iterate whose loss or gradient fails (it
        is kept; ``status`` says why). With the loop's `Guard`, a candidate is kept only if
        the guard accepts it, else retried at its smaller step sizes; a step rejected with all its tries ends the
        run at the best iterate. A candidate's loss is computed anyway, for the next step's gradient, and its
        backward pass only when it is kept.

        Args:
            start: the first iterate.
            modes: with a guard, the last candidate runs in ``modes.own()`` without a graph, so that when it is
                kept its output is the prediction (``Steps.prediction``) and its loss ``Steps.final``.
            create_graph: keep the graph of each gradient (second-order meta-gradients).
            graph: the iterates keep their graph back to ``start`` (meta-training: ``start`` is ``theta``);
                ``False``: each step starts from detached leaves and keeps detached iterates (test time).
        """
        res = Steps([start], bound=self.step_rule.max_step, asked=steps)
        if not steps:
            return res
        value, grads, res.status = self.gradient(start if graph else leaves(start), create_graph=create_graph)
        coverage = self.coverage
        if res.status != OK:
            res.losses.append(value)
            res.nonfinite = res.status == NONFINITE
            return res
        for k in range(steps):
            last = k == steps - 1
            cand = self._next(res, value, grads, coverage, modes if last else None, last, create_graph, graph)
            if cand is None:  # rejected with all its tries: the next step would start from the same point
                break
            res.losses.append(value)
            res.params.append(cand.params)
            res.scales.append(cand.scale)
            value, grads, coverage, res.prediction = cand.value, cand.grads, self.coverage, cand.output
            if cand.status != OK:  # a plain step cannot go on from this iterate
                res.losses.append(value)
                res.status, res.nonfinite, value = cand.status, cand.status == NONFINITE, None
                break
        res.final = value
        return res

    def _next(self, res: Steps, value: float, grads: list[Tensor], coverage: float | None, modes: Modes | None,
              last: bool, create_graph: bool, graph: bool) -> _Candidate | None:
        """The next kept iterate from ``res.params[-1]``, or ``None`` where the guard rejected every try (counted
        in ``res``)."""
        params, guard = res.params[-1], self.guard
        for scale in (guard.scales() if guard is not None else (1.0,)):
            cand = self._candidate(params, grads, scale, evaluate=guard is not None or not last,
                                   modes=modes if guard is not None else None, graph=graph)
            if cand.status == NO_CHANGE:  # not a step (a smaller one would move nothing either)
                res.status, res.unmoved = NO_CHANGE, self.step_rule.why_unmoved(params, grads)
                return None
            kept = harmful = False
            if guard is None:
                kept = True
            elif cand.status == OK:
                kept, harmful = judge(guard, value, cand.value, coverage=(coverage, self.coverage),
                                      needed=needed(guard, params, cand.params, grads))
            if kept and not last and cand.loss is not None:  # the backward only for a candidate kept
                cand.grads, cand.status = self.backward(cand.loss, cand.at, create_graph=create_graph)
                kept = guard is None or cand.status == OK
            if kept:
                return cand
            res.nonfinite |= cand.status == NONFINITE
            res.rejected += 1
            res.harmful |= harmful
        return None

    def _candidate(self, params: dict[str, Tensor], grads: list[Tensor], scale: float, *, evaluate: bool,
                   modes: Modes | None, graph: bool) -> _Candidate:
        """``params`` moved by ``scale`` times the step, and (``evaluate``) its loss: with ``modes``, in the
        model's own modes without a graph (its output kept), else with the graph its gradient needs."""
        new = self.update(params, grads, scale)
        if not graph:
            new = {n: t.detach() for n, t in new.items()}
        if all(torch.equal(new[n], params[n]) for n in params):  # no forward for a step that moves nothing
            return _Candidate(new, scale, status=NO_CHANGE)
        if not evaluate:
            return _Candidate(new, scale)
        if modes is not None:
            with modes.own(), torch.no_grad():
                out = self.outputs(new)
                loss = self.loss(out)
            finite = loss is not None and bool(torch.isfinite(loss))
            return _Candidate(new, scale, value=float(loss) if finite else math.nan,
                              status=OK if finite else NONFINITE, output=out)
        at = new if graph else leaves(new)
        loss, value, status = self.evaluate(at)
        return _Candidate(new, scale, value=value, status=status, loss=loss, at=at)

    def run_masked(self, start: dict[str, Tensor], steps: int, *, first_order: bool = False
                   ) -> tuple[dict[str, Tensor], list[Tensor], list[Tensor]]:
        """`run`'s steps without a data-dependent branch, for ``torch.func.vmap`` (meta-training's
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
