"""The unmodified public MVSFormer++ adapting itself at test time, in two lines.

Imports ``DINOv2MVSNet`` from a checkout of the public code (``--repo``, the folder holding ``models/`` and
``config/``), builds it from one of its configs (DTU's ``config/mvsformer++.json`` by default) in eval mode,
optionally loads a checkpoint and local DINOv2 weights, and adapts it with the library's defaults on a
procedural scene (``--size H W``) or on the reference views of any layout mvstta reads (``--data``). Prints the
photometric loss of the plain model and of the adapted prediction, seconds per sample of both (alternating,
``--reps`` times) and the peak resident memory; ``--meta-step`` also runs one ``MetaAuxTrainer`` step.

    pip install einops   # MVSFormer++ needs it (missing from its requirements.txt)
    python examples/public_mvsformer.py --repo ~/MVSFormerPlusPlus --size 64 128 [--meta-step]
    python examples/public_mvsformer.py --repo ~/MVSFormerPlusPlus --data ~/dtu_test --checkpoint best.pth \
        --vit-path ~/dinov2_vitb14_pretrain.pth

Nothing of the public code is copied into mvstta: it is imported from your checkout.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

from mvstta import (
    CascadeDepthLoss,
    ExpectationDepth,
    MetaAuxTrainer,
    MVSFormerPPAdapter,
    PhotometricConsistencyLoss,
    TTAWrapper,
)


def public_model(repo: Path, config: str, checkpoint: str | None, vit_path: str | None) -> torch.nn.Module:
    sys.path.insert(0, str(repo))
    from models.networks.DINOv2_mvsformer_model import DINOv2MVSNet  # the public code, unmodified

    args = json.loads((repo / config).read_text())["arch"]["args"]
    # a missing ViT file only prints a warning in the public code and leaves the ViT random
    args["vit_path"] = vit_path or str(repo / args["vit_path"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = DINOv2MVSNet(args)
    if checkpoint:
        state = torch.load(checkpoint, map_location="cpu", weights_only=True)
        model.load_state_dict(state.get("state_dict", state), strict=False)
    return model.eval()


def samples(args) -> list[dict]:
    if args.data is None:
        from mvstta.data.synthetic import textured_plane_scene

        return [textured_plane_scene(views=args.views, height=args.size[0], width=args.size[1], seed=3)]
    from mvstta.data import open_dataset, to_device

    ds = open_dataset(args.data, num_views=args.views, num_depth=args.num_depth, divisible_by=64)
    return [to_device(torch.utils.data.default_collate([ds[i]]), torch.device("cpu"))
            for i in range(min(args.samples, len(ds)))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repo", required=True, type=Path, help="checkout of the public MVSFormer++ code")
    ap.add_argument("--config", default="config/mvsformer++.json", help="its config, relative to --repo")
    ap.add_argument("--checkpoint", help="a checkpoint of the public code (its 'state_dict')")
    ap.add_argument("--vit-path", help="local DINOv2 weights (dinov2_vitb14_pretrain.pth); default: the config's")
    ap.add_argument("--data", help="a dataset folder (DTU, BlendedMVS or a plain folder); default: a procedural scene")
    ap.add_argument("--size", type=int, nargs=2, default=[64, 128], metavar=("H", "W"),
                    help="the procedural scene's size (multiples of 64)")
    ap.add_argument("--views", type=int, default=4, help="views of each sample (the model and the loss see them all)")
    ap.add_argument("--num-depth", type=int, default=192)
    ap.add_argument("--samples", type=int, default=3, help="reference views of --data")
    ap.add_argument("--reps", type=int, default=3, help="timed passes over the samples (after one warm-up)")
    ap.add_argument("--meta-step", action="store_true", help="also one meta-training step (training mode)")
    args = ap.parse_args()
    if args.meta_step and args.data:
        ap.error("--meta-step runs on the procedural scene (its per-stage ground truth): leave out --data")

    torch.manual_seed(0)
    model = public_model(args.repo, args.config, args.checkpoint, args.vit_path)
    batches = samples(args)
    adapter = MVSFormerPPAdapter()
    # Line 1: wrap the unmodified model (eval mode: its temperature-softmax depth is differentiable) ...
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter)
    plain = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter,
                       steps=0)  # not the default: the plain model, for its loss and time
    seconds: dict[str, list[float]] = {"plain": [], "two lines": []}
    for rep in range(args.reps + 1):
        for b in batches:
            for name, w in (("plain", plain), ("two lines", tta)):
                t0 = time.perf_counter()
                # Line 2: ... and call it as the model
                out = w(b["imgs"], b["proj_matrices"], b["depth_values"])
                if rep:  # the first pass warms up (and resolves the recipe)
                    seconds[name].append(time.perf_counter() - t0)
                if rep == args.reps:
                    print(f"{name:10s} photometric loss {out['tta']['loss'][-1]:.5f}"
                          + (f" (before the steps {out['tta']['loss'][0]:.5f}; steps {out['tta']['steps']}, "
                             f"rejected {out['tta']['rejected']})" if name != "plain" else ""))
    p, a = statistics.median(seconds["plain"]), statistics.median(seconds["two lines"])
    print(f"adapted: {tta.plan.config.params} on {tta.plan.config.photo_stages}'s loss")
    print(f"seconds per sample: plain {p:.2f}, two lines {a:.2f} ({a / p:.2f}x; medians of {len(seconds['plain'])})")
    print(f"peak resident memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    if args.meta_step:
        model.train()  # training mode: argmax depth, so the inner loop scores the expectation
        start = {k: v.clone() for k, v in model.state_dict().items()}
        trainable = [p for p in model.parameters() if p.requires_grad]
        trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                                 torch.optim.SGD(trainable, lr=1e-3), inner_steps=1, inner_lr=0.5,
                                 adapter=ExpectationDepth(adapter), params=tta.plan.config.params)
        b = batches[0]
        logs = trainer.step({**b, "depth": b["depth"]["stage3"], "mask": b["mask"]["stage3"]})
        changed = sum(not torch.equal(start[k], v) for k, v in model.state_dict().items())
        finite = all(torch.isfinite(v).all() for v in model.state_dict().values() if v.is_floating_point())
        print(f"one meta-training step: {changed} tensors changed, all finite: {finite}, "
              f"{logs['seconds']:.1f} s")


if __name__ == "__main__":
    main()
