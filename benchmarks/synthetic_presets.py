"""Render every procedural preset, time it on one core, and write docs/synthetic.md with a picture of each.

    python benchmarks/synthetic_presets.py [--repeats 3] [--views 10] [--height 128] [--width 160]

Writes docs/img/preset_<name>.png (three views and their depth maps) and docs/synthetic.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from mvstta.data.io import write_image
from mvstta.data.synthetic import PRESETS, render_scene

ROOT = Path(__file__).resolve().parents[1]


def _colormap(depth: np.ndarray) -> np.ndarray:
    """Depth (H, W) -> (H, W, 3) turbo-like colours, black where there is no depth."""
    valid = depth > 0
    lo, hi = (depth[valid].min(), depth[valid].max()) if valid.any() else (0.0, 1.0)
    x = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
    r = np.clip(1.5 - np.abs(4 * x - 3), 0, 1)
    g = np.clip(1.5 - np.abs(4 * x - 2), 0, 1)
    b = np.clip(1.5 - np.abs(4 * x - 1), 0, 1)
    return np.stack([r, g, b], -1) * valid[..., None]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=160)
    args = ap.parse_args()
    torch.set_num_threads(1)
    img_dir = ROOT / "docs" / "img"
    img_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, preset in PRESETS.items():
        times = []
        for r in range(args.repeats):
            t0 = time.perf_counter()
            scene = render_scene(name, seed=r, views=args.views, height=args.height, width=args.width)
            times.append(time.perf_counter() - t0)
            if r == 0:
                first = scene
        views = [0] + [j for j, _ in first.pairs[0][:2]]
        top = np.concatenate([first.images[v] for v in views], 1)
        bottom = np.concatenate([_colormap(first.depths[v]) for v in views], 1)
        write_image(img_dir / f"preset_{name}.png", np.concatenate([top, bottom], 0))
        d = first.depths[first.depths > 0]
        rows.append((name, preset, statistics.median(times), min(times), max(times), float(d.min()), float(d.max()),
                     first.meta["unit"]))
        print(f"{name:14s} median {statistics.median(times):.2f}s  (min {min(times):.2f}, max {max(times):.2f})",
              file=sys.stderr)

    cpu = platform.processor() or platform.machine()
    lines = [
        "# Procedural scenes",
        "",
        "`mvstta.data.synthetic` renders multi-view scenes with exact ground-truth depth: textured primitives",
        "(ground plane, boxes, spheres, cylinders) ray-cast analytically from calibrated cameras, with 2×2",
        "supersampled colours and depth exact at pixel centres. `generate_dataset` / `write_scene` write them in the",
        "DTU test-tree layout plus depth maps (`scene/images/{vid:08}.png`, `scene/cams/{vid:08}_cam.txt`,",
        "`scene/pair.txt`, `scene/depths/{vid:08}.pfm`, `scene/scene.json`), so every reader and command treats them",
        "like real data. `pair.txt` holds MVSNet's view-selection score (a Gaussian in the triangulation angle of",
        "co-visible points, peak at 5°). The same preset and seed give byte-identical files.",
        "",
        "Object presets are in millimetres with a DTU-like camera cap (depth about 400–1000 mm, 192 hypotheses per",
        "cam file); the outdoor preset is in metres with a free trajectory and a large depth range.",
        "",
        "## Presets",
        "",
    ]
    for name, preset, *_ in rows:
        lines += [f"### `{name}`", "", preset.description + ".", "",
                  f"![{name}: three views (top) and their depth (bottom)](img/preset_{name}.png)", ""]
    lines += [
        "## Generation time",
        "",
        f"{args.views} views at {args.width}×{args.height}, one thread (`torch.set_num_threads(1)`), "
        f"{args.repeats} seeds per preset.",
        "",
        "| preset | median s | min s | max s | depth range (seed 0) |",
        "|---|---|---|---|---|",
    ]
    for name, _, med, lo, hi, dmin, dmax, unit in rows:
        lines.append(f"| `{name}` | {med:.2f} | {lo:.2f} | {hi:.2f} | {dmin:.0f}–{dmax:.0f} {unit} |")
    lines += [
        "",
        f"Measured with `python benchmarks/synthetic_presets.py --repeats {args.repeats} --views {args.views} "
        f"--height {args.height} --width {args.width}` on {datetime.date.today().isoformat()}, "
        f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, torch {torch.__version__}.",
        "",
    ]
    (ROOT / "docs" / "synthetic.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
