"""Running a model with its shortcuts (private): calls answered from a cache, stage outputs given back, a forward
pass ended after the scored stages. The calls are the model's modules' and those of the module-level functions its
``forward`` methods call by name (the public code's ``homo_warping``); each module's ``forward`` (each function's
name in its module) is replaced for the adapting thread only, while a call needs it."""

from __future__ import annotations

import threading
import types
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from ...adapters.base import ModelAdapter
from ..parameters import SHORTCUTS

__all__ = ["Function", "Route", "Shortcuts", "patched", "prefix", "targets"]


@dataclass(frozen=True)
class Function:
    """A module-level function that forward methods call by name: ``namespace[name]`` (the module's globals)."""

    namespace: dict = field(compare=False, hash=False, repr=False)
    module: str
    name: str

    @property
    def label(self) -> str:
        return f"{self.module}.{self.name}()"


#: what a call's patch stands in front of: a module (its ``forward``) or a module-level function
Target = nn.Module | Function


def targets(model: nn.Module) -> dict[str, Target]:
    """The model's modules by name, and the module-level Python functions their classes' ``forward`` methods
    (their base classes' too, with the comprehensions and closures inside them) call by name, outside torch, by
    ``Function.label``."""
    out: dict[str, Target] = dict(model.named_modules())
    seen: set[tuple[int, str]] = set()
    forwards = {cls.__dict__["forward"] for m in model.modules() for cls in type(m).__mro__
                if cls is not nn.Module and "forward" in cls.__dict__}  # a subclass's super().forward(...) too
    for forward in forwards:
        code, namespace = getattr(forward, "__code__", None), getattr(forward, "__globals__", None)
        codes = [code] if code is not None else []
        while codes:
            c = codes.pop()
            codes += [k for k in c.co_consts if isinstance(k, types.CodeType)]
            for name in c.co_names:
                f = namespace.get(name)
                if (isinstance(f, types.FunctionType) and not (f.__module__ or "").startswith("torch")
                        and (id(namespace), name) not in seen):
                    seen.add((id(namespace), name))
                    fn = Function(namespace, str(namespace.get("__name__")), name)
                    out[fn.label] = fn
    return out


@dataclass(frozen=True)
class Route:
    """The shortcuts one model allows on one input layout.

    Attributes:
        cached: names (`targets`) of the modules and functions whose calls before ``boundary`` are computed once
            per sample.
        boundary: names of the outermost modules holding adapted parameters: entering one ends the
            once-per-sample part.
        calls: how many outermost calls of the cached ones that part makes: after the last, it ends.
        stops: ``(stage, module name, call index, path)`` of each scored stage's output, coarse to fine.
        resume: whether the prediction may take the stage outputs of the kept candidate.
    """

    cached: tuple[str, ...]
    boundary: tuple[str, ...]
    calls: int = 0
    stops: tuple[tuple[str, str, int, tuple], ...] = ()
    resume: bool = False


class _Boundary(BaseException):
    """Raised on entering a module that owns an adapted parameter, to end the once-per-sample part."""


class _Stopped(BaseException):
    """Raised once every scored stage's output exists; carries the truncated output (a BaseException, so that a
    model's own ``except Exception`` cannot swallow it)."""

    def __init__(self, output: dict) -> None:
        super().__init__()
        self.output = output


@dataclass
class _Entry:
    """One cached call: its inputs (with their version counters) and its output."""

    args: tuple
    kwargs: dict
    versions: list[int]
    output: Any
    out_versions: list[int]


