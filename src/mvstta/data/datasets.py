"""``torch.utils.data.Dataset``\\ s for the MVSNet-family dataset trees (DTU, BlendedMVS, plain folders).

Every tree holds, per scene, a ``pair.txt`` (each reference view's source views, best first) and, per view, an
image and a cam file (world-to-camera extrinsic, intrinsic, depth range of the hypotheses), plus ground-truth
depth maps (PFM) where it has them; `mvstta.data.io` reads these formats. The trees differ only in where
the files are (one path template each, see the classes).

Every dataset returns, per item, the batch dict the core consumes (``V = num_views + extra_views`` views,
the reference first, then the source views of ``pair.txt`` in file order; ``S = stages``):

* ``imgs``: ``(V, 3, H, W)`` float32 in [0, 1].
* ``proj_matrices``: cascade layout ``{"stage1": (V, 2, 4, 4), ..., "stageS": (V, 2, 4, 4)}`` (``P[:, 0]`` the
  world-to-camera extrinsic, ``P[:, 1, :3, :3]`` K of that stage; stage ``S`` at full resolution, each
  earlier one at half the next); projection layout ``(V, 4, 4)`` holding ``K_quarter @ E`` (K's first two rows
  divided by 4), last row ``[0, 0, 0, 1]``.
* ``depth_values``: ``(D,)`` float32, ``depth_min + arange(D) * depth_interval * interval_scale`` from the
  reference view's cam file.
* ``intrinsics``: ``(V, 3, 3)`` at full resolution (after resizing and cropping); ``extrinsics``: ``(V, 4, 4)``.
* where ground truth exists: ``depth`` and ``mask`` (float 0/1): ``{"stageK": (h_K, w_K)}`` in the cascade
  layout, ``(H / 4, W / 4)`` tensors in the projection layout. Non-finite ground truth is stored as 0.
* ``scene`` (str), ``ref_view`` (int), ``view_ids``: ``(V,)`` int64; `DTUTrainDataset` adds ``light``.

torch's default collate batches these dicts (a leading ``B`` on every tensor).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import ClassVar

import numpy as np
from torch.utils.data import Dataset

from . import _items
from ._layouts import BLENDEDMVS, DTU_TEST, DTU_TRAIN, FOLDER, FileLayout, Sample, sorted_dirs
from .io import MVSFormatError, PathLike
from .pairs import read_pair
from .splits import split_scenes

__all__ = [
    "BlendedMVSDataset",
    "DTUTestDataset",
    "DTUTrainDataset",
    "FolderDataset",
    "MVSDataset",
    "detect_layout",
    "open_dataset",
]


def _check_int(name: str, value: object, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------------------------- base
class MVSDataset(Dataset):
    """Base of the MVS datasets: one item per (scene, reference view) of ``pair.txt``.

    Subclasses say where the files are (a path-template description of their tree); this class reads,
    resizes, crops and builds cameras. Each item holds ``V = num_views + extra_views`` views: the reference,
    then its source views in ``pair.txt`` order.

    Args:
        root: the dataset folder.
        num_views: ``N``, the reference plus ``N - 1`` source views the model sees (>= 2).
        extra_views: further source views (the next ones in ``pair.txt``), only for the photometric loss.
        num_depth: ``D``, number of depth hypotheses.
        interval_scale: factor on the cam file's depth interval; ``None``: the layout's default
            (`default_interval_scale`: 1.06 for the DTU trees, as both public codebases train and test
            with, 1.0 otherwise).
        image_size: ``(H, W)`` to resize every image to (K's first row scales by ``W / W0``, its second by
            ``H / H0``); ``None`` keeps the files' size.
        divisible_by: after resizing, centre-crop so that H and W are multiples of this (``cx``, ``cy`` shift
            by the crop offset); 1 = no crop.
        layout: ``"cascade"`` (per-stage dicts) or ``"projection"`` (MVSNet ``K @ E`` at 1/4 resolution).
        stages: number of cascade stages (the last at full resolution).
        scenes: scene names to use, or ``None`` for every scene found in ``root`` (natural sort).
        split: ``"train"``, ``"val"`` or ``"test"``: the standard split's scenes (`mvstta.data.splits`;
            DTU and BlendedMVS), each of which must be present; in place of ``scenes``.

    Raises:
        FileNotFoundError: ``root`` or a listed scene is missing (at construction); an image, cam or depth
            file is missing (when the item is read).
        ValueError: a bad option; no sample; a ``pair.txt`` entry with fewer than ``V - 1`` source views;
            images of one sample with different sizes; an image size the layout cannot use.
    """

    #: What the layout expects in ``root``, for error messages.
    expects: str = ""
    #: Where the files are (set by each subclass).
    _files: ClassVar[FileLayout | None] = None
    #: ``interval_scale`` when none is given.
    default_interval_scale: ClassVar[float] = 1.0
    #: the dataset whose standard splits ``split=`` selects (`mvstta.data.splits.split_scenes`), if any
    split_of: ClassVar[str | None] = None

    def __init__(
        self,
        root: PathLike,
        *,
        num_views: int = 5,
        extra_views: int = 0,
        num_depth: int = 192,
        interval_scale: float | None = None,
        image_size: tuple[int, int] | None = None,
        divisible_by: int = 32,
        layout: str = "cascade",
        stages: int = 3,
        scenes: Sequence[str] | None = None,
        split: str | None = None,
    ) -> None:
        super().__init__()
        if self._files is None:
            raise NotImplementedError(f"{type(self).__name__} does not say where its files are (_files); use "
                                      "FolderDataset, DTUTestDataset, DTUTrainDataset or BlendedMVSDataset")
        files = self._files
        self.root = Path(root)
        self.num_views = _check_int("num_views", num_views, 2)
        self.extra_views = _check_int("extra_views", extra_views, 0)
        self.num_depth = _check_int("num_depth", num_depth, 2)
        if interval_scale is None:
            interval_scale = self.default_interval_scale
        if not float(interval_scale) > 0:
            raise ValueError(f"interval_scale must be > 0, got {interval_scale!r}")
        self.interval_scale = float(interval_scale)
        if image_size is not None:
            if len(image_size) != 2:
                raise ValueError(f"image_size must be None or (H, W), got {image_size!r}")
            image_size = (_check_int("image_size[0] (H)", image_size[0], 1),
                          _check_int("image_size[1] (W)", image_size[1], 1))
        self.image_size = image_size
        self.divisible_by = _check_int("divisible_by", divisible_by, 1)
        if layout not in ("cascade", "projection"):
            raise ValueError(f"layout must be 'cascade' or 'projection', got {layout!r}")
        self.layout = layout
        self.stages = _check_int("stages", stages, 1)
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset root is not a folder: {self.root}")
        if isinstance(scenes, str):
            raise ValueError(f"scenes must be a list of scene names, got the string {scenes!r} (write [{scenes!r}])")
        if split is not None:
            if scenes is not None:
                raise ValueError(f"give scenes or split, not both (scenes={scenes!r}, split={split!r})")
            if self.split_of is None:
                raise ValueError(f"{type(self).__name__} has no standard splits; pass scenes= instead of "
                                 f"split={split!r}")
            self.scenes = split_scenes(self.split_of, split, files.discover(self.root))
        elif scenes is None:
            self.scenes = files.discover(self.root)
        else:
            self.scenes = [str(s) for s in scenes]
            for s in self.scenes:
                d = files.scene_path(self.root, s)
                if not d.is_dir():
                    raise FileNotFoundError(f"scene {s!r} not found: {d} is not a folder")
        self._has_depth = self._ground_truth_available()
        self._samples: list[Sample] = []
        lights = self.lights if files.per_light else (None,)
        for scene in self.scenes:
            entries = self._pair_entries(scene)
            name = files.scene_name(scene)
            self._samples.extend(Sample(name, ref, sources, light) for light in lights for ref, sources in entries)
        if not self._samples:
            raise ValueError(f"no sample found in {self.root} (scenes: {self.scenes}); "
                             f"{type(self).__name__} expects {self.expects}")

    def _ground_truth_available(self) -> bool:
        """Whether items carry ground truth; with optional depth folders, only when every scene has one."""
        files = self._files
        if files.depth is None:
            return False
        if not files.depth_optional:
            return True
        has = [files.has_depth_folder(self.root, s) for s in self.scenes]
        if any(has) and not all(has):
            missing = [s for s, h in zip(self.scenes, has) if not h]
            folder = Path(files.depth).parent.name
            warnings.warn(f"{self.root}: scenes {missing} have no {folder!r} folder; no ground truth is returned "
                          "for any scene (so that every item has the same keys)", stacklevel=3)
        return bool(has) and all(has)

    def _pair_entries(self, scene: str) -> list[tuple[int, tuple[int, ...]]]:
        """``(ref, sources)`` of every ``pair.txt`` entry of ``scene``, in file order, ``V - 1`` sources each."""
        need = self.num_views + self.extra_views - 1
        pair_path = self._files.pair_path(self.root, scene)
        entries = []
        for ref, src in read_pair(pair_path).items():
            if len(src) < need:
                raise ValueError(
                    f"{pair_path}: reference view {ref} has {len(src)} source view(s), but {need} were asked "
                    f"for (num_views={self.num_views} + extra_views={self.extra_views} - 1 reference); " + (
                        "lower num_views or extra_views" if src else "a view without sources cannot be a reference"))
            entries.append((ref, tuple(v for v, _ in src[:need])))
        if self._files.per_light:  # images per light (DTU training): a missing one is named when it is read
            return entries
        name = self._files.scene_name(scene)
        for ref, sources in entries:  # every listed view needs its image
            for v in (ref, *sources):
                try:
                    img = self._files.image_path(self.root, Sample(name, ref, sources), v)
                except FileNotFoundError as e:
                    raise MVSFormatError(pair_path, f"view {v} (entry of reference {ref}): {e}") from None
                if not img.is_file():
                    raise MVSFormatError(pair_path, f"view {v} (entry of reference {ref}) has no image: {img}")
        return entries

    @property
    def has_ground_truth(self) -> bool:
        """Whether the items hold ground-truth ``depth`` and ``mask`` (known without reading an item)."""
        return self._has_depth

    @property
    def ground_truth_files(self) -> str:
        """Where the layout keeps ground-truth depth, for messages (``"root/{scene}/depths/{vid:08d}.pfm"``)."""
        return f"{self.root}/{self._files.depth}" if self._files.depth else "no file (the layout has none)"

    def image_shape(self, index: int) -> tuple[int, int] | None:
        """``(H, W)`` of item ``index``'s reference image as stored, read from its header (the pixels are not
        decoded); ``None`` where the header cannot be read."""
        sample = self._samples[index]
        try:
            return _items.header_shape(self._files.image_path(self.root, sample, sample.ref))
        except FileNotFoundError:
            return None

    def input_files(self, index: int) -> list[Path]:
        """The files item ``index`` reads (`_items.input_files`)."""
        return _items.input_files(self._files, self.root, self._samples[index], self._has_depth)

    def pairs(self, scene: str) -> dict[int, list[tuple[int, float]]]:
        """The scene's ``pair.txt``: ``{ref: [(src, score), ...]}``, best first."""
        return read_pair(self._files.pair_path(self.root, scene))

    @property
    def samples(self) -> list[tuple[str, int]]:
        """``(scene, reference view)`` of every item, in item order (to select items without reading them)."""
        return [(s.scene, s.ref) for s in self._samples]

    def __len__(self) -> int:
        return len(self._samples)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(root={str(self.root)!r}, scenes={len(self.scenes)}, samples={len(self)}, "
                f"num_views={self.num_views}, extra_views={self.extra_views}, layout={self.layout!r})")

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        sample = self._samples[index]
        item = _items.read_views(self._files, self.root, sample)
        if self._has_depth:
            item = _items.read_ground_truth(self._files, self.root, sample, item)
        item = _items.crop(_items.resize(item, self.image_size), self.divisible_by)
        _items.check_divisible(item, self.layout, self.stages)
        return _items.pack(item, sample, layout=self.layout, stages=self.stages, num_depth=self.num_depth,
                           interval_scale=self.interval_scale, span_cam_range=self._files.cam_depth_range)


