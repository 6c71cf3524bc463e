"""What ``mvstta eval`` writes per sample: the public per-scene layout (`mvstta.data.outputs`) and its
pictures in ``OUT/<scene>/vis`` (inside the scene folder, so that the public fusion script, which takes every
folder of OUT for a scene, reads only scenes)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..adapters import auto_adapter
from ..data import ground_truth
from ..data.io import Camera
from ..data.outputs import (
    CAMS,
    CONFIDENCE,
    DEPTH,
    GT,
    IMAGES,
    PAIR,
    ViewOutput,
    view_paths,
    write_scene_pairs,
    write_view,
)
from ..geometry.cameras import resize_images
from ..models._common import photometric_confidence
from ..models.registry import get_backbone
from ._errors import CLIError

VIS = "vis"
#: the per-sample files under OUT and what fusion made of them (what --overwrite removes)
PER_SAMPLE = (f"*/{DEPTH}/*.pfm", f"*/{CONFIDENCE}/*.pfm", f"*/{CAMS}/*_cam.txt", f"*/{IMAGES}/*.jpg",
              f"*/{GT}/*.pfm", f"*/{PAIR}", f"*/{VIS}/*.png", "*.ply", "fusion.json")
NO_CONFIDENCE = ("the model's output has neither 'photometric_confidence' nor 'prob_volume': no confidence maps "
                 "are written, and fusion needs --min-confidence 0")


def confidence_of(pred: dict, size: tuple[int, int]) -> Tensor | None:
    """The confidence ``(B, h, w)`` of the returned prediction at the depth map's ``size``: the model's
    ``photometric_confidence``, else the probability mass around the expected hypothesis of its ``prob_volume``
    (the public MVSNet's); ``None`` where it has neither."""
    conf = pred.get("photometric_confidence")
    if conf is None and isinstance(pred.get("prob_volume"), Tensor) and pred["prob_volume"].dim() == 4:
        conf = photometric_confidence(pred["prob_volume"].detach())
    if conf is None:
        return None
    conf = conf.detach().float()
    if conf.dim() == 4 and conf.shape[1] == 1:
        conf = conf[:, 0]
    if tuple(conf.shape[-2:]) != size:
        conf = F.interpolate(conf[:, None], size=size, mode="nearest")[:, 0]
    return conf


def view_output(pred: dict, batch: dict, backbone: str, view: int) -> ViewOutput:
    """The returned prediction of a one-sample ``batch`` as the layout's view: its depth and confidence, the depth
    map's camera (K at its resolution, from the cameras the model was given), the reference image at its size, and
    the ground truth there (0 where none) where the batch has it."""
    depth = pred["depth"].detach()[0].float()
    size = tuple(depth.shape)
    proj = batch["proj_matrices"]
    adapter = get_backbone(backbone).adapter() or auto_adapter(proj)
    target = adapter.photo_targets({**pred, "depth": pred["depth"].detach()}, proj)[0]
    K, E = target.intrinsics[0, 0].double().cpu().numpy(), target.extrinsics[0, 0].double().cpu().numpy()
    hyp = batch["depth_values"][0].double().cpu()
    hyp = hyp.reshape(hyp.shape[0], -1)[:, 0] if hyp.dim() > 1 else hyp
    camera = Camera(E, K, float(hyp[0]), float((hyp[-1] - hyp[0]) / max(len(hyp) - 1, 1)), len(hyp), float(hyp[-1]))
    image = resize_images(batch["imgs"][:, 0].float(), size)[0].permute(1, 2, 0).cpu().numpy()
    conf = confidence_of(pred, size)
    gt_at = None
    if "depth" in batch:
        gt, mask = ground_truth(batch)
        gt_at = _at(gt[0].float(), size)
        valid = _at(mask[0].float(), size) > 0.5
        gt_at = torch.where(valid, gt_at, torch.zeros_like(gt_at)).cpu().numpy()
    return ViewOutput(view, depth.cpu().numpy(), None if conf is None else conf[0].cpu().numpy(), camera,
                      np.clip(image, 0, 1), gt_at)


def write_sample(out: Path, row: dict, pred: dict, batch: dict, backbone: str, pictures: bool = True) -> bool:
    """The sample's view in ``OUT/<scene>/`` (`view_output`) and, with ``pictures``, its picture in
    ``OUT/<scene>/vis``; returns whether a confidence was written."""
    view = view_output(pred, batch, backbone, int(row["ref_view"]))
    write_view(out / row["scene"], view)
    if pictures and "depth" in batch:
        gt, mask = ground_truth(batch)
        _write_pictures(out, row, view, gt[0].float().cpu().numpy(), (mask[0] > 0.5).cpu().numpy())
    elif pictures:
        _write_pictures_without_gt(out, row, view)
    return view.confidence is not None


def _at(x: Tensor, size: tuple[int, int]) -> Tensor:
    """``(h, w)`` ``x`` at ``size`` by nearest neighbour."""
    return x if tuple(x.shape) == size else F.interpolate(x[None, None], size=size, mode="nearest")[0, 0]


def warn_without_confidence() -> None:
    warnings.warn(NO_CONFIDENCE, stacklevel=2)


def write_pairs(out: Path, ds, rows: list[dict]) -> None:
    """Each scene's ``pair.txt``: the reference views written, each with the dataset's source views among them."""
    scenes: dict[str, list[int]] = {}
    for r in rows:
        if "error" not in r and depth_file(out, r["scene"], r["ref_view"]).is_file():
            scenes.setdefault(r["scene"], []).append(int(r["ref_view"]))
    for scene, views in scenes.items():
        write_scene_pairs(out / scene, ds.pairs(scene), views)


def _write_pictures(out: Path, row: dict, view: ViewOutput, gt: np.ndarray, valid: np.ndarray) -> Path:
    """``OUT/<scene>/vis/<view>.png``: the reference image, the depth, the ground truth (one colour bar, in the
    cam files' depth units) and the relative error in percent, at the ground truth's resolution, with the sample's
    metrics in the title."""
    from . import _figures as fig_

    depth = _at(torch.from_numpy(view.depth), gt.shape).numpy()
    g = gt[valid] if valid.any() else depth[np.isfinite(depth)].reshape(-1)
    lo, hi = (float(g.min()), float(g.max())) if g.size else (0.0, 1.0)
    h, w = gt.shape
    fig, axes = fig_.figure(1, 4, (3.2, 3.2 * h / w + 0.4))
    fig_.image_panel(axes[0][0], view.image, f"reference image (view {row['ref_view']})")
    im = fig_.depth_panel(axes[0][1], depth, lo, hi, "depth")
    fig_.depth_panel(axes[0][2], gt, lo, hi, "ground truth (grey: none)", valid)
    fig_.colour_bar(fig, im, axes[0][1:3], "depth (cam-file units)")
    err = fig_.error_panel(axes[0][3], fig_.relative_error(depth, gt, valid), 10.0, "relative error")
    fig_.colour_bar(fig, err, axes[0][3], "|depth - gt| / gt (%)")
    metrics = (f": rel {row['rel']:.2f} %, tau 1.03 {row['tau_1.03']:.1f} %" if row.get("rel") == row.get("rel")
               else ": no ground truth")
    fig.suptitle(f"{row['scene']} view {row['ref_view']}{metrics}", fontsize=11)
    return fig_.save(fig, out / row["scene"] / VIS / f"{row['ref_view']:08d}.png")


def _write_pictures_without_gt(out: Path, row: dict, view: ViewOutput) -> Path:
    """``OUT/<scene>/vis/<view>.png`` for a sample without ground truth: the reference image, the depth (between
    its own 2nd and 98th percentiles, in the cam files' units) and, where the model gives one, the confidence."""
    from . import _figures as fig_

    depth = view.depth
    finite = depth[np.isfinite(depth) & (depth > 0)]
    lo, hi = (float(np.percentile(finite, 2)), float(np.percentile(finite, 98))) if finite.size else (0.0, 1.0)
    h, w = depth.shape
    panels = 2 if view.confidence is None else 3
    fig, axes = fig_.figure(1, panels, (3.2, 3.2 * h / w + 0.4))
    fig_.image_panel(axes[0][0], view.image, f"reference image (view {row['ref_view']})")
    im = fig_.depth_panel(axes[0][1], depth, lo, hi if hi > lo else lo + 1.0, "depth")
    fig_.colour_bar(fig, im, axes[0][1], "depth (cam-file units)")
    if view.confidence is not None:
        conf = fig_.error_panel(axes[0][2], view.confidence, 1.0, "confidence", cmap=fig_.CONFIDENCE_MAP)
        fig_.colour_bar(fig, conf, axes[0][2], "confidence (0 to 1)")
    fig.suptitle(f"{row['scene']} view {row['ref_view']}: no ground truth", fontsize=11)
    return fig_.save(fig, out / row["scene"] / VIS / f"{row['ref_view']:08d}.png")


def depth_file(out: Path, scene: str, ref: int) -> Path:
    """Where eval writes the depth map of ``scene``'s reference view ``ref`` (the layout's `view_paths`)."""
    return view_paths(out / scene, int(ref))["depth"]


def check_complete(out: Path, record, samples: list[dict], no_files: bool) -> None:
    """Before the summaries that call the run complete: every sample's depth map and the record's header are there
    (a folder changed or removed during the run is said, not written over with "complete")."""
    lost = [] if no_files else [s for s in samples if not depth_file(out, s["scene"], s["ref_view"]).is_file()]
    if lost:
        raise CLIError(f"{depth_file(out, lost[0]['scene'], lost[0]['ref_view'])} is missing although its sample "
                       f"is recorded ({len(lost)} of {len(samples)} samples): was {out} changed during the run? "
                       "--resume runs them again")
    if not record.intact():
        raise CLIError(f"{record.path} lost its header during the run (was {out} removed while it ran?); the results "
                       "cannot be trusted: start again with --overwrite")
