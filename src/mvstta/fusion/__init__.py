"""Fusion: depth maps of the public output layout (`mvstta.data.outputs`) filtered by confidence and
geometric consistency, back-projected into one coloured point cloud per scene, written as PLY.

Examples:
    >>> from mvstta.fusion import FusionOptions
    >>> FusionOptions(method="dynamic").min_confidence
    0.9
"""

from .filter import FusionOptions, consistency, filter_view, points_of
from .scene import FusedCloud, fuse_scene, fuse_views, ground_truth_cloud, ply_name, read_ply, warn_if_empty, write_ply

__all__ = ["FusedCloud", "FusionOptions", "consistency", "filter_view", "fuse_scene", "fuse_views",
           "ground_truth_cloud", "ply_name", "points_of", "read_ply", "warn_if_empty", "write_ply"]
