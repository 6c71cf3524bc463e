"""Fault injection for the command line (tests only): run ``mvstta`` in a child process that is killed with SIGKILL
at the moment it is about to rename a file onto a given name for the n-th time (every atomic write of the library
ends in such a rename), or whose writes of a given file fail as a full disk does."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import errno, os, signal, sys
from pathlib import Path

mode, name, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
seen = [0]
real_replace, real_rename, real_open = os.replace, os.rename, open

def renaming(fn):
    def rename(src, dst, *a, **k):
        if Path(dst).name == name:
            seen[0] += 1
            if mode == "kill" and seen[0] == n:
                os.kill(os.getpid(), signal.SIGKILL)
        return fn(src, dst, *a, **k)
    return rename

os.replace, os.rename = renaming(real_replace), renaming(real_rename)

if mode == "full":  # writes to files whose name starts with `name` fail with ENOSPC after n bytes
    import builtins, io

    class Full(io.FileIO):
        written = 0

        def write(self, b):
            if Full.written + len(b) > n:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            Full.written += len(b)
            return super().write(b)

    def opening(file, mode_="r", *a, **k):
        if any(c in mode_ for c in "wax") and Path(str(file)).name.startswith(name):
            raw = Full(file, mode_.replace("b", "").replace("t", "") or "w")
            return raw if "b" in mode_ else io.TextIOWrapper(io.BufferedWriter(raw), encoding=k.get("encoding"))
        return real_open(file, mode_, *a, **k)

    builtins.open = opening

from mvstta.cli import main
sys.exit(main(sys.argv[4:]))
"""


def run_faulty(mode: str, name: str, n: int, *argv, timeout: float = 600) -> subprocess.CompletedProcess:
    """``mvstta *argv`` in a child process; ``mode="kill"``: killed (SIGKILL) as it is about to rename a file onto
    ``name`` for the ``n``-th time; ``mode="full"``: writes to files named ``name...`` fail with ENOSPC once ``n``
    bytes are written."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-c", _CHILD, mode, name, str(n), *map(str, argv)], capture_output=True,
                          text=True, timeout=timeout, env=env)
