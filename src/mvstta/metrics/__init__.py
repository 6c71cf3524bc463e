"""Depth metrics."""

from .depth import DepthMetricAccumulator, depth_metrics

__all__ = ["DepthMetricAccumulator", "depth_metrics"]
