"""Wrap an MVS model in two lines and adapt it at test time.

A small cascade model (``TinyMVSNet``) is briefly trained with ground truth on procedural textured planes,
then evaluated on an unseen plane scene twice: as is, and wrapped in ``TTAWrapper`` (a few photometric
gradient steps per sample before predicting). Prints the depth metrics of both.

    python examples/wrap_toy_model.py [--iters 150] [--steps N]
"""

from __future__ import annotations

import argparse
import time

import torch

from mvstta import CascadeDepthLoss, DepthMetricAccumulator, PhotometricConsistencyLoss, TTAWrapper
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import TinyMVSNet


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iters", type=int, default=150, help="supervised pre-training iterations")
    ap.add_argument("--steps", type=int, help="TTA steps (default: the library's)")
    ap.add_argument("--test-scenes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)

    model = TinyMVSNet()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    primary = CascadeDepthLoss()
    t0 = time.perf_counter()
    model.train()
    for it in range(args.iters):
        batch = textured_plane_scene(views=3, height=32, width=40, batch=2, seed=1000 + it)
        out = model(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        loss = primary(out, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    print(f"pre-trained {args.iters} iterations in {time.perf_counter() - t0:.1f}s (last loss {loss.item():.4f})")
    model.eval()

    # The two lines:
    overrides = {"steps": args.steps} if args.steps is not None else {}
    tta = TTAWrapper(model, PhotometricConsistencyLoss(top_k=2), model_views=3,  # not the default: the model sees
                     **overrides)                                  # the 3 views it was trained with, the loss all 4

    base_acc, tta_acc = DepthMetricAccumulator(), DepthMetricAccumulator()
    for s in range(args.test_scenes):
        scene = textured_plane_scene(views=4, height=32, width=40, seed=s)  # seeds disjoint from training
        gt = scene["depth"]["stage3"]
        with torch.no_grad():
            base = model(scene["imgs"][:, :3], {k: v[:, :3] for k, v in scene["proj_matrices"].items()},
                         scene["depth_values"])
        base_acc.update(base["depth"], gt)
        with torch.no_grad():  # TTA still adapts inside no_grad
            out = tta(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
        tta_acc.update(out["depth"], gt)
        loss = out["tta"]["loss"]
        print(f"scene {s}: photometric loss {loss[0]:.4f} -> {loss[-1]:.4f} in {out['tta']['seconds']:.2f}s")

    print(f"{'':10s}{'rel':>8s}{'tau_1.03':>10s}{'tau_1.10':>10s}")
    for name, acc in (("baseline", base_acc), ("MVS-TTA", tta_acc)):
        m = acc.compute()
        print(f"{name:10s}{m['rel']:8.3f}{m['tau_1.03']:10.2f}{m['tau_1.10']:10.2f}")


if __name__ == "__main__":
    main()
