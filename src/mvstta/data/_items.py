"""Reading one dataset item (private): views and cameras, ground truth, resizing, cropping, the batch dict.

Each step takes and returns an `Item` (the views of one sample at their current size); `pack`
turns it into the batch dict described in `mvstta.data.datasets`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..geometry.cameras import proj_matrices_for, resize_images, scale_intrinsics, stage_factors
from ._layouts import FileLayout, Sample
from .io import Camera, MVSFormatError, read_cam, read_image, read_pfm

__all__ = ["Item", "check_divisible", "crop", "pack", "read_ground_truth", "read_views", "resize"]


@dataclass(frozen=True)
class Item:
    """The views of one sample, at their current size ``(H, W)``.

    Attributes:
        images: ``(V, 3, H, W)`` float32 in [0, 1], the reference first.
        K: ``(V, 3, 3)`` float64 intrinsics at ``(H, W)``.
        E: ``(V, 4, 4)`` float64 world-to-camera extrinsics.
        ref_cam: the reference view's cam file (depth range).
        ref_path: the reference image's file, for messages.
        depth: ``(H, W)`` ground-truth depth (0 where not finite), or ``None``.
        mask: ``(H, W)`` bool validity of ``depth``, or ``None``.
    """

    images: Tensor
    K: Tensor
    E: Tensor
    ref_cam: Camera
    ref_path: Path
    depth: np.ndarray | None = None
    mask: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.images.shape[-2:])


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


def _f32(x: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def read_views(files: FileLayout, root: Path, sample: Sample) -> Item:
    """Images and cameras of the reference and source views, as stored (K times ``files.intrinsic_scale``).

    Raises:
        FileNotFoundError: an image or cam file is missing.
        ValueError: the images differ in size.
    """
    imgs, Ks, Es, cams = [], [], [], []
    for vid in (sample.ref, *sample.sources):
        path = files.image_path(root, sample, vid)
        img = read_image(path)
        if not imgs:
            ref_path, hw0 = path, img.shape[:2]
        elif img.shape[:2] != hw0:
            raise ValueError(f"images of one sample differ in size: {ref_path} is {hw0[0]}x{hw0[1]} (HxW) "
                             f"but {path} is {img.shape[0]}x{img.shape[1]}")
        cams.append(read_cam(files.path(root, files.cam, sample, vid)))
        imgs.append(img)
        Ks.append(cams[-1].intrinsic)
        Es.append(cams[-1].extrinsic)
    K = torch.from_numpy(np.stack(Ks).astype(np.float64))
    s = files.intrinsic_scale
    return Item(images=torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous(),
                K=K if s == 1 else scale_intrinsics(K, s, s),
                E=torch.from_numpy(np.stack(Es).astype(np.float64)), ref_cam=cams[0], ref_path=ref_path)


def input_files(files: FileLayout, root: Path, sample: Sample, ground_truth: bool) -> list[Path]:
    """The files a sample reads: each view's image and cam, the scene's pair file and, with ``ground_truth``,
    the reference view's depth and mask files that exist."""
    paths = [files.pair_path(root, sample.scene)]
    for vid in (sample.ref, *sample.sources):
        paths += [files.image_path(root, sample, vid), files.path(root, files.cam, sample, vid)]
    templates = (files.depth_raw, files.mask_raw, files.depth, files.mask) if ground_truth else ()
    return paths + [p for p in (files.path(root, t, sample) for t in templates if t) if p.is_file()]


