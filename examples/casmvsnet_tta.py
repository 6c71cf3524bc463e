"""CasMVSNet + MVS-TTA in two lines, on a procedural scene from a shifted domain.

Loads a CasMVSNet checkpoint (``--checkpoint``, a state dict) or, without one, pre-trains a CPU-size
CasMVSNet with ground truth on procedural training-domain scenes for ``--iters`` iterations. Then it
evaluates a scene of another domain (``--preset``) as is and wrapped in ``TTAWrapper``, and prints the depth
metrics of both.

    python examples/casmvsnet_tta.py [--preset lighting] [--iters 150] [--steps N] [--max-step T]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from torch.utils.data import DataLoader

from mvstta import CascadeDepthLoss, DepthMetricAccumulator, PhotometricConsistencyLoss, TTAWrapper
from mvstta.data import FolderDataset
from mvstta.data.synthetic import PRESETS, generate_dataset
from mvstta.models import CasMVSNet

CPU_SIZE = dict(ndepths=(16, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="CasMVSNet state dict (torch.save(model.state_dict()))")
    ap.add_argument("--preset", default="lighting", choices=sorted(PRESETS), help="domain of the test scene")
    ap.add_argument("--iters", type=int, default=150, help="pre-training iterations without --checkpoint")
    ap.add_argument("--steps", type=int, help="adaptation steps (default: the library's)")
    ap.add_argument("--max-step", type=float,
                    help="each step at most this share of each tensor's norm (default: the library's)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    work = tempfile.mkdtemp(prefix="mvstta_example_")
    size = dict(views=5, height=64, width=96)

    model = CasMVSNet(**CPU_SIZE)
    if args.checkpoint:
        model.load_state_dict(torch.load(args.checkpoint, map_location="cpu", weights_only=True))
    else:
        generate_dataset(f"{work}/train", presets="train", scenes=4, seed=1000, **size)
        train = FolderDataset(f"{work}/train", num_views=3, num_depth=64)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        loss_fn = CascadeDepthLoss()
        model.train()
        t0, it = time.perf_counter(), 0
        while it < args.iters:
            for batch in DataLoader(train, batch_size=2, shuffle=True):
                loss = loss_fn(model(batch["imgs"], batch["proj_matrices"], batch["depth_values"]), batch)
                opt.zero_grad()
                loss.backward()
                opt.step()
                it += 1
                if it >= args.iters:
                    break
        print(f"pre-trained {args.iters} iterations in {time.perf_counter() - t0:.1f}s (last loss {loss.item():.3f})")
    model.eval()

    # The two lines (the library's defaults, but for what the command line overrides):
    overrides = {k: v for k, v in {"steps": args.steps, "max_step": args.max_step}.items() if v is not None}
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), model_views=3,  # not the default: the model sees its 3
                     **overrides)                                          # training views, the loss also a 4th

    generate_dataset(f"{work}/test", presets=args.preset, scenes=1, seed=0, **size)
    test = FolderDataset(f"{work}/test", num_views=3, extra_views=1, num_depth=64)
    accs = {"baseline": DepthMetricAccumulator(), "MVS-TTA": DepthMetricAccumulator()}
    for batch in DataLoader(test, batch_size=1):
        gt, mask = batch["depth"]["stage3"], batch["mask"]["stage3"]
        with torch.no_grad():
            base = model(batch["imgs"][:, :3], {k: v[:, :3] for k, v in batch["proj_matrices"].items()},
                         batch["depth_values"])
        out = tta(batch["imgs"], batch["proj_matrices"], batch["depth_values"])
        accs["baseline"].update(base["depth"], gt, mask)
        accs["MVS-TTA"].update(out["depth"], gt, mask)
    print(f"{args.preset} scene, {len(test)} reference views")
    print(f"{'':10s}{'rel':>8s}{'tau_1.03':>10s}{'tau_1.10':>10s}")
    for name, acc in accs.items():
        m = acc.compute()
        print(f"{name:10s}{m['rel']:8.3f}{m['tau_1.03']:10.2f}{m['tau_1.10']:10.2f}")


if __name__ == "__main__":
    main()
