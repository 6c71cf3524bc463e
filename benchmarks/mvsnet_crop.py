"""The MVSNet family's recipe, fifth round: the steps on a window of the images (``adapt_crop``), of the regulariser
or of every parameter, against the two lines' default and full adaptation, on the supervised MVSNet-cpu; writes
docs/records/mvsnet_crop.md.

    python benchmarks/mvsnet_crop.py [--mvsnet CKPT] [--work /tmp/mvstta_recipe] [--cells DIR] [--rows ...]
        [--splits val3 test] [--sizes 96x128 192x256] [--scenes 6] [--refs 0 2 4 6] [--views 3] [--page-only]

As benchmarks/mvsnet_recipe.py (the second round), benchmarks/mvsnet_depths.py (the third) and
benchmarks/mvsnet_onestep.py (the fourth), measured the same way, its cells cached with theirs (default
benchmarks/outputs/mvsnet_depths_cells, committed: the two references are the third round's cells). Why these
candidates: every step of the MVSNet family runs its 3-D regulariser forward and backward over the whole cost
volume, and the cheaper settings tried so far changed what the steps see (half resolution: the scene at another
scale than the model was trained at, 38-52 % of the gain, docs/records/mvsnet_recipe.md; fewer hypotheses: a coarser
cost volume, 16-61 %, docs/records/mvsnet_depths.md) or how far they go (one step, 37-62 %). A window of the images
keeps the scale and the hypotheses and costs about its share of the pixels; the window starts at pixel (0, 0), so
the cameras stay as given. ``mvs-crop-*`` adapt the two lines' parameters; ``mvs-all-crop-*`` every parameter
(full adaptation's gain is the larger reference at both sizes, and every parameter on a quarter of the pixels might
cost what the default costs on all of them).

RULE (fixed on 2026-12-24, before any cell of this round was measured): the fourth round's
(benchmarks/mvsnet_onestep.py), unchanged, its text below: """

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import mvsnet_onestep  # noqa: E402
import mvsnet_recipe  # noqa: E402

from mvstta import Runtime  # noqa: E402

__doc__ += mvsnet_onestep.__doc__[mvsnet_onestep.__doc__.index("on the fresh"):]
COST = mvsnet_onestep.COST
#: row -> (the two lines' fields, title); fixed with the rule
CANDIDATES = {
    "mvs-default": mvsnet_recipe.CANDIDATES["mvs-default"],
    "mvs-all": mvsnet_recipe.CANDIDATES["mvs-all"],
    "mvs-crop-half": ({"adapt_crop": 0.5}, "the two lines' parameters, the steps on the top-left window of half of "
                      "each side (a quarter of the pixels at 192x256, a third at 96x128)"),
    "mvs-crop-0.7": ({"adapt_crop": 0.7}, "the two lines' parameters, the steps on the top-left window of about 0.7 "
                     "of each side (half of the pixels)"),
    "mvs-crop-half-fwd": ({"adapt_crop": 0.5, "runtime": Runtime(onednn_forward=True)},
                          "as `mvs-crop-half`, the steps' forward passes on oneDNN (`Runtime(onednn_forward=True)`)"),
    "mvs-all-crop-half": ({"params": None, "adapt_crop": 0.5},
                          "every parameter adapting, the steps on the top-left window of half of each side"),
    "mvs-all-crop-0.35": ({"params": None, "adapt_crop": 0.35},
                          "every parameter adapting, the steps on the top-left window of about 0.35 of each side "
                          "(an eighth of the pixels at 192x256, a twelfth at 96x128)"),
}
ROUND = ("mvsnet_crop.py", "The MVSNet family's recipe: the steps on a window of the images", __doc__, CANDIDATES,
         COST)

if __name__ == "__main__":
    mvsnet_recipe.main(ROUND, HERE.parent / "docs" / "records" / "mvsnet_crop.md",
                       HERE / "outputs" / "mvsnet_depths_cells")
