"""Test-time adaptation (paper Eq. 13), in the manner of TENT: `TTAWrapper` wraps the user's ``nn.Module``
without touching it; every forward adapts a functional copy of the selected parameters with gradient steps on the
photometric consistency loss (`mvstta._inner_loop`) and returns the model's own output at them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
import warnings
from collections.abc import Hashable
from typing import Any

import torch
from torch import Tensor, nn

from ._checks import ADAPTATION_WARNINGS, UNMOVED_WHY
from ._functional import (
    adaptation_mode,
    model_lock,
    plain_checkpoints,
    select_parameter_names,
    substituted,
    theta_and_fixed,
)
from ._inner_loop import NO_CHANGE, NO_GRADIENT, InnerLoop, Steps, all_finite, default_photo_loss, photometric_objective
from ._onednn_conv3d import onednn_conv3d
from ._recipe import pending, resolve
from ._shortcuts import offer
from ._task import Task, at_scale, prepare, with_shared_prefix
from .adapters.base import ModelAdapter
from .adapters.staging import with_photo_stages
from .config import AUTO, COARSEST_REGULARIZER, RUNTIME_OPTIONS, TTAConfig, loss_top_k

__all__ = ["TTAWrapper"]


def _config_field(name: str, doc: str) -> property:
    """An attribute that reads and (validated) replaces one field of the wrapper's `TTAConfig`."""

    def set_field(self: TTAWrapper, value: Any) -> None:
        self.config = dataclasses.replace(self.config, **{name: value})

    return property(lambda self: getattr(self.config, name), set_field, doc=doc)


