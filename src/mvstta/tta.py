"""Test-time adaptation: a few photometric gradient steps on a functional copy of the model (paper Eq. 13).

One file for one idea, in the manner of TENT: :class:`TTAWrapper` wraps the user's ``nn.Module`` without
touching it. Every forward adapts a functional copy of the selected parameters with plain gradient descent
on the photometric consistency loss and returns the model's own output computed with the adapted
parameters.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from ._functional import (
    ParamSpec,
    adaptation_mode,
    all_finite,
    call_with,
    check_step_settings,
    select_parameter_names,
)
from .adapters.base import ModelAdapter, auto_adapter
from .losses.photometric import PhotometricConsistencyLoss

__all__ = ["TTAWrapper", "photometric_objective"]


def photometric_objective(
    photo_loss: nn.Module, adapter: ModelAdapter, outputs: Mapping, imgs: Tensor, proj_matrices: Any
) -> Tensor | None:
    """The photometric loss of a model output over all views; ``None`` when a scored depth is non-finite.

    Args:
        photo_loss: e.g. :class:`~mvstta.PhotometricConsistencyLoss`, called as
            ``photo_loss(depth, imgs, intrinsics, extrinsics)``.
        adapter: says which depth(s) to score and with which cameras.
        outputs: the model's output dict.
        imgs: ``(B, V, 3, H, W)`` all views (reference first), including those the model did not see.
        proj_matrices: the cameras of all ``V`` views, in the adapter's layout.
    """
    total = None
    for target in adapter.photo_targets(outputs, proj_matrices):
        if not bool(torch.isfinite(target.depth).all()):
            return None
        if isinstance(photo_loss, PhotometricConsistencyLoss) and type(photo_loss).forward is _BASE_FORWARD:
            # inputs were validated once by the adapter: skip the per-call checks
            value = photo_loss.compute(target.depth, imgs, target.intrinsics, target.extrinsics)
        else:
            value = photo_loss(target.depth, imgs, target.intrinsics, target.extrinsics)
        value = target.weight * value
        total = value if total is None else total + value
    return total


_BASE_FORWARD = PhotometricConsistencyLoss.forward


def _detach_inputs(x: Any) -> Any:
    """Copies of inference-mode tensors that autograd may use."""
    if isinstance(x, Tensor):
        return x.clone() if x.is_inference() else x
    if isinstance(x, Mapping):
        return {k: _detach_inputs(v) for k, v in x.items()}
    return x


class TTAWrapper(nn.Module):
    """Wrap an MVS model so that it adapts itself to every test sample before predicting.

    ``forward(imgs, proj_matrices, depth_values, **kwargs)`` takes ``steps`` gradient steps
    ``phi <- phi - lr * grad L_photo(phi)`` from the model's parameters ``theta`` on the photometric loss of
    the model's depth over *all* given views, then returns the model's own output dict computed at ``phi``,
    plus ``out["tta"]``:

    * ``"loss"``: floats, the photometric loss before each step taken and, last, of the returned prediction;
    * ``"steps"``: steps taken; ``"skipped"``: steps not taken because a loss or gradient was non-finite
      (adaptation stops there and the prediction uses the last finite parameters);
    * ``"nonfinite"``: whether that happened; ``"no_gradient"``: the loss did not depend on the adapted
      parameters (e.g. an argmax depth head: use :class:`~mvstta.ExpectationDepth`);
    * ``"seconds"``: wall time of the whole call.

    The wrapped model is never written to: its parameters, buffers, ``.grad``, ``requires_grad`` and every
    module's ``training`` flag are the same afterwards, also when the loss raises. During adaptation the model
    runs in training mode with normalisation and dropout layers in eval mode (public MVS code has in-place
    eval-mode paths that break autograd); the final prediction runs in the model's own mode. Adaptation works
    inside the caller's ``torch.no_grad()`` or ``torch.inference_mode()``.

    Args:
        model: the MVS model, called as ``model(imgs, proj_matrices, depth_values, **kwargs)`` (see adapters).
        photo_loss: the auxiliary loss, e.g. :class:`~mvstta.PhotometricConsistencyLoss`.
        steps: number of adaptation steps (0 returns exactly the model's output).
        lr: adaptation learning rate ``alpha``.
        adapter: how to call the model and read its outputs; ``None`` picks one from the camera layout.
        params: which parameters adapt: ``None`` (all with ``requires_grad``), a regex, or names / module
            prefixes (see ``docs/api.md``). The rest stay at ``theta``.
        model_views: ``N``, the number of views the model sees (the first ``N``); the loss sees all views
            given. ``None``: the model sees all.
        episodic: ``True`` (the paper): every sample starts from ``theta``. ``False``: adaptation carries over
            from sample to sample (continual, Tonioni et al.) until :meth:`reset`.

    Example:
        >>> from mvstta.models import TinyMVSNet
        >>> from mvstta.data.synthetic import textured_plane_scene
        >>> batch = textured_plane_scene(views=3, height=32, width=40)
        >>> model = TinyMVSNet().eval()
        >>> tta = TTAWrapper(model, PhotometricConsistencyLoss(top_k=2), steps=2, lr=1e-3)
        >>> out = tta(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        >>> out["depth"].shape, out["tta"]["steps"]
        (torch.Size([1, 32, 40]), 2)
    """

    def __init__(
        self,
        model: nn.Module,
        photo_loss: nn.Module,
        steps: int = 2,
        lr: float = 1e-4,
        *,
        adapter: ModelAdapter | None = None,
        params: ParamSpec = None,
        model_views: int | None = None,
        episodic: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(model, nn.Module):
            raise ValueError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        check_step_settings("steps", steps, "lr", lr, model_views)
        self.model = model
        self.photo_loss = photo_loss
        self.steps = steps
        self.lr = float(lr)
        self.adapter = adapter
        self.model_views = model_views
        self.episodic = bool(episodic)
        self.param_names = select_parameter_names(model, params)
        self._state: dict[str, Tensor] | None = None
        self._warned_no_grad = False

    def reset(self) -> None:
        """Forget the carried-over adaptation (continual mode): the next sample starts from ``theta``."""
        self._state = None

    def adapted_parameters(self) -> dict[str, Tensor] | None:
        """In continual mode, the current adapted parameters (copies); ``None`` before the first sample."""
        return None if self._state is None else {k: v.clone() for k, v in self._state.items()}

    def forward(self, imgs: Tensor, proj_matrices: Any, depth_values: Tensor, **kwargs: Any) -> dict:
        start = time.perf_counter()
        adapter = self.adapter if self.adapter is not None else auto_adapter(proj_matrices)
        adapter.validate(imgs, proj_matrices, depth_values)
        V = imgs.shape[1]
        n = self.model_views if self.model_views is not None else V
        if n > V:
            raise ValueError(f"model_views={n} but imgs {tuple(imgs.shape)} holds only {V} views")
        model_imgs, model_proj = imgs[:, :n], adapter.select_views(proj_matrices, n)

        grad_ctx = torch.inference_mode(False) if torch.is_inference_mode_enabled() else contextlib.nullcontext()
        with grad_ctx:  # copies made here are ordinary tensors, usable by autograd
            named = dict(self.model.named_parameters())
            theta = {k: named[k].detach() for k in self.param_names}
            fixed: dict[str, Tensor] = {k: p.detach() for k, p in named.items() if k not in theta}
            fixed.update({k: b.clone() for k, b in self.model.named_buffers()})
        phi = dict(self._state) if (not self.episodic and self._state is not None) else theta
        history = [phi]
        losses: list[float] = []
        nonfinite = no_gradient = False
        taken = 0

        if self.steps > 0:
            with grad_ctx, torch.enable_grad(), adaptation_mode(self.model):
                a_imgs, a_proj = _detach_inputs(imgs), _detach_inputs(proj_matrices)
                a_dv, a_kwargs = _detach_inputs(depth_values), _detach_inputs(kwargs)
                a_model_imgs, a_model_proj = a_imgs[:, :n], adapter.select_views(a_proj, n)
                for _ in range(self.steps):
                    leaves = {k: v.detach().requires_grad_(True) for k, v in phi.items()}
                    out = call_with(self.model, adapter, {**fixed, **leaves}, a_model_imgs, a_model_proj, a_dv,
                                    a_kwargs)
                    loss = photometric_objective(self.photo_loss, adapter, out, a_imgs, a_proj)
                    if loss is None or not bool(torch.isfinite(loss)):
                        losses.append(math.nan)
                        nonfinite = True
                        break
                    losses.append(float(loss.detach()))
                    if not loss.requires_grad:
                        no_gradient = True
                        self._warn_no_grad()
                        break
                    grads = torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)
                    grads = [torch.zeros_like(p) if g is None else g for p, g in zip(leaves.values(), grads)]
                    if not all_finite(grads):
                        nonfinite = True
                        break
                    phi = {k: (p - self.lr * g).detach() for (k, p), g in zip(leaves.items(), grads)}
                    history.append(phi)
                    taken += 1

        if taken == 0 and phi is theta:
            out = adapter.call(self.model, model_imgs, model_proj, depth_values, **kwargs)
        else:
            out = None
            while history:
                phi = history[-1]
                out = call_with(self.model, adapter, {**fixed, **phi}, model_imgs, model_proj, depth_values, kwargs)
                if len(history) == 1 or all_finite([t.depth for t in adapter.photo_targets(out, model_proj)]):
                    break
                history.pop()  # the prediction at these parameters is not finite: fall back one step
                taken -= 1
                nonfinite = True
        with torch.no_grad():
            final = photometric_objective(self.photo_loss, adapter, out, imgs, proj_matrices)
        losses.append(math.nan if final is None else float(final))
        if not self.episodic:
            self._state = {k: v.detach() for k, v in phi.items()}
        out = dict(out) if not isinstance(out, dict) else out
        out["tta"] = {
            "loss": losses,
            "steps": taken,
            "skipped": self.steps - taken,
            "nonfinite": nonfinite,
            "no_gradient": no_gradient,
            "seconds": time.perf_counter() - start,
        }
        return out

    def _warn_no_grad(self) -> None:
        if not self._warned_no_grad:
            self._warned_no_grad = True
            warnings.warn(
                "the photometric loss does not depend on the adapted parameters, so TTA changes nothing. "
                "Winner-take-all (argmax) depth heads have no gradient: wrap the adapter in "
                "mvstta.ExpectationDepth; or check params= selects parameters upstream of the depth.",
                stacklevel=3,
            )

    def extra_repr(self) -> str:
        return (f"steps={self.steps}, lr={self.lr}, params={len(self.param_names)} tensors, "
                f"model_views={self.model_views}, episodic={self.episodic}")