@dataclass
class Shortcuts:
    """A sample's shortcuts, passed to the model's calls under the keyword `SHORTCUTS`: the cached calls and,
    for the prediction, the stage outputs to give back."""

    plan: Route
    modules: dict[str, Target]
    cache: dict[str, list[_Entry]] = field(default_factory=dict)
    given: dict[tuple[str, int], Any] | None = None

    def resumed(self, outputs: Mapping) -> Shortcuts | None:
        """The same cache with the stage outputs a truncated call returned in ``outputs`` given back."""
        captured = outputs.get(SHORTCUTS) if isinstance(outputs, Mapping) else None
        if not isinstance(captured, dict):
            return None
        return Shortcuts(self.plan, self.modules, self.cache, dict(captured))

    def run(self, call: Callable[[], Any], stop: bool) -> Any:
        """``call()`` (one forward pass of the model) with the cached calls answered from the cache, the given
        stage outputs substituted, and (``stop``) ended once every scored stage's output exists."""
        plan, counts, captured = self.plan, {}, {}
        wanted = {(name, n): (stage, path) for stage, name, n, path in plan.stops} if stop else {}

        def cached(name: str) -> Callable:
            def fn(original: Callable, args: tuple, kwargs: dict) -> Any:
                for entry in self.cache.get(name, ()):
                    if _versions(entry.output) == entry.out_versions and _matches(entry, args, kwargs):
                        return _rebuilt(entry.output)
                return original(*args, **kwargs)
            return fn

        def staged(name: str) -> Callable:
            def fn(original: Callable, args: tuple, kwargs: dict) -> Any:
                n = counts[name] = counts.get(name, -1) + 1
                if self.given is not None and (name, n) in self.given:
                    return _rebuilt(self.given[(name, n)], Tensor.detach)
                out = original(*args, **kwargs)
                if (name, n) in wanted:
                    captured[(name, n)] = out
                    if len(captured) == len(wanted):
                        result = {stage: _at(captured[key], path) for key, (stage, path) in wanted.items()}
                        raise _Stopped({**result, SHORTCUTS: dict(captured)})
                return out
            return fn

        patches = {self.modules[n]: cached(n) for n in plan.cached}
        if stop or self.given:
            patches.update({self.modules[name]: staged(name) for _, name, _, _ in plan.stops})
        with patched(patches):
            try:
                return call()
            except _Stopped as e:
                return e.output


def prefix(plan: Route, model: nn.Module, adapter: ModelAdapter, imgs: Tensor, proj: Any, dv: Tensor,
            kwargs: Mapping[str, Any], call: Callable | None = None) -> Shortcuts:
    """The sample's cache: the model run through ``adapter`` (``call``: a function standing for the model) until it
    enters a module owning an adapted parameter, keeping the outermost calls of the cached modules and functions."""
    modules = targets(model)
    sc = Shortcuts(plan, modules)
    depth = [0]

    def keep(name: str) -> Callable:
        def fn(original: Callable, args: tuple, kw: dict) -> Any:
            depth[0] += 1
            try:
                out = original(*args, **kw)
            finally:
                depth[0] -= 1
            if depth[0] == 0:
                sc.cache.setdefault(name, []).append(_Entry(args, dict(kw), _versions((args, kw)), out,
                                                            _versions(out)))
                if sum(map(len, sc.cache.values())) == plan.calls:  # nothing more to keep: the rest is the steps'
                    raise _Boundary
            return out
        return fn

    def stop(original: Callable, args: tuple, kw: dict) -> Any:
        raise _Boundary

    patches = {modules[n]: keep(n) for n in plan.cached}
    patches.update({modules[n]: stop for n in plan.boundary})
    with patched(patches), torch.no_grad():
        try:
            adapter.call(call or model, imgs, proj, dv, **kwargs)
        except _Boundary:
            pass
    return sc


#: per module whose ``forward`` is replaced (per function whose name is): each thread's stack of patches (innermost
#: last), and what the dispatcher stands in front of; the lock guards them
_ACTIVE: dict[Any, dict[int, list[Callable]]] = {}
_HAD: dict[Any, Any] = {}
_LOCK = threading.Lock()


def _key(target: Target) -> Any:
    return ("function", id(target.namespace), target.name) if isinstance(target, Function) else target


@contextmanager
def patched(patches: Mapping[Target, Callable[[Callable, tuple, dict], Any]]) -> Iterator[None]:
    """Inside: each module's ``forward`` (each function) is ``fn(original, args, kwargs)`` for calls from this
    thread (patches of one thread nest: the inner one's ``original`` is the outer one). One dispatcher per target
    serves every thread's patches and is removed when the last of them ends, whatever order the threads end in."""
    me, mine = threading.get_ident(), [(_key(t), t, fn) for t, fn in patches.items()]
    with _LOCK:
        for key, target, fn in mine:
            if key not in _ACTIVE:
                _install(key, target)
            _ACTIVE[key].setdefault(me, []).append(fn)
    try:
        yield
    finally:
        with _LOCK:
            for key, target, _ in reversed(mine):
                stacks = _ACTIVE[key]
                stacks[me].pop()
                if not stacks[me]:
                    del stacks[me]
                if not stacks:
                    del _ACTIVE[key]
                    _uninstall(key, target)


