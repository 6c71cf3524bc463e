"""Camera geometry: inverse warping through depth."""

from .warp import inverse_warp, pixel_coordinates_in_source, relative_pose

__all__ = ["inverse_warp", "pixel_coordinates_in_source", "relative_pose"]
