"""Reference MVS backbones."""

from .tiny import TinyMVSNet

__all__ = ["TinyMVSNet"]
