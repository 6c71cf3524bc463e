"""The unmodified public GeoMVSNet adapting itself at test time, in two lines.

Imports ``GeoMVSNet`` from a checkout of the public code (``--repo``, the folder holding ``models/``), builds
it with the defaults of its ``models/utils/opts.py``, optionally loads a checkpoint, and evaluates a few
reference views of any layout mvstta reads (``--data``; images cropped to multiples of 64) as is and wrapped
in ``TTAWrapper`` through ``ExpectationDepth(GeoMVSNetAdapter())``.

    python examples/public_geomvsnet.py --repo ~/GeoMVSNet --data ~/dtu_test --scene scan1 \
        [--checkpoint geomvsnet.ckpt] [--views 5 --photo-views 2 --steps N]

Nothing of the public code is copied into mvstta: it is imported from your checkout.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from mvstta import DepthMetricAccumulator, ExpectationDepth, GeoMVSNetAdapter, PhotometricConsistencyLoss, TTAWrapper
from mvstta.data import open_dataset

#: the defaults of the public models/utils/opts.py
PUBLIC = dict(levels=4, hypo_plane_num_stages=[8, 8, 4, 4], depth_interal_ratio_stages=[0.5, 0.5, 0.5, 1],
              feat_base_channel=8, reg_base_channel=8, group_cor_dim_stages=[8, 8, 4, 4])


def public_model(repo: Path, checkpoint: str | None) -> torch.nn.Module:
    sys.path.insert(0, str(repo))
    from models.geomvsnet import GeoMVSNet  # the public code, unmodified

    model = GeoMVSNet(**PUBLIC)
    if checkpoint:
        state = torch.load(checkpoint, map_location="cpu", weights_only=True)
        model.load_state_dict(state.get("model", state), strict=True)
    return model.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repo", required=True, type=Path, help="checkout of the public GeoMVSNet code")
    ap.add_argument("--data", required=True, help="a dataset folder (DTU, BlendedMVS or a plain folder)")
    ap.add_argument("--scene", help="the scene to evaluate (default: the first)")
    ap.add_argument("--checkpoint", help="a checkpoint of the public train.py")
    ap.add_argument("--views", type=int, default=5, help="views the model sees")
    ap.add_argument("--photo-views", type=int, default=2, help="extra source views for the photometric loss")
    ap.add_argument("--num-depth", type=int, default=192)
    ap.add_argument("--samples", type=int, default=3, help="reference views to evaluate")
    ap.add_argument("--steps", type=int, help="adaptation steps (default: the library's)")
    args = ap.parse_args()

    model = public_model(args.repo, args.checkpoint)
    ds = open_dataset(args.data, num_views=args.views, extra_views=args.photo_views, num_depth=args.num_depth,
                      scenes=[args.scene] if args.scene else None, divisible_by=64)
    adapter = GeoMVSNetAdapter()
    # Line 1: wrap the unmodified model (its argmax depth replaced by the expectation, for a gradient) ...
    overrides = {"steps": args.steps} if args.steps is not None else {}
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=ExpectationDepth(adapter),
                     model_views=args.views,  # not the default: the loss scores the --photo-views the model does
                     **overrides)             # not see

    accs = {"public GeoMVSNet": DepthMetricAccumulator(), "+ MVS-TTA": DepthMetricAccumulator()}
    for i in range(min(args.samples, len(ds))):
        b = torch.utils.data.default_collate([ds[i]])
        n = args.views
        gt, mask = b["depth"]["stage3"], b["mask"]["stage3"]
        with torch.no_grad():
            plain = adapter.call(model, b["imgs"][:, :n], adapter.select_views(b["proj_matrices"], n),
                                 b["depth_values"])
        adapted = tta(b["imgs"], b["proj_matrices"], b["depth_values"])  # ... line 2: call it as the model
        accs["public GeoMVSNet"].update(plain["depth"], gt, mask)
        accs["+ MVS-TTA"].update(adapted["depth"].detach(), gt, mask)
    print(f"{'':18s}{'rel':>8s}{'tau_1.03':>10s}{'tau_1.10':>10s}")
    for name, acc in accs.items():
        m = acc.compute()
        print(f"{name:18s}{m['rel']:8.3f}{m['tau_1.03']:10.2f}{m['tau_1.10']:10.2f}")


if __name__ == "__main__":
    main()
