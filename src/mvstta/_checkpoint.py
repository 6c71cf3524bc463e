"""The one checkpoint file format (private): written atomically, read with ``weights_only=True``.

A checkpoint is a dict ``{"format": FORMAT, "model": state_dict, ...}``; what else it holds depends on who
wrote it, always under the same keys:

* ``"backbone"``, ``"config"``: the named backbone and the command-line configuration that made it
  (``mvstta train`` / ``meta-train``, :func:`mvstta.models.save_checkpoint`);
* ``"tta"``: a :class:`~mvstta.TTAConfig` as a dict: the adaptation the weights were made for;
* ``"optimizer"``, ``"scheduler"``, ``"step"``, ``"rng"``, ``"first_order"``: training state to resume from
  (:meth:`mvstta.MetaAuxTrainer.save`, the CLI's ``last.pt``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

FORMAT = "mvstta-checkpoint-1"


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` that never leaves a half-written file at ``path`` (an interrupted run keeps the old one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a checkpoint is an ordinary file
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Write ``state`` (which must hold ``"model"``) in the checkpoint format, atomically."""
    if "model" not in state:
        raise ValueError(f"a checkpoint needs 'model'; got {sorted(state)}")
    return atomic_torch_save({"format": FORMAT, **state}, path)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint dict, loaded on the CPU with ``weights_only=True``; errors name the file.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: not a readable torch file, or not in the mvstta format.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"{p} is not a readable checkpoint: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{p} is not an mvstta checkpoint (expected a dict with format={FORMAT!r}); "
                         "to load a bare state dict, build the model and call load_state_dict")
    return ckpt