class TTAWrapper(nn.Module):
    """Wrap an MVS model so that it adapts itself to every test sample before predicting.

    ``forward(imgs, proj_matrices, depth_values, **kwargs)`` takes ``steps`` gradient steps
    ``phi <- phi - lr * grad L_photo(phi)`` from the model's parameters ``theta`` on the photometric loss of
    the model's depth over *all* given views, then returns the model's own output dict computed at ``phi``,
    plus ``out["tta"]``:

    * ``"loss"``: floats, the photometric loss before each step taken and, last, of the returned prediction;
    * ``"steps"``: steps taken; ``"skipped"``: steps not taken (adaptation stopped: a non-finite loss or gradient,
      or a step the guard rejected with all its backtracks; the prediction uses the last kept parameters);
    * ``"nonfinite"``: whether that happened; ``"no_gradient"``: the loss did not depend on the adapted
      parameters (e.g. an argmax depth head: use `ExpectationDepth`); ``"no_change"``: a step would have moved
      no adapted parameter, so it was not taken (a warning says why, once);
    * ``"adapted"``: ``False`` for a call of per-scene adaptation (``scene_samples``) after the scene's
      adapting samples: it predicted with the carried parameters, took no step and computed no loss (``"loss"``
      is empty);
    * ``"seconds"``: wall time of the whole call.

    The wrapped model is never written to: its parameters, buffers, ``.grad``, ``requires_grad`` and every
    module's ``training`` flag are the same afterwards, also when the loss raises. The steps run the model in
    training mode with normalisation and dropout layers in eval mode (public CasMVSNet / MVSNet code has in-place
    eval-mode paths that break autograd), or in its own modes where the adapter says its prediction is
    differentiable there (``adapt_in_own_mode``, MVSFormer++); the prediction runs in the model's own modes.
    Gradient-checkpointed sections run as plain calls. Works inside ``torch.no_grad()`` / ``inference_mode()``.
    The output carries no autograd graph, also for inputs that require grad (adaptation is inference; gradients
    through the steps are `MetaAuxTrainer`'s). Wrap the model itself, not a ``torch.compile``'d
    one: each adapting call substitutes new parameter tensors, which a compiled module recompiles for.

    Args:
        model: the MVS model, called as ``model(imgs, proj_matrices, depth_values, **kwargs)`` (see adapters).
        photo_loss: the auxiliary loss, e.g. `PhotometricConsistencyLoss` (``None``: that loss with
            the config's ``top_k``).
        config: a whole `TTAConfig`; ``None``: TTAConfig's defaults, the validated recipe.
        adapter: how to call the model and read its outputs; ``None`` picks one from the camera layout.
        onednn_backward: on the CPU, the steps' backward passes through one-sample, stride-1 ``nn.Conv3d``
            layers run as oneDNN convolutions instead of PyTorch's slow unfold path; every forward pass stays
            PyTorch's own (plain inference and the prediction equal to the bit), the gradients equal to float
            rounding. Nothing changes on other devices. Not part of the recipe (`RUNTIME_OPTIONS`).
        onednn_forward: on the CPU, the forward passes that build the steps' graphs run those convolutions on
            oneDNN too; the passes without a graph stay PyTorch's. The steps' losses and gradients then differ
            from PyTorch's at float rounding, which can move a guard decision.
        **fields: any `TTAConfig` field, e.g. ``steps=2`` or ``max_step=0.01``, in place of the
            config's. ``top_k`` defaults to the loss's.

    With nothing given, the wrapper adapts as `TTAConfig` says by default: 3 guarded steps, each at
    most 0.006 of each adapted tensor's norm, of the parameters the adapter's `recipe`
    chooses (cascade and MVSNet families: the coarsest stage's cost regulariser) on the photometric loss of the
    stage it chooses (the coarsest). What ``"auto"`` leaves to the adapter is resolved at the first call, from the
    model and its inputs, and written into ``tta.config`` (``params`` as module prefixes); a model the adapter
    cannot read adapts every parameter on the final depth's loss, said in one warning. ``tta.config`` is what
    `from_config` and a checkpoint's ``"tta"`` entry hold; `from_checkpoint` builds the wrapper from a
    checkpoint.

    Examples:
        >>> from mvstta.models import TinyMVSNet
        >>> from mvstta.data.synthetic import textured_plane_scene
        >>> batch = textured_plane_scene(views=3, height=32, width=40)
        >>> from mvstta import PhotometricConsistencyLoss
        >>> model = TinyMVSNet().eval()  # your model
        >>> tta = TTAWrapper(model, PhotometricConsistencyLoss(top_k=2))
        >>> out = tta(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        >>> out["depth"].shape, out["tta"]["steps"] + out["tta"]["skipped"]
        (torch.Size([1, 32, 40]), 3)
        >>> tta.config.params, tta.config.photo_stages  # the adapter's choice, resolved at the first call
        (['regularizers.0'], ['stage1'])
        >>> out["tta"]["loss"][-1] <= out["tta"]["loss"][0]  # guarded: never above the plain model's loss
        True
    """

    def __init__(self, model: nn.Module, photo_loss: nn.Module | None = None, config: TTAConfig | None = None, *,
                 adapter: ModelAdapter | None = None, onednn_backward: bool = RUNTIME_OPTIONS["onednn_backward"],
                 onednn_forward: bool = RUNTIME_OPTIONS["onednn_forward"], **fields: Any) -> None:
        super().__init__()
        if isinstance(model, TTAWrapper):  # its own steps would run inside every step of this one
            raise ValueError("model is already a TTAWrapper: wrap the model itself (TTAWrapper(tta.model, ...)), "
                             "and give the settings to that one wrapper")
        if config is not None and not isinstance(config, TTAConfig):
            raise ValueError(f"config must be a TTAConfig, got {type(config).__name__}")
        for name, value in (("onednn_backward", onednn_backward), ("onednn_forward", onednn_forward)):
            if not isinstance(value, bool):
                raise ValueError(f"TTAWrapper: {name} must be True or False, got {value!r}")
        #: how the steps run on this machine (`RUNTIME_OPTIONS`), beside the recipe ``self.config``
        self.runtime = {"onednn_backward": onednn_backward, "onednn_forward": onednn_forward}
        if config is None and "top_k" not in fields and loss_top_k(photo_loss) is not None:
            fields["top_k"] = loss_top_k(photo_loss)
        self._free = set(fields) if config is None else None  # the defaults: the adapter's recipe may set the rest
        try:
            config = TTAConfig.from_dict((config or TTAConfig()).to_dict(), **fields)
        except ValueError as e:
            raise ValueError(f"TTAWrapper: {e}") from None
        if not isinstance(model, nn.Module):
            raise ValueError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        self.model = model
        self.photo_loss = photo_loss if photo_loss is not None else default_photo_loss(config.top_k)
        self._user_adapter = adapter
        self._settle(config)
        self._state: dict[str, Tensor] | None = None
        self._calls = 0  # since reset(): per-scene adaptation adapts only the first config.scene_samples
        self._scene: Hashable | None = None  # of the last call, with scene_samples
        self._warned: set[str] = set()
        self._tally = (0, 0, 0)  # calls, steps asked and steps kept by the guard (for its warning)

    @classmethod
    def from_config(cls, model: nn.Module, config: TTAConfig, photo_loss: nn.Module | None = None, *,
                    adapter: ModelAdapter | None = None, onednn_backward: bool = RUNTIME_OPTIONS["onednn_backward"],
                    onednn_forward: bool = RUNTIME_OPTIONS["onednn_forward"]) -> TTAWrapper:
        """The wrapper a `TTAConfig` describes (e.g. read from a checkpoint's ``"tta"``); the
        photometric loss defaults to ``PhotometricConsistencyLoss(top_k=config.top_k)``.

        Examples:
            >>> from mvstta.models import TinyMVSNet
            >>> tta = TTAWrapper.from_config(TinyMVSNet().eval(), TTAConfig(steps=1, lr=1e-3))
            >>> tta.config.steps, tta.photo_loss.top_k
            (1, 3)
        """
        if not isinstance(config, TTAConfig):
            raise ValueError(f"config must be a TTAConfig, got {type(config).__name__}")
        return cls(model, photo_loss, config, adapter=adapter, onednn_backward=onednn_backward,
                   onednn_forward=onednn_forward)

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike, map_location: str | torch.device = "cpu",
                        **overrides: Any) -> TTAWrapper:
        """The model of an mvstta checkpoint (a path, or a shipped name such as ``"casmvsnet-cpu-meta"``)
        wrapped with the adaptation settings stored in it (``overrides``: `TTAConfig` fields to change, or
        the wrapper's runtime options); a checkpoint without them adapts with the defaults.

        Examples:
            >>> tta = TTAWrapper.from_checkpoint("casmvsnet-cpu-meta")
            >>> tta.config.steps, tta.config.guard
            (3, True)
        """
        from .models.registry import get_backbone, load_checkpoint, tta_config

        model, ckpt = load_checkpoint(checkpoint, map_location=map_location)
        return cls(model, None, tta_config(ckpt), adapter=get_backbone(ckpt["backbone"]).adapter(), **overrides)

    def _settle(self, config: TTAConfig) -> None:
        """Take ``config``; where it leaves no choice to the adapter, its adapter and adapted parameters now (the
        parameters it names are checked now in any case)."""
        self.config, self.adapter, self.param_names = config, self._user_adapter, None
        names = None if config.params in (AUTO, COARSEST_REGULARIZER) else select_parameter_names(self.model,
                                                                                                   config.params)
        unknown = sorted(set(config.step_sizes or {}) - set(names or ())) if names is not None else None
        if unknown:
            shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
            raise ValueError(f"step_sizes names {unknown}, which are not adapted parameters of "
                             f"{type(self.model).__name__} (adapted: {shown})")
        self.param_names, self._pending = names, pending(config) or self._free is not None
        if not self._pending:
            self.adapter = with_photo_stages(self._user_adapter, config.photo_stages)

    def _resolve(self, task: Task) -> Task:
        """At the first call: the adapter's choices for this model (`resolve`) made
        concrete in ``self.config``; the task with the adapter that scores the chosen stages."""
        with _autograd_copies():
            t = task.for_autograd()
            config, note = resolve(self.config, self.model, t.adapter, t.model_imgs, t.model_proj, t.depth_values,
                                   t.kwargs, self._free)
        self._free = None
        if note:
            warnings.warn(note, stacklevel=5)
        self._user_adapter = self._user_adapter or (task.adapter if config.photo_stages else None)
        self._settle(config)
        return dataclasses.replace(task, adapter=self.adapter or task.adapter)

    steps = _config_field("steps", "Adaptation steps per sample.")
    lr = _config_field("lr", "Step size alpha.")
    model_views = _config_field("model_views", "Views the model sees (the first N).")
    episodic = _config_field("episodic", "Whether every sample starts from theta.")

    def reset(self) -> None:
        """Forget the carried-over adaptation (continual and per-scene modes): the next sample starts from
        ``theta`` (and, with ``scene_samples``, adapts again; a call naming a new scene does this itself)."""
        self._state = None
        self._calls = 0
        self._scene: Hashable | None = None

    def adapted_parameters(self) -> dict[str, Tensor] | None:
        """In continual mode, the current adapted parameters (copies); ``None`` before the first sample."""
        return None if self._state is None else {k: v.clone() for k, v in self._state.items()}

    def forward(self, imgs: Tensor, proj_matrices: Any, depth_values: Tensor, *, scene: Hashable | None = None,
                **kwargs: Any) -> dict:
        # adaptation swaps parameters and modes on the module: one call at a time; checkpointed sections run plain
        with model_lock(self.model), plain_checkpoints(self.model):
            if self.config.scene_samples is not None:
                self._enter_scene(scene)
            return self._forward(imgs, proj_matrices, depth_values, **kwargs)

    def _enter_scene(self, scene: Hashable | None) -> None:
        """Per-scene adaptation: a call of another scene than the last starts from ``theta`` and adapts again."""
        if scene is None:
            raise ValueError(f"scene_samples={self.config.scene_samples} adapts on each scene's first samples: "
                             "call tta(imgs, proj_matrices, depth_values, scene=<the sample's scene id>)")
        if scene != self._scene:
            self.reset()
            self._scene = scene

    def _forward(self, imgs: Tensor, proj_matrices: Any, depth_values: Tensor, **kwargs: Any) -> dict:
        start = time.perf_counter()
        task = prepare(self.adapter, imgs, proj_matrices, depth_values, kwargs, self.config.model_views,
                       model=self.model)
        if self._pending:  # the first call: what the config leaves to the adapter
            task = self._resolve(task)
        if task.imgs.shape[0] > 1 and self.config.steps:
            self._warn_once("batch", samples=task.imgs.shape[0])
        self._calls += 1
        if self.config.scene_samples is not None and self._calls > self.config.scene_samples:
            return self._carried(task, start)
        with _autograd_copies():
            theta, fixed = theta_and_fixed(self.model, self.param_names, detached=True)
        phi = dict(self._state) if (not self.config.episodic and self._state is not None) else theta
        with substituted(self.model, fixed) as tied:  # the tensors that do not adapt: once for the whole call
            res = self._adapt(task, tied, phi)
            out = self._prediction(task, tied, res, theta)
        if not self.config.episodic:
            self._state = {k: v.detach() for k, v in res.params[-1].items()}
        return self._report(out, task, res, start)

    def _loop(self, task: Task, tied: bool, **kwargs: Any) -> InnerLoop:
        """The inner loop on ``task`` inside `substituted` (``tied``: what it yielded)."""
        return InnerLoop(self.model, self.photo_loss, task, self.config.lr, tie_weights=tied, **kwargs)

    def _carried(self, task: Task, start: float) -> dict:
        """A call of per-scene adaptation after the scene's adapting samples: the model's own output at the
        carried parameters (``theta`` before any), at the cost of plain inference: no step and no loss."""
        if self._state is None:
            with torch.no_grad():
                out = task.adapter.call(self.model, task.model_imgs, task.model_proj, task.depth_values, **task.kwargs)
        else:
            _, fixed = theta_and_fixed(self.model, self.param_names, detached=True)
            with substituted(self.model, fixed) as tied, torch.no_grad():
                out = self._loop(task, tied).outputs(self._state)
        report = {"loss": [], "steps": 0, "skipped": 0, "nonfinite": False, "no_gradient": False, "no_change": False,
                  "rejected": 0, "step_scales": [], "adapted": False}
        self._check_depth(out, task, report)
        return {**out, "tta": {**report, "seconds": time.perf_counter() - start}}

    def _adapt(self, task: Task, tied: bool, phi: dict[str, Tensor]) -> Steps:
        """The adaptation steps from ``phi`` (at ``adapt_scale``; guarded or plain), with the prediction and its
        loss where they come for free from the last step."""
        c, on = self.config, self.runtime
        if not c.steps:
            return Steps([phi])
        with _autograd_copies(), torch.enable_grad(), adaptation_mode(self.model, task.adapter.adapt_in_own_mode) \
                as modes, onednn_conv3d(self.model, any(on.values()), "graph" if on["onednn_forward"] else "pytorch"):
            small = at_scale(task, c.adapt_scale)
            base = small.for_autograd()
            split, stop, resume = offer(task.adapter, self.model, self.param_names, base, modes)
            with torch.no_grad():  # what the adapted parameters cannot change: once, without a graph
                adapting = with_shared_prefix(base, split)
            stepping = dataclasses.replace(adapting, kwargs={**adapting.kwargs, **stop}) if stop else adapting
            loop = InnerLoop.from_config(self.model, self.photo_loss, stepping, c, tie_weights=tied)
            res = loop.run(phi, c.steps, modes=modes)
            self._warn_about(res)
            if small is not task:  # the prediction is at full resolution; the objective at the adaptation's
                res.prediction = None
                if res.final is None and res.taken:
                    with torch.no_grad():
                        loss = loop.loss(loop.outputs(res.params[-1]))
                    res.final = math.nan if loss is None else float(loss)
            elif stop and res.taken:  # a truncated candidate is no prediction: the whole model, with the prefix,
                resumed = None  # or continuing after the kept candidate's stages
                if res.prediction is not None and split is not None:
                    prefix = resume(adapting.kwargs[split.keyword], res.prediction)
                    if prefix is not None:
                        resumed = self._loop(dataclasses.replace(
                            adapting, kwargs={**adapting.kwargs, split.keyword: prefix}), tied)
                with modes.own(), torch.no_grad():
                    res.prediction = self._predict(self._loop(adapting, tied), res, resumed)
            return res

    def _prediction(self, task: Task, tied: bool, res: Steps, theta: dict[str, Tensor]) -> dict:
        """The model's output at the adapted parameters: the one the steps computed, or the model's own call
        when nothing adapted, or one more forward pass."""
        if res.prediction is not None:
            return res.prediction
        with torch.no_grad():  # the output carries no graph, whatever the steps did
            if res.taken == 0 and res.params[0] is theta:  # nothing adapted: the model's own output
                return task.adapter.call(self.model, task.model_imgs, task.model_proj, task.depth_values,
                                         **task.kwargs)
            return self._predict(self._loop(task, tied), res)

    def _report(self, out: dict, task: Task, res: Steps, start: float) -> dict:
        """``out`` with ``out["tta"]``: the losses (the prediction's last), steps and what went wrong."""
        final = res.final
        if final is None:
            with torch.no_grad():
                loss = photometric_objective(self.photo_loss, task.adapter, out, task.imgs, task.proj_matrices)
            final = math.nan if loss is None else float(loss)
        report = {"nonfinite": res.nonfinite, "no_gradient": res.status == NO_GRADIENT,
                  "no_change": res.status == NO_CHANGE, "rejected": res.rejected, "step_scales": res.scales[:res.taken]}
        if res.nonfinite:  # in the steps, or only in the prediction, which fell back a step
            self._warn_once("nonfinite")
        self._check_depth(out, task, report)
        return {**out, "tta": {"loss": [*res.losses, final], "steps": res.taken,
                               "skipped": self.config.steps - res.taken, **report, "adapted": True,
                               "seconds": time.perf_counter() - start}}

    def _check_depth(self, out: dict, task: Task, report: dict) -> None:
        """``report["nonpositive_depth"]``: the share of scored depth pixels <= 0 (the photometric loss does not
        see them: a model predicting negative depth would show a loss of 0); warned once."""
        with torch.no_grad():
            depths = [t.depth for t in task.adapter.photo_targets(out, task.model_proj)]
            share = float(torch.stack([(d <= 0).float().mean() for d in depths]).mean()) if depths else 0.0
        report["nonpositive_depth"] = share
        if share > 0:
            self._warn_once("nonpositive_depth")

    def _warn_about(self, res: Steps) -> None:
        if not (res.nonfinite or res.status in (NO_GRADIENT, NO_CHANGE)):  # the steps the guard let through, so far
            calls, asked, kept = self._tally
            self._tally = (calls + 1, asked + self.config.steps, kept + res.taken)
            if res.harmful and 2 * self._tally[2] < self._tally[1]:
                self._warn_once("rejected", **dict(zip(("calls", "asked", "kept"), self._tally)))
        if res.status == NO_GRADIENT:  # (a non-finite loss or prediction is warned of in _report, for both)
            self._warn_once("no_gradient")
        if res.status == NO_CHANGE:
            self._warn_once("no_change", why=UNMOVED_WHY[res.unmoved])

    @staticmethod
    def _predict(loop: InnerLoop, res: Steps, resumed: InnerLoop | None = None) -> dict:
        """The model's output (in its own mode) at the last iterate whose scored depth is finite; ``resumed``,
        when given, computes it at ``res.params[-1]`` (continuing after what the kept candidate computed)."""
        while True:
            out = (resumed or loop).outputs(res.params[-1])
            resumed = None
            t = loop.task
            if res.taken == 0 or all_finite([p.depth for p in t.adapter.photo_targets(out, t.model_proj)]):
                return out
            res.params.pop()  # the prediction at these parameters is not finite: fall back one step
            res.nonfinite = True

    def _warn_once(self, key: str, **numbers: int) -> None:
        """Each warning of `ADAPTATION_WARNINGS` (with ``numbers`` filled in) at most once
        per wrapper."""
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(ADAPTATION_WARNINGS[key].format(**numbers), stacklevel=4)

    def extra_repr(self) -> str:
        c, adapted = self.config, "auto" if self.param_names is None else f"{len(self.param_names)} tensors"
        return f"steps={c.steps}, lr={c.lr}, params={adapted}, model_views={c.model_views}, episodic={c.episodic}"


def _autograd_copies() -> contextlib.AbstractContextManager:
    """Leave inference mode if the caller is in it, so that copies made inside are ordinary tensors."""
    return torch.inference_mode(False) if torch.is_inference_mode_enabled() else contextlib.nullcontext()
