"""Test-time adaptation (paper Eq. 13), in the manner of TENT: `TTAWrapper` wraps the user's ``nn.Module``
without touching it; every forward adapts a functional copy of the selected parameters with gradient steps on the
photometric consistency loss (`mvstta.adaptation`) and returns the model's own output at them.
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from collections.abc import Hashable
from typing import Any

import torch
from torch import Tensor, nn

from .adaptation.call import adapt, carried
from .adaptation.exclusive import model_lock, plain_checkpoints
from .adaptation.plan import Plan, adapted_names, needs_inputs, requested, resolve_plan
from .adaptation.report import Warnings
from .adaptation.steps import default_photo_loss
from .adaptation.task import prepare
from .adapters.base import ModelAdapter
from .config import TTAConfig
from .runtime import Runtime

__all__ = ["TTAWrapper"]


def _config_field(name: str, doc: str) -> property:
    """An attribute that reads one field of the recipe in effect (``tta.plan``'s once made) and replaces it in
    ``tta.config`` (validated; the plan is made again)."""

    def set_field(self: TTAWrapper, value: Any) -> None:
        self._take(dataclasses.replace(self.config, **{name: value}), None if self._given is None
                   else self._given | {name})

    return property(lambda self: getattr(self._recipe, name), set_field, doc=doc)


class TTAWrapper(nn.Module):
    """Wrap an MVS model so that it adapts itself to every test sample before predicting.

    ``forward(imgs, proj_matrices, depth_values, **kwargs)`` takes ``steps`` gradient steps
    ``phi <- phi - lr * grad L_photo(phi)`` from the model's parameters ``theta`` on the photometric loss of
    the model's depth over *all* given views, then returns the model's own output dict computed at ``phi``, plus
    ``out["tta"]``, the call's report: ``"loss"`` (before each step taken and, last, of the prediction),
    ``"steps"`` taken (a step that would move no adapted parameter is not one) and ``"skipped"``, what stopped
    them (``"nonfinite"``, ``"no_gradient"``, ``"no_change"``, ``"rejected"``), ``"adapted"`` (``False`` for a
    per-scene call after the scene's adapting samples) and ``"seconds"``; docs/api.md describes each key.

    The wrapped model is never written to (parameters, buffers, ``.grad``, ``requires_grad``, ``training``
    flags), also when the loss raises. The steps run the model in training mode with normalisation and dropout
    layers in eval mode (or in its own modes where the adapter's ``adapt_in_own_mode`` says so), the prediction in
    the model's own modes; gradient-checkpointed sections run as plain calls. Works inside ``torch.no_grad()`` /
    ``inference_mode()``; the output carries no autograd graph. Wrap the model itself, not a ``torch.compile``'d
    one (each call substitutes new parameter tensors).

    Args:
        model: the MVS model, called as ``model(imgs, proj_matrices, depth_values, **kwargs)`` (see adapters).
        photo_loss: the auxiliary loss, e.g. `PhotometricConsistencyLoss` (``None``: that loss with
            the config's ``top_k``).
        config: a whole `TTAConfig`; ``None``: TTAConfig's defaults, the validated recipe.
        adapter: how to call the model and read its outputs; ``None`` picks one from the camera layout.
        runtime: how the steps run on this machine (`Runtime`; ``None``: ``Runtime()``, the steps' passes
            through 3-D convolutions on oneDNN on the CPU).
        **fields: any `TTAConfig` field, e.g. ``steps=2`` or ``max_step=0.01``, in place of the
            config's. ``top_k`` defaults to the loss's.

    With nothing given, the wrapper adapts as `TTAConfig` says by default: 3 guarded steps, each at most 0.006 of
    each adapted tensor's norm (scaled with the image height where the adapter says), of the parameters the
    adapter's ``recipe`` chooses (cascade and MVSNet families: the coarsest stage's cost regulariser) on the
    photometric loss of the stage it chooses (the coarsest).
    ``tta.config`` stays as given; what it leaves to the adapter is chosen at the first call, from the model and
    its inputs, and shown in ``tta.plan`` (a `Plan`); a model the adapter cannot read adapts every parameter on
    the final depth's loss, said in one warning. `from_checkpoint` builds the wrapper from a checkpoint.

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
        >>> tta.config.params, tta.plan.config.params, tta.plan.config.photo_stages  # chosen at the first call
        ('auto', ['regularizers.0'], ['stage1'])
        >>> out["tta"]["loss"][-1] <= out["tta"]["loss"][0]  # guarded: never above the plain model's loss
        True
    """

    def __init__(self, model: nn.Module, photo_loss: nn.Module | None = None, config: TTAConfig | None = None, *,
                 adapter: ModelAdapter | None = None, runtime: Runtime | None = None, **fields: Any) -> None:
        super().__init__()
        if isinstance(model, TTAWrapper):  # its own steps would run inside every step of this one
            raise ValueError("model is already a TTAWrapper: wrap the model itself (TTAWrapper(tta.model, ...)), "
                             "and give the settings to that one wrapper")
        if not isinstance(runtime, (Runtime, type(None))):
            raise ValueError(f"runtime must be a Runtime, got {type(runtime).__name__}")
        #: how the steps run on this machine (`Runtime`), beside the recipe ``self.config``
        self.runtime = runtime if runtime is not None else Runtime()
        config, given = requested(_checked(config), fields, photo_loss)
        if not isinstance(model, nn.Module):
            raise ValueError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        self.model, self._adapter = model, adapter
        self.photo_loss = photo_loss if photo_loss is not None else default_photo_loss(config.top_k)
        self._take(config, given)
        self._warnings = Warnings()
        self.reset()

    @classmethod
    def from_config(cls, model: nn.Module, config: TTAConfig, photo_loss: nn.Module | None = None, *,
                    adapter: ModelAdapter | None = None, runtime: Runtime | None = None) -> TTAWrapper:
        """The wrapper a `TTAConfig` describes (e.g. read from a checkpoint's ``"tta"``); the
        photometric loss defaults to ``PhotometricConsistencyLoss(top_k=config.top_k)``.

        Examples:
            >>> from mvstta.models import TinyMVSNet
            >>> tta = TTAWrapper.from_config(TinyMVSNet().eval(), TTAConfig(steps=1, lr=1e-3))
            >>> tta.config.steps, tta.photo_loss.top_k
            (1, 3)
        """
        return cls(model, photo_loss, _checked(config, none=False), adapter=adapter, runtime=runtime)

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike, map_location: str | torch.device = "cpu",
                        **overrides: Any) -> TTAWrapper:
        """The model of an mvstta checkpoint (a path, or a shipped name such as ``"casmvsnet-cpu-meta"``)
        wrapped with the adaptation settings stored in it (``overrides``: `TTAConfig` fields to change, or
        ``runtime``); a checkpoint without them adapts with the defaults.

        Examples:
            >>> tta = TTAWrapper.from_checkpoint("casmvsnet-cpu-meta")
            >>> tta.config.steps, tta.config.guard.max_coverage_drop
            (3, 0.01)
        """
        from .models.registry import get_backbone, load_checkpoint, tta_config

        model, ckpt = load_checkpoint(checkpoint, map_location=map_location)
        return cls(model, None, tta_config(ckpt), adapter=get_backbone(ckpt["backbone"]).adapter(), **overrides)

    @property
    def config(self) -> TTAConfig:
        """The recipe as given (``"auto"`` left as it is); assigning one makes the plan again."""
        return self._config

    @config.setter
    def config(self, config: TTAConfig) -> None:
        self._take(_checked(config, none=False), None)

    @property
    def plan(self) -> Plan | None:
        """What the wrapper adapts (`Plan`); ``None`` until the first call where the config leaves a choice to
        the adapter."""
        return self._plan

    @property
    def adapter(self) -> ModelAdapter | None:
        """The adapter the calls use (``None``: the one the camera layout picks)."""
        return self._plan.adapter if self._plan is not None else self._adapter

    @property
    def _recipe(self) -> TTAConfig:
        return self._plan.config if self._plan is not None else self._config

    def _take(self, config: TTAConfig, given: set[str] | None) -> None:
        """Adapt as ``config`` says: its plan now where it needs no inputs, else at the next call (the parameters
        it names are checked now in any case)."""
        plan = None if needs_inputs(config, given) else resolve_plan(config, self.model, self._adapter)
        if plan is None:
            adapted_names(self.model, config)  # resolve_plan checks them where it runs now
        self._config, self._given, self._plan = config, given, plan

    steps = _config_field("steps", "Adaptation steps per sample.")
    lr = _config_field("lr", "Step size alpha.")
    model_views = _config_field("model_views", "Views the model sees (the first N).")
    episodic = _config_field("episodic", "Whether every sample starts from theta.")

    def reset(self) -> None:
        """Forget the carried-over adaptation (continual and per-scene modes): the next sample starts from
        ``theta`` (and, with ``scene_samples``, adapts again; a call naming a new scene does this itself)."""
        self._state: dict[str, Tensor] | None = None  # continual and per-scene modes: the carried parameters
        self._calls = 0  # since reset(): per-scene adaptation adapts only the first config.scene_samples
        self._scene: Hashable | None = None  # of the last call, with scene_samples

    def adapted_parameters(self) -> dict[str, Tensor] | None:
        """In continual mode, the current adapted parameters (copies); ``None`` before the first sample."""
        return None if self._state is None else {k: v.clone() for k, v in self._state.items()}

    def forward(self, imgs: Tensor, proj_matrices: Any, depth_values: Tensor, *, scene: Hashable | None = None,
                **kwargs: Any) -> dict:
        # adaptation swaps parameters and modes on the module: one call at a time; checkpointed sections run plain
        with model_lock(self.model), plain_checkpoints(self.model):
            started = time.perf_counter()
            if self._recipe.scene_samples is not None:
                self._enter_scene(scene)
            task = prepare(self.adapter, imgs, proj_matrices, depth_values, kwargs, self._recipe.model_views,
                           model=self.model)
            if self._plan is None:  # the first call: what the config leaves to the adapter
                self._plan = resolve_plan(self._config, self.model, self._adapter, task, self._given)
                if self._plan.note:
                    warnings.warn(self._plan.note, stacklevel=3)
            plan = self._plan
            task = dataclasses.replace(task, adapter=plan.adapter or task.adapter)
            if task.imgs.shape[0] > 1 and plan.config.steps:
                self._warnings.once("batch", samples=task.imgs.shape[0])
            self._calls += 1
            if plan.config.scene_samples is not None and self._calls > plan.config.scene_samples:
                result = carried(self.model, self.photo_loss, plan, task, self._state, started)
            else:
                result = adapt(self.model, self.photo_loss, plan, self.runtime, task,
                               None if plan.config.episodic else self._state, started)
                if not plan.config.episodic:
                    self._state = {k: v.detach() for k, v in result.params.items()}
            self._warnings.say(result)
            return result.output

    def _enter_scene(self, scene: Hashable | None) -> None:
        """Per-scene adaptation: a call of another scene than the last starts from ``theta`` and adapts again."""
        if scene is None:
            raise ValueError(f"scene_samples={self._recipe.scene_samples} adapts on each scene's first samples: "
                             "call tta(imgs, proj_matrices, depth_values, scene=<the sample's scene id>)")
        if scene != self._scene:
            self.reset()
            self._scene = scene

    def extra_repr(self) -> str:
        c, plan = self._recipe, self._plan
        adapted = "auto" if plan is None else f"{len(plan.param_names)} tensors"
        return f"steps={c.steps}, lr={c.lr}, params={adapted}, model_views={c.model_views}, episodic={c.episodic}"


def _checked(config: Any, none: bool = True) -> Any:
    """``config`` where it is a `TTAConfig` (or, with ``none``, ``None``: the defaults), else a ``ValueError``
    naming its type."""
    if not (isinstance(config, TTAConfig) or (none and config is None)):
        raise ValueError(f"config must be a TTAConfig, got {type(config).__name__}")
    return config
