"""Readers and writers of the MVSNet-family file formats: PFM depth maps, cam files, pair.txt, images.

Every reader raises `MVSFormatError` (a ``ValueError``) naming the file, the line where it applies, and
what was expected.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

import numpy as np

__all__ = ["Camera", "MVSFormatError", "read_cam", "read_image", "read_pfm", "read_pfm_shape", "write_cam",
           "write_image", "write_pfm"]

PathLike = str | os.PathLike


class MVSFormatError(ValueError):
    """A file that breaks its format; the message names the file, the line and what was expected."""

    def __init__(self, path: PathLike, message: str, line: int | None = None) -> None:
        where = f"{path}" + (f", line {line}" if line is not None else "")
        super().__init__(f"{where}: {message}")
        self.path = Path(path)
        self.line = line


def write_atomic(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder (flushed to disk), renamed over it:
    ``path`` holds its old content or ``data``, never a part of it, and no temporary file stays behind an error or an
    interruption. A failure names the file (``OSError`` with its errno)."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, f"cannot write {p}: {e.strerror or e}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _require_file(path: PathLike, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"missing {what}: {p}")
    return p


# ----------------------------------------------------------------------------------------------- PFM
def _read_text(p: Path) -> str:
    """The file as text; a file that is not UTF-8 (or ASCII) text is an MVSFormatError naming the offset."""
    data = p.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise MVSFormatError(p, f"not a text file: byte {data[e.start]:#04x} at offset {e.start} is not UTF-8 "
                                "text") from None


def _pfm_header(p: Path, f: BinaryIO) -> tuple[tuple[int, ...], float, int]:
    """The shape, the scale and the body's offset of the PFM file ``p``, from its header lines read off ``f``."""
    header: list[str] = []
    line_no = pos = 0
    while len(header) < 4 and (line := f.readline()):
        line_no += 1
        pos += len(line)
        text = line.decode("ascii", errors="replace").strip()
        if text.startswith("#"):
            continue
        header.extend(text.split())
        if header and header[0] not in ("PF", "Pf"):
            raise MVSFormatError(p, f"expected 'PF' or 'Pf' as the PFM header, got {header[0]!r}", 1)
    if not line_no:
        raise MVSFormatError(p, "empty PFM file: expected the header 'Pf'/'PF', width height, and scale")
    if len(header) < 4:
        raise MVSFormatError(p, "truncated PFM header: expected 'Pf'/'PF', width height, and scale", line_no)
    try:
        width, height = int(header[1]), int(header[2])
        scale = float(header[3])
    except ValueError:
        raise MVSFormatError(p, f"expected integer width and height and a float scale, got {header[1:4]}",
                             line_no) from None
    if width <= 0 or height <= 0 or scale == 0:
        raise MVSFormatError(p, f"expected positive width/height and a nonzero scale, got {header[1:4]}", line_no)
    return ((height, width, 3) if header[0] == "PF" else (height, width)), scale, pos


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM image: ``(H, W)`` float32 for ``Pf`` (grey), ``(H, W, 3)`` for ``PF`` (colour).

    Rows are stored bottom-up; the sign of the scale gives the endianness (negative: little-endian).
    """
    p = _require_file(path, "PFM file")
    data = p.read_bytes()
    shape, scale, pos = _pfm_header(p, BytesIO(data))
    count = int(np.prod(shape))
    body = data[pos:]
    if len(body) < 4 * count:
        channels = shape[2] if len(shape) == 3 else 1
        raise MVSFormatError(p, f"truncated PFM data: {len(body)} bytes, expected {4 * count} for "
                                f"{shape[1]}x{shape[0]}x{channels} float32")
    extra = body[4 * count:]
    if extra.strip(b" \t\r\n\0"):
        raise MVSFormatError(p, f"{len(extra)} bytes after the {shape[1]}x{shape[0]} float32 data: not one PFM image")
    dtype = "<f4" if scale < 0 else ">f4"
    arr = np.frombuffer(body, dtype=dtype, count=count).astype(np.float32)
    return np.ascontiguousarray(np.flipud(arr.reshape(shape)))


def read_pfm_shape(path: PathLike) -> tuple[int, ...]:
    """The shape `read_pfm` would return for ``path`` (``(H, W)`` or ``(H, W, 3)``), from its header lines alone,
    with the same errors for a bad header; the body is neither read nor checked."""
    p = _require_file(path, "PFM file")
    with p.open("rb") as f:
        return _pfm_header(p, f)[0]


def write_pfm(path: PathLike, image: np.ndarray) -> None:
    """Write ``(H, W)`` or ``(H, W, 3)`` float data as little-endian PFM (rows bottom-up)."""
    arr = np.asarray(image, dtype=np.float32)
    if arr.ndim == 3 and arr.shape[2] == 3:
        kind = "PF"
    elif arr.ndim == 2:
        kind = "Pf"
    else:
        raise ValueError(f"write_pfm: image must be (H, W) or (H, W, 3), got {arr.shape} for {path}")
    h, w = arr.shape[:2]
    write_atomic(path, f"{kind}\n{w} {h}\n-1\n".encode("ascii") + np.flipud(arr).astype("<f4").tobytes())


# ----------------------------------------------------------------------------------------------- cams
@dataclass
class Camera:
    """One MVSNet cam file.

    Attributes:
        extrinsic: ``(4, 4)`` world-to-camera.
        intrinsic: ``(3, 3)`` K.
        depth_min: smallest depth hypothesis (> 0).
        depth_interval: spacing of hypotheses.
        num_depth: number of hypotheses, when the file gives it.
        depth_max: largest depth, when the file gives it.
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float
    depth_interval: float
    num_depth: int | None = None
    depth_max: float | None = None
    extra: dict = field(default_factory=dict)


