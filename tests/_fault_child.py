"""The child process of tests/_faults.py: ``python _fault_child.py MODE NAME N mvstta-args...`` (also as a
torchrun script, one per rank): ``mvstta`` with the fault patched in."""

import builtins
import errno
import io
import os
import signal
import sys
from pathlib import Path


def kill_at_rename(name: str, n: int) -> None:
    """SIGKILL as a file is about to be renamed onto ``name`` for the ``n``-th time."""
    seen = [0]

    def renaming(fn):
        def rename(src, dst, *a, **k):
            if Path(dst).name == name:
                seen[0] += 1
                if seen[0] == n:
                    os.kill(os.getpid(), signal.SIGKILL)
            return fn(src, dst, *a, **k)

        return rename

    os.replace, os.rename = renaming(os.replace), renaming(os.rename)


def full_disk(name: str, n: int) -> None:
    """Writes to files whose name starts with ``name`` fail with ENOSPC once ``n`` bytes are written."""
    real_open = builtins.open

    class Full(io.FileIO):
        written = 0

        def write(self, b):
            if Full.written + len(b) > n:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            Full.written += len(b)
            return super().write(b)

    def opening(file, mode="r", *a, **k):
        if any(c in mode for c in "wax") and Path(str(file)).name.startswith(name):
            raw = Full(file, mode.replace("b", "").replace("t", "") or "w")
            return raw if "b" in mode else io.TextIOWrapper(io.BufferedWriter(raw), encoding=k.get("encoding"))
        return real_open(file, mode, *a, **k)

    builtins.open = opening


if __name__ == "__main__":
    mode, name, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    {"kill": kill_at_rename, "full": full_disk}[mode](name, n)
    from mvstta.cli import main  # after the patches

    sys.exit(main(sys.argv[4:]))
