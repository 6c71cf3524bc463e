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


def add_demo_parser(sub: argparse._SubParsersAction) -> None:
    from ._common import add_common

    p = sub.add_parser("demo", help="baseline vs MVS-TTA on a shifted-domain scene (no arguments needed)",
                       description="Runs the shipped supervised CasMVSNet (baseline), the same model wrapped in the "
                                   "two lines with the library's defaults (baseline + TTA), and the shipped "
                                   "meta-trained one adapting with its stored settings (MVS-TTA) on a procedural "
                                   f"scene of the '{DEMO_PRESET}' domain, prints their metrics and times, and writes "
                                   "a figure.")
    p.add_argument("--out", default="mvstta_demo", help="folder for the figure and metrics (default: ./mvstta_demo)")
    p.add_argument("--preset", default=DEMO_PRESET, help=f"domain of the scene (default: {DEMO_PRESET})")
    add_common(p)
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from torch.utils.data import default_collate

    from ..data import FolderDataset
    from ..data.io import write_image
    from ..data.synthetic import PRESETS, render_scene, write_scene
    from ..losses import PhotometricConsistencyLoss
    from ..metrics import DepthMetricAccumulator
    from ..models.registry import load_checkpoint, tta_config
    from ..tta import TTAWrapper
    from ._common import CLIError, device_of, ground_truth, predict, to_device, write_json
    from ._figures import depth_rgb, error_rgb, labelled_grid
    from ._records import check_writable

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
    print(f"scene: '{args.preset}' domain, {len(items)} reference views at {w}x{h} (WxH) "
          f"(rendered in {time.perf_counter() - t0:.1f}s)")
    tta = TTAWrapper.from_config(meta_model, tta_cfg)
    two_lines = TTAWrapper(base_model, PhotometricConsistencyLoss())  # the supervised model, the library's defaults
    names = ("baseline", "baseline + TTA", "MVS-TTA")
    accs = {name: DepthMetricAccumulator() for name in names}
    seconds = dict.fromkeys(names, 0.0)
    first = {}
    for i, item in enumerate(items):
        b = to_device(default_collate([item]), device)
        gt, mask = ground_truth(b)
        t = time.perf_counter()
        base = predict(base_model, base_ckpt["backbone"], b, views)["depth"]
        seconds["baseline"] += time.perf_counter() - t
        t = time.perf_counter()
        plain = two_lines(b["imgs"][:, :views], _views(b["proj_matrices"], views), b["depth_values"])["depth"]
        seconds["baseline + TTA"] += time.perf_counter() - t
        t = time.perf_counter()
        per_scene = {"scene": "scene"} if tta_cfg.scene_samples is not None else {}  # one scene, many views
        full = tta(b["imgs"], b["proj_matrices"], b["depth_values"], **per_scene)["depth"]
        seconds["MVS-TTA"] += time.perf_counter() - t
        depths = dict(zip(names, (base, plain, full)))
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
          f"TTAWrapper(model, PhotometricConsistencyLoss()), adapting {two_lines.config.params} on "
          f"{two_lines.config.photo_stages}'s loss ({views} views, as the baseline); MVS-TTA: meta-trained, "
          f"{tta_cfg.steps} adaptation "
          f"step(s) of {what}{where}, lr {tta_cfg.lr:g}"
          + (f", each at most {tta_cfg.max_step:g} of its tensor's norm" if tta_cfg.max_step is not None else "")
          + (", backward passes on oneDNN" if tta.runtime["onednn_backward"] else "")
          + ". One scene: see docs/adaptation_domains_onednn.md and "
          "docs/scene_adaptation.md for the measured effect and its spread, docs/speed.md for the cost.")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    g, v = first["gt"], first["valid"]
    lo, hi = float(g[v].min()), float(g[v].max())
    tiles = [("reference image", first["img"]), *((f"{n} depth", depth_rgb(first[n], lo, hi)) for n in names),
             ("ground truth", depth_rgb(g, lo, hi, v)),
             *((f"{n} error (0-10%)", error_rgb(first[n], g, v)) for n in names)]
    write_image(out / "demo.png", labelled_grid(tiles, columns=4).astype(np.float64) / 255.0)
    write_json(out / "demo.json", {"preset": args.preset, "seed": DEMO_SEED, "rows": rows, "tta": tta_cfg.to_dict(),
                                   "two_lines": two_lines.config.to_dict()})
    print(f"wrote {out / 'demo.png'}")
    return 0


def _views(proj_matrices: dict, n: int) -> dict:
    """The cascade cameras of the first ``n`` views (the views the baseline model sees)."""
    return {k: v[:, :n] for k, v in proj_matrices.items()}
