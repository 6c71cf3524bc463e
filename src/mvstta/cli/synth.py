"""``mvstta synth``: write a procedural dataset."""

from __future__ import annotations

import argparse

from ..data.synthetic import PRESETS, check_new, generate_dataset, scene_folders
from . import _dist
from ._errors import CLIError
from ._options import add_common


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
    """Under torchrun each process writes its share of the scenes (every n-th); rank 0 reports."""
    unknown = [n for n in args.presets if n not in PRESETS]
    if unknown:
        raise CLIError(f"unknown preset(s) {unknown}; choose from {', '.join(PRESETS)}")
    n, main = _dist.world(), _dist.is_main()
    failure, paths = None, []
    try:
        if n > 1 and not args.overwrite:  # every rank looks at every folder before any rank writes one
            try:
                check_new([path for _, _, path in scene_folders(args.out, args.presets, args.scenes, args.seed)])
            finally:
                _dist.barrier()
        paths = generate_dataset(args.out, presets=args.presets, scenes=args.scenes, views=args.views,
                                 height=args.size[0], width=args.size[1], seed=args.seed, overwrite=args.overwrite,
                                 progress=main, share=(_dist.rank(), n))
    except (FileExistsError, ValueError) as e:
        failure = str(e)
    said = _dist.failures(failure)
    if said:
        raise CLIError("; ".join(said), quiet=not main)
    written = sum(_dist.gather(len(paths)))
    if main:
        print(f"wrote {written} scenes to {args.out}" + (f" ({n} processes)" if n > 1 else ""))
    return 0
