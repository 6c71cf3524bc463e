"""Input validation shared by the public functions, and the one switch that turns it off.

Every check raises `ValueError` naming the tensor, its shape and what was expected, before any
work is done. Public entry points (the photometric loss, `inverse_warp`, the adapters'
``validate`` in the adaptation loop) check their inputs only while `checks_enabled` is true; as
kornia's ``KORNIA_CHECK`` switch, this lets a hot loop validate once and then skip the checks:

* `set_input_checks` turns them on or off for the whole process;
* `input_checks` turns them on or off inside a ``with`` block, for the current thread or task only
  (the adaptation loop uses ``with input_checks(False)`` after validating its inputs once).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any

import torch
from torch import Tensor

__all__ = ["checks_enabled", "input_checks", "set_input_checks"]

_GLOBAL = True
_SCOPED: ContextVar[bool | None] = ContextVar("mvstta_input_checks", default=None)


def checks_enabled() -> bool:
    """Whether public functions validate their inputs here and now (see `input_checks`)."""
    scoped = _SCOPED.get()
    return _GLOBAL if scoped is None else scoped


def set_input_checks(enabled: bool) -> None:
    """Turn input validation on or off for the whole process (default on).

    Examples:
        >>> from mvstta import set_input_checks
        >>> set_input_checks(False); set_input_checks(True)
    """
    global _GLOBAL
    _GLOBAL = bool(enabled)


@contextmanager
def input_checks(enabled: bool) -> Iterator[None]:
    """Turn input validation on or off inside a ``with`` block (this thread or asyncio task only).

    Examples:
        >>> from mvstta import input_checks, PhotometricConsistencyLoss
        >>> loss_fn = PhotometricConsistencyLoss()
        >>> with input_checks(False):  # inputs known to be well formed: skip the per-call checks
        ...     pass
    """
    token = _SCOPED.set(bool(enabled))
    try:
        yield
    finally:
        _SCOPED.reset(token)


def _shape(t: Tensor) -> str:
    return "(" + ", ".join(str(s) for s in t.shape) + ")"


def check_tensor(x: object, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    return x


def check_precision(x: Tensor, name: str) -> None:
    """A library input in float32 or float64: the photometric loss and the camera algebra need them."""
    if x.dtype in (torch.float16, torch.bfloat16):
        raise ValueError(f"{name} {_shape(x)} is {x.dtype}: the photometric loss and the camera algebra need "
                         f"float32 or float64 (torch.linalg does not invert {x.dtype}); give the inputs as float32 "
                         "(a model that runs in lower precision can cast them inside, or run under torch.autocast)")


def check_rank(x: Tensor, name: str, rank: int, layout: str) -> None:
    check_tensor(x, name)
    if x.dim() != rank:
        raise ValueError(f"{name} must have shape {layout} ({rank} dims), got {_shape(x)}")


def check_trailing(x: Tensor, name: str, trailing: Sequence[int], layout: str) -> None:
    if tuple(x.shape[-len(trailing):]) != tuple(trailing):
        raise ValueError(f"{name} must have shape {layout}, got {_shape(x)}")


def check_finite(x: Tensor, name: str) -> None:
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} {_shape(x)} holds {bad} non-finite value(s) (NaN or inf)")


def check_dim_equal(a: Tensor, a_name: str, a_dim: int, b: Tensor, b_name: str, b_dim: int, what: str) -> None:
    if a.shape[a_dim] != b.shape[b_dim]:
        raise ValueError(
            f"{what} differs: {a_name} {_shape(a)} has {a.shape[a_dim]} but {b_name} {_shape(b)} has "
            f"{b.shape[b_dim]}"
        )


def check_images(imgs: Tensor, name: str = "imgs") -> None:
    """imgs: (B, V, 3, H, W) in [0, 1]."""
    check_rank(imgs, name, 5, "(B, V, 3, H, W)")
    check_precision(imgs, name)
    if imgs.shape[2] != 3:
        raise ValueError(f"{name} must have shape (B, V, 3, H, W) with 3 colour channels, got {_shape(imgs)}")
    if imgs.shape[1] < 2:
        raise ValueError(f"{name} {_shape(imgs)} holds {imgs.shape[1]} view(s); a reference and >= 1 source needed")
    if imgs.shape[-1] < 2 or imgs.shape[-2] < 2:
        raise ValueError(f"{name} {_shape(imgs)} is smaller than 2x2 pixels")
    check_finite(imgs, name)
    lo, hi = float(imgs.detach().min()), float(imgs.detach().max())
    if lo < -1e-3 or hi > 1.0 + 1e-3:
        raise ValueError(
            f"{name} {_shape(imgs)} has values in [{lo:.4g}, {hi:.4g}]; expected raw colours in [0, 1] "
            "(divide 8-bit images by 255; do not mean/std-normalise, a model that wants it does it inside)"
        )


def check_intrinsics(K: Tensor, name: str = "intrinsics") -> None:
    """K: (..., 3, 3), finite and invertible."""
    check_tensor(K, name)
    if K.dim() < 2:
        raise ValueError(f"{name} must end in (3, 3), got {_shape(K)}")
    check_trailing(K, name, (3, 3), "(..., 3, 3)")
    check_precision(K, name)
    check_finite(K, name)
    det = torch.linalg.det(K.double())
    scale = K.double().abs().amax(dim=(-2, -1)).clamp_min(1e-300) ** 3
    singular = det.abs() <= 1e-12 * scale
    if bool(singular.any()):
        idx = tuple(int(i) for i in torch.nonzero(singular)[0])
        raise ValueError(f"{name} {_shape(K)} is singular or ill-conditioned at index {idx}: its det "
                         f"{float(det[idx]):.3g} is below 1e-12 of its largest entry cubed "
                         f"({float(scale[idx]) ** (1 / 3):.3g}^3)")


def check_extrinsics(E: Tensor, name: str = "extrinsics") -> None:
    """E: (..., 4, 4) world-to-camera, finite, invertible, last row [0, 0, 0, 1]."""
    check_tensor(E, name)
    if E.dim() < 2:
        raise ValueError(f"{name} must end in (4, 4), got {_shape(E)}")
    check_trailing(E, name, (4, 4), "(..., 4, 4)")
    check_precision(E, name)
    check_finite(E, name)
    last = E[..., 3, :]
    want = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=E.dtype, device=E.device)
    if not bool(torch.allclose(last, want.expand_as(last), atol=1e-6)):
        raise ValueError(f"{name} {_shape(E)} must be homogeneous 4x4 matrices with last row [0, 0, 0, 1]")
    det = torch.linalg.det(E[..., :3, :3].double())
    if bool((det.abs() < 1e-12).any()):
        raise ValueError(f"{name} {_shape(E)} has a singular rotation block")


def check_depth_values(depth_values: Tensor, batch: int, name: str = "depth_values") -> None:
    """depth_values: (B, D) increasing and positive, or per-pixel (B, D, h, w)."""
    check_tensor(depth_values, name)
    if depth_values.dim() not in (2, 4):
        raise ValueError(f"{name} must have shape (B, D) or (B, D, h, w), got {_shape(depth_values)}")
    if depth_values.shape[0] != batch:
        raise ValueError(f"{name} {_shape(depth_values)} has batch {depth_values.shape[0]}, imgs has {batch}")
    if depth_values.shape[1] < 2:
        raise ValueError(f"{name} {_shape(depth_values)} needs at least 2 depth hypotheses (min and max)")
    check_finite(depth_values, name)
    if bool((depth_values <= 0).any()):
        raise ValueError(
            f"{name} {_shape(depth_values)} holds non-positive depths (min {float(depth_values.detach().min()):.4g})"
        )
    steps = depth_values[:, 1:] - depth_values[:, :-1]
    if bool((steps <= 0).any()):
        raise ValueError(f"{name} {_shape(depth_values)} is not strictly increasing along the hypothesis dim 1")


def check_depth_map(depth: Tensor, name: str = "depth") -> None:
    check_rank(depth, name, 3, "(B, h, w)")
    check_finite(depth, name)


def check_model_inputs(model: Any, imgs: Tensor, size_multiple: int | None) -> None:
    """Before the model runs: its parameters in the images' dtype and on their device, and ``H`` and ``W``
    multiples of ``size_multiple`` (the model's ``size_multiple`` attribute, where it declares one), each said in
    one line instead of an error deep inside the model."""
    H, W = imgs.shape[-2:]
    if size_multiple and (H % size_multiple or W % size_multiple):
        raise ValueError(f"{type(model).__name__} needs image heights and widths divisible by {size_multiple}, got "
                         f"imgs {_shape(imgs)} ({H}x{W}); resize or crop the images (the readers' divisible_by="
                         f"{size_multiple}), with the cameras")
    for name, p in model.named_parameters():
        if p.is_floating_point() and p.dtype != imgs.dtype:
            raise ValueError(f"imgs are {imgs.dtype} but the model's parameter {name!r} is {p.dtype}; convert one "
                             f"(model.to({imgs.dtype}) or imgs.to({p.dtype}), with the cameras and depth_values)")
        if p.device != imgs.device:
            raise ValueError(f"imgs are on {imgs.device} but the model's parameter {name!r} is on {p.device}; move "
                             "the inputs (imgs, proj_matrices, depth_values) or the model")
        break  # the first parameter stands for the model


#: what `TTAWrapper` warns of, each at most once per wrapper
#: why adaptation moved nothing (`mvstta.adaptation.update.UNMOVED`), in the "no_change" warning's words
UNMOVED_WHY = {
    "zero_gradient": "the photometric gradient of every adapted tensor is zero (a freshly initialised model at its "
                     "initial normalisation statistics has near-zero activations: load trained weights, or "
                     "calibrate the statistics on the scene)",
    "zero_norm": "adapted tensors with a gradient have zero norm, as do the other parameters of their modules, so "
                 "the relative bound max_step gives them no step (the other tensors' steps are below their "
                 "floating-point resolution): load trained weights, or give max_step=None for steps of lr * g",
    "below_resolution": "each step is below the floating-point resolution of its tensor: raise lr (or max_step)",
}
ADAPTATION_WARNINGS = {
    "rejected": "test-time adaptation kept {kept} of the {asked} steps asked over {calls} call(s): the guard "
                "rejected the others and each smaller retry of them (they raised the photometric loss or shrank the "
                "area the source views see), so those predictions come from the last kept iterate "
                "(out['tta']['steps'] and out['tta']['rejected'] count them per call). Steps this often rejected "
                "are too long for this model and data: lower max_step (lr where max_step is None). (Warned once "
                "per wrapper, when fewer than half the steps asked so far were kept.)",
    "nonpositive_depth": "the model predicted depth <= 0 at some pixels (out['tta']['nonpositive_depth'] is their "
                         "share); the photometric loss does not score them, so a low loss says nothing there. "
                         "Check the depth_values range and the model's depth head. (Warned once per wrapper.)",
    "nonfinite": "test-time adaptation met a non-finite photometric loss or gradient (NaN or inf in the model's "
                 "depth, or in the loss) and stopped there; the prediction comes from the last finite iterate "
                 "(out['tta']['nonfinite'] marks the samples). (Warned once per wrapper.)",
    "no_change": "test-time adaptation moved no adapted parameter, so it took no step (out['tta']['steps'] is 0 and "
                 "out['tta']['no_change'] marks the samples): {why}. (Warned once per wrapper.)",
    "batch": "test-time adaptation adapts a batch of {samples} samples as one: one photometric loss over the batch, "
             "one guard decision per step and one set of adapted parameters for all of them, so each sample's "
             "prediction depends on the others in its batch; call the wrapper with one sample at a time (B = 1) for "
             "each to adapt on its own. (Warned once per wrapper.)",
    "no_gradient": "the photometric loss does not depend on the adapted parameters, so TTA changes nothing. "
                   "Winner-take-all (argmax) depth heads have no gradient: wrap the adapter in "
                   "mvstta.ExpectationDepth; or check params= selects parameters upstream of the depth.",
}
