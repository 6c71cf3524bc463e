"""One adapting call: the steps from a start, the prediction at the kept parameters and the report, as one result
that nobody edits afterwards (`adapt`; `carried` for a call that takes no step). It warns of nothing: the
wrapper says what the result shows.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..onednn_conv3d import onednn_conv3d
from ..runtime import Runtime
from .modes import adaptation_mode
from .parameters import substituted, theta_and_fixed
from .plan import Plan
from .shortcuts import offer
from .steps import NO_CHANGE, NO_GRADIENT, InnerLoop, Steps, all_finite, photometric_objective
from .task import Task, at_crop, at_depths, at_scale, autograd_copies, with_shared_prefix

__all__ = ["Adapted", "adapt", "carried"]


@dataclass(frozen=True)
class Adapted:
    """What one adapting call gave.

    Attributes:
        output: the model's output dict at the kept parameters, with ``output["tta"]`` (`TTAWrapper`'s report).
        params: the parameters the prediction used (the start where no step was kept, or the last iterate whose
            scored depth is finite): what continual adaptation carries on from.
        steps: the steps' run as the loop returned it (``None`` where no step was asked for or none could be
            taken, a call after a scene's adapting samples).
        fell_back: whether the prediction at the last iterate was not finite, so it used an earlier one.
    """

    output: dict
    params: Mapping[str, Tensor]
    steps: Steps | None
    fell_back: bool = False


def adapt(model: nn.Module, photo_loss: nn.Module, plan: Plan, runtime: Runtime, task: Task,
          start: Mapping[str, Tensor] | None, started: float) -> Adapted:
    """One adapting call on ``task``: the plan's steps at the images' height (`TTAConfig.steps_at`) from ``start``
    (``None``: the model's own parameters), then the model's output at the kept parameters in its own modes, and
    the report.

    Args:
        runtime: how the steps run (`Runtime`).
        started: ``time.perf_counter()`` at the call's start (the report's ``"seconds"``).
    """
    with autograd_copies():
        theta, fixed = theta_and_fixed(model, plan.param_names, detached=True)
    phi = dict(start) if start is not None else theta
    with substituted(model, fixed) as tied:  # the tensors that do not adapt: once for the whole call
        res, out, kept, final = _steps(model, photo_loss, plan, runtime, task, tied, phi)
        if out is None:
            with torch.no_grad():  # the output carries no graph, whatever the steps did
                if res.taken == 0 and res.params[0] is theta:  # nothing adapted: the model's own output
                    out = task.adapter.call(model, task.model_imgs, task.model_proj, task.depth_values,
                                            **task.kwargs)
                else:
                    out, kept = _predict(_loop(model, photo_loss, plan, task, tied), res)
    fell_back = kept < res.taken
    if final is None or fell_back:  # the loss of the prediction returned
        with torch.no_grad():
            loss = photometric_objective(photo_loss, task.adapter, out, task.imgs, task.proj_matrices)
        final = math.nan if loss is None else float(loss)
    report = {"loss": [*res.losses, final], "steps": kept, "skipped": res.asked - kept,
              "nonfinite": res.nonfinite or fell_back, "no_gradient": res.status == NO_GRADIENT,
              "no_change": res.status == NO_CHANGE, "rejected": res.rejected, "step_scales": res.scales[:kept],
              "nonpositive_depth": nonpositive_share(out, task), "adapted": True, "max_step": res.bound,
              "seconds": time.perf_counter() - started}
    return Adapted({**out, "tta": report}, res.params[kept], res if res.asked else None, fell_back)


def carried(model: nn.Module, photo_loss: nn.Module, plan: Plan, task: Task, state: Mapping[str, Tensor] | None,
            started: float) -> Adapted:
    """A call of per-scene adaptation after the scene's adapting samples: the model's own output at the carried
    parameters ``state`` (``theta`` where ``None``), at the cost of plain inference: no step and no loss."""
    if state is None:
        with torch.no_grad():
            out = task.adapter.call(model, task.model_imgs, task.model_proj, task.depth_values, **task.kwargs)
    else:
        _, fixed = theta_and_fixed(model, plan.param_names, detached=True)
        with substituted(model, fixed) as tied, torch.no_grad():
            out = _loop(model, photo_loss, plan, task, tied).outputs(state)
    report = {"loss": [], "steps": 0, "skipped": 0, "nonfinite": False, "no_gradient": False, "no_change": False,
              "rejected": 0, "step_scales": [], "adapted": False, "max_step": None,
              "nonpositive_depth": nonpositive_share(out, task),
              "seconds": time.perf_counter() - started}
    return Adapted({**out, "tta": report}, state if state is not None else {}, None)


def nonpositive_share(out: Mapping, task: Task) -> float:
    """The share of the scored depth pixels <= 0 (the photometric loss does not see them: a model predicting
    negative depth would show a loss of 0)."""
    with torch.no_grad():
        depths = [t.depth for t in task.adapter.photo_targets(out, task.model_proj)]
        return float(torch.stack([(d <= 0).float().mean() for d in depths]).mean()) if depths else 0.0


def _loop(model: nn.Module, photo_loss: nn.Module, plan: Plan, task: Task, tied: bool) -> InnerLoop:
    """The loop that runs the model on ``task`` inside `substituted` (``tied``: what it yielded)."""
    return InnerLoop.from_config(model, photo_loss, task, plan.config, tie_weights=tied)


def _steps(model: nn.Module, photo_loss: nn.Module, plan: Plan, runtime: Runtime, task: Task,
           tied: bool, phi: dict[str, Tensor]) -> tuple[Steps, dict | None, int, float | None]:
    """The steps from ``phi`` (at ``adapt_scale``, ``adapt_crop`` and ``adapt_depths``; guarded or plain) and,
    where they come for free from the last step (or from continuing after its truncated pass), the prediction, the
    index of the iterate it is at and its loss: ``(run, prediction or None, index, loss or None)``."""
    c = plan.config
    if not c.steps:
        return Steps([phi]), None, 0, None
    with autograd_copies(), torch.enable_grad(), adaptation_mode(model, task.adapter.adapt_in_own_mode) as modes, \
            onednn_conv3d(model, runtime.onednn, "graph" if runtime.onednn_forward else "pytorch"):
        small = at_depths(at_crop(at_scale(task, c.adapt_scale), c.adapt_crop), c.adapt_depths)
        base = small.for_autograd()
        split, stop, resume = offer(task.adapter, model, plan.param_names, base, modes)
        with torch.no_grad():  # what the adapted parameters cannot change: once, without a graph
            adapting = with_shared_prefix(base, split)
        stepping = dataclasses.replace(adapting, kwargs={**adapting.kwargs, **stop}) if stop else adapting
        loop = InnerLoop.from_config(model, photo_loss, stepping, c, tie_weights=tied)
        res = loop.run(phi, c.steps_at(stepping.imgs.shape[-2]), modes=modes)
        if small is not task:  # the prediction with the whole task; the objective at the adaptation's
            final = res.final
            if final is None and res.taken:
                with torch.no_grad():
                    loss = loop.loss(loop.outputs(res.params[-1]))
                final = math.nan if loss is None else float(loss)
            return res, None, res.taken, final
        if not (stop and res.taken):
            return res, res.prediction, res.taken, res.final
        # a truncated candidate is no prediction: the whole model, with the prefix, or continuing after the kept
        # candidate's stages
        resumed = None
        if res.prediction is not None and split is not None:
            prefix = resume(adapting.kwargs[split.keyword], res.prediction)
            if prefix is not None:
                resumed = _loop(model, photo_loss, plan, dataclasses.replace(
                    adapting, kwargs={**adapting.kwargs, split.keyword: prefix}), tied)
        with modes.own(), torch.no_grad():
            out, kept = _predict(_loop(model, photo_loss, plan, adapting, tied), res, resumed)
        return res, out, kept, res.final


def _predict(loop: InnerLoop, res: Steps, resumed: InnerLoop | None = None) -> tuple[dict, int]:
    """The model's output (in the mode it is called in) at the last iterate of ``res`` whose scored depth is finite,
    and that iterate's index; ``resumed``, when given, computes it at the last iterate (continuing after what the
    kept candidate computed)."""
    t, k = loop.task, res.taken
    out = (resumed or loop).outputs(res.params[k])
    while k > 0 and not all_finite([p.depth for p in t.adapter.photo_targets(out, t.model_proj)]):
        k -= 1  # the prediction at these parameters is not finite: fall back one step
        out = loop.outputs(res.params[k])
    return out, k