# ----------------------------------------------------------------------------------------------- layouts
class FolderDataset(MVSDataset):
    """A plain folder of scenes, the layout COLMAP-to-MVSNet converters write.

    ``root/scene/images/{vid:08}.jpg`` (or ``.png``), ``root/scene/cams/{vid:08}_cam.txt`` (K for the image's
    own resolution), ``root/scene/pair.txt``, and optionally ground truth ``root/scene/depths/{vid:08}.pfm``.
    Scenes are the sub-folders holding an ``images`` folder. Ground truth is returned when every scene has a
    ``depths`` folder (then each reference view needs its PFM); keys stay the same for every item.

    ``root``: the folder of scenes; the other arguments are `MVSDataset`'s.
    """

    _files = FOLDER
    expects = FOLDER.expects


class DTUTestDataset(FolderDataset):
    """The DTU test tree: ``scanN/images/{vid:08}.jpg``, ``scanN/cams/{vid:08}_cam.txt``, ``scanN/pair.txt``.

    The layout of `FolderDataset`; by default the scenes are the folders named ``scan*``.

    ``root``: the folder holding ``scan1``, ``scan4``, ...; the other arguments are `MVSDataset`'s.
    """

    _files = DTU_TEST
    expects = DTU_TEST.expects
    default_interval_scale = 1.06
    split_of = "dtu"


