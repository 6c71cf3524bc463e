"""``mvstta demo``: the shipped checkpoints on a procedural scene from a shifted domain."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

DEMO_PRESET = "lighting"
DEMO_SEED = 4242  # outside the seed ranges of the training, validation and test scenes
#: the fused clouds' filter: the public CasMVSNet's, with 3 agreeing source views (the scene has 5 per view)
DEMO_MIN_VIEWS = 3


def add_demo_parser(sub: argparse._SubParsersAction) -> None:
    from ._options import add_common

    p = sub.add_parser("demo", help="baseline vs MVS-TTA on a shifted-domain scene (no arguments needed)",
                       description="Runs the shipped supervised CasMVSNet (baseline), the same model wrapped in the "
                                   "two lines with the library's defaults (baseline + TTA), and the shipped "
                                   "meta-trained one adapting with its stored settings (MVS-TTA) on a procedural "
                                   f"scene of the '{DEMO_PRESET}' domain, prints their metrics and times, fuses each "
                                   "one's depth maps into a point cloud, and writes a figure.")
    p.add_argument("--out", default="mvstta_demo", help="folder for the figure and metrics (default: ./mvstta_demo)")
    p.add_argument("--preset", default=DEMO_PRESET, help=f"domain of the scene (default: {DEMO_PRESET})")
    add_common(p)
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from torch.utils.data import default_collate

    from ..data import FolderDataset, ground_truth, to_device
    from ..data.synthetic import PRESETS, render_scene, write_scene
    from ..losses import PhotometricConsistencyLoss
    from ..metrics import DepthMetricAccumulator
    from ..models.registry import load_checkpoint, predict, tta_config
    from ..tta import TTAWrapper
    from . import _dist
    from ._errors import CLIError
    from ._files import write_json
    from ._options import device_of
    from ._outputs import view_output
    from ._records import check_writable

    if _dist.world() > 1:
        raise CLIError("mvstta demo runs in one process (one scene, three models in turn): run it without torchrun",
                       quiet=not _dist.is_main())
    if args.preset not in PRESETS:
        raise CLIError(f"unknown preset {args.preset!r}; choose from {', '.join(PRESETS)}")
    check_writable(Path(args.out))
    device = device_of(args.device)
    torch.manual_seed(args.seed)
    try:
        base_model, base_ckpt = load_checkpoint("casmvsnet-cpu-baseline", map_location=device)
        meta_model, meta_ckpt = load_checkpoint("casmvsnet-cpu-meta", map_location=device)
    except (FileNotFoundError, ValueError) as e:
        raise CLIError(f"shipped checkpoint: {e}") from None
    try:
        tta_cfg = tta_config(meta_ckpt)
    except ValueError as e:
        raise CLIError(f"shipped meta checkpoint: {e}") from None
    if tta_cfg is None:
        raise CLIError("the shipped meta checkpoint has no recommended TTA settings ('tta')")
    cfg = base_ckpt["config"]
    h, w = cfg["image_size"] or (96, 128)
    views, photo = cfg["views"], tta_cfg.photo_views

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mvstta_demo_") as tmp:
        write_scene(render_scene(args.preset, seed=DEMO_SEED, views=views + photo + 2, height=h, width=w), tmp,
                    "scene")
        ds = FolderDataset(tmp, num_views=views, extra_views=photo, num_depth=cfg["num_depth"])
        items = [ds[i] for i in range(len(ds))]
        pairs = {ref: [v for v, _ in src] for ref, src in ds.pairs("scene").items()}
    print(f"scene: '{args.preset}' domain, {len(items)} reference views at {w}x{h} (WxH) "
          f"(rendered in {time.perf_counter() - t0:.1f}s)")
    tta = TTAWrapper.from_config(meta_model, tta_cfg)
    two_lines = TTAWrapper(base_model, PhotometricConsistencyLoss())  # the supervised model, the library's defaults
    names = ("baseline", "baseline + TTA", "MVS-TTA")
    accs = {name: DepthMetricAccumulator() for name in names}
    seconds = dict.fromkeys(names, 0.0)
    first, fused = {}, {name: {} for name in names}
    for i, item in enumerate(items):
        b = to_device(default_collate([item]), device)
        gt, mask = ground_truth(b)
        t = time.perf_counter()
        base = predict(base_model, base_ckpt["backbone"], b, views)
        seconds["baseline"] += time.perf_counter() - t
        t = time.perf_counter()
        plain = two_lines(b["imgs"][:, :views], _views(b["proj_matrices"], views), b["depth_values"])
        seconds["baseline + TTA"] += time.perf_counter() - t
        t = time.perf_counter()
        per_scene = {"scene": "scene"} if tta_cfg.scene_samples is not None else {}  # one scene, many views
        full = tta(b["imgs"], b["proj_matrices"], b["depth_values"], **per_scene)
        seconds["MVS-TTA"] += time.perf_counter() - t
        for name, pred in zip(names, (base, plain, full)):
            fused[name][int(item["ref_view"])] = view_output(pred, b, base_ckpt["backbone"], int(item["ref_view"]))
        depths = {name: pred["depth"] for name, pred in zip(names, (base, plain, full))}
        for name in names:
            accs[name].update(depths[name], gt, mask)
        if i == 0:
            first = {"img": b["imgs"][0, 0].permute(1, 2, 0).cpu().numpy(), "gt": gt[0].cpu().numpy(),
                     "valid": (mask[0] > 0.5).cpu().numpy(),
                     **{name: d[0].detach().cpu().numpy() for name, d in depths.items()}}

    rows = {}
    print(f"\n{'':16s}{'rel':>8s}{'tau_1.03':>10s}{'tau_1.10':>10s}{'s/sample':>10s}")
    for name, acc in accs.items():
        m = acc.compute()
        rows[name] = {**m, "seconds_per_sample": seconds[name] / len(items)}
        print(f"{name:16s}{m['rel']:8.3f}{m['tau_1.03']:10.2f}{m['tau_1.10']:10.2f}{rows[name]['seconds_per_sample']:10.3f}")
    where = (f" on each of the scene's first {tta_cfg.scene_samples} views, whose parameters the other views reuse"
             if tta_cfg.scene_samples is not None else " per view")
    what = "all parameters" if tta_cfg.params is None else f"the parameters matching {tta_cfg.params!r}"
    print("\nbaseline: supervised CasMVSNet (CPU size); baseline + TTA: the same model in the two lines, "
          f"TTAWrapper(model, PhotometricConsistencyLoss()), adapting {two_lines.plan.config.params} on "
          f"{two_lines.plan.config.photo_stages}'s loss ({views} views, as the baseline); MVS-TTA: meta-trained, "
          f"{tta.plan.config.steps_at(h)} adaptation "
          f"step(s) of {what}{where}, lr {tta_cfg.lr:g}"
          + (f", each at most {tta.plan.config.bound(h):.4f} of its tensor's norm at {h} rows"
             if tta_cfg.max_step is not None else "")
          + (", the steps' passes on oneDNN" if tta.runtime.onednn_forward
             else ", backward passes on oneDNN" if tta.runtime.onednn_backward else "")
          + ". One scene: docs/settings.md says what to expect, docs/records/ has the measurements with their "
          "spread.")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    clouds = _clouds(pairs, fused, names)
    for name in names:
        rows[name].update({k: v for k, v in clouds[name].items() if k != "image"})
    print(f"fused clouds (the public CasMVSNet filter, >= {DEMO_MIN_VIEWS} source views agreeing): "
          + "; ".join(f"{n} {clouds[n]['cloud_points']} points, {clouds[n]['cloud_within_1pct']:.1f} % within 1 % "
                      "of the true depth" for n in names))
    _figure(out / "demo.png", first, rows, clouds, names, args.preset)
    write_json(out / "demo.json", {"preset": args.preset, "seed": DEMO_SEED, "rows": rows, "tta": tta_cfg.to_dict(),
                                   "two_lines": two_lines.plan.config.to_dict()})
    print(f"wrote {out / 'demo.png'}")
    return 0


def _figure(path: Path, first: dict, rows: dict, clouds: dict, names: tuple[str, ...], preset: str) -> None:
    """``demo.png``: per method (columns) the first view's depth, its relative error and the fused cloud's point
    errors, beside the ground truth, the reference image and the ground truth's points; one colour bar a row."""
    from . import _figures as fig_

    g, v = first["gt"], first["valid"]
    lo, hi = float(g[v].min()), float(g[v].max())
    h, w = g.shape
    fig, axes = fig_.figure(3, 1 + len(names), (3.0, 3.0 * h / w + 0.45))
    im = fig_.depth_panel(axes[0][0], g, lo, hi, "ground truth (grey: none)", v)
    fig_.image_panel(axes[1][0], first["img"], "reference image")
    fig_.image_panel(axes[2][0], clouds["gt"], "ground-truth points")
    for c, name in enumerate(names, start=1):
        r = rows[name]
        fig_.depth_panel(axes[0][c], first[name], lo, hi, f"{name}: rel {r['rel']:.2f} %")
        err = fig_.error_panel(axes[1][c], fig_.relative_error(first[name], g, v), 10.0,
                               f"{name}: tau 1.03 {r['tau_1.03']:.1f} %")
        pts = fig_.error_panel(axes[2][c], clouds[name]["image"], 5.0,
                               f"{name}: {r['cloud_points']} points, {r['cloud_within_1pct']:.0f} % within 1 %")
    fig_.colour_bar(fig, im, axes[0], "depth (scene units)")
    fig_.colour_bar(fig, err, axes[1], "relative depth error (%)")
    fig_.colour_bar(fig, pts, axes[2], "point's relative depth error (%)")
    fig.suptitle(f"a '{preset}' scene, view 0 (rel and tau 1.03: mean over the scene's views); fused clouds seen "
                 "from view 0", fontsize=11)
    fig_.save(fig, path)


