"""Pieces shared by the commands (private)."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import default_collate

from .._nested import map_nested
from ..adapters import auto_adapter
from ..data import detect_layout, open_dataset
from ..data.io import write_atomic
from ..geometry import finest_stage
from ..models.registry import BACKBONES, get_backbone
from . import _dist


class CLIError(Exception):
    """A user error: printed as one line without a traceback, exit status 2. ``quiet``: exit with the status but
    print nothing (under torchrun, a rank that stops with an error rank 0 prints)."""

    def __init__(self, message: str, quiet: bool = False):
        super().__init__(message)
        self.quiet = quiet


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu, cuda, cuda:1 (default: cpu)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--debug", action="store_true",
                   help=f"show the traceback of an error instead of one line (or set {DEBUG_ENV}=1)")


#: an environment variable that, set to 1, makes errors show their traceback (as --debug)
DEBUG_ENV = "MVSTTA_DEBUG"
_debug = False


def set_debug(on: bool) -> None:
    global _debug
    _debug = bool(on) or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def reraise(error: BaseException) -> None:
    """Raise ``error`` again with --debug (its traceback shown); otherwise return, and the caller reports it."""
    if _debug:
        raise error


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


def predict(model: nn.Module, backbone: str, batch: dict, views: int) -> dict:
    """The plain model's output (no adaptation, no gradient) on the first ``views`` views of ``batch``."""
    proj = batch["proj_matrices"]
    adapter = get_backbone(backbone).adapter() or auto_adapter(proj)
    with torch.no_grad():
        return adapter.call(model, batch["imgs"][:, :views], adapter.select_views(proj, views), batch["depth_values"])


def ground_truth(batch: dict) -> tuple[Tensor, Tensor]:
    """``(depth, mask)`` at the final depth's resolution (the finest stage of the cascade layout)."""
    depth, mask = batch["depth"], batch["mask"]
    if isinstance(depth, dict):
        return depth[finest_stage(depth)], mask[finest_stage(mask)]
    return depth, mask


def dataset(args: argparse.Namespace, backbone: str, *, need_gt: str | None, extra_views: int | None = None,
            views: int | None = None):
    """The dataset of ``args.data`` in the backbone's camera layout (``views``/``extra_views``: in place of
    ``--views``/``--photo-views``); errors as CLIError. ``need_gt``: why the command needs ground-truth depth
    (refused, saying so, where the dataset has none), or ``None``."""
    root = Path(args.data)
    if not root.exists():
        raise CLIError(f"dataset folder not found: {root}")
    extra = {}
    if getattr(args, "lights", None):
        layout = data_layout(root)
        if layout != "dtu_train":
            raise CLIError(f"--lights applies to the DTU training tree; {root} is a {layout!r} tree")
        extra["lights"] = args.lights
    try:
        ds = open_dataset(root, **extra, num_views=args.views if views is None else views,
                          extra_views=args.photo_views if extra_views is None else
                          extra_views, num_depth=args.num_depth, interval_scale=args.interval_scale,
                          image_size=tuple(args.image_size) if args.image_size else None,
                          layout=get_backbone(backbone).layout, scenes=args.scenes,
                          split=getattr(args, "split", None))
    except (ValueError, FileNotFoundError) as e:
        raise CLIError(option_names(str(e))) from None
    if ds.image_size is not None and min(ds.image_size) < ds.divisible_by:  # else every sample would fail
        raise CLIError(f"--image-size {ds.image_size[0]} {ds.image_size[1]}: smaller than {ds.divisible_by}, the "
                       "multiple the images are cropped to")
    if need_gt and not ds.has_ground_truth:
        raise CLIError(f"{root}: {need_gt}, and the dataset has none ({type(ds).__name__} expects it in "
                       f"{ds.ground_truth_files}); mvstta eval predicts depth without it")
    check_memory(ds, root)
    return ds


#: bytes held per stored pixel of each view while a sample is read: its float32 RGB and the working copies of
#: decoding and resizing
BYTES_PER_PIXEL = 3 * 4 * 2.5