def _numbers(p: Path, line_no: int, text: str, n: int, what: str) -> list[float]:
    parts = text.split()
    if len(parts) != n:
        raise MVSFormatError(p, f"expected {n} numbers ({what}), got {len(parts)}: {text.strip()!r}", line_no)
    try:
        return [float(x) for x in parts]
    except ValueError:
        raise MVSFormatError(p, f"expected numbers ({what}), got {text.strip()!r}", line_no) from None


#: how far a cam file's rotation may be from orthonormal (largest entry of ``R R^T - I``): files printed with 4
#: decimals are within 1e-3; a skew or a scale in the extrinsic is far beyond
ORTHONORMAL_TOLERANCE = 0.01


def read_cam(path: PathLike) -> Camera:
    """Read a cam file: ``extrinsic`` + 4 rows of 4, ``intrinsic`` + 3 rows of 3, then
    ``depth_min depth_interval [num_depth [depth_max]]`` (blank lines between blocks are optional)."""
    p = _require_file(path, "cam file")
    lines = [(i + 1, ln) for i, ln in enumerate(_read_text(p).splitlines()) if ln.strip()]

    def expect_word(k: int, word: str) -> None:
        if k >= len(lines) or lines[k][1].strip().lower() != word:
            got = lines[k][1].strip() if k < len(lines) else "end of file"
            raise MVSFormatError(p, f"expected the word {word!r}, got {got!r}", lines[k][0] if k < len(lines) else None)

    def matrix(name: str, start: int, n: int, stop_word: str | None = None) -> list[list[float]]:
        rows = []
        for r in range(n):
            k = start + r
            if k >= len(lines):
                raise MVSFormatError(p, f"{name} has {r} rows, expected {n} rows of {n} numbers")
            if stop_word is not None and lines[k][1].strip().lower() == stop_word:
                raise MVSFormatError(p, f"{name} has {r} rows, expected a {n}x{n} matrix ({n} rows of {n} numbers)",
                                     lines[k][0])
            rows.append(_numbers(p, lines[k][0], lines[k][1], n, f"{name} row {r + 1} of {n}"))
        return rows

    expect_word(0, "extrinsic")
    ext = matrix("extrinsic", 1, 4, stop_word="intrinsic")
    expect_word(5, "intrinsic")
    K = matrix("intrinsic", 6, 3)
    if len(lines) < 10:
        raise MVSFormatError(p, "missing the depth line 'depth_min depth_interval [num_depth [depth_max]]'")
    line_no, text = lines[9]
    parts = text.split()
    if not 2 <= len(parts) <= 4:
        raise MVSFormatError(p, f"expected 'depth_min depth_interval [num_depth [depth_max]]', got {text.strip()!r}",
                             line_no)
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        raise MVSFormatError(p, f"expected numbers on the depth line, got {text.strip()!r}", line_no) from None
    E = np.array(ext, dtype=np.float64)
    for name, M, first in (("extrinsic", E, 1), ("intrinsic", np.array(K, dtype=np.float64), 6)):
        bad = np.argwhere(~np.isfinite(M))
        if len(bad):
            r = int(bad[0][0])
            raise MVSFormatError(p, f"{name} row {r + 1} holds a non-finite number: {M[r].tolist()}",
                                 lines[first + r][0])
    if not np.isfinite(vals).all():
        raise MVSFormatError(p, f"the depth line holds a non-finite number: {text.strip()!r}", line_no)
    if not np.allclose(E[3], [0, 0, 0, 1]):
        raise MVSFormatError(p, f"extrinsic's last row must be 0 0 0 1, got {E[3].tolist()}", lines[4][0])
    det_r = float(np.linalg.det(E[:3, :3]))
    if abs(det_r - 1.0) > 0.05:
        raise MVSFormatError(p, f"extrinsic's rotation has determinant {det_r:.6g}, expected 1 (a rotation)",
                             lines[1][0])
    orthogonality = float(np.abs(E[:3, :3] @ E[:3, :3].T - np.eye(3)).max())
    if orthogonality > ORTHONORMAL_TOLERANCE:
        raise MVSFormatError(p, f"extrinsic's rotation is not orthonormal: R R^T differs from the identity by "
                                f"{orthogonality:.3g} (a skew or scale in it?)", lines[1][0])
    Km = np.array(K, dtype=np.float64)
    if not np.allclose(Km[2], [0, 0, 1], atol=1e-9):
        raise MVSFormatError(p, f"intrinsic's last row must be 0 0 1, got {Km[2].tolist()}", lines[8][0])
    if not (Km[0, 0] > 0 and Km[1, 1] > 0):
        raise MVSFormatError(p, f"intrinsic's focal lengths must be > 0, got fx {Km[0, 0]:g} and fy {Km[1, 1]:g}",
                             lines[6][0])
    if abs(np.linalg.det(Km)) < 1e-12:
        raise MVSFormatError(p, f"intrinsic is singular: {Km.tolist()}", lines[6][0])
    if not vals[0] > 0:
        raise MVSFormatError(p, f"depth_min must be > 0, got {vals[0]}", line_no)
    if not vals[1] > 0:
        raise MVSFormatError(p, f"depth_interval must be > 0, got {vals[1]}", line_no)
    if len(vals) > 2 and not (vals[2] >= 2 and float(vals[2]).is_integer()):
        raise MVSFormatError(p, f"num_depth must be an integer >= 2, got {parts[2]!r}", line_no)
    if len(lines) > 10:
        raise MVSFormatError(p, f"unexpected text after the depth line: {lines[10][1].strip()[:60]!r}", lines[10][0])
    num_depth = int(vals[2]) if len(vals) > 2 else None
    depth_max = vals[3] if len(vals) > 3 else None
    if depth_max is not None and depth_max <= vals[0]:
        raise MVSFormatError(p, f"depth_max {depth_max} must exceed depth_min {vals[0]}", line_no)
    return Camera(E, Km, vals[0], vals[1], num_depth, depth_max)