def _clouds(pairs: dict, fused: dict, names: tuple[str, ...]) -> dict:
    """Each method's depth maps fused into a cloud (`fuse_views`) and seen from view 0:
    ``{name: {cloud_points, cloud_within_1pct, image}}`` (``image``: each pixel's point's relative depth error in
    percent, NaN where none), and ``"gt"``: the ground truth's points in their colours."""
    import torch

    from ..fusion import FusionOptions, fuse_views, points_of
    from ._figures import cloud_image, cloud_rgb, project

    first = next(iter(fused[names[0]].values()))
    K0, E0, size = first.camera.intrinsic, first.camera.extrinsic, first.depth.shape
    gt_points = [points_of(torch.from_numpy(o.gt_depth), torch.from_numpy(o.gt_depth > 0),
                           torch.from_numpy(o.camera.intrinsic), torch.from_numpy(o.camera.extrinsic)).numpy()
                 for o in fused[names[0]].values()]
    gt_colors = [o.image[o.gt_depth > 0] for o in fused[names[0]].values()]
    out = {"gt": cloud_rgb(np.concatenate(gt_points), np.concatenate(gt_colors), K0, E0, size)}
    for name in names:
        views = fused[name]
        cloud = fuse_views(pairs, views.__getitem__, FusionOptions(min_views=DEMO_MIN_VIEWS))
        err = np.zeros(len(cloud.points))
        for v, o in views.items():
            sel = cloud.view_of == v  # each point in the view it came from: its pixel's ground truth
            x, y, z = project(cloud.points[sel], o.camera.intrinsic, o.camera.extrinsic)
            gt = o.gt_depth[np.clip(y, 0, size[0] - 1), np.clip(x, 0, size[1] - 1)]
            err[sel] = np.where(gt > 0, np.abs(z - gt) / np.where(gt > 0, gt, 1), np.inf)
        out[name] = {"cloud_points": int(len(cloud.points)),
                     "cloud_within_1pct": 100.0 * float(np.mean(err < 0.01)) if len(err) else 0.0,
                     "image": cloud_image(cloud.points, np.where(np.isfinite(err), 100.0 * err, np.nan), K0, E0,
                                          size)}
    return out


def _views(proj_matrices: dict, n: int) -> dict:
    """The cascade cameras of the first ``n`` views (the views the baseline model sees)."""
    return {k: v[:, :n] for k, v in proj_matrices.items()}
