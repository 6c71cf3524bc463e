"""Meta-auxiliary training (paper Eq. 11-12, Alg. 1): teach the model to profit from photometric TTA.

For each sample ``b`` of a batch, the selected parameters take ``inner_steps`` gradient steps on the
photometric loss over all views, ``phi_b = theta - alpha * grad L_photo(theta)``; the primary (supervised)
loss of the model at ``phi_b`` on the first ``N`` views is backpropagated to ``theta`` (through the inner
updates unless ``first_order``), summed over ``b``, and the user's optimizer steps ``theta``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ._atomic import atomic_torch_save
from ._functional import ParamSpec, all_finite, call_with, check_step_settings, select_parameter_names
from .adapters.base import ModelAdapter, auto_adapter
from .tta import photometric_objective

__all__ = ["MetaAuxTrainer"]

PrimaryLoss = Callable[[Mapping, Mapping], Tensor]


def _sample(batch: Any, b: int, size: int) -> Any:
    """Sample ``b`` of a batch (tensors with leading dim ``size`` sliced to ``b:b+1``, nested dicts too)."""
    if isinstance(batch, Tensor):
        return batch[b:b + 1] if batch.dim() > 0 and batch.shape[0] == size else batch
    if isinstance(batch, Mapping):
        return {k: _sample(v, b, size) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)) and len(batch) == size:
        return batch[b:b + 1]
    return batch


class MetaAuxTrainer:
    """MAML-style meta-auxiliary training of an MVS model with ``torch.func`` functional updates.

    The model is used in whatever mode the caller put it in (normally ``model.train()``); batch-norm running
    statistics update as in ordinary training.

    Args:
        model: the MVS model (its parameters are ``theta``).
        photo_loss: the auxiliary loss, e.g. :class:`~mvstta.PhotometricConsistencyLoss`.
        primary_loss: ``primary_loss(outputs, batch) -> scalar``, e.g. :class:`~mvstta.CascadeDepthLoss`; it
            receives one sample's batch dict (batch size 1).
        optimizer: a ``torch.optim`` optimizer over the model's parameters (the outer learning rate ``beta``).
        inner_steps: photometric steps per sample.
        inner_lr: inner learning rate ``alpha``.
        first_order: drop second-order terms (the inner gradient is taken without ``create_graph``).
        adapter: how to call the model; ``None`` picks one from the camera layout.
        params: which parameters the inner loop adapts (as :class:`~mvstta.TTAWrapper`); all parameters in
            ``optimizer`` receive the outer gradient.
        model_views: ``N``, the views the model sees (inner and outer); the photometric loss sees all.

    ``step(batch)`` takes a dict with ``imgs`` ``(B, V, 3, H, W)``, ``proj_matrices``, ``depth_values`` and the
    ground truth ``primary_loss`` reads (``depth``/``mask``, per stage for cascade models), optionally
    ``model_kwargs`` (extra keyword arguments of the model), and returns floats:
    ``primary_loss`` (summed over samples), ``inner_loss_k`` (photometric loss before inner step ``k``,
    mean over samples), ``skipped_inner``/``skipped_outer`` (non-finite inner or outer losses), ``seconds``.

    Data-parallel training: when ``torch.distributed`` is initialised, gradients are summed over ranks after
    the outer backward (each rank holding its part of the meta-batch), so Eq. 12's sum spans all ranks.

    Example:
        >>> from mvstta.models import TinyMVSNet
        >>> from mvstta.data.synthetic import textured_plane_scene
        >>> model = TinyMVSNet().train()
        >>> trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
        ...                          torch.optim.Adam(model.parameters(), 1e-4))
        >>> sorted(trainer.step(textured_plane_scene(views=3, height=32, width=40)))[:2]
        ['inner_loss_0', 'primary_loss']
    """

    def __init__(
        self,
        model: nn.Module,
        photo_loss: nn.Module,
        primary_loss: PrimaryLoss,
        optimizer: torch.optim.Optimizer,
        *,
        inner_steps: int = 1,
        inner_lr: float = 1e-4,
        first_order: bool = False,
        adapter: ModelAdapter | None = None,
        params: ParamSpec = None,
        model_views: int | None = None,
    ) -> None:
        check_step_settings("inner_steps", inner_steps, "inner_lr", inner_lr, model_views)
        self.model = model
        self.photo_loss = photo_loss
        self.primary_loss = primary_loss
        self.optimizer = optimizer
        self.inner_steps = inner_steps
        self.inner_lr = float(inner_lr)
        self.first_order = bool(first_order)
        self.adapter = adapter
        self.model_views = model_views
        self.param_names = select_parameter_names(model, params)
        self.step_count = 0

    # ------------------------------------------------------------------ training
    def compute_gradients(self, batch: Mapping) -> dict[str, float]:
        """Accumulate the meta-gradient of ``batch`` into the parameters' ``.grad`` (no optimizer step)."""
        start = time.perf_counter()
        for key in ("imgs", "proj_matrices", "depth_values"):
            if key not in batch:
                raise ValueError(f"batch lacks {key!r}; it has {sorted(batch)}")
        imgs, proj, depth_values = batch["imgs"], batch["proj_matrices"], batch["depth_values"]
        adapter = self.adapter if self.adapter is not None else auto_adapter(proj)
        adapter.validate(imgs, proj, depth_values)
        B, V = imgs.shape[:2]
        n = self.model_views if self.model_views is not None else V
        if n > V:
            raise ValueError(f"model_views={n} but imgs {tuple(imgs.shape)} holds only {V} views")

        named = dict(self.model.named_parameters())
        inner_sums = [0.0] * self.inner_steps
        inner_counts = [0] * self.inner_steps
        primary_total = 0.0
        skipped_inner = skipped_outer = 0
        for b in range(B):
            sample = _sample(batch, b, B)
            s_imgs, s_proj, s_dv = sample["imgs"], sample["proj_matrices"], sample["depth_values"]
            m_imgs, m_proj = s_imgs[:, :n], adapter.select_views(s_proj, n)
            kwargs = dict(sample.get("model_kwargs", {}))
            phi = {k: named[k] for k in self.param_names}
            for k in range(self.inner_steps):
                out = call_with(self.model, adapter, phi, m_imgs, m_proj, s_dv, kwargs)
                loss = photometric_objective(self.photo_loss, adapter, out, s_imgs, s_proj)
                if loss is None or not bool(torch.isfinite(loss)):
                    skipped_inner += 1
                    break
                inner_sums[k] += float(loss.detach())
                inner_counts[k] += 1
                if not loss.requires_grad:
                    break
                grads = torch.autograd.grad(loss, list(phi.values()), create_graph=not self.first_order,
                                            allow_unused=True)
                grads = [torch.zeros_like(p) if g is None else g for p, g in zip(phi.values(), grads)]
                if not all_finite([g.detach() for g in grads]):
                    skipped_inner += 1
                    break
                if self.first_order:
                    grads = [g.detach() for g in grads]
                phi = {name: p - self.inner_lr * g for (name, p), g in zip(phi.items(), grads)}
            out = call_with(self.model, adapter, phi, m_imgs, m_proj, s_dv, kwargs)
            primary = self.primary_loss(out, sample)
            if not bool(torch.isfinite(primary)):
                skipped_outer += 1
                continue
            primary.backward()
            primary_total += float(primary.detach())
        self._sync_gradients()
        logs = {"primary_loss": primary_total if skipped_outer < B else math.nan}
        for k in range(self.inner_steps):
            logs[f"inner_loss_{k}"] = inner_sums[k] / inner_counts[k] if inner_counts[k] else math.nan
        logs.update(skipped_inner=float(skipped_inner), skipped_outer=float(skipped_outer),
                    seconds=time.perf_counter() - start)
        self._last_all_skipped = skipped_outer == B
        return logs

    def step(self, batch: Mapping) -> dict[str, float]:
        """One meta-iteration of Alg. 1 on ``batch``: zero grads, meta-gradient, optimizer step."""
        self.optimizer.zero_grad(set_to_none=True)
        logs = self.compute_gradients(batch)
        if not self._last_all_skipped:
            self.optimizer.step()
            self.step_count += 1
        logs["step"] = float(self.step_count)
        return logs

    def _sync_gradients(self) -> None:
        """Sum gradients over data-parallel ranks (no-op without an initialised process group)."""
        dist = torch.distributed
        if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
            return
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in params])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        offset = 0
        for p in params:
            p.grad.copy_(flat[offset:offset + p.numel()].view_as(p))
            offset += p.numel()

    # ------------------------------------------------------------------ state
    def config(self) -> dict[str, Any]:
        """The settings that define the meta-training (saved with the state)."""
        return {"inner_steps": self.inner_steps, "inner_lr": self.inner_lr, "first_order": self.first_order,
                "params": list(self.param_names), "model_views": self.model_views}

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "step": self.step_count, "config": self.config()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for key in ("model", "optimizer", "step"):
            if key not in state:
                raise ValueError(f"meta-training state lacks {key!r}; it has {sorted(state)}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step_count = int(state["step"])

    def save(self, path: str | os.PathLike) -> Path:
        """Write the state atomically (a temporary file in the same folder, then renamed)."""
        return atomic_torch_save(self.state_dict(), path)

    def load(self, path: str | os.PathLike) -> None:
        """Resume from a file written by :meth:`save` (loaded with ``weights_only=True``)."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"no meta-training checkpoint at {path}")
        self.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))

