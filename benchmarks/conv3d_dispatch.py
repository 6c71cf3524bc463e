"""Why fewer depth hypotheses in the steps can cost more on the MVSNet-cpu: where PyTorch sends its 3-D
convolutions, with the steps' forward passes on PyTorch's path (the default) and on oneDNN
(``Runtime(onednn_forward=True)``); writes docs/records/conv3d_dispatch.md.

    python benchmarks/conv3d_dispatch.py [--work /tmp/mvstta_sizes] [--size 192x256] [--domains noisy outdoor]
        [--scenes 2]

docs/records/mvsnet_depths.md measured ``adapt_depths=1/2`` at 7.18x plain at 192x256 against the default's 5.32x.
Here, on the first ``--scenes`` validation scenes of the size study (``val4``, benchmarks/size_bound.py's) of each
domain, reference views 0 and 4, for each setting: one untimed call, then plain inference and the wrapper one after
the other on each sample (time / plain: sums of seconds), and one more call under ``torch.profiler`` counting the
3-D convolutions PyTorch ran on its unfold path (``aten::slow_conv3d_forward``) and the convolutions on oneDNN
(``aten::mkldnn_convolution``, 2-D ones included), with their self CPU time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch
from torch.profiler import profile

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import recipe  # noqa: E402

from mvstta import Runtime  # noqa: E402
from mvstta.models import get_backbone  # noqa: E402

CKPT = HERE / "checkpoints" / "mvsnet-cpu-supervised.pt"
OPS = {"aten::slow_conv3d_forward": "unfold 3-D", "aten::mkldnn_convolution": "oneDNN"}
SETTINGS = {"default": ({}, False), "default, forward on oneDNN": ({}, True),
            "1/2 of the hypotheses": ({"adapt_depths": 0.5}, False),
            "1/2 of the hypotheses, forward on oneDNN": ({"adapt_depths": 0.5}, True)}


def measure(fields: dict, forward: bool, batches: list) -> dict:
    tta, backbone = recipe.wrapper(str(CKPT), False, fields)
    tta.runtime = Runtime(onednn_forward=forward)

    def inputs(b):
        return b["imgs"], b["proj_matrices"], b["depth_values"]

    tta(*inputs(batches[0]))
    seconds = {"plain": [], "wrapper": []}
    for i, b in enumerate(batches):
        for name in recipe.order(i):
            t0 = time.perf_counter()
            recipe.predict(tta.model, backbone, b, b["imgs"].shape[1]) if name == "plain" else tta(*inputs(b))
            seconds["wrapper" if name == "adapted" else "plain"].append(time.perf_counter() - t0)
    with profile() as prof:
        out = tta(*inputs(batches[-1]))
    ops = {e.key: (e.count, e.self_cpu_time_total / 1e3) for e in prof.key_averages() if e.key in OPS}
    return {"ratio": sum(seconds["wrapper"]) / sum(seconds["plain"]),
            "plain": statistics.median(seconds["plain"]), "ops": ops, "steps": out["tta"]["steps"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_sizes"))
    ap.add_argument("--size", type=recipe.parse_size, default=(192, 256), metavar="HxW")
    ap.add_argument("--domains", nargs="+", default=["noisy", "outdoor"])
    ap.add_argument("--scenes", type=int, default=2, help="scenes per domain")
    ap.add_argument("--out", type=Path, default=HERE.parent / "docs" / "records" / "conv3d_dispatch.md")
    args = ap.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    torch.set_num_threads(2)
    data = recipe.make_data(args.work, args.size, "val4", 6)
    layout = get_backbone(recipe.read_checkpoint(CKPT)["backbone"]).layout
    batches = []
    for d in args.domains:
        found = recipe.samples(data, d, layout, 3, 0, [0, 4])
        batches += [b for b, _, _ in found[:2 * args.scenes]]
    rows = {name: measure(fields, forward, batches) for name, (fields, forward) in SETTINGS.items()}
    L = ["# Where the MVSNet-cpu's 3-D convolutions run", "",
         recipe.generated("conv3d_dispatch.py", {}, 0, minutes=False)
         + f". The supervised MVSNet-cpu (48 hypotheses) in the two lines at {recipe.size_name(args.size)}, "
         f"{len(batches)} samples ({', '.join(args.domains)}; {args.scenes} scenes each, reference views 0 and 4; "
         "3 views). Time / plain: sums of seconds, plain inference and the wrapper one after the other on each "
         "sample. The convolutions of one more wrapper call, from `torch.profiler` (calls, self CPU ms).", "",
         "| setting | time / plain | plain s | " + " | ".join(f"`{k}` ({v})" for k, v in OPS.items())
         + " | steps kept |", "|---|---|---|---|---|---|"]
    for name, r in rows.items():
        cells = [f"{r['ops'].get(k, (0, 0.0))[0]} calls, {r['ops'].get(k, (0, 0.0))[1]:.0f} ms" for k in OPS]
        L.append(f"| {name} | {r['ratio']:.2f}x | {r['plain']:.3f} | " + " | ".join(cells) + f" | {r['steps']} |")
    L += ["", "PyTorch's CPU convolution chooses, call by call from the shapes, between oneDNN and its own unfold "
          "path; the table counts what it chose. `Runtime(onednn_forward=True)` runs the steps' forward passes "
          "(those that build a graph) on oneDNN whatever PyTorch would choose; plain inference and the prediction "
          "stay PyTorch's.", ""]
    recipe.finish_page(args.out, L, args.work)


if __name__ == "__main__":
    main()
