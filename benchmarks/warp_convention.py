"""How much does the feature warp's grid_sample convention change a trained model's depth?

    python benchmarks/warp_convention.py [--scenes 5] > benchmarks/outputs/warp_convention.txt

The public MVSNet / CasMVSNet code normalises its sampling coordinates for ``align_corners=True`` and calls
``grid_sample`` without the argument: under the torch it was written for (<= 1.2) that is ``True``, under
torch >= 1.3 it is ``False``. The reference backbones use ``True`` (``warp_align_corners``). This runs the
shipped CPU CasMVSNet checkpoints (trained with ``True``) both ways on procedural test scenes of every domain
(seeds 3000+, reference view 0, 96x128) and prints the mean rel of each and the mean relative change of depth
between them, per domain.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import tempfile

import torch

from mvstta.data import FolderDataset, ground_truth
from mvstta.data.synthetic import PRESETS, render_scene, write_scene
from mvstta.metrics import depth_metrics
from mvstta.models import load_checkpoint, predict


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=5, help="test scenes per domain")
    args = ap.parse_args()
    torch.set_num_threads(2)
    print(f"# benchmarks/warp_convention.py --scenes {args.scenes}: {datetime.date.today()}, {platform.machine()}, "
          f"2 CPU cores, torch {torch.__version__}")
    print("| checkpoint | domain | rel, align_corners=True (ours) | rel, False (public code under torch >= 1.3) "
          "| mean abs(d_False / d_True - 1) |")
    print("|---|---|---|---|---|")
    for name in ("casmvsnet-cpu-baseline", "casmvsnet-cpu-meta"):
        model, ckpt = load_checkpoint(name)
        for preset in PRESETS:
            rel = {True: [], False: []}
            change = []
            with tempfile.TemporaryDirectory() as tmp:
                for k in range(args.scenes):
                    write_scene(render_scene(preset, seed=3000 + k, views=5, height=96, width=128), tmp,
                                f"{preset}_{3000 + k:05d}")
                ds = FolderDataset(tmp, num_views=3, num_depth=192)
                for i, (_, ref) in enumerate(ds.samples):
                    if ref != 0:
                        continue
                    b = torch.utils.data.default_collate([ds[i]])
                    gt, mask = ground_truth(b)
                    depth = {}
                    for align in (True, False):
                        model.warp_align_corners = align
                        depth[align] = predict(model, ckpt["backbone"], b, 3)["depth"]
                        rel[align].append(float(depth_metrics(depth[align], gt, mask)["rel"][0]))
                    m = mask > 0.5
                    change.append(float((depth[False][m] / depth[True][m] - 1).abs().mean()))
            model.warp_align_corners = True
            print(f"| {name} | {preset} | {statistics.fmean(rel[True]):.3f} | {statistics.fmean(rel[False]):.3f} "
                  f"| {100 * statistics.fmean(change):.2f} % |", flush=True)


if __name__ == "__main__":
    main()
