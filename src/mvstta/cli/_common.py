"""Pieces shared by the commands (private)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import default_collate

from ..data import open_dataset
from ..models.registry import BACKBONES, layout_of


class CLIError(Exception):
    """A user error: printed as one line without a traceback, exit status 2."""


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu, cuda, cuda:1 (default: cpu)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")


def add_data_options(p: argparse.ArgumentParser, views: int = 3, photo_views: int = 0) -> None:
    p.add_argument("--views", type=int, default=views, help=f"N: views the model sees, reference included ({views})")
    p.add_argument("--photo-views", type=int, default=photo_views,
                   help=f"extra source views for the photometric loss only ({photo_views})")
    p.add_argument("--num-depth", type=int, default=192, help="depth hypotheses read from the cam files (192)")
    p.add_argument("--interval-scale", type=float, default=1.0, help="scale of the cam files' depth interval (1.0)")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), help="resize images (K scaled to match)")
    p.add_argument("--scenes", nargs="+", help="scene names to use (default: all in the folder)")


def device_of(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise CLIError(f"--device {name!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise CLIError(f"--device {name}: CUDA is not available on this machine (torch {torch.__version__})")
    return dev


def check_backbone(name: str) -> str:
    if name not in BACKBONES:
        raise CLIError(f"unknown backbone {name!r}; choose from {', '.join(sorted(BACKBONES))}")
    return name


def dataset(args: argparse.Namespace, backbone: str, *, need_gt: bool, extra_views: int | None = None):
    """The dataset of ``args.data`` in the backbone's camera layout; errors as CLIError."""
    root = Path(args.data)
    if not root.exists():
        raise CLIError(f"dataset folder not found: {root}")
    try:
        ds = open_dataset(root, num_views=args.views, extra_views=args.photo_views if extra_views is None else
                          extra_views, num_depth=args.num_depth, interval_scale=args.interval_scale,
                          image_size=tuple(args.image_size) if args.image_size else None,
                          layout=layout_of(backbone), scenes=args.scenes)
    except (ValueError, FileNotFoundError) as e:
        raise CLIError(str(e)) from None
    if need_gt and "depth" not in ds[0]:
        raise CLIError(f"{root}: this command needs ground-truth depth, and the dataset has none")
    return ds


def batch_of(ds, indices: list[int], device: torch.device) -> dict:
    return to_device(default_collate([ds[i] for i in indices]), device)


def step_indices(n: int, step: int, batch_size: int, seed: int) -> list[int]:
    """The samples of training step ``step``: epoch-wise permutations fixed by ``seed`` (resumable)."""
    per_epoch = max(n // batch_size, 1)
    epoch, k = divmod(step, per_epoch)
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    return [perm[(k * batch_size + j) % n] for j in range(batch_size)]


def to_device(x: Any, device: torch.device) -> Any:
    if torch.is_tensor(x):
        return x.to(device)
    if isinstance(x, Mapping):
        return {k: to_device(v, device) for k, v in x.items()}
    return x


def write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)


def fail(message: str) -> int:
    sys.stderr.write(f"mvstta: error: {message}\n")
    return 2
