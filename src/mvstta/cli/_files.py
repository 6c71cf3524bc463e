"""The commands' files: written atomically, and what an interrupted run left behind removed."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from ..data.io import write_atomic


def write_text_atomic(path: Path, text: str) -> None:
    """``path`` holds either its old content or ``text``, never a part of it (`write_atomic`)."""
    write_atomic(path, text.encode())


def write_json(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


#: temporary files of the atomic writes (`write_atomic`: ``.NAME.PID.tmp``; checkpoints: ``NAME.pt.XXXXXX.tmp``,
#: mkstemp's) that a killed run can leave behind, in ``out`` and its scene folders and their sub-folders (the last
#: two: those of older versions, in ``out`` only)
_ORPHAN = re.compile(r"^(\..+\.\d+|.+\.pt\.[^.]+)\.tmp$")


_OLD_ORPHANS = ("*.json.tmp", "*.csv.tmp")


def remove_orphans(out: Path) -> list[Path]:
    """Delete the temporary files an interrupted run left in ``out``, its scene folders and their sub-folders
    (never a finished file)."""
    folders = [out, *(d for d in out.iterdir() if d.is_dir())] if out.is_dir() else []
    folders += [d for f in folders[1:] for d in f.iterdir() if d.is_dir()]
    gone = [p for f in folders for p in f.iterdir() if p.is_file() and _ORPHAN.match(p.name)]
    gone += [p for pattern in _OLD_ORPHANS for p in out.glob(pattern) if p.is_file()]
    for p in gone:
        p.unlink()
    return gone
