"""Depth metrics; point-cloud metrics in `mvstta.metrics.pointcloud` (they need scipy)."""

from .depth import DepthMetricAccumulator, depth_metrics

__all__ = ["DepthMetricAccumulator", "depth_metrics"]
