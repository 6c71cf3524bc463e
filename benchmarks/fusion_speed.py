"""Seconds per reference view of mvstta's fusion at the DTU evaluation's depth-map size.

    python benchmarks/fusion_speed.py [--size 1152 1600] [--sources 10] [--refs 3] [--result FILE]

A fronto-parallel plane seen by ``1 + sources`` cameras side by side (the DTU pair files list 10 source views per
view), every depth map at ``size``; fuses ``refs`` reference views with the standard and the dynamic filter
(:func:`mvstta.fusion.fuse_views`, views held in memory: reading the files is not timed) and prints the seconds per
reference view and the points kept.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from mvstta.data.io import Camera  # noqa: E402
from mvstta.data.outputs import ViewOutput  # noqa: E402
from mvstta.fusion import FusionOptions, fuse_views  # noqa: E402


def views(size: tuple[int, int], n: int) -> dict[int, ViewOutput]:
    h, w = size
    K = np.array([[1.2 * w, 0, (w - 1) / 2], [0, 1.2 * w, (h - 1) / 2], [0, 0, 1]])
    out = {}
    for v in range(n):
        E = np.eye(4)
        E[0, 3] = 0.02 * (v - n // 2)  # cameras side by side, 2 % of the plane's distance apart
        depth = np.full((h, w), 1.0, np.float32)  # the plane z = 1 in every camera (the cameras are not rotated)
        out[v] = ViewOutput(v, depth, np.ones_like(depth), Camera(E, K, 0.5, 0.01, 100, 1.5),
                            np.full((h, w, 3), 0.5, np.float32))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, nargs=2, default=[1152, 1600])
    ap.add_argument("--sources", type=int, default=10)
    ap.add_argument("--refs", type=int, default=3)
    ap.add_argument("--result", type=Path, default=None)
    args = ap.parse_args()
    vs = views(tuple(args.size), args.sources + 1)
    pairs = {r: [v for v in vs if v != r] for r in list(vs)[: args.refs]}
    lines = [f"# python benchmarks/fusion_speed.py --size {args.size[0]} {args.size[1]} --sources {args.sources} "
             f"--refs {args.refs}", f"# {platform.machine()}, {torch.get_num_threads()} threads, torch "
             f"{torch.__version__}, {time.strftime('%Y-%m-%d')}"]
    for method in ("standard", "dynamic"):
        start = time.perf_counter()
        cloud = fuse_views(pairs, vs.__getitem__, FusionOptions(method=method))
        seconds = (time.perf_counter() - start) / args.refs
        lines.append(f"{method}: {seconds:.2f} s per reference view ({args.size[1]}x{args.size[0]}, {args.sources} "
                     f"sources), {len(cloud.points) / args.refs:.0f} points per view")
    text = "\n".join(lines)
    print(text)
    if args.result:
        args.result.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
