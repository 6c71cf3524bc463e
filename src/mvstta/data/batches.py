"""What a batch of a dataset holds beyond the model's inputs: its ground truth at the final depth's resolution, and
the whole batch on a device."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .._nested import map_nested
from ..geometry.cameras import finest_stage

__all__ = ["ground_truth", "to_device"]


def ground_truth(batch: dict) -> tuple[Tensor, Tensor]:
    """``(depth, mask)`` of a batch at the final depth's resolution: the finest stage's for the cascade layout
    (``batch["depth"]`` a dict per stage), else the batch's own.

    Examples:
        >>> import torch
        >>> batch = {"depth": {"stage1": torch.ones(1, 2, 2), "stage2": torch.ones(1, 4, 4)},
        ...          "mask": {"stage1": torch.ones(1, 2, 2), "stage2": torch.zeros(1, 4, 4)}}
        >>> [tuple(t.shape) for t in ground_truth(batch)]
        [(1, 4, 4), (1, 4, 4)]
    """
    depth, mask = batch["depth"], batch["mask"]
    if isinstance(depth, dict):
        return depth[finest_stage(depth)], mask[finest_stage(mask)]
    return depth, mask


def to_device(x: Any, device: torch.device | str) -> Any:
    """Every tensor in ``x`` (nested in dicts, lists and tuples, as a batch holds them) moved to ``device``; other
    entries as they are."""
    return map_nested(lambda t: t.to(device), x)
