"""Reference MVS backbones with the public call and output contract (design.md §1)."""

from .casmvsnet import CasMVSNet
from .mvsnet import MVSNet
from .tiny import TinyMVSNet

__all__ = ["CasMVSNet", "MVSNet", "TinyMVSNet"]
