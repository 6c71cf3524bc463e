"""Finding a model's `Route` (private): one forward pass with every module's calls recorded, then each shortcut
kept only where it gives the model's own outputs (within 1e-5 of their scale):

1. the cached calls: the once-per-sample part computed with the adapted parameters moved gives the same outputs
   (so it does not depend on them);
2. the stops: the truncated steps' pass gives the scored depths of the whole pass (in adaptation mode);
3. in the model's own mode (the guard's last candidate and the prediction): the pass with the cache, and with
   the truncated pass's stage outputs given back (the resume), gives the whole output of the plain pass.

A shortcut that fails is dropped (the others stay); the cache failing in the model's own mode drops them all.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.func import functional_call

from ...adapters.base import ModelAdapter
from ...geometry.cameras import stage_keys
from ..parameters import SHORTCUTS
from .calls import Route, Shortcuts, Target, _tensors, patched, prefix, targets

__all__ = ["find_plan"]


@dataclass
class _Call:
    name: str
    n: int  # the module's n-th call in the pass
    start: int
    parent: int | None
    end: int = -1
    output: Any = None


def find_plan(model: nn.Module, adapter: ModelAdapter, adapted: Sequence[str], task: Any, modes: Any,
              stages: Sequence[str] | None) -> Route | None:
    """The shortcuts ``model`` allows on ``task``'s inputs when ``adapted`` adapt and ``stages`` are scored
    (``None``: the final depth), or ``None`` where there are none (or the model fails with them)."""
    try:
        with torch.no_grad():
            return _search(model, adapter, list(adapted), task, modes, stages)
    except Exception:  # noqa: BLE001 (a model that cannot run with them simply gets no shortcuts)
        return None


def _search(model: nn.Module, adapter: ModelAdapter, adapted: list[str], task: Any, modes: Any,
            stages: Sequence[str] | None) -> Route | None:
    modules = targets(model)
    owners = _entered_first(model, adapted)
    args = (task.model_imgs, task.model_proj, task.depth_values)
    calls, full = _recorded(model, adapter, args, task.kwargs, modules)
    boundary = min((c.start for c in calls if c.name in owners), default=None)
    if boundary is None:
        return None
    before = [c.end < boundary and c.end >= 0 for c in calls]
    outermost = [c for i, c in enumerate(calls) if before[i] and (c.parent is None or not before[c.parent])]
    cached = tuple(dict.fromkeys(c.name for c in outermost if c.name))
    plan = Route(cached, tuple(sorted(owners)), sum(c.name in cached for c in outermost), _stops(calls, stages))
    if not plan.cached and not plan.stops:
        return None

    def through(sc: Shortcuts | None, stop: bool = False, call: Callable | None = None) -> dict:
        model_fn = call or model
        if sc is None:
            return adapter.call(model_fn, *args, **task.kwargs)
        return adapter.call(lambda *a, **k: sc.run(lambda: model_fn(*a, **k), stop), *args, **task.kwargs)

    if plan.cached and not _independent(plan, model, adapter, args, task.kwargs, outermost, adapted):
        plan = dataclasses.replace(plan, cached=(), calls=0)
    sc = prefix(plan, model, adapter, *args, task.kwargs)
    if plan.stops and not _same_targets(adapter, through(sc, stop=True), full, task.model_proj):
        plan = dataclasses.replace(plan, stops=())
        sc = dataclasses.replace(sc, plan=plan)
    if not plan.cached and not plan.stops:
        return None
    if plan.cached and not plan.stops and not _close(through(sc), full):  # whole steps with the cache
        return None
    with modes.own():
        own = through(None)
        if plan.cached and not _close(through(sc), own):
            return None
        if plan.stops:
            resumed = sc.resumed(through(sc, stop=True))
            plan = dataclasses.replace(plan, resume=resumed is not None and _close(through(resumed), own))
    return plan if plan.cached or plan.stops else None


def _entered_first(model: nn.Module, adapted: list[str]) -> set[str]:
    """The outermost modules through which the adapted parameters are reached: for each, its highest ancestor
    (below the model) whose every parameter adapts, else the module that holds it."""
    names = set(adapted)
    params = {n: [f"{n}.{p}" if n else p for p, _ in m.named_parameters()] for n, m in model.named_modules()}
    out = set()
    for name in adapted:
        parts = name.split(".")[:-1]
        chosen = ".".join(parts)
        for k in range(1, len(parts) + 1):
            prefix = ".".join(parts[:k])
            if params.get(prefix) and all(p in names for p in params[prefix]):
                chosen = prefix
                break
        out.add(chosen)
    return out


def _recorded(model: nn.Module, adapter: ModelAdapter, args: tuple, kwargs: Mapping[str, Any],
              modules: Mapping[str, Target]) -> tuple[list[_Call], dict]:
    """Every call of ``modules`` (`targets`) in one pass through ``adapter`` (outermost first), and the adapter's
    output."""
    calls: list[_Call] = []
    stack: list[int] = []
    clock = [0]
    counts: dict[str, int] = {}

    def record(name: str) -> Callable:
        def fn(original: Callable, a: tuple, k: dict) -> Any:
            n = counts[name] = counts.get(name, -1) + 1
            i = len(calls)
            calls.append(_Call(name, n, clock[0], stack[-1] if stack else None))
            clock[0] += 1
            stack.append(i)
            try:
                out = original(*a, **k)
            finally:
                stack.pop()
            calls[i].end, calls[i].output = clock[0], out
            clock[0] += 1
            return out
        return fn

    with patched({m: record(n) for n, m in modules.items()}):
        full = adapter.call(model, *args, **kwargs)
    return calls, full


def _stops(calls: list[_Call], stages: Sequence[str] | None) -> tuple[tuple[str, str, int, tuple], ...]:
    """Where each scored stage's output dict comes from: the earliest-ending call that returns it (itself, or
    inside a tuple, list or dict it returns); none when the scored stages include the model's last."""
    top = next((c for c in calls if c.name == ""), None)
    raw = top.output if top is not None else None
    if not stages or not isinstance(raw, Mapping):
        return ()
    order = stage_keys(raw)
    if not set(stages) <= set(order) or order.index(list(stages)[-1]) == len(order) - 1:
        return ()
    found = []
    for stage in stages:
        hits = [(c.end, c, path) for c in calls if c.name for path in _paths(c.output, raw[stage])]
        if not hits:
            return ()
        _, c, path = min(hits, key=lambda h: h[0])
        found.append((stage, c.name, c.n, path))
    return tuple(found)


