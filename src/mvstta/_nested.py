"""One helper for the nested batch dicts of MVS code (private): ``{"imgs": T, "proj_matrices": {"stage1": T}}``."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from torch import Tensor


def map_nested(fn: Callable[[Any], Any], x: Any, types: tuple[type, ...] = (Tensor,)) -> Any:
    """``fn`` applied to every leaf of one of ``types`` inside nested mappings (which become dicts); other
    leaves are returned unchanged.

    Examples:
        >>> import torch
        >>> map_nested(lambda t: t * 2, {"a": torch.ones(1), "b": {"c": torch.ones(1)}, "n": "name"})
        {'a': tensor([2.]), 'b': {'c': tensor([2.])}, 'n': 'name'}
    """
    if isinstance(x, Mapping):
        return {k: map_nested(fn, v, types) for k, v in x.items()}
    return fn(x) if isinstance(x, types) else x


def sample_of(batch: Any, b: int, size: int) -> Any:
    """Sample ``b`` of a batch of ``size``: tensors with leading dim ``size`` sliced to ``b:b+1`` (and lists or
    tuples of length ``size``, e.g. collated scene names), inside nested mappings; everything else as is.

    Examples:
        >>> import torch
        >>> sample_of({"imgs": torch.zeros(2, 3), "scene": ["a", "b"], "n": 5}, 1, 2)["scene"]
        ['b']
    """

    def pick(x: Any) -> Any:
        if isinstance(x, Tensor):
            return x[b:b + 1] if x.dim() > 0 and x.shape[0] == size else x
        return x[b:b + 1] if len(x) == size else x

    return map_nested(pick, batch, types=(Tensor, list, tuple))