class DTUTrainDataset(MVSDataset):
    """The DTU training tree of MVSNet: one item per (scan, light, reference view).

    ``root/Cameras/train/{vid:08}_cam.txt`` (K for the 160x128 depth maps, a quarter of the 640x512 images:
    its first two rows are multiplied by 4), ``root/Cameras/pair.txt`` (shared by the scans),
    ``root/Rectified/scanN_train/rect_{vid+1:03}_{light}_r5000.png``,
    ``root/Depths/scanN_train/depth_map_{vid:04}.pfm`` (brought to the image size by nearest neighbour) and,
    where present, the mask ``depth_visual_{vid:04}.png``. Items are ordered by scan, then light, then
    reference view; each has an extra ``light`` (int).

    Args:
        root: the folder holding ``Cameras``, ``Rectified`` and ``Depths``.
        lights: light indices (DTU has 0..6).
        **kwargs: the options of `MVSDataset`; ``scenes`` are ``scanN`` names (default: every
            ``Rectified/scan*_train``).
    """

    _files = DTU_TRAIN
    expects = DTU_TRAIN.expects
    default_interval_scale = 1.06
    split_of = "dtu"

    def __init__(self, root: PathLike, lights: Iterable[int] = range(7), **kwargs) -> None:
        if isinstance(lights, (int, np.integer)):
            lights = [lights]
        self.lights = tuple(_check_int("lights entry", v, 0) for v in lights)
        if not self.lights:
            raise ValueError("lights must name at least one light index (DTU has 0..6)")
        super().__init__(root, **kwargs)


