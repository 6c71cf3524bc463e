"""Two questions about the guard's signal, measured on the validation scenes of ``adaptation_sweep.py``;
writes benchmarks/outputs/guard_diagnostic.txt.

    python benchmarks/guard_diagnostic.py [--work /tmp/mvstta_sweep]

1. How well does the gradient predict the loss's decrease for a small step (what ``sufficient_decrease``
   assumes)? The ratio (L(theta) - L(theta - lr g)) / (lr |g|^2) in float64, for the shipped meta-trained
   CasMVSNet-cpu with its per-stage loss (all parameters) and for an untrained CasMVSNet-cpu. 1 for a smooth
   loss and a small step; the cascade's later hypotheses follow the earlier depth, detached, which the
   gradient does not see.
2. Does the loss on source views the step did not use tell harmful steps apart? Guarded per-stage steps (the
   shipped setting, per sample, alpha 0.01) on the first 4 source views; the 5th and 6th source views of the
   pair list are held out: how often the sign of each step's change in rel agrees with that of the held-out
   loss, and the rel of keeping steps only while the held-out loss does not rise.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from adaptation_sweep import SHIFTED, make_data  # noqa: E402

from mvstta import TTAWrapper  # noqa: E402
from mvstta.adaptation import adaptation_mode, photometric_objective  # noqa: E402
from mvstta.data import ground_truth, open_dataset, to_device  # noqa: E402
from mvstta.metrics import depth_metrics  # noqa: E402
from mvstta.models import build_model  # noqa: E402

LRS = (1e-5, 1e-4, 1e-3)


def each(fn, proj):
    """``fn`` on every stage's cameras (a dict per stage, or one tensor)."""
    return {k: fn(v) for k, v in proj.items()} if isinstance(proj, dict) else fn(proj)


def first_order_ratios(model, adapter, loss_fn, batch) -> list[float]:
    imgs, dv = batch["imgs"].double(), batch["depth_values"].double()
    proj = each(lambda t: t.double(), batch["proj_matrices"])

    def loss():
        with adaptation_mode(model):
            out = adapter.call(model, imgs[:, :3], adapter.select_views(proj, 3), dv)
            return photometric_objective(loss_fn, adapter, out, imgs, proj)

    params = list(model.parameters())
    l0 = loss()
    g = [torch.zeros_like(p) if x is None else x for p, x in
         zip(params, torch.autograd.grad(l0, params, allow_unused=True))]
    g2, l0 = sum(float((x * x).sum()) for x in g), float(l0.detach())
    ratios = []
    for lr in LRS:
        with torch.no_grad():
            for p, x in zip(params, g):
                p.sub_(lr * x)
        ratios.append((l0 - float(loss().detach())) / (lr * g2))
        with torch.no_grad():
            for p, x in zip(params, g):
                p.add_(lr * x)
    return ratios


def views(batch, idx):
    return batch["imgs"][:, idx], each(lambda t: t[:, idx], batch["proj_matrices"])


def record(tta, out, batch, gt, mask) -> tuple[float, float, float]:
    """(rel, loss on the views the step used, loss on the held-out views) of one output."""
    with torch.no_grad():
        used = photometric_objective(tta.photo_loss, tta.adapter, out, *views(batch, [0, 1, 2, 3, 4]))
        held = photometric_objective(tta.photo_loss, tta.adapter, out, *views(batch, [0, 5, 6]))
    return float(depth_metrics(out["depth"].detach(), gt, mask)["rel"][0]), float(used), float(held)


def held_out(work: Path, lines: list[str]) -> None:
    tta = TTAWrapper.from_checkpoint("casmvsnet-cpu-meta", scene_samples=None, episodic=False, steps=1)
    for preset in SHIFTED:
        root = work / "data" / "val"
        ds = open_dataset(root, num_views=3, extra_views=4, num_depth=192,
                          scenes=sorted(p.name for p in root.iterdir() if p.name.startswith(preset + "_")))
        agree = {"used views": [], "held-out views": []}
        rel = {"no adaptation": [], "guarded": [], "guarded, held-out loss must not rise": []}
        for i, (_, ref) in enumerate(ds.samples):
            batch = to_device(torch.utils.data.default_collate([ds[i]]), torch.device("cpu"))
            if ref not in (0, 3, 6) or batch["imgs"].shape[1] != 7:
                continue
            imgs, proj = views(batch, [0, 1, 2, 3, 4])
            gt, mask = ground_truth(batch)

            with torch.no_grad():
                its = [record(tta, tta.adapter.call(tta.model, imgs[:, :3], tta.adapter.select_views(proj, 3),
                                                    batch["depth_values"]), batch, gt, mask)]
            tta.reset()
            for _ in range(2):  # two guarded steps, one per call, each continuing from the last
                its.append(record(tta, tta(imgs, proj, batch["depth_values"]), batch, gt, mask))
            for a, b in zip(its, its[1:]):
                if b[1] != a[1]:  # a step was taken
                    agree["used views"].append((b[1] > a[1]) == (b[0] > a[0]))
                    agree["held-out views"].append((b[2] > a[2]) == (b[0] > a[0]))
            kept = its[0]
            for it in its[1:]:
                if it[2] > kept[2]:
                    break
                kept = it
            for k, v in zip(rel, (its[0][0], its[-1][0], kept[0])):
                rel[k].append(v)
        lines.append(f"{preset:13s} {len(rel['guarded'])} samples, {len(agree['used views'])} steps; sign agrees "
                     "with rel: " + ", ".join(f"{k} {statistics.fmean(v):.2f}" for k, v in agree.items())
                     + "; mean rel: " + ", ".join(f"{k} {statistics.fmean(v):.3f}" for k, v in rel.items()))
        print(lines[-1], flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/mvstta_sweep", type=Path)
    args = ap.parse_args()
    make_data(args.work)
    torch.manual_seed(0)
    lines = [f"# python benchmarks/guard_diagnostic.py, {datetime.date.today().isoformat()}, {platform.machine()}, "
             f"{os.cpu_count()} CPU cores, torch {torch.__version__}", "",
             f"1. actual / predicted decrease of the photometric loss for a step lr g, lr = {LRS} (float64)"]
    shipped = TTAWrapper.from_checkpoint("casmvsnet-cpu-meta", scene_samples=None, episodic=True)
    shipped.model.double()
    untrained = build_model("casmvsnet-cpu").eval().double()
    ds = open_dataset(args.work / "data" / "val", num_views=3, extra_views=2, num_depth=192)
    for i, (scene, ref) in enumerate(ds.samples):
        if ref != 0 or not scene.endswith("_02000"):
            continue
        batch = torch.utils.data.default_collate([ds[i]])
        for name, model in (("meta-trained", shipped.model), ("untrained", untrained)):
            r = first_order_ratios(model, shipped.adapter, shipped.photo_loss, batch)
            lines.append(f"   {scene} ({name}): " + ", ".join(f"{x:.2f}" for x in r))
            print(lines[-1], flush=True)
    lines += ["", "2. held-out views as the guard's signal (validation, refs 0, 3, 6 of each scene)"]
    held_out(args.work, lines)
    (ROOT / "benchmarks" / "outputs" / "guard_diagnostic.txt").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
