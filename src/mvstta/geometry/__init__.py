"""Camera geometry: the projection layouts, stage names, K-consistent resizing, and inverse warping through depth."""

from .cameras import (
    cascade_proj_matrices,
    compose_projection,
    decompose_projection,
    finest_stage,
    proj_matrices_for,
    resize_images,
    scale_intrinsics,
    single_proj_matrices,
    split_cascade,
    stage_factors,
    stage_keys,
)
from .warp import inverse_warp, pixel_coordinates_in_source, relative_pose, reproject_with_depth

__all__ = [
    "cascade_proj_matrices",
    "compose_projection",
    "decompose_projection",
    "finest_stage",
    "inverse_warp",
    "pixel_coordinates_in_source",
    "proj_matrices_for",
    "relative_pose",
    "reproject_with_depth",
    "resize_images",
    "scale_intrinsics",
    "single_proj_matrices",
    "split_cascade",
    "stage_factors",
    "stage_keys",
]
