"""The view score, the source views and the depth range against hand-worked cases."""

import math

import numpy as np
import pytest

from mvstta.colmap import depth_range, pair_scores, select_sources


def _point_at_angle(theta_degrees: float, baseline: float = 2.0) -> np.ndarray:
    """A point on the perpendicular bisector of centres (0, 0, 0) and (baseline, 0, 0) seen at ``theta``."""
    return np.array([baseline / 2, 0.0, baseline / 2 / math.tan(math.radians(theta_degrees) / 2)])


def test_the_score_sums_the_public_converters_kernel_over_shared_points():
    centres = np.array([[0.0, 0, 0], [2.0, 0, 0], [0.0, 5, 0]])
    points = np.stack([_point_at_angle(5), _point_at_angle(15), _point_at_angle(3)])
    tracks = [[0, 1], [0, 1, 1], [1, 0]]  # a view seen twice in a track counts once
    s = pair_scores(points, tracks, centres)
    # theta = 5: 1; theta = 15 > theta0: exp(-(15 - 5)^2 / (2 * 10^2)); theta = 3 <= theta0: exp(-(3 - 5)^2 / 2)
    expected = 1.0 + math.exp(-0.5) + math.exp(-2.0)
    assert s[0, 1] == pytest.approx(expected, rel=1e-9) and s[1, 0] == s[0, 1]
    assert s[0, 2] == 0 and s[1, 2] == 0 and np.all(np.diag(s) == 0)  # view 2 shares no point


def test_sources_rank_by_score_then_views_without_shared_points_by_distance():
    centres = np.array([[0.0, 0, 0], [1.0, 0, 0], [9.0, 0, 0], [3.0, 0, 0]])
    scores = np.zeros((4, 4))
    scores[0, 2] = scores[2, 0] = 5.0
    scores[0, 1] = scores[1, 0] = 2.0
    chosen = select_sources(scores, centres, 10)
    assert chosen[0] == [(2, 5.0), (1, 2.0), (3, 0.0)]
    assert chosen[3] == [(1, 0.0), (0, 0.0), (2, 0.0)]  # no shared point at all: the nearest first
    assert [len(c) for c in select_sources(scores, centres, 2)] == [2, 2, 2, 2]


def test_the_depth_range_is_the_percentiles_with_the_margins():
    z = np.concatenate([np.arange(1.0, 101.0), [-3.0, np.nan, np.inf]])  # behind the camera or not finite: dropped
    r = depth_range(z)
    assert r.points == 100 and r.source == "points"
    assert r.low == pytest.approx(np.percentile(np.arange(1.0, 101.0), 1) * 0.75)
    assert r.high == pytest.approx(np.percentile(np.arange(1.0, 101.0), 99) * 1.25)
    assert depth_range(np.arange(1.0, 20.0)) is None  # fewer than 20 points