class BlendedMVSDataset(MVSDataset):
    """BlendedMVS (low-res): ``root/scene/blended_images/{vid:08}.jpg``, ``root/scene/cams/{vid:08}_cam.txt``,
    ``root/scene/cams/pair.txt``, ``root/scene/rendered_depth_maps/{vid:08}.pfm``.

    The ``*_masked.jpg`` images are not used. Cam files may end their depth line with ``num_depth depth_max``;
    where ``depth_max`` is given, the ``num_depth`` hypotheses span ``[depth_min, depth_max)`` evenly (spacing
    ``(depth_max - depth_min) / num_depth``, as the original MVSNet code on BlendedMVS; ``interval_scale`` is
    not used) and ``mask`` also requires ``depth_min <= gt <= depth_max`` (reference cam).
    Scenes are the sub-folders holding a ``blended_images`` folder.

    ``root``: the folder of scenes; the other arguments are `MVSDataset`'s.
    """

    _files = BLENDEDMVS
    expects = BLENDEDMVS.expects
    split_of = "blendedmvs"


# ----------------------------------------------------------------------------------------------- detection
_LAYOUTS: dict[str, type[MVSDataset]] = {
    "dtu_train": DTUTrainDataset,
    "dtu_test": DTUTestDataset,
    "blendedmvs": BlendedMVSDataset,
    "folder": FolderDataset,
}


def detect_layout(root: PathLike) -> str:
    """Which layout a dataset folder has, by looking at its files.

    Args:
        root: the dataset folder.

    Returns:
        ``"dtu_train"`` (``root/Cameras`` and ``root/Rectified``), ``"blendedmvs"`` (a scene folder holding
        ``blended_images``), ``"dtu_test"`` (scene folders holding ``images``, every one named ``scanN``) or
        ``"folder"`` (scene folders holding ``images``).

    Raises:
        FileNotFoundError: ``root`` is not a folder.
        ValueError: none of the layouts matches; the message lists what each expects.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root is not a folder: {root}")
    if (root / "Cameras").is_dir() and (root / "Rectified").is_dir():
        return "dtu_train"
    subs = sorted_dirs(root)
    if any((p / "blended_images").is_dir() for p in subs):
        return "blendedmvs"
    scenes = [p for p in subs if (p / "images").is_dir()]
    if scenes:
        return "dtu_test" if all(re.fullmatch(r"scan\d+", p.name) for p in scenes) else "folder"
    found = sorted(p.name for p in root.iterdir())
    shown = ", ".join(found[:10]) + (", ..." if len(found) > 10 else "") if found else "nothing"
    hint = ""
    if (root / "images").is_dir() or (root / "blended_images").is_dir():
        hint = (f"\n{root} looks like a single scene: pass its parent as root and scenes=[{root.name!r}]")
    raise ValueError(
        f"{root}: unknown MVS dataset layout (it holds {shown}); expected one of\n"
        + "\n".join(f"  {name}: {cls.expects}" for name, cls in _LAYOUTS.items())
        + hint
    )


def open_dataset(root: PathLike, **kwargs) -> MVSDataset:
    """Build the dataset class of ``root``'s layout (`detect_layout`).

    Args:
        root: the dataset folder.
        **kwargs: passed to the class (the options of `MVSDataset`; ``lights`` for DTU training).

    Returns:
        a `DTUTrainDataset`, `BlendedMVSDataset` or `FolderDataset`.
    """
    return _LAYOUTS[detect_layout(root)](root, **kwargs)
