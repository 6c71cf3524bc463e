"""Procedural multi-view scenes with exact ground-truth depth.

* `render_scene` / `write_scene` / `generate_dataset` (`scene_folders`: the folders it writes; `check_new`:
  that none exists): textured primitives (planes, boxes, spheres, cylinders on a ground plane) ray-cast from a
  DTU-like camera cap or a free trajectory, in domain presets (`PRESETS`), written in the DTU test-tree layout
  plus depth maps.
* `textured_plane_scene`: a one-plane scene in memory, in the batch-dict contract, for tests.
"""

from .plane import look_at, textured_plane_scene
from .presets import PRESETS, DomainPreset, get_preset
from .render import SyntheticScene, check_new, generate_dataset, render_scene, scene_folders, write_scene

__all__ = ["PRESETS", "DomainPreset", "SyntheticScene", "check_new", "generate_dataset", "get_preset",
           "look_at", "render_scene", "scene_folders", "textured_plane_scene", "write_scene"]