def header_shape(path: Path) -> tuple[int, int] | None:
    """``(H, W)`` of an image from its header (the pixels are not decoded); ``None`` where it cannot be read."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return im.height, im.width
    except Exception:  # noqa: BLE001 (an unreadable header: the reader names the file later)
        return None


def read_ground_truth(files: FileLayout, root: Path, sample: Sample, item: Item) -> Item:
    """``item`` with the reference view's depth and mask at the image size: the full-resolution files where the
    layout has them and they exist (subsampled and centre-cropped, `FileLayout`), otherwise the depth
    file brought to the image size by nearest neighbour (with a note, once per tree, where full-resolution
    ground truth was expected).

    The mask is ``depth > 0`` and finite, and where the layout says so, inside the mask image and the
    reference cam's ``[depth_min, depth_max]``.
    """
    hw = item.size
    raw = files.path(root, files.depth_raw, sample) if files.depth_raw else None
    if raw is not None and raw.is_file():
        gt = _raw(read_pfm(raw), files.raw_step, hw, raw)
        mask_path, mask_fit = files.path(root, files.mask_raw, sample), lambda m, p: _raw(m, files.raw_step, hw, p)
    else:
        if raw is not None:
            _note_once(root, f"{root}: no full-resolution ground truth ({raw} and the like are absent); using "
                             f"{files.depth.split('/')[0]}/ brought to the image size by nearest neighbour")
        path = files.path(root, files.depth, sample)
        gt = _nearest_resize(_one_depth_map(read_pfm(path), hw, path), hw)
        mask_path = files.path(root, files.mask, sample) if files.mask else None
        mask_fit = lambda m, p: _nearest_resize(m, hw)  # noqa: E731
    mask = np.isfinite(gt) & (gt > 0)
    gt = np.where(np.isfinite(gt), gt, 0.0)
    if mask_path is not None and mask_path.is_file():
        mask &= mask_fit(read_image(mask_path)[..., 0], mask_path) > MASK_THRESHOLD
    cam = item.ref_cam
    if files.cam_depth_range and cam.depth_max is not None:
        mask &= (gt >= cam.depth_min) & (gt <= cam.depth_max)
    return replace(item, depth=gt, mask=mask)


#: the largest factor by which a ground-truth depth map may be smaller than its image (DTU's training depth maps
#: are a quarter of the images)
MAX_GT_FACTOR = 8


def _one_depth_map(gt: np.ndarray, hw: tuple[int, int], path: Path) -> np.ndarray:
    """``gt`` if it is a one-channel depth map of the image's shape or the same shape smaller by a factor of at most
    `MAX_GT_FACTOR`; an `MVSFormatError` naming the file otherwise (a colour PFM, a map of another
    aspect ratio, a map too small to be this image's)."""
    if gt.ndim != 2:
        raise MVSFormatError(path, f"a depth map must have one channel, got {gt.shape[2]} (a colour PFM)")
    (gh, gw), (h, w) = gt.shape, hw
    fy, fx = h / gh, w / gw
    if abs(fy - fx) > 0.02 * max(fy, fx) + 1.0 / min(gh, gw) or max(fy, fx) > MAX_GT_FACTOR or min(fy, fx) < 1:
        raise MVSFormatError(path, f"the depth map is {gw}x{gh} (WxH) but its image is {w}x{h}: ground truth must "
                                   f"have the image's size, or that size divided by a factor of at most "
                                   f"{MAX_GT_FACTOR}")
    return gt


def _raw(a: np.ndarray, step: int, hw: tuple[int, int], path: Path) -> np.ndarray:
    """Every ``step``-th pixel of a full-resolution map, centre-cropped to ``hw``."""
    if a.ndim == 3:
        raise MVSFormatError(path, f"a depth map must have one channel, got {a.shape[2]} (a colour PFM)")
    a = a[::step, ::step]
    h, w = hw
    if a.shape[0] < h or a.shape[1] < w:
        raise ValueError(f"{path}: {a.shape[0] * step}x{a.shape[1] * step} full-resolution ground truth is "
                         f"smaller than the images ({h}x{w}) after taking every {step}th pixel")
    top, left = (a.shape[0] - h) // 2, (a.shape[1] - w) // 2
    return a[top:top + h, left:left + w]


_NOTED: set[str] = set()


def _note_once(root: Path, message: str) -> None:
    if str(root) not in _NOTED:
        _NOTED.add(str(root))
        warnings.warn(message, stacklevel=4)


def resize(item: Item, size: tuple[int, int] | None) -> Item:
    """``item`` resized to ``size = (h, w)`` (bilinear images, K's rows scaled by ``w / W`` and ``h / H``,
    nearest-neighbour ground truth); unchanged where ``size`` is ``None`` or the current size."""
    H, W = item.size
    if size is None or tuple(size) == (H, W):
        return item
    h, w = size
    gt = {} if item.depth is None else {"depth": _nearest_resize(item.depth, (h, w)),
                                        "mask": _nearest_resize(item.mask, (h, w))}
    return replace(item, images=resize_images(item.images, (h, w)).clamp(0.0, 1.0),
                   K=scale_intrinsics(item.K, w / W, h / H), **gt)


def crop(item: Item, divisible_by: int) -> Item:
    """``item`` centre-cropped to multiples of ``divisible_by`` (``cx``, ``cy`` shifted by the offset).

    Raises:
        ValueError: the image is smaller than ``divisible_by``.
    """
    H, W = item.size
    d = divisible_by
    Hc, Wc = H // d * d, W // d * d
    if Hc == 0 or Wc == 0:
        raise ValueError(f"{item.ref_path}: image of {H}x{W} (HxW, after resizing) is smaller than "
                         f"divisible_by={d}")
    if (Hc, Wc) == (H, W):
        return item
    top, left = (H - Hc) // 2, (W - Wc) // 2
    K = item.K.clone()
    K[:, 0, 2] -= left
    K[:, 1, 2] -= top
    rows, cols = slice(top, top + Hc), slice(left, left + Wc)
    gt = {} if item.depth is None else {"depth": item.depth[rows, cols], "mask": item.mask[rows, cols]}
    return replace(item, images=item.images[:, :, rows, cols], K=K, **gt)


def check_divisible(item: Item, layout: str, stages: int) -> None:
    """Raise ValueError where the size is not divisible by what the camera layout needs (``2 ** (stages - 1)``
    for the cascade, 4 for the projection layout)."""
    H, W = item.size
    req = 2 ** (stages - 1) if layout == "cascade" else 4
    if H % req or W % req:
        what = f"{stages} cascade stages" if layout == "cascade" else "the projection layout"
        raise ValueError(f"{item.ref_path}: image of {H}x{W} (HxW, after resizing and cropping) is not divisible "
                         f"by {req}, which {what} need(s); choose image_size or divisible_by accordingly")


#: a mask image's pixel counts where it is above 10 (of 255), as the public MVSNet / CasMVSNet loaders
#: threshold ``depth_visual`` images (anti-aliased edges count)
MASK_THRESHOLD = 10.0 / 255.0


def depth_hypotheses(cam: Camera, num_depth: int, interval_scale: float, span_cam_range: bool) -> np.ndarray:
    """``num_depth`` hypotheses from the reference cam: ``depth_min + k * depth_interval * interval_scale``
    (the MVSNet DTU protocol), or, with ``span_cam_range`` and a cam that gives ``depth_max`` (BlendedMVS),
    ``depth_min + k * (depth_max - depth_min) / num_depth`` so that the planes span the cam's own range whatever
    ``num_depth`` is (as the original MVSNet code trains on BlendedMVS; ``interval_scale`` unused)."""
    steps = np.arange(num_depth, dtype=np.float64)
    if span_cam_range and cam.depth_max is not None:
        return cam.depth_min + steps * (cam.depth_max - cam.depth_min) / num_depth
    return cam.depth_min + steps * cam.depth_interval * interval_scale


def pack(item: Item, sample: Sample, *, layout: str, stages: int, num_depth: int, interval_scale: float,
         span_cam_range: bool = False) -> dict:
    """The batch dict of ``item`` (keys and shapes in `mvstta.data.datasets`)."""
    out: dict = {"imgs": item.images.contiguous().float()}
    cams = proj_matrices_for(layout, item.K, item.E, stages)
    out["proj_matrices"] = {k: v.float() for k, v in cams.items()} if layout == "cascade" else cams.float()
    out["depth_values"] = _f32(depth_hypotheses(item.ref_cam, num_depth, interval_scale, span_cam_range))
    out["intrinsics"] = item.K.float().contiguous()
    out["extrinsics"] = item.E.float().contiguous()
    if item.depth is not None:
        gt, mask = item.depth, item.mask.astype(np.float32)
        if layout == "cascade":
            factors = stage_factors(stages)
            out["depth"] = {k: _f32(gt[::f, ::f]) for k, f in factors.items()}
            out["mask"] = {k: _f32(mask[::f, ::f]) for k, f in factors.items()}
        else:
            out["depth"], out["mask"] = _f32(gt[::4, ::4]), _f32(mask[::4, ::4])
    out["scene"] = sample.scene
    out["ref_view"] = int(sample.ref)
    out["view_ids"] = torch.tensor((sample.ref, *sample.sources), dtype=torch.long)
    if sample.light is not None:
        out["light"] = int(sample.light)
    return out
