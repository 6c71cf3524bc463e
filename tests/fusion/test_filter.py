"""The depth filter's arithmetic on hand-worked cases: identical cameras (every round trip is the identity in
pixels and returns the source's depth), so each source's relative depth error is its depth ratio minus one."""

import pytest
import torch

from mvstta.fusion.filter import FusionOptions, filter_view

K = torch.tensor([[20.0, 0, 9.5], [0, 20.0, 7.5], [0, 0, 1]], dtype=torch.float64)


def _filter(ratios, **options):
    """The reference at depth 2 everywhere, one source per ratio at ``2 * ratio``, all at the reference's pose."""
    d = torch.full((16, 20), 2.0, dtype=torch.float64)
    src = torch.stack([d * r for r in ratios])
    n = len(ratios)
    return filter_view(d, None, K, torch.eye(4, dtype=torch.float64), src, K.expand(n, 3, 3),
                       torch.eye(4, dtype=torch.float64).expand(n, 4, 4),
                       FusionOptions(min_confidence=0.0, **options))


def test_a_source_5_percent_off_is_rejected_by_the_relative_depth_test():
    """Its pixel error is 0 (within 1 px) but its relative depth error 0.05 exceeds 0.01."""
    mask, _ = _filter([1.05], min_views=1)
    assert not mask.any()
    mask, _ = _filter([1.005], min_views=1)
    assert mask.all()


def test_the_fused_depth_averages_the_reference_with_the_agreeing_sources():
    """Five sources at 2.01 and the reference at 2: (5 * 2.01 + 2) / 6 = 2.008333..."""
    mask, fused = _filter([1.005] * 5, min_views=5)
    assert mask.all()
    assert float(fused[0, 0]) == pytest.approx(12.05 / 6, abs=1e-12)


def test_dynamic_consistency_averages_the_loosest_levels_sources():
    """Levels i = 2..10 allow i / 1300 relative depth: sources at x1.0005 agree from level 2 on, those at x1.003
    from level 4; the loosest level (10) averages all five with the reference: (2 * 2.001 + 3 * 2.006 + 2) / 6
    = 2.003333..., where the strictest would give (2 * 2.001 + 2) / 3."""
    mask, fused = _filter([1.0005, 1.0005, 1.003, 1.003, 1.003], method="dynamic")
    assert mask.all()
    assert float(fused[0, 0]) == pytest.approx(12.02 / 6, abs=1e-12)
