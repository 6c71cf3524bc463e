"""The commands under ``torchrun`` (private): the process group, this rank's device and share of the work.

``torchrun`` sets ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK``; with more than one process the group is
initialised (``nccl`` on CUDA, ``gloo`` on the CPU) for the duration of a command. Everything here is a no-op
for a single process.
"""

from __future__ import annotations

import gc
import os
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist

#: seconds a collective waits for the other ranks before the command fails (a dead rank must not hang the rest)
TIMEOUT_ENV = "MVSTTA_DIST_TIMEOUT"


def world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def is_main() -> bool:
    """Whether this process writes files, logs and progress (rank 0, or the only process)."""
    return rank() == 0


def local_device(name: str) -> str:
    """``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun (one device per process)."""
    if world() > 1 and name == "cuda":
        return f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    return name


@contextmanager
def process_group(device: str) -> Iterator[None]:
    """Initialise the process group when started by torchrun with more than one process."""
    n = int(os.environ.get("WORLD_SIZE", "1"))
    if n <= 1 or not dist.is_available() or dist.is_initialized():
        yield
        return
    backend = "nccl" if device.startswith("cuda") and torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group(backend, timeout=timedelta(seconds=float(os.environ.get(TIMEOUT_ENV, 300))))
    try:
        yield
        dist.barrier()  # nobody tears the connections down while another rank still uses them
    finally:
        # what still holds the group (a DistributedDataParallel in a reference cycle) is freed while the group is,
        # not at interpreter exit, where freeing a gloo group's threads aborts the process ("terminate called
        # without an active exception", seen once in CI after a finished run)
        gc.collect()
        dist.destroy_process_group()
        gc.collect()


def gather(obj: Any) -> list[Any]:
    """``obj`` of every rank, in rank order (``[obj]`` for one process)."""
    if world() == 1:
        return [obj]
    out: list[Any] = [None] * world()
    dist.all_gather_object(out, obj)
    return out


def failures(failure: str | None) -> list[str]:
    """What went wrong on any rank this round, in rank order, each named by its ranks under torchrun (``[]``:
    nothing). Every rank calls it at the same point, so all of them stop together, before a collective that a
    stopped rank would leave the others waiting in (one ``all_reduce`` of a flag when nothing failed)."""
    if world() == 1:
        return [failure] if failure is not None else []
    flag = torch.tensor([float(failure is not None)])
    dist.all_reduce(flag)
    if not flag.item():
        return []
    ranks: dict[str, list[str]] = {}  # the same message from several ranks is said once, naming them all
    for k, f in enumerate(gather(failure)):
        if f is not None:
            ranks.setdefault(f, []).append(str(k))
    return [f"rank{'s' * (len(r) > 1)} {', '.join(r)}: {f}" for f, r in ranks.items()]


def barrier() -> None:
    """Wait until every rank gets here (nothing for one process)."""
    if world() > 1:
        dist.barrier()


def broadcast(obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank."""
    if world() == 1:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


#: step logs that are sums over the batch (summed over ranks); the others are averaged
SUMMED_LOGS = ("primary_loss", "skipped_inner", "skipped_outer")


def reduce_logs(logs: dict[str, float]) -> dict[str, float]:
    """The step's logs over the global batch: sums summed, means averaged over ranks."""
    if world() == 1:
        return logs
    keys = sorted(k for k, v in logs.items() if isinstance(v, (int, float)))
    t = torch.tensor([float(logs[k]) for k in keys], dtype=torch.float64)
    dist.all_reduce(t)
    return {**logs, **{k: float(v) / (1 if k in SUMMED_LOGS else world()) for k, v in zip(keys, t.tolist())}}
