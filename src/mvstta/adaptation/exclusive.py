"""What holds the model for one adapting call: its lock (one call at a time on a module), and its gradient-
checkpointed sections run as plain calls."""

from __future__ import annotations

import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from torch import nn

_LOCKS: weakref.WeakKeyDictionary[nn.Module, threading.RLock] = weakref.WeakKeyDictionary()
_LOCKS_GUARD = threading.Lock()


def model_lock(model: nn.Module) -> threading.RLock:
    """The lock that serialises adaptation calls on ``model`` (shared by every wrapper around it)."""
    with _LOCKS_GUARD:
        lock = _LOCKS.get(model)
        if lock is None:
            lock = _LOCKS[model] = threading.RLock()
        return lock


def _plain_checkpoint(function: Any, *args: Any, use_reentrant: Any = None, context_fn: Any = None,
                      determinism_check: Any = None, debug: Any = None, preserve_rng_state: Any = True,
                      **kwargs: Any) -> Any:
    """``torch.utils.checkpoint.checkpoint`` as a plain call: the same numbers, the activations kept."""
    return function(*args, **kwargs)


def _plain_checkpoint_sequential(functions: Any, segments: int, input: Any, use_reentrant: Any = None,
                                 **kwargs: Any) -> Any:
    for f in functions.children() if isinstance(functions, nn.Sequential) else functions:
        input = f(input)
    return input


_PLAIN = {"checkpoint": _plain_checkpoint, "checkpoint_sequential": _plain_checkpoint_sequential}
#: (module, name) -> [torch's function there, how many adapting calls hold it replaced]: threads share modules
_REPLACED: dict[tuple[Any, str], list] = {}
_REPLACED_GUARD = threading.Lock()


@contextmanager
def plain_checkpoints(model: nn.Module) -> Iterator[None]:
    """Inside: ``torch.utils.checkpoint.checkpoint`` (and ``checkpoint_sequential``) call their function
    directly, in the ``torch.utils.checkpoint`` module and in the modules that define ``model``'s classes where
    they imported them by name; restored when the last adapting call that replaced them ends, also on error.

    A checkpointed section recomputes its forward pass during the backward pass, with the module's own
    parameters: the adapted parameters substituted for one forward call are gone by then (the non-reentrant
    variant gives the gradient of other weights), and the reentrant variant refuses ``torch.autograd.grad``.
    Run as plain calls, the sections give the gradient of the same model without checkpointing, at the memory
    checkpointing saves. (Code elsewhere in the process sees the plain calls too while an adapting call runs.)
    """
    import sys

    import torch.utils.checkpoint as cp

    places = dict.fromkeys([cp, *(sys.modules.get(type(m).__module__) for m in model.modules())])
    held = []
    with _REPLACED_GUARD:
        for place in places:
            for name, plain in _PLAIN.items():
                key, torch_fn = (place, name), _REPLACED.get((cp, name), [getattr(cp, name)])[0]
                if key in _REPLACED:
                    _REPLACED[key][1] += 1
                elif place is not None and getattr(place, name, None) is torch_fn:
                    _REPLACED[key] = [getattr(place, name), 1]
                    setattr(place, name, plain)
                else:
                    continue
                held.append(key)
    try:
        yield
    finally:
        with _REPLACED_GUARD:
            for key in held:
                entry = _REPLACED[key]
                entry[1] -= 1
                if entry[1] == 0:
                    setattr(key[0], key[1], entry[0])
                    del _REPLACED[key]
