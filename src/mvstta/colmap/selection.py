"""Source views and depth ranges from a sparse model's points: the choices a COLMAP-to-MVSNet conversion makes.

Pure numpy on arrays (no pycolmap): a view is its camera centre and world-to-camera matrix, a sparse point is
its position and the views that see it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["DepthRange", "depth_range", "pair_scores", "select_sources"]

#: the public converters' view score: triangulation angles near THETA0 degrees score highest, with SIGMA1 below it
#: and SIGMA2 above it (a wide baseline is penalised less than a narrow one)
THETA0, SIGMA1, SIGMA2 = 5.0, 1.0, 10.0


def pair_scores(points: np.ndarray, tracks: Sequence[Sequence[int]], centres: np.ndarray,
                theta0: float = THETA0, sigma1: float = SIGMA1, sigma2: float = SIGMA2) -> np.ndarray:
    """The score of every pair of views: over the sparse points both see, the sum of
    ``exp(-(theta - theta0)^2 / (2 sigma^2))``, ``theta`` the angle in degrees between the rays from the point to
    the two camera centres and ``sigma = sigma1`` where ``theta <= theta0``, else ``sigma2`` (the score of the
    public ``colmap2mvsnet.py``).

    Args:
        points: ``(P, 3)`` sparse points.
        tracks: per point, the indices of the views that see it (a view seen twice counts once).
        centres: ``(N, 3)`` camera centres.

    Returns:
        ``(N, N)`` symmetric scores, 0 on the diagonal and for views that share no point.

    Examples:
        >>> centres = np.array([[0.0, 0, 0], [1.0, 0, 0]])
        >>> point = np.array([[0.5, 0, 0.5 / np.tan(np.radians(2.5))]])  # seen at 5 degrees: score 1
        >>> float(pair_scores(point, [[0, 1]], centres)[0, 1])
        1.0
    """
    points, centres = np.asarray(points, np.float64), np.asarray(centres, np.float64)
    n = len(centres)
    scores = np.zeros((n, n))
    for xyz, track in zip(points, tracks):
        views = np.unique(np.asarray(track, np.int64))
        if len(views) < 2:
            continue
        rays = centres[views] - xyz
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        i, j = np.triu_indices(len(views), 1)
        theta = np.degrees(np.arccos(np.clip((rays[i] * rays[j]).sum(1), -1.0, 1.0)))
        sigma = np.where(theta <= theta0, sigma1, sigma2)
        s = np.exp(-((theta - theta0) ** 2) / (2 * sigma**2))
        np.add.at(scores, (views[i], views[j]), s)
        np.add.at(scores, (views[j], views[i]), s)
    return scores


def select_sources(scores: np.ndarray, centres: np.ndarray, count: int) -> list[list[tuple[int, float]]]:
    """Each view's ``count`` best source views (fewer where the scene has fewer): by score, highest first; views
    that share no sparse point with it (score 0) come after every scored one, nearest camera centre first, so that
    a view always has sources to adapt and fuse with.

    Args:
        scores: ``(N, N)`` from `pair_scores`.
        centres: ``(N, 3)`` camera centres.
        count: at most this many sources per view.

    Returns:
        per view, ``[(source, score), ...]`` best first.

    Examples:
        >>> s = np.array([[0, 2.0, 0], [2.0, 0, 1.0], [0, 1.0, 0]])
        >>> c = np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]])
        >>> select_sources(s, c, 2)[0]  # view 2 shares no point with view 0: after view 1
        [(1, 2.0), (2, 0.0)]
    """
    scores, centres = np.asarray(scores, np.float64), np.asarray(centres, np.float64)
    n = len(scores)
    chosen = []
    for ref in range(n):
        others = np.array([v for v in range(n) if v != ref], np.int64)
        distance = np.linalg.norm(centres[others] - centres[ref], axis=1)
        order = np.lexsort((distance, -scores[ref, others]))  # by score (descending), then distance
        chosen.append([(int(others[k]), float(scores[ref, others[k]])) for k in order[:count]])
    return chosen


@dataclass(frozen=True)
class DepthRange:
    """A view's depth hypotheses' range.

    Attributes:
        low, high: the smallest and largest depth (camera z, in the model's units).
        points: the sparse points in front of the camera it was taken from (0 for a fallback).
        source: ``"points"`` (the view's own points), ``"fallback"`` (too few: the scene's widest range) or
            ``"given"`` (set by the user).
    """

    low: float
    high: float
    points: int
    source: str


#: the percentiles of a view's point depths, and the margins on them (the public converters' 1st / 99th
#: percentiles, times 0.75 and 1.25)
PERCENTILES, MARGINS = (1.0, 99.0), (0.75, 1.25)
#: a view whose own points are fewer than this takes the fallback range
MIN_POINTS = 20


def depth_range(depths: np.ndarray, percentiles: tuple[float, float] = PERCENTILES,
                margins: tuple[float, float] = MARGINS, min_points: int = MIN_POINTS) -> DepthRange | None:
    """A view's depth range from the depths (camera z) of the sparse points it sees: the ``percentiles`` of those
    in front of the camera, times the ``margins``; ``None`` where fewer than ``min_points`` are in front.

    Examples:
        >>> r = depth_range(np.linspace(1.0, 2.0, 101))
        >>> round(r.low, 4), round(r.high, 4), r.points
        (0.7575, 2.4875, 101)
    """
    z = np.asarray(depths, np.float64)
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) < min_points:
        return None
    lo, hi = np.percentile(z, percentiles)
    return DepthRange(float(lo * margins[0]), float(hi * margins[1]), len(z), "points")
