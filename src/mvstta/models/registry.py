"""Named backbone configurations and checkpoint files (saved with the configuration that made them)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .._atomic import atomic_torch_save
from .casmvsnet import CasMVSNet
from .mvsnet import MVSNet
from .tiny import TinyMVSNet

__all__ = ["BACKBONES", "build_model", "load_checkpoint", "save_checkpoint", "shipped_checkpoint"]

CPU_CASMVSNET = {"ndepths": (16, 8, 8), "interval_ratios": (8.0, 4.0, 2.0), "base_channels": 4,
                 "cr_base_channels": (4, 4, 4)}

#: name -> (class, constructor arguments, camera layout)
BACKBONES: dict[str, tuple[type[nn.Module], dict[str, Any], str]] = {
    "casmvsnet": (CasMVSNet, {}, "cascade"),
    "casmvsnet-cpu": (CasMVSNet, CPU_CASMVSNET, "cascade"),
    "casmvsnet-argmax-cpu": (CasMVSNet, {**CPU_CASMVSNET, "head": "argmax"}, "cascade"),
    "mvsnet": (MVSNet, {}, "projection"),
    "mvsnet-cpu": (MVSNet, {"base_channels": 4, "cr_base_channels": 4}, "projection"),
    "tiny": (TinyMVSNet, {}, "cascade"),
}

FORMAT = "mvstta-checkpoint-1"
_SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints"


def build_model(name: str) -> nn.Module:
    """A freshly initialised backbone by name (see :data:`BACKBONES`)."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose from {sorted(BACKBONES)}")
    cls, kwargs, _ = BACKBONES[name]
    return cls(**kwargs)


def layout_of(name: str) -> str:
    """Camera layout (``"cascade"`` or ``"projection"``) of a named backbone."""
    return BACKBONES[name][2]


def save_checkpoint(path: str | os.PathLike, model: nn.Module, backbone: str, config: Mapping[str, Any],
                    **state: Any) -> Path:
    """Write ``{"format", "backbone", "config", "model", **state}`` atomically (temporary file, then rename).

    ``state`` may hold an optimizer/scheduler state dict, the step count, RNG states: anything
    ``torch.load(weights_only=True)`` can read back.
    """
    path = Path(path)
    atomic_torch_save({"format": FORMAT, "backbone": backbone, "config": dict(config), "model": model.state_dict(),
                  **state}, path)
    return path


def shipped_checkpoint(name: str) -> Path:
    """Path of a checkpoint shipped inside the package (``casmvsnet-cpu-baseline``, ``casmvsnet-cpu-meta``)."""
    path = _SHIPPED / f"{name}.pt"
    if not path.is_file():
        have = sorted(p.stem for p in _SHIPPED.glob("*.pt"))
        raise FileNotFoundError(f"no shipped checkpoint {name!r} (looked for {path}); shipped: {have}")
    return path


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The raw checkpoint dict, loaded with ``weights_only=True``; errors name the file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"{p} is not a readable checkpoint: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{p} is not an mvstta checkpoint (expected a dict with format={FORMAT!r}); "
                         "to load a bare state dict, build the model and call load_state_dict")
    return ckpt


def load_checkpoint(path: str | os.PathLike, backbone: str | None = None,
                    map_location: str | torch.device = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Build the checkpoint's backbone and load its weights.

    Args:
        path: a file written by :func:`save_checkpoint` (or the name of a shipped checkpoint).
        backbone: when given, the checkpoint must be of this backbone.

    Returns:
        ``(model, checkpoint dict)``; the model is on ``map_location``, in eval mode.
    """
    if not Path(path).exists() and (_SHIPPED / f"{path}.pt").is_file():
        path = _SHIPPED / f"{path}.pt"
    ckpt = read_checkpoint(path)
    name = ckpt.get("backbone")
    if backbone is not None and name != backbone:
        raise ValueError(f"{path} is a {name!r} checkpoint, not {backbone!r}")
    model = build_model(name)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not fit backbone {name!r}: {str(e).splitlines()[0]}") from None
    return model.to(map_location).eval(), ckpt
