"""Reference MVS backbones with the public call and output contract (design.md §1), and checkpoints."""

from .casmvsnet import CasMVSNet
from .mvsnet import MVSNet
from .registry import BACKBONES, build_model, load_checkpoint, save_checkpoint, shipped_checkpoint
from .tiny import TinyMVSNet

__all__ = ["BACKBONES", "CasMVSNet", "MVSNet", "TinyMVSNet", "build_model", "load_checkpoint", "save_checkpoint",
           "shipped_checkpoint"]
