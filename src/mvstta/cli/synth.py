"""``mvstta synth``: write a procedural dataset."""

from __future__ import annotations

import argparse

from ..data.synthetic import PRESETS, generate_dataset
from ._common import CLIError, add_common


def add_synth_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="write a procedural multi-view dataset",
                       description="Write procedural scenes (DTU test-tree layout plus depth maps) to OUT. Scene "
                                   "seeds are SEED, SEED+1, ...: use disjoint ranges for train/val/test.")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--presets", nargs="+", default=["train"], help=f"domains: {', '.join(PRESETS)}")
    p.add_argument("--scenes", type=int, default=10, help="scenes per preset")
    p.add_argument("--views", type=int, default=10, help="views per scene")
    p.add_argument("--size", type=int, nargs=2, default=[128, 160], metavar=("H", "W"),
                   help="image height and width in pixels")
    p.add_argument("--overwrite", action="store_true", help="replace existing scene folders")
    add_common(p)
    p.set_defaults(func=run_synth)


def run_synth(args: argparse.Namespace) -> int:
    unknown = [n for n in args.presets if n not in PRESETS]
    if unknown:
        raise CLIError(f"unknown preset(s) {unknown}; choose from {', '.join(PRESETS)}")
    try:
        paths = generate_dataset(args.out, presets=args.presets, scenes=args.scenes, views=args.views,
                                 height=args.size[0], width=args.size[1], seed=args.seed, overwrite=args.overwrite,
                                 progress=True)
    except (FileExistsError, ValueError) as e:
        raise CLIError(str(e)) from None
    print(f"wrote {len(paths)} scenes to {args.out}")
    return 0
