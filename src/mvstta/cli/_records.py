"""Results that survive an interruption (private): an output folder checked before the work, an append-only
per-sample record that a restarted command continues from, and summaries written atomically at the end."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

from . import _dist
from ._errors import CLIError
from ._files import remove_orphans

T = TypeVar("T")

RECORD = "samples.jsonl"


def check_apart(given: Path, out: Path, given_option: str = "--data", out_option: str = "--out") -> None:
    """Before any work: refuse an output folder that is the input folder, lies inside it or holds it (a command
    would write over its input, or read its own output as input), naming both options."""
    a, b = given.resolve(), out.resolve()
    how = ("is" if a == b else "lies inside" if a in b.parents else "holds" if b in a.parents else None)
    if how is not None:
        raise CLIError(f"{out_option} {out} {how} {given_option} {given}: the command would write over its input "
                       f"or read its own output; give an {out_option} outside {given}")


def check_writable(out: Path, option: str = "--out") -> None:
    """Create ``out`` and write a probe file into it, before any work; a clear error when it cannot."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"{option} {out} is a file, not a folder")
    probe = out / ".mvstta-write-check"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise CLIError(f"{option} {out} is not writable: {e.strerror or e}") from None


def input_fingerprint(paths: Iterable[Path], root: Path) -> dict[str, str]:
    """Each input file's signature by its path under ``root``: text files (cams, pair files) by a hash of their
    bytes, the others (images, depth maps) by size and modification time; a missing one as ``"missing"``."""
    out = {}
    for p in paths:
        try:
            if p.suffix == ".txt":
                out[os.path.relpath(p, root)] = hashlib.sha1(p.read_bytes()).hexdigest()[:16]
            else:
                st = p.stat()
                out[os.path.relpath(p, root)] = f"{st.st_size}:{st.st_mtime_ns}"
        except OSError:
            out[os.path.relpath(p, root)] = "missing"
    return out


def changed_input(recorded: dict[str, str] | None, now: dict[str, str]) -> str | None:
    """The first input file (by path under the data folder) whose signature differs from the record's, or
    ``None`` (also for a record written before inputs were recorded)."""
    if recorded is None:
        return None
    return next((k for k in sorted(set(recorded) | set(now)) if recorded.get(k) != now.get(k)), None)


