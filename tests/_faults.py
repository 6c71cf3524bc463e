"""Fault injection for the command line (tests only): run ``mvstta`` in a child process that is killed with SIGKILL
at the moment it is about to rename a file onto a given name for the n-th time (every atomic write of the library
ends in such a rename), or whose writes of a given file fail as a full disk does."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = Path(__file__).with_name("_fault_child.py")


def run_faulty(mode: str, name: str, n: int, *argv, processes: int = 1,
               timeout: float = 600) -> subprocess.CompletedProcess:
    """``mvstta *argv`` in a child process; ``mode="kill"``: killed (SIGKILL) as it is about to rename a file onto
    ``name`` for the ``n``-th time; ``mode="full"``: writes to files named ``name...`` fail with ENOSPC once ``n``
    bytes are written. ``processes`` > 1: under torchrun (gloo, one thread each), every rank with the fault."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    launch = [sys.executable]
    if processes > 1:
        launch += ["-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes)]
        env["OMP_NUM_THREADS"] = "1"
    return subprocess.run([*launch, str(CHILD), mode, name, str(n), *map(str, argv)], capture_output=True,
                          text=True, timeout=timeout, env=env)
