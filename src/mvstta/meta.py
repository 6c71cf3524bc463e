"""Meta-auxiliary training (paper Eq. 11-12, Alg. 1): teach the model to profit from photometric TTA.

For each sample ``b`` of a batch, the selected parameters take ``inner_steps`` gradient steps on the
photometric loss over all views, ``phi_b = theta - alpha * grad L_photo(theta)``; the primary (supervised)
loss of the model at ``phi_b`` on the first ``N`` views is backpropagated to ``theta`` (through the inner
updates unless ``first_order``), summed over ``b``, and the user's optimizer steps ``theta``. With
``primary_at_start = w > 0`` the outer loss of a sample is ``L_pri(phi_b) + w * L_pri(theta)``: the model is
also kept good before its steps (the paper's Eq. 12 is ``w = 0``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ._checkpoint import read_checkpoint, write_checkpoint
from ._checks import input_checks
from ._nested import sample_of
from .adaptation.exclusive import plain_checkpoints
from .adaptation.parameters import ParamSpec, select_parameter_names
from .adaptation.plan import leaves_choice
from .adaptation.stages import with_photo_stages
from .adaptation.steps import NONFINITE, InnerLoop
from .adaptation.task import prepare, with_shared_prefix
from .adaptation.vectorized import meta_losses, shared_split
from .adapters import ModelAdapter, auto_adapter
from .config import AUTO, TTAConfig, loss_top_k
from .onednn_conv3d import onednn_conv3d
from .runtime import PYTORCH_RUNTIME, Runtime

__all__ = ["MetaAuxTrainer"]

PrimaryLoss = Callable[[Mapping, Mapping], Tensor]
_INNER_NAMES = {"steps": "inner_steps", "lr": "inner_lr"}


class MetaAuxTrainer:
    """MAML-style meta-auxiliary training of an MVS model with ``torch.func`` functional updates.

    The model is used in whatever mode the caller put it in (normally ``model.train()``); batch-norm running
    statistics update as in ordinary training.

    Args:
        model: the MVS model (its parameters are ``theta``).
        photo_loss: the auxiliary loss, e.g. `PhotometricConsistencyLoss`.
        primary_loss: ``primary_loss(outputs, batch) -> scalar``, e.g. `CascadeDepthLoss`; it
            receives one sample's batch dict (batch size 1).
        optimizer: a ``torch.optim`` optimizer over the model's parameters (the outer learning rate ``beta``).
        inner_steps: photometric steps per sample.
        inner_lr: inner learning rate ``alpha``.
        first_order: drop second-order terms (the inner gradient is taken without ``create_graph``).
        adapter: how to call the model; ``None`` picks one from the camera layout.
        params: which parameters the inner loop adapts (as `TTAWrapper`); all parameters in
            ``optimizer`` receive the outer gradient.
        model_views: ``N``, the views the model sees (inner and outer); the photometric loss sees all.
        vectorize: run the inner loops of a meta-batch as one batched computation (``torch.func.vmap`` over
            the samples: one forward per step with per-sample parameters) instead of one sample after another;
            the same meta-gradient up to float rounding. Models, adapters or losses that ``vmap`` cannot run
            (data-dependent Python branches, batch norm updating its statistics) fall back to the loop with
            one warning.
        runtime: how the 3-D convolutions run on the CPU (`Runtime`); default `PYTORCH_RUNTIME`, as PyTorch
            dispatches them. ``Runtime(onednn_forward=True)``: the model's stride-1 ``nn.Conv3d`` layers run
            forward and backward as oneDNN convolutions (inside ``vmap`` sample by sample where the kernels differ
            per sample, as one batch where they are shared) instead of PyTorch's slow kernels for 3-D convolutions
            with few channels and its grouped convolution for ``vmap``'s per-sample kernels;
            ``Runtime(onednn_forward=False)``: only the backward passes of one-sample convolutions outside
            ``vmap``. The same meta-gradient up to float rounding; other devices, dtypes and convolutions keep
            PyTorch's dispatch.
        primary_at_start: ``w``, the weight of the primary loss of the model at ``theta`` (before the inner
            steps) added to each sample's outer loss; ``0`` (default) is the paper's outer loss alone. It costs
            one more forward and backward pass per sample.
        inner: the inner loop as a whole `TTAConfig`, in place of ``inner_steps``, ``inner_lr``,
            ``params`` and ``model_views`` (`from_config` is this call).

    The inner-loop keywords make the trainer's `TTAConfig` (``trainer.inner``), saved with its
    state; its ``steps_rows="auto"`` is read as ``None`` (the steps at every size: the adapters double them only
    on images of four times the training height, which meta-training does not see). The inner steps are those of
    `TTAWrapper` (one shared implementation), taken here with the graph back to ``theta``.

    ``step(batch)`` takes a dict with ``imgs`` ``(B, V, 3, H, W)``, ``proj_matrices``, ``depth_values`` and the
    ground truth ``primary_loss`` reads (``depth``/``mask``, per stage for cascade models), optionally
    ``model_kwargs`` (extra keyword arguments of the model), and returns floats:
    ``primary_loss`` (after the inner steps, summed over samples), ``primary_loss_start`` (at ``theta``, summed;
    only with ``primary_at_start``), ``inner_loss_k`` (photometric loss before inner step ``k``,
    mean over samples), ``skipped_inner``/``skipped_outer`` (non-finite inner or outer losses), ``seconds``.

    Data-parallel training: when ``torch.distributed`` is initialised, gradients are summed over ranks after
    the outer backward (each rank holding its part of the meta-batch), so Eq. 12's sum spans all ranks.

    Examples:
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
        learn_step_sizes: bool = False,
        step_size_lr: float | None = None,
        vectorize: bool = False,
        primary_at_start: float = 0.0,
        runtime: Runtime = PYTORCH_RUNTIME,
        inner: TTAConfig | None = None,
    ) -> None:
        if inner is None:
            try:
                # the paper's inner loop: plain steps on the final depth
                inner = TTAConfig(steps=inner_steps, lr=inner_lr, params=params, model_views=model_views,
                                  top_k=loss_top_k(photo_loss) or TTAConfig.top_k, max_step=None,
                                  photo_stages=None, max_step_rows=None)
            except ValueError as e:  # name the trainer's keywords, not the config's fields
                field, _, rest = str(e).partition(" ")
                raise ValueError(f"{_INNER_NAMES.get(field, field)} {rest}") from None
        elif not isinstance(inner, TTAConfig):
            raise ValueError(f"inner must be a TTAConfig, got {type(inner).__name__}")
        elif (inner_steps, inner_lr, params, model_views) != (1, 1e-4, None, None):
            raise ValueError("give the inner loop either as inner=TTAConfig(...) or as inner_steps / inner_lr / "
                             "params / model_views, not both")
        if inner.steps_rows == AUTO:  # the steps at every size (see the class docstring)
            inner = dataclasses.replace(inner, steps_rows=None)
        if isinstance(primary_at_start, bool) or not (isinstance(primary_at_start, (int, float))
                                                      and math.isfinite(primary_at_start) and primary_at_start >= 0):
            raise ValueError(f"primary_at_start must be a finite float >= 0, got {primary_at_start!r}")
        if leaves_choice(inner):
            raise ValueError(f"the inner loop's params={inner.params!r} / photo_stages={inner.photo_stages!r} / "
                             f"max_step_rows={inner.max_step_rows!r} leave "
                             "the choice to the adapter, which a TTAWrapper makes at its first call: pass its "
                             "tta.plan.config after one call, or names")
        if not isinstance(runtime, Runtime):
            raise ValueError(f"runtime must be a Runtime, got {type(runtime).__name__}")
        self.model, self.photo_loss, self.primary_loss, self.optimizer = model, photo_loss, primary_loss, optimizer
        self.primary_at_start, self.inner, self.first_order = float(primary_at_start), inner, bool(first_order)
        self.adapter = with_photo_stages(adapter, inner.photo_stages)
        self.param_names = select_parameter_names(model, inner.params)
        unknown = sorted(set(inner.step_sizes or {}) - set(self.param_names))
        if unknown:
            raise ValueError(f"step_sizes names {len(unknown)} tensors that the inner loop does not adapt "
                             f"(params={inner.params!r} selects {len(self.param_names)}): {', '.join(unknown[:5])}")
        self.step_count, self.vectorize, self.runtime = 0, bool(vectorize), runtime
        self.log_step_sizes: dict[str, nn.Parameter] = {}
        if learn_step_sizes:
            self._learn_step_sizes(step_size_lr)

    @classmethod
    def from_config(cls, model: nn.Module, photo_loss: nn.Module, primary_loss: PrimaryLoss,
                    optimizer: torch.optim.Optimizer, inner: TTAConfig, *, first_order: bool = False,
                    adapter: ModelAdapter | None = None, learn_step_sizes: bool = False,
                    step_size_lr: float | None = None, vectorize: bool = False,
                    primary_at_start: float = 0.0, runtime: Runtime = PYTORCH_RUNTIME) -> MetaAuxTrainer:
        """The trainer whose inner loop a `TTAConfig` describes (``steps``, ``lr``, ``params``,
        ``model_views``; every sample starts from ``theta``): ``MetaAuxTrainer(..., inner=inner)``."""
        return cls(model, photo_loss, primary_loss, optimizer, first_order=first_order, adapter=adapter,
                   learn_step_sizes=learn_step_sizes, step_size_lr=step_size_lr, vectorize=vectorize,
                   primary_at_start=primary_at_start, runtime=runtime, inner=inner)

    def _learn_step_sizes(self, step_size_lr: float | None) -> None:
        """Meta-SGD (Li et al. 2017): one inner step size per adapted tensor, ``exp(log_alpha)`` (positive),
        initialised at ``inner_lr`` (or the config's ``step_sizes``) and trained by the outer optimizer."""
        if step_size_lr is not None and not (isinstance(step_size_lr, (int, float)) and math.isfinite(step_size_lr)
                                             and step_size_lr > 0):
            raise ValueError(f"step_size_lr must be a finite float > 0 or None, got {step_size_lr!r}")
        named = dict(self.model.named_parameters())
        start = self.inner.step_sizes or {}
        self.log_step_sizes = {
            k: nn.Parameter(torch.tensor(math.log(start.get(k, self.inner.lr)), dtype=named[k].dtype,
                                         device=named[k].device)) for k in self.param_names}
        group = {"params": list(self.log_step_sizes.values())}
        if step_size_lr is not None:
            group["lr"] = float(step_size_lr)
        self.optimizer.add_param_group(group)

    def step_sizes(self) -> dict[str, float] | None:
        """The learned per-tensor step sizes (``None`` without ``learn_step_sizes``)."""
        if not self.log_step_sizes:
            return None
        return {k: float(v.detach().exp()) for k, v in self.log_step_sizes.items()}

    def adapted_config(self) -> TTAConfig:
        """The inner loop's `TTAConfig` with the learned step sizes: what test-time adaptation
        should use (saved in checkpoints as ``"tta"``)."""
        return dataclasses.replace(self.inner, step_sizes=self.step_sizes() or self.inner.step_sizes)

    # ------------------------------------------------------------------ training
    def compute_gradients(self, batch: Mapping) -> dict[str, float]:
        """Accumulate the meta-gradient of ``batch`` into the parameters' ``.grad`` (no optimizer step)."""
        start = time.perf_counter()
        forward = "onednn" if self.runtime.onednn_forward else "pytorch"
        with onednn_conv3d(self.model, self.runtime.onednn, forward), plain_checkpoints(self.model):
            logs = self._meta_gradients(batch)
        self._sync_gradients()
        logs["seconds"] = time.perf_counter() - start
        return logs

    def _meta_gradients(self, batch: Mapping) -> dict[str, float]:
        for key in ("imgs", "proj_matrices", "depth_values"):
            if key not in batch:
                raise ValueError(f"batch lacks {key!r}; it has {sorted(batch)}")
        adapter = self.adapter if self.adapter is not None else auto_adapter(batch["proj_matrices"])
        prepare(adapter, batch["imgs"], batch["proj_matrices"], batch["depth_values"], None,
                self.inner.model_views)  # validates the whole batch once
        B, steps = batch["imgs"].shape[0], self.inner.steps_at(batch["imgs"].shape[-2])
        named = dict(self.model.named_parameters())
        theta = {k: named[k] for k in self.param_names}
        inner_sums, inner_counts = [0.0] * steps, [0] * steps
        primary_total, start_total, skipped_inner, skipped_outer = 0.0, 0.0, 0, 0
        w = self.primary_at_start
        vectorized = self._vectorized(adapter, batch) if self.vectorize else None
        if vectorized is not None and not (bool(vectorized[2].all()) and bool(torch.isfinite(vectorized[0]).all())
                                           and bool(torch.isfinite(vectorized[3]).all())):
            # a sample with a non-finite loss or gradient: its graph would carry NaN into theta's shared
            # gradient (0 * NaN), so this meta-batch runs in the loop, which leaves that sample out exactly
            vectorized = None
        if vectorized is not None:
            primary, values, _, at_theta = vectorized
            for k in range(steps):
                inner_sums[k], inner_counts[k] = float(values[:, k].sum()), B
            (primary.sum() + w * at_theta.sum() if w else primary.sum()).backward()
            primary_total, start_total = float(primary.detach().sum()), float(at_theta.detach().sum())
        split = shared_split(adapter, self.model, self.param_names) if vectorized is None else None
        for b in range(B if vectorized is None else 0):
            sample = sample_of(batch, b, B)
            with input_checks(False):
                task = prepare(adapter, sample["imgs"], sample["proj_matrices"], sample["depth_values"],
                               sample.get("model_kwargs"), self.inner.model_views)
                task = with_shared_prefix(task, split)
            loop = InnerLoop.from_config(self.model, self.photo_loss, task, self.inner, guarded=False,
                                         step_sizes=self._step_sizes())
            run = loop.run(theta, steps, create_graph=not self.first_order, graph=True)
            for k, loss in enumerate(run.losses):
                if not math.isnan(loss):
                    inner_sums[k] += loss
                    inner_counts[k] += 1
            skipped_inner += run.status == NONFINITE
            phi = run.params[-1]
            primary = self.primary_loss(loop.outputs(phi), sample)
            at_theta = self.primary_loss(loop.outputs(theta), sample) if w else None
            outer = primary + w * at_theta if w else primary
            if not bool(torch.isfinite(outer)):
                skipped_outer += 1
                continue
            outer.backward()
            primary_total += float(primary.detach())
            start_total += float(at_theta.detach()) if w else 0.0
        logs = {"primary_loss": primary_total if skipped_outer < B else math.nan}
        if w:
            logs["primary_loss_start"] = start_total if skipped_outer < B else math.nan
        for k in range(steps):
            logs[f"inner_loss_{k}"] = inner_sums[k] / inner_counts[k] if inner_counts[k] else math.nan
        logs.update(skipped_inner=float(skipped_inner), skipped_outer=float(skipped_outer))
        self._last_all_skipped = skipped_outer == B
        return logs

    def _vectorized(self, adapter: ModelAdapter, batch: Mapping) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
        """The meta-batch's losses from one vectorised computation (`mvstta.adaptation.vectorized`), or ``None``
        when ``torch.func.vmap`` cannot run this model, adapter or loss: then (with one warning) the trainer
        runs its samples one after another from now on."""
        try:
            return meta_losses(self.model, self.photo_loss, self.primary_loss, adapter, batch, self.inner,
                               self.param_names, self._step_sizes(), self.first_order, bool(self.primary_at_start))
        except RuntimeError as e:  # vmap's refusals are RuntimeErrors; a real error recurs in the loop
            self.vectorize = False  # (nothing was backpropagated: the forward failed)
            first = str(e).strip().splitlines()[0][:300]
            warnings.warn(f"MetaAuxTrainer(vectorize=True): torch.func.vmap cannot run this model or loss "
                          f"({first}); the samples of each meta-batch run one after another instead",
                          stacklevel=4)
            return None

    def _step_sizes(self) -> dict[str, Any] | None:
        return {k: v.exp() for k, v in self.log_step_sizes.items()} or self.inner.step_sizes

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
    def state_dict(self) -> dict[str, Any]:
        """Model, optimizer, step count, learned step sizes and the adaptation they make (``"tta"``, a
        TTAConfig dict)."""
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "step": self.step_count,
                "tta": self.adapted_config().to_dict(), "first_order": self.first_order,
                "primary_at_start": self.primary_at_start,
                "log_step_sizes": {k: v.detach().clone() for k, v in self.log_step_sizes.items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for key in ("model", "optimizer", "step"):
            if key not in state:
                raise ValueError(f"meta-training state lacks {key!r}; it has {sorted(state)}")
        saved = state.get("log_step_sizes") or {}
        if set(saved) != set(self.log_step_sizes):
            raise ValueError(f"meta-training state has learned step sizes for {len(saved)} tensors, this trainer "
                             f"learns {len(self.log_step_sizes)} (learn_step_sizes and params must match)")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        with torch.no_grad():
            for k, v in saved.items():
                self.log_step_sizes[k].copy_(v)
        self.step_count = int(state["step"])

    def save(self, path: str | os.PathLike, **extra: Any) -> Path:
        """Write the state atomically in the checkpoint format (``extra``: further entries, e.g. ``backbone``,
        ``config`` and ``rng`` from the command line)."""
        return write_checkpoint(path, {**extra, **self.state_dict()})

    def load(self, path: str | os.PathLike) -> dict[str, Any]:
        """Resume from a file written by `save` (loaded with ``weights_only=True``); returns the whole
        checkpoint dict (for the ``extra`` entries)."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"no meta-training checkpoint at {path}")
        state = read_checkpoint(path)
        self.load_state_dict(state)
        return state
