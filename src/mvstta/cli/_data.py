"""The commands' datasets: opened as the options say, checked against this machine's memory, batched."""

from __future__ import annotations

import argparse
import os
import warnings
from pathlib import Path

import torch
from torch.utils.data import default_collate

from ..data import detect_layout, open_dataset, to_device
from ..models.registry import get_backbone
from ._errors import CLIError, option_names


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
