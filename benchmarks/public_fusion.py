"""mvstta's fusion against the unmodified public CasMVSNet ``filter_depth`` on the same eval output.

    python benchmarks/public_fusion.py --public CASCADE_STEREO_CHECKOUT --out EVAL_OUT [--result FILE]

``CASCADE_STEREO_CHECKOUT`` is a checkout of github.com/alibaba/cascade-stereo (fetched for this measurement only;
nothing of it is part of mvstta). Its ``CasMVSNet/test.py`` defines ``filter_depth`` and the functions it calls;
they are taken from the file as they are and run with the script's defaults (``--conf 0.9``, ``--thres_view 5``,
3 stages), on a copy of each scene folder of ``EVAL_OUT`` (``mvstta eval``'s per-scene layout). The only
adaptation is of the environment: numpy's removed alias ``np.bool`` is provided. Needs ``opencv-python`` and
``Pillow``. For each scene it prints the points of both, how many pixels the two filters decide differently, the
distance between the two clouds, and the seconds per view of each.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import io
import shutil
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from mvstta.data.outputs import read_scene_pairs, read_view  # noqa: E402
from mvstta.fusion import FusionOptions, filter_view, fuse_scene, read_ply  # noqa: E402

PUBLIC_FUNCTIONS = {"test.py": ("read_camera_parameters", "read_img", "save_mask", "read_pair_file",
                                "reproject_with_depth", "check_geometric_consistency", "filter_depth"),
                    "datasets/data_io.py": ("read_pfm",)}


def public_namespace(checkout: Path) -> dict:
    """The public functions, defined from their source as it is, in a namespace with the script's globals."""
    import cv2
    from PIL import Image
    from plyfile import PlyData, PlyElement

    numpy = types.ModuleType("numpy_with_bool")
    numpy.__dict__.update(np.__dict__)
    numpy.bool = bool  # removed from numpy 1.24; the public save_mask asserts on it
    ns = {"np": numpy, "cv2": cv2, "Image": Image, "PlyData": PlyData, "PlyElement": PlyElement, "os": __import__("os"),
          "re": __import__("re"), "sys": sys, "num_stage": 3,
          "args": argparse.Namespace(conf=0.9, thres_view=5, display=False)}
    for rel, names in PUBLIC_FUNCTIONS.items():
        tree = ast.parse((checkout / "CasMVSNet" / rel).read_text())
        defs = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name in names]
        missing = set(names) - {d.name for d in defs}
        if missing:
            raise SystemExit(f"{checkout / 'CasMVSNet' / rel} lacks {sorted(missing)}")
        exec(compile(ast.Module(body=defs, type_ignores=[]), str(checkout / "CasMVSNet" / rel), "exec"), ns)
    return ns


def our_masks(scene: Path, options: FusionOptions) -> dict[int, np.ndarray]:
    masks = {}
    for ref, src in read_scene_pairs(scene).items():
        if not src:
            continue
        r = read_view(scene, ref)
        srcs = [read_view(scene, v) for v, _ in src]
        t = lambda a: torch.from_numpy(np.asarray(a, np.float32))  # noqa: E731
        with torch.no_grad():
            mask, _ = filter_view(t(r.depth), t(r.confidence), t(r.camera.intrinsic), t(r.camera.extrinsic),
                                  torch.stack([t(s.depth) for s in srcs]),
                                  torch.stack([t(s.camera.intrinsic) for s in srcs]),
                                  torch.stack([t(s.camera.extrinsic) for s in srcs]), options)
        masks[ref] = mask.numpy()
    return masks


def compare_scene(ns: dict, scene: Path, work: Path) -> dict:
    from scipy.spatial import cKDTree

    copy = work / scene.name
    shutil.copytree(scene, copy)
    ply = work / f"{scene.name}.ply"
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        ns["filter_depth"](str(copy), str(copy), str(copy), str(ply))
    public_s = time.perf_counter() - t0
    views = len([r for r, s in read_scene_pairs(scene).items() if s])
    cloud = fuse_scene(scene, FusionOptions())
    theirs, _ = read_ply(ply)
    differ = total = 0
    from PIL import Image

    for ref, mask in our_masks(scene, FusionOptions()).items():
        public = np.asarray(Image.open(copy / "mask" / f"{ref:08d}_final.png")) > 127
        differ += int((public != mask).sum())
        total += mask.size
    d_ours, _ = cKDTree(theirs).query(cloud.points) if len(theirs) and len(cloud.points) else (np.zeros(0), None)
    return {"scene": scene.name, "views": views, "public_points": len(theirs), "our_points": len(cloud.points),
            "pixels_decided_differently": differ, "pixels": total,
            "largest_distance_share": float(d_ours.max() / np.ptp(cloud.points, 0).max()) if len(d_ours) else
            float("nan"),
            "public_s_per_view": public_s / views, "our_s_per_view": cloud.seconds / views}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--public", type=Path, required=True, help="a checkout of alibaba/cascade-stereo")
    ap.add_argument("--out", type=Path, required=True, help="an mvstta eval output folder")
    ap.add_argument("--result", type=Path, default=None, help="also write the table to this file")
    args = ap.parse_args()
    ns = public_namespace(args.public)
    scenes = sorted(p for p in args.out.iterdir() if (p / "pair.txt").is_file())
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scene in scenes:
            rows.append(compare_scene(ns, scene, Path(tmp)))
    lines = ["| scene | views | public points | mvstta points | pixels decided differently | largest distance of an "
             "mvstta point to the public cloud (share of the cloud's extent) | public s/view | mvstta s/view |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['views']} | {r['public_points']} | {r['our_points']} | "
                     f"{r['pixels_decided_differently']} of {r['pixels']} | "
                     f"{r['largest_distance_share']:.1e} | {r['public_s_per_view']:.3f} | "
                     f"{r['our_s_per_view']:.3f} |")
    text = "\n".join(lines)
    print(text)
    if args.result:
        args.result.write_text(f"# python benchmarks/public_fusion.py --public CHECKOUT --out {args.out}\n\n{text}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