def write_cam(path: PathLike, cam: Camera) -> None:
    """Write a cam file in the MVSNet layout (the inverse of `read_cam`)."""
    rows = ["extrinsic"]
    rows += [" ".join(f"{v:.10g}" for v in r) for r in np.asarray(cam.extrinsic, dtype=np.float64)]
    rows += ["", "intrinsic"]
    rows += [" ".join(f"{v:.10g}" for v in r) for r in np.asarray(cam.intrinsic, dtype=np.float64)]
    depth = [f"{cam.depth_min:.10g}", f"{cam.depth_interval:.10g}"]
    if cam.num_depth is not None:
        depth.append(str(int(cam.num_depth)))
        if cam.depth_max is not None:
            depth.append(f"{cam.depth_max:.10g}")
    rows += ["", " ".join(depth), ""]
    write_atomic(path, "\n".join(rows).encode())


# ----------------------------------------------------------------------------------------------- images
def read_image(path: PathLike) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` float32 in [0, 1].

    8- and 16-bit grey, RGB and RGBA (grey repeated, alpha dropped); palette, 1-bit, grey+alpha, CMYK and
    YCbCr images converted to RGB; float images whose values lie in [0, 1]. Anything else (32-bit integer
    images, float images outside [0, 1]) is refused by name rather than read with a wrong scale.
    """
    import imageio.v3 as iio

    p = _require_file(path, "image")
    if p.stat().st_size == 0:
        raise MVSFormatError(p, "empty image file (0 bytes)")
    mode = _pil_mode(p)
    try:
        if mode in ("1", "P", "PA", "LA", "La", "CMYK", "YCbCr", "LAB", "HSV"):
            from PIL import Image

            with Image.open(p) as im:
                arr = np.asarray(im.convert("RGB"))
        else:
            arr = np.asarray(iio.imread(p))
    except Exception as e:  # imageio and PIL raise many types; their advice on plugins is not ours: one line
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise MVSFormatError(p, f"cannot decode image: {first}") from None
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise MVSFormatError(p, f"expected an RGB image, got an array of shape {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535.0
    if arr.dtype.kind == "f":
        lo, hi = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
        if not (np.isfinite(arr).all() and lo >= 0.0 and hi <= 1.0):
            raise MVSFormatError(p, f"a float image must hold values in [0, 1], got [{lo:g}, {hi:g}]; convert it "
                                    "to 8 or 16 bits")
        return arr.astype(np.float32)
    raise MVSFormatError(p, f"{arr.dtype} images (mode {mode or 'unknown'}) have no known scale; convert it to 8 "
                            "or 16 bits per channel")


def _pil_mode(p: Path) -> str | None:
    """The PIL mode of an image file (``None`` where PIL cannot open it)."""
    try:
        from PIL import Image

        with Image.open(p) as im:
            return im.mode
    except Exception:
        return None


def write_image(path: PathLike, image: np.ndarray, **options) -> None:
    """Write ``(H, W, 3)`` floats in [0, 1] as an 8-bit image (format from the suffix; PNG is lossless), atomically
    (`write_atomic`); ``options`` go to the encoder (e.g. ``quality=95`` for JPEG)."""
    import imageio.v3 as iio

    arr = np.clip(np.asarray(image, dtype=np.float64), 0.0, 1.0)
    data = iio.imwrite("<bytes>", np.round(arr * 255.0).astype(np.uint8), extension=Path(path).suffix, **options)
    write_atomic(path, data)


def _natural_key(s: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