def check_memory(ds, root: Path) -> None:
    """Before any work: the memory one sample takes to read (its views at their stored size), against this
    machine's; refused above 80 % of it, warned above 25 %, with the numbers."""
    shape = ds.image_shape(0) if len(ds) else None
    total = _physical_memory()
    if shape is None or total is None:
        return
    views = ds.num_views + ds.extra_views
    need = views * shape[0] * shape[1] * BYTES_PER_PIXEL
    what = (f"{root}: its {shape[1]}x{shape[0]} images take about {need / 2**30:.1f} GiB per sample to read "
            f"({views} views), of this machine's {total / 2**30:.1f} GiB")
    if need > 0.8 * total:
        raise CLIError(f"{what}; resize the images on disk first (--image-size resizes after reading)")
    if need > 0.25 * total:
        warnings.warn(what, stacklevel=2)


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not on this platform
        return None


#: the datasets' argument names in their messages -> the command line's options
_OPTION_NAMES = {"num_views=": "--views ", "extra_views=": "--photo-views ", "lower num_views or extra_views":
                 "lower --views or --photo-views (without them the views come from the checkpoint's stored "
                 "settings: --views is the model's, --photo-views the loss's extra views)",
                 "num_depth=": "--num-depth ", "image_size=": "--image-size "}


#: the datasets' arguments that are named without "=" in their messages (``num_depth must be ...``)
_BARE_NAMES = {"num_depth": "--num-depth", "interval_scale": "--interval-scale", "image_size": "--image-size"}


def option_names(message: str) -> str:
    """A library message in the command line's words: its argument names as the options that set them."""
    for name, option in _OPTION_NAMES.items():
        message = message.replace(name, option)
    return re.sub(r"\b(" + "|".join(_BARE_NAMES) + r")\b(?!=)", lambda m: _BARE_NAMES[m.group(1)], message)


def leading_option(message: str, options: dict[str, str]) -> str | None:
    """An options object's error (``"min_views must be ..."``, ``"camera_model: unknown ..."``) with the field it
    starts with written as the option that sets it (``options``: field -> option); ``None`` where it starts with
    none of them."""
    field = re.match(r"[a-z_]*", message).group()
    return options[field] + message[len(field):] if field in options else None


def data_layout(root: Path) -> str:
    """`detect_layout` with errors as CLIError."""
    try:
        return detect_layout(root)
    except (ValueError, FileNotFoundError) as e:
        raise CLIError(str(e)) from None


def batch_of(ds, indices: list[int], device: torch.device) -> dict:
    items = [ds[i] for i in indices]
    sizes = {tuple(it["imgs"].shape[-2:]) for it in items}
    if len(sizes) > 1:
        where = ", ".join(f"{it['scene']} view {it['ref_view']}: {tuple(it['imgs'].shape[-2:])}" for it in items)
        raise CLIError(f"a batch holds images of different sizes ({where}); give --image-size H W to bring them "
                       "to one size, or --batch-size 1")
    return to_device(default_collate(items), device)


def to_device(x: Any, device: torch.device) -> Any:
    return map_nested(lambda t: t.to(device), x)


def write_text_atomic(path: Path, text: str) -> None:
    """``path`` holds either its old content or ``text``, never a part of it (`write_atomic`)."""
    write_atomic(path, text.encode())


def write_json(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


#: temporary files of the atomic writes (`write_atomic`: ``.NAME.PID.tmp``; checkpoints: ``NAME.pt.XXXXXX.tmp``,
#: mkstemp's) that a killed run can leave behind, in ``out`` and its scene folders and their sub-folders (the last
#: two: those of older versions, in ``out`` only)
_ORPHAN = re.compile(r"^(\..+\.\d+|.+\.pt\.[^.]+)\.tmp$")
_OLD_ORPHANS = ("*.json.tmp", "*.csv.tmp")


def remove_orphans(out: Path) -> list[Path]:
    """Delete the temporary files an interrupted run left in ``out``, its scene folders and their sub-folders
    (never a finished file)."""
    folders = [out, *(d for d in out.iterdir() if d.is_dir())] if out.is_dir() else []
    folders += [d for f in folders[1:] for d in f.iterdir() if d.is_dir()]
    gone = [p for f in folders for p in f.iterdir() if p.is_file() and _ORPHAN.match(p.name)]
    gone += [p for pattern in _OLD_ORPHANS for p in out.glob(pattern) if p.is_file()]
    for p in gone:
        p.unlink()
    return gone


def fail(message: str, code: int = 2) -> int:
    sys.stderr.write(f"mvstta: error: {message}\n")
    return code
