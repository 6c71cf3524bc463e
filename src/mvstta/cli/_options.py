"""The options several commands share, and their parsing into checked values."""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch

from ..models.registry import BACKBONES
from . import _dist
from ._errors import DEBUG_ENV, CLIError


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu, cuda, cuda:1 (default: cpu)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--debug", action="store_true",
                   help=f"show the traceback of an error instead of one line (or set {DEBUG_ENV}=1)")


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"int >= {low}"
    return parse


positive_int = _int_at_least(1)


non_negative_int = _int_at_least(0)


def add_data_options(p: argparse.ArgumentParser, views: int | None = 3, photo_views: int | None = 0,
                     default_help: str = "") -> None:
    p.add_argument("--views", type=int, default=views,
                   help="N: views the model sees, reference included" + (f" (default: {default_help})" if default_help
                                                                         else ""))
    p.add_argument("--photo-views", type=int, default=photo_views,
                   help="extra source views for the photometric loss only" + (f" (default: {default_help})"
                                                                              if default_help else ""))
    p.add_argument("--num-depth", type=int, default=192, help="depth hypotheses read from the cam files")
    p.add_argument("--interval-scale", type=float, default=None,
                   help="scale of the cam files' depth interval (the layout's: 1.06 for DTU, as the public code; "
                        "1.0 otherwise)")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), help="resize images (K scaled to match)")
    p.add_argument("--scenes", nargs="+", help="scene names to use (default: all in the folder)")
    p.add_argument("--lights", type=int, nargs="+", metavar="L",
                   help="DTU training tree: the light indices (default: all 7; the public DTU tests use 3)")
    p.add_argument("--split", choices=["train", "val", "test"],
                   help="the standard DTU / BlendedMVS split's scenes (each must be present), in place of --scenes")


def device_of(name: str) -> torch.device:
    try:
        dev = torch.device(_dist.local_device(name))
    except RuntimeError as e:
        raise CLIError(f"--device {name!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise CLIError(f"--device {name}: CUDA is not available on this machine (torch {torch.__version__})")
    return dev


def check_backbone(name: str) -> str:
    if name not in BACKBONES:
        raise CLIError(f"unknown backbone {name!r}; choose from {', '.join(sorted(BACKBONES))}")
    return name
