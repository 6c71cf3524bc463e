"""Named backbone configurations and checkpoint files (saved with the configuration that made them)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .._checkpoint import read_checkpoint, write_checkpoint
from ..adapters import ExpectationDepth, ModelAdapter, auto_adapter
from ..adapters import training_size as adapter_training_size
from ..config import TTAConfig
from .casmvsnet import CasMVSNet
from .mvsnet import MVSNet
from .tiny import TinyMVSNet

__all__ = ["BACKBONES", "Backbone", "build_model", "get_backbone", "load_checkpoint", "predict", "read_checkpoint",
           "save_checkpoint", "shipped_checkpoint", "tta_config"]


@dataclass(frozen=True)
class Backbone:
    """A named backbone configuration.

    Attributes:
        cls: the model class.
        kwargs: its constructor arguments.
        layout: its camera layout, ``"cascade"`` or ``"projection"``.
    """

    cls: type[nn.Module]
    kwargs: dict[str, Any] = field(default_factory=dict)
    layout: str = "cascade"

    @property
    def head(self) -> str:
        """``"expectation"`` (soft-argmax depth) or ``"argmax"`` (winner-take-all: no depth gradient)."""
        return self.kwargs.get("head", "expectation")

    def build(self) -> nn.Module:
        return self.cls(**self.kwargs)

    def adapter(self) -> ModelAdapter | None:
        """How adaptation calls it: argmax heads through `ExpectationDepth` (their depth has no
        gradient); ``None`` otherwise (the adapter is chosen from the camera layout)."""
        return ExpectationDepth() if self.head == "argmax" else None


CPU_CASMVSNET = {"ndepths": (16, 8, 8), "interval_ratios": (8.0, 4.0, 2.0), "base_channels": 4,
                 "cr_base_channels": (4, 4, 4)}

BACKBONES: dict[str, Backbone] = {
    "casmvsnet": Backbone(CasMVSNet),
    "casmvsnet-cpu": Backbone(CasMVSNet, CPU_CASMVSNET),
    "casmvsnet-argmax-cpu": Backbone(CasMVSNet, {**CPU_CASMVSNET, "head": "argmax"}),
    "mvsnet": Backbone(MVSNet, layout="projection"),
    "mvsnet-cpu": Backbone(MVSNet, {"base_channels": 4, "cr_base_channels": 4}, layout="projection"),
    "tiny": Backbone(TinyMVSNet),
}

_SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints"


def get_backbone(name: str) -> Backbone:
    """The registered backbone ``name`` (see `BACKBONES`)."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose from {sorted(BACKBONES)}")
    return BACKBONES[name]


def build_model(name: str) -> nn.Module:
    """A freshly initialised backbone by name (see `BACKBONES`)."""
    return get_backbone(name).build()


def save_checkpoint(path: str | os.PathLike, model: nn.Module, backbone: str, config: Mapping[str, Any],
                    *, tta: TTAConfig | None = None, **state: Any) -> Path:
    """Write ``{"format", "backbone", "config", "model", "tta", **state}`` atomically (temporary file, then
    rename).

    Args:
        tta: the adaptation the weights are made for, read back by `tta_config`.
        state: an optimizer/scheduler state dict, the step count, RNG states: anything
            ``torch.load(weights_only=True)`` can read back.
    """
    entries = {"backbone": backbone, "config": dict(config), "model": model.state_dict(), **state}
    if tta is not None:
        entries["tta"] = tta.to_dict()
    return write_checkpoint(path, entries)


def tta_config(ckpt: Mapping[str, Any]) -> TTAConfig | None:
    """The `TTAConfig` stored in a checkpoint dict, or ``None`` when it has none
    (`TTAConfig.from_dict`: fields saved before they existed take the value they had then)."""
    return None if ckpt.get("tta") is None else TTAConfig.from_dict(ckpt["tta"])


def shipped_checkpoint(name: str) -> Path:
    """Path of a checkpoint shipped inside the package (``casmvsnet-cpu-baseline``, ``casmvsnet-cpu-meta``)."""
    path = _SHIPPED / f"{name}.pt"
    if not path.is_file():
        have = sorted(p.stem for p in _SHIPPED.glob("*.pt"))
        raise FileNotFoundError(f"no shipped checkpoint {name!r} (looked for {path}); shipped: {have}")
    return path


def load_checkpoint(path: str | os.PathLike, backbone: str | None = None,
                    map_location: str | torch.device = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Build the checkpoint's backbone and load its weights.

    Args:
        path: a file written by `save_checkpoint` (or the name of a shipped checkpoint).
        backbone: when given, the checkpoint must be of this backbone.

    Returns:
        ``(model, checkpoint dict)``; the model is on ``map_location``, in eval mode, with the image size it was
        trained at as its ``training_size`` ``(H, W)`` where the checkpoint records it (``"training_size"``: the
        adapter's recipe reads it, `mvstta.adapters.training_size`).
    """
    if not Path(path).exists():
        name = str(path)[:-3] if str(path).endswith(".pt") else str(path)
        if (_SHIPPED / f"{name}.pt").is_file() and Path(name).name == name:
            path = _SHIPPED / f"{name}.pt"
        else:
            shipped = ", ".join(sorted(p.stem for p in _SHIPPED.glob("*.pt")))
            raise FileNotFoundError(f"checkpoint not found: {path} (neither a file nor a shipped name; shipped: "
                                    f"{shipped})")
    ckpt = read_checkpoint(path)
    name = ckpt.get("backbone")
    if name not in BACKBONES:
        raise ValueError(f"{path}: unknown backbone {name!r}; known: {sorted(BACKBONES)}")
    if backbone is not None and name != backbone:
        raise ValueError(f"{path} is a {name!r} checkpoint, not {backbone!r}")
    bad = sorted(k for k, v in ckpt["model"].items()
                 if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if bad:
        raise ValueError(f"{path}: {len(bad)} weight tensor(s) hold NaN or inf values ({', '.join(bad[:4])}"
                         f"{' ...' if len(bad) > 4 else ''}); the training that wrote it diverged")
    model = build_model(name)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not fit backbone {name!r}: {str(e).splitlines()[0]}") from None
    if ckpt.get("training_size") is not None:
        model.training_size = tuple(ckpt["training_size"])
        try:
            adapter_training_size(model)
        except ValueError as e:
            raise ValueError(f"{path}: the checkpoint's training_size: {e}") from None
    return model.to(map_location).eval(), ckpt


def predict(model: nn.Module, backbone: str, batch: Mapping, views: int) -> dict:
    """The plain model's output (no adaptation, no gradient) on the first ``views`` views of a dataset's
    ``batch``, called through the backbone's adapter (or the one the camera layout picks)."""
    proj = batch["proj_matrices"]
    adapter = get_backbone(backbone).adapter() or auto_adapter(proj)
    with torch.no_grad():
        return adapter.call(model, batch["imgs"][:, :views], adapter.select_views(proj, views), batch["depth_values"])
