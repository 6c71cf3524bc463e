"""The resumable loop of ``train`` and ``meta-train`` (private): the samples of each step, the resumed state,
the log, and every rank stopping together when one cannot go on."""

from __future__ import annotations

import argparse
import csv
import io
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from .._checkpoint import read_checkpoint
from .._progress import Progress
from . import _dist
from ._data import batch_of
from ._errors import CLIError, reraise
from ._files import remove_orphans, write_json, write_text_atomic
from ._options import device_of


def step_indices(n: int, step: int, batch_size: int, seed: int) -> list[int]:
    """The samples of training step ``step``: epoch-wise permutations fixed by ``seed`` (resumable)."""
    per_epoch = max(n // batch_size, 1)
    epoch, k = divmod(step, per_epoch)
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    return [perm[(k * batch_size + j) % n] for j in range(batch_size)]


def resume_state(out: Path, config: dict[str, Any], ignore=("iters", "save_every", "device", "onednn",
                                                                     "runtime")) -> dict | None:
    """The state in ``out/last.pt`` when its configuration matches ``config`` (``ignore`` aside: how long, where
    and on which kernels it runs)."""
    last = out / "last.pt"
    if not last.is_file():
        return None
    try:
        state = read_checkpoint(last)
    except ValueError as e:
        raise CLIError(str(e)) from None
    old = {k: v for k, v in state.get("config", {}).items() if k not in ignore}
    new = {k: v for k, v in config.items() if k not in ignore}
    diff = {k: (old.get(k), new.get(k)) for k in set(old) | set(new) if old.get(k) != new.get(k)}
    if diff:  # a setting absent from an older run's file counts as None, its default
        raise CLIError(f"{last} was made with other settings {diff} (saved, given); use another --out to start anew")
    return state


def first_size(ds) -> list[int]:
    """``[H, W]`` of the dataset's first sample: the image size a training run records in the checkpoint it writes
    (``"training_size"``, which `mvstta.models.load_checkpoint` puts on the model for the adapter's recipe)."""
    return [int(x) for x in ds[0]["imgs"].shape[-2:]]


def rng_state() -> dict:
    return {"torch": torch.get_rng_state()}


def training_loop(args: argparse.Namespace, ds, out: Path, config: dict[str, Any], start: int, desc: str,
                  train_step: Callable[[dict], dict[str, float]], save_last: Callable[[int, list[dict]], None],
                  shown: Callable[[dict[str, float]], dict[str, float]], every: int = 25,
                  history: list[dict] | None = None,
                  augment: Callable[[dict, list[int]], dict] | None = None) -> None:
    """The resumable loop of ``train`` and ``meta-train``: iterations ``start .. args.iters`` over epoch-wise
    permutations of ``ds`` fixed by ``args.seed``; ``train_step(batch) -> logs``; every ``args.save_every``
    iterations (and at the end) ``save_last(iterations done, log)`` and ``out/log.csv``, the logs of every
    iteration. ``save_last`` stores the log in the checkpoint, so that the log and the state it belongs to are
    written in one atomic step; ``history`` is the log of the checkpoint resumed from (``None``: none stored,
    ``out/log.csv`` is read instead). ``augment(batch, numbers) -> batch``, if given, changes each batch before
    ``train_step``; ``numbers`` are its samples' places in the run (``step * args.batch_size + j``), the same
    for any number of processes and on resume.

    Under torchrun, ``args.batch_size`` is the global batch: each of the ``n`` processes takes its consecutive
    ``batch_size / n`` samples of the same global batch (so a run continues identically with another ``n``),
    logs are reduced over ranks, and rank 0 alone writes files and progress."""
    n, rank = _dist.world(), _dist.rank()
    if args.batch_size % n:
        raise CLIError(f"--batch-size {args.batch_size} (the global batch) must be divisible by the {n} processes")
    per_rank = args.batch_size // n
    main = _dist.is_main()
    if main:
        out.mkdir(parents=True, exist_ok=True)
        remove_orphans(out)
        write_json(out / "config.json", config)
        if n > 1:
            print(f"{n} processes: global batch {args.batch_size} = {per_rank} per process x {n}")
    device = device_of(args.device)
    rows = earlier_log(out, start, history) if main else []
    bar = Progress(args.iters, desc, start=start, every=every, enabled=main)
    t0 = time.perf_counter()
    for step in range(start, args.iters):
        every_index = step_indices(len(ds), step, args.batch_size, args.seed)  # the same global batch for any n
        mine = range(rank * per_rank, (rank + 1) * per_rank)
        failure = None
        try:  # a sample that cannot be read stops every rank here, before the step's collectives
            batch = batch_of(ds, [every_index[j] for j in mine], device)
            if augment is not None:
                batch = augment(batch, [step * args.batch_size + j for j in mine])
        except (ValueError, OSError, RuntimeError, CLIError) as e:
            reraise(e)
            failure = str(e) if isinstance(e, CLIError) else f"{type(e).__name__}: {e}"
        stop_together(failure, f"iteration {step + 1}", out)
        logs = _dist.reduce_logs(train_step(batch))
        rows.append({"step": step + 1, **{k: v for k, v in logs.items() if k != "step"},
                     "elapsed": time.perf_counter() - t0})
        bar.update(step + 1, **shown(logs))
        if main and ((step + 1) % args.save_every == 0 or step + 1 == args.iters):
            save_last(step + 1, rows)
            _write_log(out, rows)


def stop_together(failure: str | None, where: str, out: Path) -> None:
    """Raise one `CLIError` on every rank when ``failure`` (this rank's, or ``None``) or another rank's is set:
    rank 0 prints every rank's message with ``where`` it stopped and, where ``out/last.pt`` exists, that the same
    command resumes from it; the others exit quietly. A no-op when nothing failed."""
    said = _dist.failures(failure)
    if said:
        then = f"; the same command resumes from {out / 'last.pt'}" if (out / "last.pt").is_file() else ""
        raise CLIError(f"stopped at {where}: " + "; ".join(said) + then, quiet=not _dist.is_main())


def earlier_log(out: Path, start: int, history: list[dict] | None) -> list[dict]:
    """The log rows of the iterations before ``start``: the resumed checkpoint's, else (a checkpoint written
    before it stored them) those of ``out/log.csv``; a warning says which steps the history lacks."""
    if start == 0:
        return []
    if history is not None:
        rows = [dict(r) for r in history if int(r["step"]) <= start]
    else:
        rows = _read_log(out / "log.csv", start) if (out / "log.csv").is_file() else []
    have = {int(r["step"]) for r in rows}
    missing = [k for k in range(1, start + 1) if k not in have]
    if missing:
        warnings.warn(f"{out / 'log.csv'}: the training history lacks steps {missing[0]}..{missing[-1]} "
                      f"({len(missing)} of {start}); the rest is kept", stacklevel=3)
    return rows


def _write_log(out: Path, rows: list[dict]) -> None:
    """``out/log.csv``: every row of the run so far, written atomically."""
    fields = list(dict.fromkeys(k for r in rows for k in r)) or ["step"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out / "log.csv", buf.getvalue())


def _read_log(path: Path, upto: int) -> list[dict]:
    """The rows of ``path`` with ``step <= upto``; rows that cannot be read (a log cut short by an older
    version's non-atomic write) are dropped (`earlier_log` says which steps are missing)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    keep = []
    for r in rows:
        try:
            if int(r["step"]) <= upto and None not in r.values():
                keep.append(r)
        except (KeyError, TypeError, ValueError):
            continue
    return keep
