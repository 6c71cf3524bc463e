"""``torch.utils.data.Dataset``\\ s for the MVSNet-family dataset layouts (design notes, section 4).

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
* ``scene`` (str), ``ref_view`` (int), ``view_ids``: ``(V,)`` int64; :class:`DTUTrainDataset` adds ``light``.

torch's default collate batches these dicts (a leading ``B`` on every tensor).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from ..geometry.cameras import proj_matrices_for, resize_images, stage_factors
from .io import Camera, PathLike, _natural_key, read_cam, read_image, read_pair, read_pfm

__all__ = [
    "BlendedMVSDataset",
    "DTUTestDataset",
    "DTUTrainDataset",
    "FolderDataset",
    "MVSDataset",
    "detect_layout",
    "open_dataset",
]


@dataclass(frozen=True)
class _Sample:
    """One item: a scene, a reference view, its source views in pair order, and (DTU training) a light."""

    scene: str
    ref: int
    sources: tuple[int, ...]
    light: int | None = None


# ----------------------------------------------------------------------------------------------- helpers
def _nearest_indices(n_out: int, n_in: int) -> np.ndarray:
    """Index ``round(i * n_in / n_out)`` (halves up), clipped to ``[0, n_in)``, for ``i < n_out``: ``(n_out,)``."""
    i = np.arange(n_out, dtype=np.int64)
    return np.clip((2 * i * n_in + n_out) // (2 * n_out), 0, n_in - 1)


def _nearest_resize(arr: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of ``(h0, w0)`` to ``(h, w)``, sampling source pixel ``(y h0 / h, x w0 / w)``."""
    h, w = size
    if arr.shape == (h, w):
        return arr
    iy = _nearest_indices(h, arr.shape[0])
    ix = _nearest_indices(w, arr.shape[1])
    return arr[iy[:, None], ix[None, :]]