class SampleRecord:
    """``OUT/samples.jsonl``: a header line (the settings), then one JSON line per finished sample, each flushed
    to disk as it is written, so that a killed run loses at most the sample in progress.

    Args:
        out: the output folder (checked writable).
        header: the settings that must match for a run to continue this record.
        resume: continue the record in ``out`` (its settings must equal ``header``).
        overwrite: start anew, removing the record, the summaries and the per-sample files of an earlier run.
        summaries: the files written at the end (removed at the start, so that a folder holding them is always
            a finished run).
        per_sample: globs of per-sample files under ``out`` that ``overwrite`` removes.
    """

    def __init__(self, out: Path, header: dict[str, Any], *, resume: bool, overwrite: bool,
                 summaries: Iterable[str], per_sample: Iterable[str] = ()) -> None:
        self.out, self.path = out, out / RECORD
        self.summaries = [out / s for s in summaries]
        self.done: dict[tuple[str, int], dict] = {}
        remove_orphans(out)
        started = self.path.exists() and self.path.stat().st_size > 0  # an empty record holds nothing (a full disk)
        earlier = started or any(p.exists() for p in self.summaries)
        if earlier and not (resume or overwrite):
            raise CLIError(f"{out} holds the results of an earlier run; use --resume to continue it, --overwrite "
                           "to start anew, or another --out")
        if resume and started:
            self._read(header)
        else:
            self.path.unlink(missing_ok=True)
            for pattern in per_sample if overwrite else ():
                for p in out.glob(pattern):
                    p.unlink()
            self._append({"header": header})
        for p in self.summaries:  # only a finished run has them
            p.unlink(missing_ok=True)

    def _read(self, header: dict[str, Any]) -> None:
        text = self.path.read_text()
        lines = text.split("\n")
        complete = lines[:-1]  # the part after the last newline is a line the kill cut short
        good = 0
        for k, line in enumerate(complete):
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                raise CLIError(f"{self.path}, line {k + 1}: not a JSON record; use --overwrite to start anew") from None
            if k == 0:
                if not isinstance(entry, dict) or "header" not in entry:
                    raise CLIError(f"{self.path}, line 1: not the record's header; use --overwrite to start anew")
                given = json.loads(json.dumps(header))
                if entry["header"] != given:
                    raise CLIError(f"{self.path} was made with other settings: {differences(entry['header'], given)} "
                                   "(recorded -> given); use --overwrite to start anew or another --out")
            else:
                if not (isinstance(entry, dict) and "header" not in entry and isinstance(entry.get("scene"), str)
                        and isinstance(entry.get("ref_view"), int)):
                    raise CLIError(f"{self.path}, line {k + 1}: not a sample's record (a JSON object with 'scene' "
                                   "and 'ref_view'); use --overwrite to start anew")
                self.done[(entry["scene"], int(entry["ref_view"]))] = entry
            good += len(line.encode()) + 1
        if not complete:
            raise CLIError(f"{self.path} has no header line; use --overwrite to start anew")
        if good < len(text.encode()):
            with open(self.path, "r+b") as f:  # drop the cut-short line before appending
                f.truncate(good)

    def _append(self, entry: dict[str, Any]) -> None:
        try:
            with open(self.path, "a") as f:
                f.write(json.dumps(entry) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:  # a full disk: the file named (the finished samples before it stay recorded)
            raise OSError(e.errno, f"cannot write {self.path}: {e.strerror or e}") from None

    def add(self, row: dict[str, Any]) -> None:
        """Record one finished (or failed) sample; a later row of the same sample replaces an earlier one."""
        self._append(row)
        self.done[(row["scene"], int(row["ref_view"]))] = row

    def intact(self) -> bool:
        """Whether the record on disk still starts with its header (a folder removed during the run loses it)."""
        try:
            with open(self.path) as f:
                return "header" in json.loads(f.readline() or "{}")
        except (OSError, json.JSONDecodeError):
            return False

    @property
    def finished(self) -> set[tuple[str, int]]:
        """The samples with a result; a failed sample is not one (a resumed run tries it again)."""
        return {k for k, row in self.done.items() if "error" not in row}


def differences(recorded: Any, given: Any, where: str = "") -> str:
    """The entries in which two nested settings dicts differ, as ``name: recorded -> given``."""
    if isinstance(recorded, dict) and isinstance(given, dict):
        parts = [differences(recorded.get(k), given.get(k), f"{where}{k}" if not where else f"{where}.{k}")
                 for k in sorted(set(recorded) | set(given), key=str) if recorded.get(k) != given.get(k)]
        return "; ".join(p for p in parts if p)
    return f"{where.removeprefix('settings.')}: {recorded!r} -> {given!r}"


def run_locked(out: Path, run: Callable[[], T]) -> T:
    """``run()`` with ``out`` checked writable and locked (`OutputLock`) for it by the process that writes (rank 0
    under torchrun). When rank 0 cannot take it, every rank stops with its message before any work."""
    with contextlib.ExitStack() as held:
        failure = None
        if _dist.is_main():
            try:
                check_writable(out)
                held.enter_context(OutputLock(out))
            except CLIError as e:
                failure = str(e)
        said = _dist.failures(failure)
        if said:
            raise CLIError("; ".join(said), quiet=not _dist.is_main())
        return run()


class OutputLock:
    """``OUT/.mvstta.lock`` for the duration of a run, so that two runs never write one folder: it holds the
    process id and host of its owner. Where the system has ``flock`` the file is also locked by the kernel while
    held, so two processes taking over one stale lock at once cannot both hold it, and a killed owner's lock is
    released with it; a lock file whose named owner on this host is no longer running is stale and taken over.
    Released on any exit of the ``with`` block (a killed run leaves a stale file, which the next run takes).
    """

    NAME = ".mvstta.lock"

    def __init__(self, out: Path) -> None:
        self.path = out / self.NAME
        self.held = False
        self._fd: int | None = None

    def __enter__(self) -> OutputLock:
        import socket

        mine = f"{os.getpid()} {socket.gethostname()}"
        try:
            import fcntl
        except ImportError:  # not on this system (Windows): the owner's process id alone decides
            fcntl = None
        for _ in range(3):
            if fcntl is None:
                fd = self._create_exclusive()
                if fd is None:
                    continue
            else:
                fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:  # a live run holds it
                    os.close(fd)
                    self._refuse(self._owner() or "a process that holds it")
                if not self._still_the_file(fd):  # its owner removed it as it ended: take the new one
                    os.close(fd)
                    continue
                owner = self._owner()
                if owner is not None:  # named by a live run that does not hold the kernel's lock (an older version)
                    os.close(fd)
                    self._refuse(owner)
                os.ftruncate(fd, 0)
            try:
                os.write(fd, mine.encode())
            except OSError as e:  # a full disk: no empty lock file left behind
                os.close(fd)
                self.path.unlink(missing_ok=True)
                raise OSError(e.errno, f"cannot write {self.path}: {e.strerror or e}") from None
            self._fd, self.held = fd, True
            return self
        raise CLIError(f"cannot take {self.path}")

    def _create_exclusive(self) -> int | None:
        """The lock file created anew (``None`` where a stale one was removed, to try again)."""
        try:
            return os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = self._owner()
            if owner is not None:
                self._refuse(owner)
            self.path.unlink(missing_ok=True)  # stale: its owner is not running
            return None

    def _still_the_file(self, fd: int) -> bool:
        try:
            return os.fstat(fd).st_ino == os.stat(self.path).st_ino
        except FileNotFoundError:
            return False

    def _refuse(self, owner: str) -> None:
        raise CLIError(f"{self.path.parent} is being written by another mvstta run ({owner}); wait for it, or remove "
                       f"{self.path} if that run is gone")

    def _owner(self) -> str | None:
        """The live owner of the lock (``"pid P on host H"``), or ``None`` when it is stale."""
        import socket

        try:
            pid_text, _, host = self.path.read_text().partition(" ")
            pid = int(pid_text)
        except (OSError, ValueError):
            return None
        if host.strip() != socket.gethostname():
            return f"pid {pid} on host {host.strip()}"  # another host: cannot tell, so it counts as live
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
        return f"pid {pid}"

    def __exit__(self, *exc: object) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            os.close(self._fd)
            self._fd, self.held = None, False
