"""COLMAP: a sparse model (or structure from motion on photos) as a scene of the folder layout, and eval's depth
maps back into a COLMAP dense workspace. Needs pycolmap (``pip install "mvstta[colmap]"``), imported only when a
model is read or written."""

from .convert import ConversionOptions, convert_model
from .export import export_workspace, normals_from_depth, read_colmap_array, write_colmap_array
from .model import PINHOLE_MODELS, ColmapView, intrinsics, model_views, read_model, sparse_points
from .selection import DepthRange, depth_range, pair_scores, select_sources
from .sfm import MATCHERS, SfMOptions, photo_names, reconstruct

__all__ = [
    "MATCHERS",
    "PINHOLE_MODELS",
    "ColmapView",
    "ConversionOptions",
    "DepthRange",
    "SfMOptions",
    "convert_model",
    "depth_range",
    "export_workspace",
    "intrinsics",
    "model_views",
    "normals_from_depth",
    "pair_scores",
    "photo_names",
    "read_colmap_array",
    "read_model",
    "reconstruct",
    "select_sources",
    "sparse_points",
    "write_colmap_array",
]
