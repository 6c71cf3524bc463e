"""The MVSNet family's recipe, sixth round: the MVSNet-cpu meta-trained for one step, against the two lines' default
and full adaptation of the supervised MVSNet-cpu; writes docs/records/mvsnet_meta.md.

    python benchmarks/mvsnet_meta.py [--mvsnet CKPT] [--work /tmp/mvstta_recipe] [--cells DIR] [--rows ...]
        [--splits val3 test] [--sizes 96x128 192x256] [--scenes 6] [--refs 0 2 4 6] [--views 3] [--page-only]

As the fourth round (benchmarks/mvsnet_onestep.py), measured the same way, its cells cached with the third round's
(default benchmarks/outputs/mvsnet_depths_cells, committed: the two references are that round's cells). Why this
candidate: five rounds found no cheaper setting of the supervised MVSNet-cpu with 90 % of the larger reference gain;
one step of three times the bound (``mvs-1-x3``, about 3x plain at 96x128 and 192x256) kept 47 % and 61 % of it
(docs/records/mvsnet_onestep.md). Meta-auxiliary training optimises the weights for what that one step does, the
paper's own answer to few steps; on the CasMVSNet-cpu it added nothing (docs/records/meta_study.md), whose
second-order candidates diverged, so this one is first order. The candidate's checkpoint is trained first
(``train``, into WORK/runs/mvs-meta; a killed run continues from its last.pt; then committed as ``META``) with the
options ``TRAIN`` gives, on the training scenes only.

RULE (fixed on 2026-12-24, before the candidate was trained or any of its cells measured): the fourth round's,
unchanged: on the fresh validation scenes (``val3``), at every size of ``--sizes``, a candidate must

1. cost at most ``COST`` (3.0) times plain inference (time / plain, sums of seconds);
2. keep at least ``GAIN`` (90 %) of the larger of the two reference gains, the two lines' default (``mvs-default``)
   and full adaptation (``mvs-all``), the gain being the decrease of mean rel against plain inference (the
   candidate's against its own plain inference);
3. leave no shifted domain significantly worse: no domain whose 95 % interval of the paired per-scene change lies
   above zero.

If it passes it would be measured on the public MVSNet before anything ships (a public user would need to
meta-train their model the same way). The test scenes are measured afterwards for the candidate and reported
whatever they show; they choose nothing.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import mvsnet_onestep  # noqa: E402
import mvsnet_recipe  # noqa: E402

COST = mvsnet_onestep.COST
SUPERVISED = HERE / "checkpoints" / "mvsnet-cpu-supervised.pt"
#: the candidate's meta-training: first order, outer learning rate 1e-5, 2000 meta-iterations of 2 samples, each
#: one step of the regulariser at most 0.018 of each tensor's norm (``mvs-1-x3``'s step) on the training scenes
TRAIN = ("--init", str(SUPERVISED), "--iters", "2000", "--batch-size", "2", "--first-order", "--beta", "1e-5",
         "--alpha", "1", "--inner-steps", "1", "--max-step", "0.018", "--tta-steps", "1",
         "--params", r"^cost_regularization\.", "--views", "3", "--num-depth", "48", "--interval-scale", "4",
         "--onednn-forward", "--save-every", "50")
#: the candidate's checkpoint, committed (``train`` makes it)
META = HERE / "checkpoints" / "mvsnet-cpu-meta-one-step.pt"
#: row -> (the two lines' fields, title[, the checkpoint it wraps: the supervised MVSNet-cpu where not given])
CANDIDATES = {
    "mvs-default": mvsnet_recipe.CANDIDATES["mvs-default"],
    "mvs-all": mvsnet_recipe.CANDIDATES["mvs-all"],
    "mvs-meta-1-x3": ({"steps": 1, "max_step": 0.018},
                      "the MVSNet-cpu meta-trained for it (``TRAIN``), 1 step of three times the bound", META),
}
#: written on 2026-12-25 after the verdict, when the cells showed what the rule's gain measures for this candidate
AFTER = """
**Read after the verdict: the pass is hollow, and nothing ships.** The rule measures a candidate's gain against its
own plain inference. Meta-training made the MVSNet-cpu's plain inference much worse (mean rel 12.381 against the
supervised model's 8.807 at 96x128, 13.713 against 10.409 at 192x256), and its one step mostly undoes that: adapted,
it reaches 8.872 and 11.216, no better than the supervised model without any adaptation (8.807, 10.409) and far from
the references adapted (the default 7.196 and 8.888, full adaptation 6.661 and 8.715); on the test scenes the same
(7.982 and 10.087 adapted, against the supervised model's plain 7.946 and 9.470). A user would get a model no better
than the one they started from. So the candidate is not the family's recipe, and it is not measured on the
public MVSNet. The rule's loophole (a gain against a plain inference that the candidate itself changed) is named
here for the next round: a candidate that changes the weights is to be judged by its adapted rel against the
supervised model's plain and adapted rel, not against its own plain. (The meta-training's outer loss weighs the
model only after the step, the paper's Eq. 12 with ``w = 0``; ``--primary-at-start`` weighs it before the step too,
untried here.)
"""
ROUND = ("mvsnet_meta.py", "The MVSNet family's recipe: meta-trained for one step", __doc__, CANDIDATES, COST,
         AFTER)


def train(work: Path) -> None:
    """`META`, unless it exists: meta-trained into WORK/runs/mvs-meta (a killed run continues from its last.pt) on
    the training scenes (the ``train`` preset, rendered as the supervised model's were), then copied."""
    if META.is_file():
        return
    out, data = work / "runs" / "mvs-meta", work / "data" / "train-mvsnet"
    cli = [sys.executable, "-m", "mvstta"]
    if not data.is_dir():
        subprocess.run([*cli, "synth", "--out", str(data), "--presets", "train", "--scenes", "40", "--views", "8",
                        "--size", "96", "128", "--seed", "1000"], check=True)
    subprocess.run([*cli, "meta-train", "--data", str(data), "--out", str(out), *TRAIN], check=True)
    shutil.copyfile(out / "model.pt", META)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_recipe"))
    ap.add_argument("--page-only", action="store_true")
    first, _ = ap.parse_known_args()
    if not first.page_only:
        train(first.work)
    mvsnet_recipe.main(ROUND, HERE.parent / "docs" / "records" / "mvsnet_meta.md",
                       HERE / "outputs" / "mvsnet_depths_cells")