def _scale_intrinsic(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K ``(3, 3)`` with its first row times ``sx`` and its second row times ``sy`` (MVSNet convention)."""
    K = K.copy()
    K[0] *= sx
    K[1] *= sy
    return K


def _f32(x: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def _sorted_dirs(folder: Path, pattern: str = "*") -> list[Path]:
    return sorted((p for p in folder.glob(pattern) if p.is_dir()), key=lambda p: _natural_key(p.name))


def _check_int(name: str, value: object, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------------------------- base
class MVSDataset(Dataset):
    """Base of the MVS datasets: one item per (scene, reference view) of ``pair.txt``.

    Subclasses say where the files are; this class reads, resizes, crops and builds cameras. Each item holds
    ``V = num_views + extra_views`` views: the reference, then its source views in ``pair.txt`` order.

    Args:
        root: the dataset folder.
        num_views: ``N``, the reference plus ``N - 1`` source views the model sees (>= 2).
        extra_views: further source views (the next ones in ``pair.txt``), only for the photometric loss.
        num_depth: ``D``, number of depth hypotheses.
        interval_scale: factor on the cam file's depth interval.
        image_size: ``(H, W)`` to resize every image to (K's first row scales by ``W / W0``, its second by
            ``H / H0``); ``None`` keeps the files' size.
        divisible_by: after resizing, centre-crop so that H and W are multiples of this (``cx``, ``cy`` shift
            by the crop offset); 1 = no crop.
        layout: ``"cascade"`` (per-stage dicts) or ``"projection"`` (MVSNet ``K @ E`` at 1/4 resolution).
        stages: number of cascade stages (the last at full resolution).
        scenes: scene names to use, or ``None`` for every scene found in ``root`` (natural sort).

    Raises:
        FileNotFoundError: ``root`` or a listed scene is missing (at construction); an image, cam or depth
            file is missing (when the item is read).
        ValueError: a bad option; no sample; a ``pair.txt`` entry with fewer than ``V - 1`` source views;
            images of one sample with different sizes; an image size the layout cannot use.
    """

    #: What the layout expects in ``root``, for error messages.
    expects: str = ""

    def __init__(
        self,
        root: PathLike,
        *,
        num_views: int = 5,
        extra_views: int = 0,
        num_depth: int = 192,
        interval_scale: float = 1.0,
        image_size: tuple[int, int] | None = None,
        divisible_by: int = 32,
        layout: str = "cascade",
        stages: int = 3,
        scenes: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        self.root = Path(root)
        self.num_views = _check_int("num_views", num_views, 2)
        self.extra_views = _check_int("extra_views", extra_views, 0)
        self.num_depth = _check_int("num_depth", num_depth, 2)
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
        if scenes is None:
            self.scenes = self._discover_scenes()
        else:
            self.scenes = [str(s) for s in scenes]
            for s in self.scenes:
                d = self._scene_dir(s)
                if not d.is_dir():
                    raise FileNotFoundError(f"scene {s!r} not found: {d} is not a folder")
        self._setup()
        self._samples: list[_Sample] = []
        need = self.num_views + self.extra_views - 1
        for scene in self.scenes:
            pair_path = self._pair_path(scene)
            entries = []
            for ref, src in read_pair(pair_path).items():
                if len(src) < need:
                    raise ValueError(
                        f"{pair_path}: reference view {ref} has {len(src)} source view(s), but {need} were asked "
                        f"for (num_views={self.num_views} + extra_views={self.extra_views} - 1 reference); "
                        "lower num_views or extra_views")
                entries.append((ref, tuple(v for v, _ in src[:need])))
            self._samples.extend(self._scene_samples(scene, entries))
        if not self._samples:
            raise ValueError(f"no sample found in {self.root} (scenes: {self.scenes}); "
                             f"{type(self).__name__} expects {self.expects}")

    # ---- what a layout says ---------------------------------------------------------------------------
    def _discover_scenes(self) -> list[str]:
        raise NotImplementedError

    def _scene_dir(self, scene: str) -> Path:
        raise NotImplementedError

    def _pair_path(self, scene: str) -> Path:
        raise NotImplementedError

    def _image_path(self, sample: _Sample, vid: int) -> Path:
        raise NotImplementedError

    def _cam_path(self, sample: _Sample, vid: int) -> Path:
        raise NotImplementedError

    def _depth_path(self, sample: _Sample) -> Path | None:
        """Ground-truth depth of the reference view, or ``None`` where the layout has none."""
        return None

    def _mask_path(self, sample: _Sample) -> Path | None:
        """Optional mask image of the reference view (used where the file exists)."""
        return None

    def _setup(self) -> None:
        """Per-dataset preparation once the scenes are known."""

    def _scene_samples(self, scene: str, entries: list[tuple[int, tuple[int, ...]]]) -> list[_Sample]:
        """The items of one scene from its ``(ref, sources)`` pairs (in ``pair.txt`` order)."""
        return [_Sample(scene, ref, sources) for ref, sources in entries]

    def _intrinsic(self, cam: Camera, image_hw: tuple[int, int]) -> np.ndarray:
        """K ``(3, 3)`` for the image as stored (``image_hw`` its size)."""
        return cam.intrinsic

    def _valid_range(self, cam: Camera) -> tuple[float, float] | None:
        """Depth range outside which ground truth is masked out, or ``None``."""
        return None

    def _extra_keys(self, sample: _Sample) -> dict:
        return {}

    # ---- Dataset -----------------------------------------------------------------------------------------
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
        view_ids = (sample.ref, *sample.sources)

        imgs, Ks, Es, ref_cam = [], [], [], None
        ref_path, hw0 = None, None
        for vid in view_ids:
            path = self._image_path(sample, vid)
            img = read_image(path)
            if hw0 is None:
                ref_path, hw0 = path, img.shape[:2]
            elif img.shape[:2] != hw0:
                raise ValueError(f"images of one sample differ in size: {ref_path} is {hw0[0]}x{hw0[1]} (HxW) "
                                 f"but {path} is {img.shape[0]}x{img.shape[1]}")
            cam = read_cam(self._cam_path(sample, vid))
            ref_cam = cam if ref_cam is None else ref_cam
            imgs.append(img)
            Ks.append(self._intrinsic(cam, hw0))
            Es.append(cam.extrinsic)
        K = np.stack(Ks).astype(np.float64)
        E = np.stack(Es).astype(np.float64)
        images = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous()  # (V, 3, H0, W0)

        # Ground truth, brought to the stored image size first.
        gt = mask = None
        depth_path = self._depth_path(sample)
        if depth_path is not None:
            gt = read_pfm(depth_path)
            if gt.ndim == 3:
                gt = gt[..., 0]
            gt = _nearest_resize(gt, hw0)
            mask = np.isfinite(gt) & (gt > 0)
            gt = np.where(np.isfinite(gt), gt, 0.0)
            mask_path = self._mask_path(sample)
            if mask_path is not None and mask_path.is_file():
                m = read_image(mask_path)[..., 0]
                mask &= _nearest_resize(m, hw0) > 0.5
            rng = self._valid_range(ref_cam)
            if rng is not None:
                mask &= (gt >= rng[0]) & (gt <= rng[1])

        # Resize.
        H, W = hw0
        if self.image_size is not None and tuple(self.image_size) != (H, W):
            h, w = self.image_size
            images = resize_images(images, (h, w)).clamp(0.0, 1.0)
            K = np.stack([_scale_intrinsic(k, w / W, h / H) for k in K])
            if gt is not None:
                gt, mask = _nearest_resize(gt, (h, w)), _nearest_resize(mask, (h, w))
            H, W = h, w

        # Centre-crop to multiples of divisible_by.
        d = self.divisible_by
        Hc, Wc = H // d * d, W // d * d
        if Hc == 0 or Wc == 0:
            raise ValueError(f"{ref_path}: image of {H}x{W} (HxW, after resizing) is smaller than "
                             f"divisible_by={d}")
        if (Hc, Wc) != (H, W):
            top, left = (H - Hc) // 2, (W - Wc) // 2
            images = images[:, :, top:top + Hc, left:left + Wc]
            K = K.copy()
            K[:, 0, 2] -= left
            K[:, 1, 2] -= top
            if gt is not None:
                gt, mask = gt[top:top + Hc, left:left + Wc], mask[top:top + Hc, left:left + Wc]
            H, W = Hc, Wc
        req = 2 ** (self.stages - 1) if self.layout == "cascade" else 4
        if H % req or W % req:
            what = f"{self.stages} cascade stages" if self.layout == "cascade" else "the projection layout"
            raise ValueError(f"{ref_path}: image of {H}x{W} (HxW, after resizing and cropping) is not divisible "
                             f"by {req}, which {what} need(s); choose image_size or divisible_by accordingly")

        out: dict = {"imgs": images.contiguous().float()}
        cams = proj_matrices_for(self.layout, torch.from_numpy(K), torch.from_numpy(E), self.stages)
        out["proj_matrices"] = {k: v.float() for k, v in cams.items()} if self.layout == "cascade" else cams.float()
        steps = np.arange(self.num_depth, dtype=np.float64)
        out["depth_values"] = _f32(ref_cam.depth_min + steps * ref_cam.depth_interval * self.interval_scale)
        out["intrinsics"] = _f32(K)
        out["extrinsics"] = _f32(E)
        if gt is not None:
            mask = mask.astype(np.float32)
            if self.layout == "cascade":
                factors = stage_factors(self.stages)
                out["depth"] = {k: _f32(gt[::f, ::f]) for k, f in factors.items()}
                out["mask"] = {k: _f32(mask[::f, ::f]) for k, f in factors.items()}
            else:
                out["depth"], out["mask"] = _f32(gt[::4, ::4]), _f32(mask[::4, ::4])
        out["scene"] = sample.scene
        out["ref_view"] = int(sample.ref)
        out["view_ids"] = torch.tensor(view_ids, dtype=torch.long)
        out.update(self._extra_keys(sample))
        return out


# ----------------------------------------------------------------------------------------------- layouts
def _folder_image(folder: Path, vid: int) -> Path:
    """``folder/{vid:08}.jpg``, else ``.png``; FileNotFoundError naming both when neither exists."""
    jpg = folder / f"{vid:08d}.jpg"
    if jpg.is_file():
        return jpg
    png = jpg.with_suffix(".png")
    if png.is_file():
        return png
    raise FileNotFoundError(f"missing image: {jpg} (nor {png.name})")


class FolderDataset(MVSDataset):
    """A plain folder of scenes, the layout COLMAP-to-MVSNet converters write.

    ``root/scene/images/{vid:08}.jpg`` (or ``.png``), ``root/scene/cams/{vid:08}_cam.txt`` (K for the image's
    own resolution), ``root/scene/pair.txt``, and optionally ground truth ``root/scene/depths/{vid:08}.pfm``.
    Scenes are the sub-folders holding an ``images`` folder. Ground truth is returned when every scene has a
    ``depths`` folder (then each reference view needs its PFM); keys stay the same for every item.

    Args:
        root: the folder of scenes.
        **kwargs: the options of :class:`MVSDataset`.
    """

    expects = "root/SCENE/images/{vid:08}.jpg|png, root/SCENE/cams/{vid:08}_cam.txt, root/SCENE/pair.txt"

    def __init__(self, root: PathLike, **kwargs) -> None:
        super().__init__(root, **kwargs)

    def _discover_scenes(self) -> list[str]:
        return [p.name for p in _sorted_dirs(self.root) if (p / "images").is_dir()]

    def _scene_dir(self, scene: str) -> Path:
        return self.root / scene

    def _setup(self) -> None:
        has = [(self._scene_dir(s) / "depths").is_dir() for s in self.scenes]
        self._has_depth = bool(has) and all(has)
        if any(has) and not all(has):
            missing = [s for s, h in zip(self.scenes, has) if not h]
            warnings.warn(f"{self.root}: scenes {missing} have no 'depths' folder; no ground truth is returned "
                          "for any scene (so that every item has the same keys)", stacklevel=3)

    def _pair_path(self, scene: str) -> Path:
        return self._scene_dir(scene) / "pair.txt"

    def _image_path(self, sample: _Sample, vid: int) -> Path:
        return _folder_image(self._scene_dir(sample.scene) / "images", vid)

    def _cam_path(self, sample: _Sample, vid: int) -> Path:
        return self._scene_dir(sample.scene) / "cams" / f"{vid:08d}_cam.txt"

    def _depth_path(self, sample: _Sample) -> Path | None:
        if not self._has_depth:
            return None
        return self._scene_dir(sample.scene) / "depths" / f"{sample.ref:08d}.pfm"


class DTUTestDataset(FolderDataset):
    """The DTU test tree: ``scanN/images/{vid:08}.jpg``, ``scanN/cams/{vid:08}_cam.txt``, ``scanN/pair.txt``.

    The layout of :class:`FolderDataset`; by default the scenes are the folders named ``scan*``.

    Args:
        root: the folder holding ``scan1``, ``scan4``, ...
        **kwargs: the options of :class:`MVSDataset`.
    """

    expects = "root/scanN/images/{vid:08}.jpg, root/scanN/cams/{vid:08}_cam.txt, root/scanN/pair.txt"

    def _discover_scenes(self) -> list[str]:
        return [p.name for p in _sorted_dirs(self.root, "scan*")]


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
        **kwargs: the options of :class:`MVSDataset`; ``scenes`` are ``scanN`` names (default: every
            ``Rectified/scan*_train``).
    """

    expects = ("root/Cameras/train/{vid:08}_cam.txt, root/Cameras/pair.txt, "
               "root/Rectified/scanN_train/rect_{vid+1:03}_{light}_r5000.png, "
               "root/Depths/scanN_train/depth_map_{vid:04}.pfm")

    def __init__(self, root: PathLike, lights: Iterable[int] = range(7), **kwargs) -> None:
        if isinstance(lights, (int, np.integer)):
            lights = [lights]
        self.lights = tuple(_check_int("lights entry", v, 0) for v in lights)
        if not self.lights:
            raise ValueError("lights must name at least one light index (DTU has 0..6)")
        super().__init__(root, **kwargs)

    @staticmethod
    def _scan(scene: str) -> str:
        return scene[: -len("_train")] if scene.endswith("_train") else scene

    def _discover_scenes(self) -> list[str]:
        return [self._scan(p.name) for p in _sorted_dirs(self.root / "Rectified", "scan*_train")]

    def _scene_dir(self, scene: str) -> Path:
        return self.root / "Rectified" / f"{self._scan(scene)}_train"

    def _pair_path(self, scene: str) -> Path:
        return self.root / "Cameras" / "pair.txt"

    def _scene_samples(self, scene: str, entries: list[tuple[int, tuple[int, ...]]]) -> list[_Sample]:
        return [_Sample(self._scan(scene), ref, sources, light) for light in self.lights for ref, sources in entries]

    def _image_path(self, sample: _Sample, vid: int) -> Path:
        return self._scene_dir(sample.scene) / f"rect_{vid + 1:03d}_{sample.light}_r5000.png"

    def _cam_path(self, sample: _Sample, vid: int) -> Path:
        return self.root / "Cameras" / "train" / f"{vid:08d}_cam.txt"

    def _depth_path(self, sample: _Sample) -> Path:
        return self.root / "Depths" / f"{sample.scene}_train" / f"depth_map_{sample.ref:04d}.pfm"

    def _mask_path(self, sample: _Sample) -> Path:
        return self.root / "Depths" / f"{sample.scene}_train" / f"depth_visual_{sample.ref:04d}.png"

    def _intrinsic(self, cam: Camera, image_hw: tuple[int, int]) -> np.ndarray:
        return _scale_intrinsic(cam.intrinsic, 4.0, 4.0)

    def _extra_keys(self, sample: _Sample) -> dict:
        return {"light": int(sample.light)}


class BlendedMVSDataset(MVSDataset):
    """BlendedMVS (low-res): ``root/scene/blended_images/{vid:08}.jpg``, ``root/scene/cams/{vid:08}_cam.txt``,
    ``root/scene/cams/pair.txt``, ``root/scene/rendered_depth_maps/{vid:08}.pfm``.

    The ``*_masked.jpg`` images are not used. Cam files may end their depth line with ``num_depth depth_max``;
    where ``depth_max`` is given, ``mask`` also requires ``depth_min <= gt <= depth_max`` (reference cam).
    Scenes are the sub-folders holding a ``blended_images`` folder.

    Args:
        root: the folder of scenes.
        **kwargs: the options of :class:`MVSDataset`.
    """

    expects = ("root/SCENE/blended_images/{vid:08}.jpg, root/SCENE/cams/{vid:08}_cam.txt, root/SCENE/cams/pair.txt, "
               "root/SCENE/rendered_depth_maps/{vid:08}.pfm")

    def __init__(self, root: PathLike, **kwargs) -> None:
        super().__init__(root, **kwargs)

    def _discover_scenes(self) -> list[str]:
        return [p.name for p in _sorted_dirs(self.root) if (p / "blended_images").is_dir()]

    def _scene_dir(self, scene: str) -> Path:
        return self.root / scene

    def _pair_path(self, scene: str) -> Path:
        return self._scene_dir(scene) / "cams" / "pair.txt"

    def _image_path(self, sample: _Sample, vid: int) -> Path:
        return self._scene_dir(sample.scene) / "blended_images" / f"{vid:08d}.jpg"

    def _cam_path(self, sample: _Sample, vid: int) -> Path:
        return self._scene_dir(sample.scene) / "cams" / f"{vid:08d}_cam.txt"

    def _depth_path(self, sample: _Sample) -> Path:
        return self._scene_dir(sample.scene) / "rendered_depth_maps" / f"{sample.ref:08d}.pfm"

    def _valid_range(self, cam: Camera) -> tuple[float, float] | None:
        return None if cam.depth_max is None else (cam.depth_min, cam.depth_max)


# ----------------------------------------------------------------------------------------------- detection
_LAYOUTS: dict[str, type[MVSDataset]] = {
    "dtu_train": DTUTrainDataset,
    "blendedmvs": BlendedMVSDataset,
    "folder": FolderDataset,
}


def detect_layout(root: PathLike) -> str:
    """Which layout a dataset folder has, by looking at its files.

    Args:
        root: the dataset folder.

    Returns:
        ``"dtu_train"`` (``root/Cameras`` and ``root/Rectified``), ``"blendedmvs"`` (a scene folder holding
        ``blended_images``) or ``"folder"`` (a scene folder holding ``images``; the DTU test tree is one).

    Raises:
        FileNotFoundError: ``root`` is not a folder.
        ValueError: none of the layouts matches; the message lists what each expects.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root is not a folder: {root}")
    if (root / "Cameras").is_dir() and (root / "Rectified").is_dir():
        return "dtu_train"
    subs = _sorted_dirs(root)
    if any((p / "blended_images").is_dir() for p in subs):
        return "blendedmvs"
    if any((p / "images").is_dir() for p in subs):
        return "folder"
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
    """Build the dataset class of ``root``'s layout (:func:`detect_layout`).

    Args:
        root: the dataset folder.
        **kwargs: passed to the class (the options of :class:`MVSDataset`; ``lights`` for DTU training).

    Returns:
        a :class:`DTUTrainDataset`, :class:`BlendedMVSDataset` or :class:`FolderDataset`.
    """
    return _LAYOUTS[detect_layout(root)](root, **kwargs)