def _paths(x: Any, target: Any, depth: int = 2) -> Iterator[tuple]:
    """The paths (keys and indices) at which ``target`` itself sits in ``x``, at most ``depth`` deep."""
    if x is target:
        yield ()
        return
    if depth == 0:
        return
    items = x.items() if isinstance(x, Mapping) else enumerate(x) if isinstance(x, (list, tuple)) else ()
    for k, v in items:
        for p in _paths(v, target, depth - 1):
            yield (k, *p)


def _independent(plan: Route, model: nn.Module, adapter: ModelAdapter, args: tuple, kwargs: Mapping[str, Any],
                 outermost: list[_Call], adapted: list[str]) -> bool:
    """Whether the cached calls give the same outputs with the adapted parameters moved."""
    named = dict(model.named_parameters())
    g = torch.Generator(device="cpu").manual_seed(0)
    moved = {}
    for n in adapted:
        p = named[n].detach()
        noise = torch.randn(p.shape, generator=g, dtype=p.dtype).to(p.device)
        moved[n] = p + noise * (p.abs().mean() + 0.1)
    sc = prefix(plan, model, adapter, *args, kwargs,
                call=lambda *a, **k: functional_call(model, moved, a, k, strict=False))
    got = [e.output for name in plan.cached for e in sc.cache.get(name, [])]
    want = [c.output for name in plan.cached for c in outermost if c.name == name]
    return len(got) == len(want) and all(_close(a, b) for a, b in zip(got, want))


def _same_targets(adapter: ModelAdapter, truncated: Mapping, full: Mapping, proj: Any) -> bool:
    """Whether the truncated pass gives the scored depths of the whole pass."""
    a = [t.depth for t in adapter.photo_targets(truncated, proj)]
    b = [t.depth for t in adapter.photo_targets(full, proj)]
    return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))


def _close(a: Any, b: Any) -> bool:
    """The same tensors (by position) within 1e-5 of their scale, NaN where NaN; the shortcuts' key left out."""
    if isinstance(a, Mapping):
        a = {k: v for k, v in a.items() if k != SHORTCUTS}
    if isinstance(b, Mapping):
        b = {k: v for k, v in b.items() if k != SHORTCUTS}
    xs, ys = list(_tensors(a)), list(_tensors(b))
    if len(xs) != len(ys):
        return False
    for x, y in zip(xs, ys):
        if x.shape != y.shape or x.dtype != y.dtype:
            return False
        if x.is_floating_point():
            scale = float(y.detach().abs().nan_to_num(0, 0, 0).max()) if y.numel() else 0.0
            if not torch.allclose(x, y, rtol=0, atol=1e-5 * scale + 1e-30, equal_nan=True):
                return False
        elif not torch.equal(x, y):
            return False
    return True
