"""COLMAP: a sparse model (or structure from motion on photos) as a scene of the folder layout, and eval's depth
maps back into a COLMAP dense workspace. Needs pycolmap (``pip install "mvstta[colmap]"``), imported only when a
model is read or written."""

from .convert import ConversionOptions, convert_model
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
    "intrinsics",
    "model_views",
    "pair_scores",
    "photo_names",
    "read_model",
    "reconstruct",
    "select_sources",
    "sparse_points",
]
