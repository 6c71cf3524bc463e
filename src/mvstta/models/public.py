"""Checkpoints of the public CasMVSNet (cascade-stereo) and MVSNet (MVSNet_pytorch) code in the reference backbones.

The reference `CasMVSNet` and `MVSNet` have the public
architectures, module for module; only the names of some modules differ. The public convolution wrappers hold
``.conv`` and ``.bn`` where ours are ``nn.Sequential`` (``.0``, ``.1``), and the public MVSNet names its eight
feature layers ``feature.conv0`` … ``feature.conv6`` and ``feature.feature`` where ours is ``feature.net.0`` …
``feature.net.7``. ``docs/public_models.md`` has the table. Every key is mapped or reported: a key that maps to
nothing, a weight of ours that nothing fills, or a shape that differs is an error listing them.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .._checkpoint import load_weights_only
from .casmvsnet import CasMVSNet
from .mvsnet import MVSNet

__all__ = ["from_public_state_dict", "load_public_checkpoint"]


def _wrapper_names(key: str) -> str:
    """The public ``Conv2d``/``Conv3d``/``Deconv3d``/``ConvBnReLU`` wrappers' ``.conv`` / ``.bn`` -> ``.0`` / ``.1``."""
    key = re.sub(r"\.conv\.(weight|bias)$", r".0.\1", key)
    return key.replace(".bn.", ".1.")


def _mvsnet_names(key: str) -> str:
    m = re.fullmatch(r"feature\.conv(\d)\.(conv|bn)\.(.+)", key)
    if m:
        return f"feature.net.{m[1]}.{0 if m[2] == 'conv' else 1}.{m[3]}"
    if key.startswith("feature.feature."):
        return "feature.net.7." + key[len("feature.feature."):]
    return _wrapper_names(key)


def _renamer(model: nn.Module):
    if isinstance(model, CasMVSNet):
        return _wrapper_names
    if isinstance(model, MVSNet):
        return _mvsnet_names
    raise ValueError(f"public checkpoints load into CasMVSNet or MVSNet backbones, not {type(model).__name__}")


def _weights(obj: Any, where: str) -> dict[str, torch.Tensor]:
    """The state dict in what a public training script saved: ``{"model": sd, ...}``, ``{"state_dict": sd}``,
    or a bare state dict; a DataParallel ``module.`` prefix removed."""
    sd = obj
    if isinstance(obj, Mapping):
        for key in ("model", "state_dict"):
            if isinstance(obj.get(key), Mapping):
                sd = obj[key]
                break
    if not isinstance(sd, Mapping) or not sd or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{where}: expected a state dict of tensors (bare, or under 'model' or 'state_dict'); got "
                         f"{type(obj).__name__} with keys {sorted(obj)[:8] if isinstance(obj, Mapping) else '-'}")
    keys = list(sd)
    if all(k.startswith("module.") for k in keys):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return dict(sd)


def from_public_state_dict(model: nn.Module, public: Mapping[str, Any], where: str = "state dict"
                           ) -> dict[str, torch.Tensor]:
    """The public code's weights (``public``: its checkpoint dict or state dict) under ``model``'s names.

    Raises:
        ValueError: keys that map to no weight of ``model``, weights of ``model`` that nothing fills, shapes
            that differ, or several keys that map to one weight; each listed (the first 8, with the count).
    """
    rename = _renamer(model)
    sd = _weights(public, where)
    mapped, sources = {}, {}
    for k, v in sd.items():
        mapped[rename(k)] = (k, v)
        sources.setdefault(rename(k), []).append(k)
    collide = sorted(f"{' and '.join(ks)} -> {name}" for name, ks in sources.items() if len(ks) > 1)
    ours = model.state_dict()
    unknown = sorted(src for name, (src, _) in mapped.items() if name not in ours)
    missing = sorted(name for name in ours if name not in mapped)
    shapes = sorted(f"{src} {tuple(v.shape)} -> {name} {tuple(ours[name].shape)}" for name, (src, v) in mapped.items()
                    if name in ours and tuple(v.shape) != tuple(ours[name].shape))
    problems = [f"{len(items)} {what}: {items[:8]}{' ...' if len(items) > 8 else ''}" for what, items in
                (("keys that map to no weight", unknown), ("weights that nothing fills", missing),
                 ("shapes that differ", shapes), ("keys that map to the same weight", collide)) if items]
    if problems:
        raise ValueError(f"{where} does not fit {type(model).__name__}: " + "; ".join(problems))
    return {name: v.to(ours[name].dtype) if ours[name].is_floating_point() else v for name, (_, v) in mapped.items()}


def load_public_checkpoint(path: str | os.PathLike, backbone: str = "casmvsnet",
                           map_location: str | torch.device = "cpu", *, warp_align_corners: bool = True
                           ) -> tuple[nn.Module, dict[str, Any]]:
    """A checkpoint of the public CasMVSNet or MVSNet training code in the reference backbone ``backbone``.

    Read with ``torch.load(weights_only=True)`` (nothing is unpickled). Accepts what the public ``train.py``
    saves (``{"epoch", "model", "optimizer"}``), a bare state dict, and ``module.``-prefixed keys.

    Args:
        path: the ``.ckpt`` / ``.pth`` file.
        backbone: a registered backbone of the CasMVSNet or MVSNet class (``"casmvsnet"``, ``"mvsnet"``, ...).
        warp_align_corners: the feature warp's convention: ``True`` (default) as the public checkpoints were
            trained (torch <= 1.2); ``False`` as the public code runs unchanged under torch >= 1.3.

    Returns:
        ``(model in eval mode, a checkpoint dict {"backbone", "config", "model"})`` as `load_checkpoint`,
        without adaptation settings.
    """
    from .registry import get_backbone

    p = Path(path)
    obj = load_weights_only(p)
    model = get_backbone(backbone).build()
    state = from_public_state_dict(model, obj, str(p))
    model.load_state_dict(state, strict=True)
    model.warp_align_corners = bool(warp_align_corners)
    ckpt = {"backbone": backbone, "config": {"public_checkpoint": str(p.resolve()),
                                             "warp_align_corners": bool(warp_align_corners)}, "model": state}
    return model.to(map_location).eval(), ckpt
