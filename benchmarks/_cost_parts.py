"""Where the time of an adapting sample goes (``tta_cost.py``'s parts table): the wrapper's pieces timed inside
its own calls, in a child process of their own.

Each piece is timed where it is called from the adaptation (the outermost timed call only: the prediction's own
forward pass counts as the prediction), and the plain model is timed alternately on the same samples, so every
piece reads as a share of plain inference measured in the same process.
"""

from __future__ import annotations

import statistics
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch

#: (key, column, words) of the timed pieces, in the order an adapting sample runs them
PARTS = [
    ("prefix", "prefix", "features and stage 1's cost volume, once per sample (the split's prefix)"),
    ("forward", "step forwards", "the forward passes of the steps: the first iterate and every candidate, rejected "
     "ones included"),
    ("loss", "losses", "the photometric losses of those forward passes, with the covered share"),
    ("backward", "backwards", "the backward passes, of the kept candidates only"),
    ("update", "updates", "the parameter updates, one per candidate"),
    ("predict", "prediction", "the prediction: stages 2 and 3 after the kept last candidate's stage 1"),
]
#: the settings the table times: the shipped setting, and the shipped setting with these fields changed (without
#: its oneDNN backward passes; the previous shipped setting's 6 steps of 0.003; a cheaper 2 steps of 0.009)
SETTINGS = {"shipped": {}, "shipped, onednn_backward=False": {"onednn_backward": False},
            "shipped, steps=6, max_step=0.003": {"steps": 6, "max_step": 0.003},
            "shipped, steps=2, max_step=0.009": {"steps": 2, "max_step": 0.009}}


def _instrument(seconds: dict[str, float], calls: dict[str, int], clock=time.perf_counter) -> list:
    """Wrap the wrapper's pieces so that each outermost call adds its seconds (read from ``clock``) to
    ``seconds[key]``; returns what to restore."""
    import mvstta.adaptation.call as call
    import mvstta.adaptation.steps as inner

    active = []

    def timed(key, fn):
        def run(*args, **kwargs):
            if active:  # inside another timed piece: counted there
                return fn(*args, **kwargs)
            active.append(key)
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[key] += clock() - t0
                calls[key] += 1
                active.pop()
        return run

    originals = [(inner.InnerLoop, "outputs", inner.InnerLoop.outputs),
                 (inner.InnerLoop, "backward", inner.InnerLoop.backward),
                 (inner.InnerLoop, "update", inner.InnerLoop.update),
                 (inner, "photometric_objective", inner.photometric_objective),
                 (call, "with_shared_prefix", call.with_shared_prefix),
                 (call, "_predict", call._predict)]
    inner.InnerLoop.outputs = timed("forward", inner.InnerLoop.outputs)
    inner.InnerLoop.backward = timed("backward", inner.InnerLoop.backward)
    inner.InnerLoop.update = timed("update", inner.InnerLoop.update)
    inner.photometric_objective = timed("loss", inner.photometric_objective)
    call.with_shared_prefix = timed("prefix", call.with_shared_prefix)
    call._predict = timed("predict", call._predict)
    return originals


@contextmanager
def instrumented(seconds: dict[str, float], calls: dict[str, int], clock=time.perf_counter) -> Iterator[None]:
    """The wrapper's pieces timed (:func:`_instrument`) inside the block, the library its own again after it."""
    originals = _instrument(seconds, calls, clock)
    try:
        yield
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)


def variant(model, tta, fields: dict):
    """A wrapper around ``model`` with ``tta``'s settings and runtime options but for ``fields`` (of either)."""
    import dataclasses

    from adaptation_page import split_runtime

    from mvstta import TTAConfig, TTAWrapper

    recipe, runtime = split_runtime(fields)
    return TTAWrapper.from_config(model, TTAConfig.from_dict({**tta.config.to_dict(), **recipe}),
                                  runtime=dataclasses.replace(tta.runtime, **runtime))


def time_parts(adapt: Callable, plain: Callable, batches: list, reps: int, clock=time.perf_counter) -> dict:
    """Milliseconds per sample of each piece of :data:`PARTS` inside ``adapt(b)`` (an adapting call), of the whole
    call and of ``plain(b)`` timed alternately, ``reps`` passes over ``batches``; the rejected candidates."""
    seconds: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    whole, alone, rejected = [], [], []
    with instrumented(seconds, calls, clock):
        for _ in range(reps):
            for b in batches:
                t0 = clock()
                plain(b)
                alone.append(clock() - t0)
                t0 = clock()
                out = adapt(b)
                whole.append(clock() - t0)
                rejected.append(out["tta"]["rejected"])
    n = len(whole)
    return {"ms": {k: 1e3 * v / n for k, v in seconds.items()}, "calls": {k: v / n for k, v in calls.items()},
            "tta_ms": 1e3 * statistics.fmean(whole), "plain_ms": 1e3 * statistics.fmean(alone),
            "rejected": statistics.fmean(rejected)}


def mean_parts(runs: list[dict]) -> dict:
    """The per-sample means of several :func:`time_parts` results of one sample each (a piece missing from a run
    took no time there)."""
    keys = {k: sorted({p for r in runs for p in r[k]}) for k in ("ms", "calls")}
    return {**{k: {p: statistics.fmean(r[k].get(p, 0.0) for r in runs) for p in ps} for k, ps in keys.items()},
            **{k: statistics.fmean(r[k] for r in runs) for k in ("tta_ms", "plain_ms", "rejected")}}


def child_parts(job: dict, setup, call, clock=time.perf_counter) -> dict:
    """:func:`time_parts` of the shipped setting with ``job["fields"]`` changed (``setup``/``call``:
    ``tta_cost._setup`` / ``_call``; ``clock``: seconds once the device is idle)."""
    model, tta, batches = setup(job)
    tta = variant(model, tta, job["fields"])
    for b in batches:  # warm-up
        call("tta", model, tta, b, job["views"])
    return {**time_parts(lambda b: call("tta", model, tta, b, job["views"]),
                         lambda b: call("plain", model, tta, b, job["views"]), batches, job["reps"], clock),
            "threads": torch.get_num_threads()}


def parts_table(results: dict[tuple[str, str], dict]) -> list[str]:
    """Markdown lines: what the pieces are, then per size and setting each piece in ms per sample, as a share of
    plain inference and in calls per sample."""
    lines = [f"*{column}*: {words}." for _, column, words in PARTS]
    lines += ["*rest*: the adapting call's time outside these pieces (inputs, the guard's bookkeeping).", "",
              "| size | setting | plain ms / sample | adapting ms / sample (× plain) | "
              + " | ".join(column for _, column, _ in PARTS) + " | rest |",
              "|---" * (len(PARTS) + 5) + "|"]
    for (size, setting), r in results.items():
        p = r["plain_ms"]
        cells = [f"{r['ms'].get(k, 0.0):.1f} ({r['ms'].get(k, 0.0) / p:.2f}; {r['calls'].get(k, 0.0):.2f}×)"
                 for k, _, _ in PARTS]
        rest = r["tta_ms"] - sum(r["ms"].values())
        lines.append(f"| {size} | {setting} | {p:.1f} | {r['tta_ms']:.1f} ({r['tta_ms'] / p:.2f}×) | "
                     + " | ".join(cells) + f" | {rest:.1f} ({rest / p:.2f}) |")
    return lines
