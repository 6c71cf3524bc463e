"""Diagnostic for the guard: does a held-out source view's photometric loss rise where adaptation makes depth
worse? (If it did, a held-out check could reject those steps.)

    python benchmarks/heldout_diagnostic.py DATA   # e.g. the 96x128 validation scenes of benchmarks/speed.py

Per reference view 0 of every scene: the shipped meta checkpoint adapts with its own settings on views 0-3
(the model sees 0-2); view 4 is held out. Prints rel before/after, the objective before/after, and the
held-out view's photometric loss (top-1) before/after.
"""

from __future__ import annotations

import os
import sys
import warnings

import torch

from mvstta import PhotometricConsistencyLoss, TTAWrapper
from mvstta.adaptation import photometric_objective
from mvstta.data import ground_truth, open_dataset
from mvstta.metrics import depth_metrics


def views(P: dict, idx: list[int]) -> dict:
    return {k: v[:, idx] for k, v in P.items()}


def main(root: str) -> None:
    warnings.simplefilter("ignore", UserWarning)
    torch.set_num_threads(2)
    tta = TTAWrapper.from_checkpoint("casmvsnet-cpu-meta", scene_samples=None, episodic=True)
    adapter, held_loss = tta.adapter, PhotometricConsistencyLoss(top_k=1)
    for preset in ["weak_texture", "lighting", "outdoor", "noisy"]:
        scenes = sorted(p for p in os.listdir(root) if p.startswith(preset + "_"))
        ds = open_dataset(root, num_views=3, extra_views=2, num_depth=192, scenes=scenes)
        for i, (_, ref) in enumerate(ds.samples):
            if ref != 0:
                continue
            b = torch.utils.data.default_collate([ds[i]])
            imgs, P, dv = b["imgs"], b["proj_matrices"], b["depth_values"]
            gt, mask = ground_truth(b)
            with torch.no_grad():
                plain = adapter.call(tta.model, imgs[:, :3], views(P, [0, 1, 2]), dv)
            out = tta(imgs[:, :4], views(P, [0, 1, 2, 3]), dv)
            with torch.no_grad():
                held = [float(photometric_objective(held_loss, adapter, o, imgs[:, [0, 4]], views(P, [0, 4])))
                        for o in (plain, out)]
            rel = [float(depth_metrics(o["depth"].detach(), gt, mask)["rel"][0]) for o in (plain, out)]
            loss = out["tta"]["loss"]
            print(f"{preset:13s} {b['scene'][0]} rel {rel[0]:.3f} -> {rel[1]:.3f} ({rel[1] - rel[0]:+.3f})  "
                  f"objective {loss[0]:.4f} -> {loss[-1]:.4f}  held-out {held[0]:.4f} -> {held[1]:.4f} "
                  f"({held[1] - held[0]:+.4f})", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
