"""``pair.txt``: each reference view's source views, best first (the MVSNet-family format)::

    N                                   the number of entries (reference views listed)
    REF                                 an entry: the reference view's id,
    COUNT SRC SCORE SRC SCORE ...       then its source views with their scores
"""

from __future__ import annotations

import warnings
from pathlib import Path

from .io import MVSFormatError, PathLike, _read_text, _require_file, write_atomic

__all__ = ["read_pair", "write_pair"]


def read_pair(path: PathLike, num_views: int | None = None) -> dict[int, list[tuple[int, float]]]:
    """Read ``pair.txt``: ``{ref_view: [(src_view, score), ...]}`` in file order.

    Args:
        path: the file.
        num_views: when given, every view id must be in ``[0, num_views)`` (e.g. the number of images).

    The first line is the number of *entries* (reference views listed), which may be fewer than the images: a
    pair file listing only some reference views is valid. A count that disagrees with the entries that
    follow, either way, is an error.
    """
    p = _require_file(path, "pair file")
    lines = [(i + 1, ln) for i, ln in enumerate(_read_text(p).splitlines()) if ln.strip()]
    if not lines:
        raise MVSFormatError(p, "empty pair file; expected the number of entries on the first line")
    try:
        n = int(lines[0][1].strip())
    except ValueError:
        raise MVSFormatError(p, f"expected the number of entries, got {lines[0][1].strip()!r}", lines[0][0]) from None
    if n < 0 or len(lines) != 1 + 2 * n:
        raise MVSFormatError(p, f"declares {n} entries but holds {(len(lines) - 1) / 2:g} "
                                "(each: a reference view id line, then 'count id score id score ...')", lines[0][0])
    bound = num_views
    out: dict[int, list[tuple[int, float]]] = {}
    for i in range(n):
        ln_ref, ref_text = lines[1 + 2 * i]
        ln_src, src_text = lines[2 + 2 * i]
        try:
            ref = int(ref_text.strip())
        except ValueError:
            raise MVSFormatError(p, f"expected a reference view id, got {ref_text.strip()!r}", ln_ref) from None
        if ref < 0 or (bound is not None and ref >= bound):
            raise MVSFormatError(p, f"reference view {ref} does not exist ({_views_text(bound)})", ln_ref)
        if ref in out:
            raise MVSFormatError(p, f"reference view {ref} is listed twice", ln_ref)
        parts = src_text.split()
        try:
            count = int(parts[0])
            ids = [int(x) for x in parts[1::2]]
            scores = [float(x) for x in parts[2::2]]
        except (ValueError, IndexError):
            raise MVSFormatError(p, f"expected 'count id score id score ...', got {src_text.strip()!r}",
                                 ln_src) from None
        if len(parts) != 1 + 2 * count or len(ids) != count or len(scores) != count:
            raise MVSFormatError(p, f"entry says {count} source views but lists {(len(parts) - 1) / 2:g}", ln_src)
        for v in ids:
            if v < 0 or (bound is not None and v >= bound):
                raise MVSFormatError(p, f"source view {v} of reference {ref} does not exist ({_views_text(bound)})",
                                     ln_src)
        out[ref] = _distinct_sources(p, ln_src, ref, list(zip(ids, scores)))
    return out


def _distinct_sources(p: Path, line: int, ref: int, sources: list[tuple[int, float]]) -> list[tuple[int, float]]:
    """``sources`` without the reference itself and without repeats (kept at their first place), with a warning
    naming the file and line where any was dropped (the public converters list the reference as its own last
    source, with score 0, in scenes of up to 10 views)."""
    seen, kept = {ref}, []
    for v, score in sources:
        if v not in seen:
            seen.add(v)
            kept.append((v, score))
    if len(kept) != len(sources):
        what = "itself" if any(v == ref for v, _ in sources) else "a source view twice"
        warnings.warn(f"{p}, line {line}: reference view {ref} lists {what} among its source views; dropped "
                      f"({len(sources) - len(kept)} of {len(sources)}), so it has {len(kept)}", stacklevel=3)
    return kept


def _views_text(bound: int | None) -> str:
    return "view ids are >= 0" if bound is None else f"views 0..{bound - 1}"


def write_pair(path: PathLike, pairs: dict[int, list[tuple[int, float]]]) -> None:
    """Write ``pair.txt`` (the inverse of `read_pair`)."""
    rows = [str(len(pairs))]
    for ref in sorted(pairs):
        rows.append(str(ref))
        rows.append(" ".join([str(len(pairs[ref]))] + [f"{v} {s:.6g}" for v, s in pairs[ref]]))
    write_atomic(path, ("\n".join(rows) + "\n").encode())
