"""The one checkpoint file format (private): written atomically, read with ``weights_only=True``.

A checkpoint is a dict ``{"format": FORMAT, "model": state_dict, ...}``; what else it holds depends on who
wrote it, always under the same keys:

* ``"backbone"``, ``"config"``: the named backbone and the command-line configuration that made it
  (``mvstta train`` / ``meta-train``, `mvstta.models.save_checkpoint`);
* ``"tta"``: a `TTAConfig` as a dict: the adaptation the weights were made for;
* ``"training_size"``: ``[H, W]``, the image size the weights were trained at (``mvstta train`` / ``meta-train``);
* ``"optimizer"``, ``"scheduler"``, ``"step"``, ``"rng"``, ``"first_order"``: training state to resume from
  (`mvstta.MetaAuxTrainer.save`, the CLI's ``last.pt``).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

FORMAT = "mvstta-checkpoint-1"


class ForeignCheckpoint(ValueError):
    """A readable torch file that is not in the mvstta format (e.g. a public codebase's checkpoint)."""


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


def weights_hash(state_dict: Mapping[str, Any]) -> str:
    """SHA-256 of a state dict's names, dtypes, shapes and bytes (what ``"model_sha256"`` stores)."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name]
        if not isinstance(t, torch.Tensor):
            h.update(f"{name}={t!r};".encode())
            continue
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def write_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Write ``state`` (which must hold ``"model"``) in the checkpoint format, atomically, with the hash of the
    weights (``"model_sha256"``) that `read_checkpoint` verifies."""
    if "model" not in state:
        raise ValueError(f"a checkpoint needs 'model'; got {sorted(state)}")
    return atomic_torch_save({"format": FORMAT, **state, "model_sha256": weights_hash(state["model"])}, path)


def load_weights_only(path: str | os.PathLike) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU (nothing is unpickled), with errors that name the file
    and say what is wrong (never the advice to load with ``weights_only=False``).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: an empty or unreadable file, or one holding Python objects besides tensors and containers.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    if p.stat().st_size == 0:
        raise ValueError(f"{p} is not a readable checkpoint: the file is empty")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        text = str(e)
        with open(p, "rb") as f:
            head = f.read(4)
        if head[:2] == b"PK" and not _complete_zip(p):
            why = "the file is cut short: its archive has no end (copy or download it again)"
        elif head[:2] != b"PK" and head[:1] != b"\x80":
            why = f"it is not a torch file: it begins with {head!r}, where a torch file begins with b'PK'"
        elif "weights_only" in text or "Weights only load failed" in text:
            why = "it holds Python objects besides tensors and plain containers, which are never unpickled"
        else:
            why = (text.strip().splitlines() or [type(e).__name__])[0]
        raise ValueError(f"{p} is not a readable checkpoint ({why})") from None


def _complete_zip(p: Path) -> bool:
    """Whether ``p`` ends with a zip archive's end-of-central-directory record (a torch file cut short has none)."""
    import zipfile

    return zipfile.is_zipfile(p)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint dict, loaded on the CPU with ``weights_only=True``; errors name the file.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: not a readable torch file, or not in the mvstta format.
    """
    p = Path(path)
    ckpt = load_weights_only(p)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ForeignCheckpoint(f"{p} is not an mvstta checkpoint (expected a dict with format={FORMAT!r}); "
                         "to load a bare state dict, build the model and call load_state_dict")
    if not isinstance(ckpt.get("model"), Mapping):
        raise ValueError(f"{p} is an mvstta checkpoint without its weights (no 'model' entry; it has "
                         f"{sorted(k for k in ckpt if k != 'format')})")
    stored = ckpt.get("model_sha256")
    if stored is not None and stored != weights_hash(ckpt["model"]):
        raise ValueError(f"{p} is corrupted: its weights do not match the hash stored with them (model_sha256); "
                         "copy or download the file again")
    return ckpt
