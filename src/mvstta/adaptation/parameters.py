"""Which parameters adapt, how they are substituted in the module, and the module modes while they do (private;
shared by adaptation, meta-training and the command line)."""

from __future__ import annotations

import re
import threading
import weakref
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from torch import Tensor, nn
from torch.func import functional_call
from torch.nn.utils.stateless import _reparametrize_module

if TYPE_CHECKING:
    from .adapters.base import ModelAdapter

ParamSpec = str | Sequence[str] | None

# Modules that must keep their inference behaviour while the rest of the model runs in training mode:
# normalisation layers use (and never update) their running statistics, dropout stays off.
_FROZEN_MODE_TYPES: tuple[type, ...] = (
    nn.modules.batchnorm._BatchNorm,
    nn.modules.instancenorm._InstanceNorm,
    nn.modules.dropout._DropoutNd,
    nn.AlphaDropout,
    nn.FeatureAlphaDropout,
)


def select_parameter_names(model: nn.Module, params: ParamSpec) -> list[str]:
    """Names of the parameters that adapt.

    * ``None``: every parameter with ``requires_grad`` (all of them for a freshly built model);
    * a string: a regular expression, matched with `re.search` against each parameter's full name;
    * a sequence of strings: each is a parameter name or a module prefix (``"reg.stage3"`` selects
      ``reg.stage3.*``), as peft's ``target_modules``.

    Raises:
        ValueError: a pattern or name that selects nothing, listing some available names.
    """
    named = dict(model.named_parameters())
    if not named:
        raise ValueError(f"{type(model).__name__} has no parameters to adapt")
    if params is None:
        names = [n for n, p in named.items() if p.requires_grad]
        if not names:
            raise ValueError(f"every parameter of {type(model).__name__} has requires_grad=False; pass params=")
        return names
    hint = ", ".join(list(named)[:8]) + (", ..." if len(named) > 8 else "")
    if isinstance(params, str):
        try:
            rx = re.compile(params)
        except re.error as e:
            raise ValueError(f"params={params!r} is not a valid regular expression: {e}") from None
        names = [n for n in named if rx.search(n)]
        if not names:
            raise ValueError(f"params={params!r} matches no parameter of {type(model).__name__} (names: {hint})")
        return names
    names: list[str] = []
    for entry in params:
        if not isinstance(entry, str):
            raise ValueError(f"params entries must be strings (names or module prefixes), got {entry!r}")
        hits = [n for n in named if n == entry or n.startswith(entry + ".")]
        if not hits:
            raise ValueError(f"params entry {entry!r} names no parameter or module of {type(model).__name__} "
                             f"(names: {hint})")
        names.extend(h for h in hits if h not in names)
    return names


#: the keyword arguments with which `call_with` runs the model with its steps' shortcuts (`mvstta._shortcuts`): the
#: sample's `Shortcuts`, and whether to end the pass after the scored stages; the model never sees them
SHORTCUTS, STOP = "mvstta_shortcuts", "mvstta_stop"


def call_with(model: nn.Module, adapter: ModelAdapter, tensors: Mapping[str, Tensor], imgs: Tensor,
              proj_matrices: Any, depth_values: Tensor, kwargs: Mapping[str, Any], tie_weights: bool = True) -> dict:
    """Run the model through the adapter with ``tensors`` (parameters and buffers) substituted (``tie_weights``:
    also under the other names of tied tensors, as `functional_call`)."""

    def model_fn(*args: Any, **kw: Any) -> Any:
        shortcuts, stop = kw.pop(SHORTCUTS, None), bool(kw.pop(STOP, False))
        call = lambda: functional_call(model, dict(tensors), args, kw, strict=False, tie_weights=tie_weights)  # noqa: E731
        return call() if shortcuts is None else shortcuts.run(call, stop)

    return adapter.call(model_fn, imgs, proj_matrices, depth_values, **kwargs)


def theta_and_fixed(model: nn.Module, names: Sequence[str], detached: bool
                    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """``theta``, the parameters ``names`` of ``model``, and ``fixed``, its other parameters and its buffers:
    ``detached`` (test time: detached parameters, cloned buffers, so that a module writing a buffer writes the
    copy), or the module's own tensors (meta-training: the graph reaches them)."""
    named = dict(model.named_parameters())
    theta = {k: named[k].detach() if detached else named[k] for k in names}
    fixed = {k: p.detach() if detached else p for k, p in named.items() if k not in theta}
    fixed.update({k: b.clone() if detached else b for k, b in model.named_buffers()})
    return theta, fixed


@contextmanager
def substituted(model: nn.Module, tensors: Mapping[str, Tensor]) -> Iterator[bool]:
    """Inside: ``tensors`` (parameters and buffers, by name; tied names follow) in place of the module's own, as
    `functional_call` substitutes them for one call; afterwards (also after an exception) the
    module's own again. Yields whether the module ties tensors (one under several names): only then must each
    call inside look for the other names of what it substitutes (``InnerLoop(tie_weights=)``).

    An adapting call substitutes the tensors that do not adapt once, instead of at every forward pass: for a
    model of some hundred tensors each pass saves a millisecond or two."""
    named = [*model.named_parameters(remove_duplicate=False), *model.named_buffers(remove_duplicate=False)]
    tied = len({id(t) for _, t in named}) < len(named)
    with _reparametrize_module(model, dict(tensors), tie_weights=tied, strict=False):
        yield tied



class Modes:
    """The ``training`` flags of every module of a model as they were before `adaptation_mode`."""

    def __init__(self, model: nn.Module, own: bool = False) -> None:
        self.model, self.own_modes = model, own
        self.flags = [(m, m.training) for m in model.modules()]
        self._adapting: list[tuple[nn.Module, bool]] | None = None  # the flags set_adaptation_mode set

    def restore(self) -> None:
        for m, flag in self.flags:
            m.training = flag

    def adapt(self) -> None:
        """`set_adaptation_mode` (with ``own``: the model's own flags); from the second time on, the flags it
        set the first time (the same modules: an adapting call holds the model's lock)."""
        if self.own_modes:
            self.restore()
        elif self._adapting is None:
            set_adaptation_mode(self.model)
            self._adapting = [(m, m.training) for m, _ in self.flags]
        else:
            for m, flag in self._adapting:
                m.training = flag

    @contextmanager
    def own(self) -> Iterator[None]:
        """Inside `adaptation_mode`: the model in its own modes for a while (a prediction), then back."""
        self.restore()
        try:
            yield
        finally:
            self.adapt()


@contextmanager
def adaptation_mode(model: nn.Module, own: bool = False) -> Iterator[Modes]:
    """Run ``model`` in training mode with normalisation and dropout layers in eval mode (``own``: in the modes
    it has, those it predicts in); restore every module's ``training`` flag afterwards, also on error. Yields the
    saved flags (`Modes`).

    Training mode avoids the in-place eval-mode paths of public MVS code that break autograd; normalisation
    layers keep their running statistics (used, never updated), as at inference. An adapter whose model's
    prediction mode is differentiable asks for ``own`` (`adapt_in_own_mode`).
    """
    modes = Modes(model, own)
    try:
        modes.adapt()
        yield modes
    finally:
        modes.restore()


def set_adaptation_mode(model: nn.Module) -> nn.Module:
    """The mode of `adaptation_mode`, set and left in place (meta-training with frozen normalisation)."""
    model.train()
    for m in model.modules():
        if isinstance(m, _FROZEN_MODE_TYPES):
            m.eval()
    return model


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