def _install(key: Any, target: Target) -> None:
    """Put the dispatcher in front of the target (a module's own ``forward`` attribute, or the function's name,
    kept to be put back)."""
    if isinstance(target, Function):
        original = had = target.namespace[target.name]
    else:
        had, original = target.__dict__.get("forward"), target.forward

    def dispatch(*args: Any, **kwargs: Any) -> Any:
        stack = _ACTIVE.get(key, {}).get(threading.get_ident())
        return _through(stack, len(stack) - 1, original, args, kwargs) if stack else original(*args, **kwargs)

    _ACTIVE[key], _HAD[key] = {}, had
    if isinstance(target, Function):
        target.namespace[target.name] = dispatch
    else:
        target.forward = dispatch


def _uninstall(key: Any, target: Target) -> None:
    had = _HAD.pop(key)
    if isinstance(target, Function):
        target.namespace[target.name] = had
    elif had is None:
        del target.forward
    else:
        target.forward = had


def _through(stack: list[Callable], i: int, original: Callable, args: tuple, kwargs: dict) -> Any:
    """The ``i``-th patch of ``stack`` called with the ones below it (the original last) as its forward."""
    inner = original if i == 0 else (lambda *a, **k: _through(stack, i - 1, original, a, k))
    return stack[i](inner, args, kwargs)


def _tensors(x: Any) -> Iterator[Tensor]:
    if isinstance(x, Tensor):
        yield x
    elif isinstance(x, Mapping):
        for v in x.values():
            yield from _tensors(v)
    elif isinstance(x, (list, tuple)):
        for v in x:
            yield from _tensors(v)


def _versions(x: Any) -> list[int]:
    return [t._version for t in _tensors(x)]


def _matches(entry: _Entry, args: tuple, kwargs: dict) -> bool:
    """Whether a call's inputs are the cached call's: the same tensors unchanged since (or equal values), the
    same modules, equal other values."""
    if _versions(entry.args) + _versions(entry.kwargs) != entry.versions:
        return False
    return _same_input(entry.args, args) and _same_input(entry.kwargs, kwargs)


def _same_input(a: Any, b: Any) -> bool:
    if isinstance(a, Tensor):
        if not isinstance(b, Tensor) or a.shape != b.shape or a.dtype != b.dtype or a.device != b.device:
            return False
        same_memory = (a.data_ptr() == b.data_ptr() and a.stride() == b.stride() and a._version == b._version
                       and a.untyped_storage().data_ptr() == b.untyped_storage().data_ptr())
        return same_memory or bool(torch.equal(a, b))
    if isinstance(a, nn.Module) or isinstance(b, nn.Module):
        return a is b
    if isinstance(a, Mapping):
        return isinstance(b, Mapping) and list(a) == list(b) and all(_same_input(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return (type(a) is type(b) and len(a) == len(b) and all(_same_input(x, y) for x, y in zip(a, b)))
    try:
        return bool(a == b)
    except Exception:  # noqa: BLE001 (an input that cannot be compared is not the same input)
        return False


def _rebuilt(x: Any, leaf: Callable[[Tensor], Tensor] = lambda t: t) -> Any:
    """``x`` with its dicts, lists and tuples copied and ``leaf`` applied to its tensors (by default shared): a
    model may edit the containers it gets."""
    if isinstance(x, Tensor):
        return leaf(x)
    if type(x) is dict:
        return {k: _rebuilt(v, leaf) for k, v in x.items()}
    if type(x) in (list, tuple):
        return type(x)(_rebuilt(v, leaf) for v in x)
    return x


def _at(x: Any, path: tuple) -> Any:
    for step in path:
        x = x[step]
    return x
