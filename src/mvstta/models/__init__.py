"""Reference MVS backbones with the public call and output contract, and checkpoints.

The backbones are called as the public MVS code calls its models, ``model(imgs, proj_matrices, depth_values)``
with ``imgs`` ``(B, V, 3, H, W)`` in [0, 1], cameras in the cascade (CasMVSNet) or single (MVSNet) layout of
`mvstta.geometry.cameras`, ``depth_values`` ``(B, D)``, and return a dict with the final ``depth``
``(B, h, w)`` (cascade models also ``stageK`` dicts, each with ``depth``, ``prob_volume`` and ``depth_values``).
"""

from .casmvsnet import CasMVSNet
from .mvsnet import MVSNet
from .public import from_public_state_dict, load_public_checkpoint
from .registry import (
    BACKBONES,
    Backbone,
    build_model,
    get_backbone,
    load_checkpoint,
    predict,
    read_checkpoint,
    save_checkpoint,
    shipped_checkpoint,
    tta_config,
)
from .tiny import TinyMVSNet

__all__ = ["BACKBONES", "Backbone", "CasMVSNet", "MVSNet", "TinyMVSNet", "build_model", "from_public_state_dict",
           "get_backbone", "load_checkpoint", "load_public_checkpoint", "predict", "read_checkpoint", "save_checkpoint",
           "shipped_checkpoint", "tta_config"]
