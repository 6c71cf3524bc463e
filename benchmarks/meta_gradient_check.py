"""Does a small step against the meta-gradient lower the outer loss of the same meta-batch? A check of the
meta-objective's smoothness for inner loops of meta-training; writes benchmarks/outputs/meta_gradient_check.txt.

    python benchmarks/meta_gradient_check.py --data TRAIN_SCENES [--batches 3] [--step-sizes FILE]

For each inner loop below and each of ``--batches`` meta-batches of 2 training samples (96x128, 3 views for the
model and 2 more for the loss), the shipped supervised CasMVSNet-cpu's meta-gradient ``g`` of the outer loss
(the primary loss after the inner steps, summed over the batch) is computed; then the outer loss is evaluated
again at ``theta - eps * g / |g|``. Where the meta-objective is smooth at that scale, the change is close to the
first-order prediction ``-eps * |g|``; the plain supervised loss along the same direction is shown beside it.
CasMVSNet centres each later stage's depth hypotheses on the previous stage's depth, detached (as the public
code does): the meta-gradient leaves out how the adapted stage 1 moves those centres, while the outer loss
evaluated again includes it. The entry with the outer loss on stage 1 alone takes that path out.
The largest ``eps`` is about the length of one step of Adam at outer learning rate 1e-5 over the model's
234,320 parameters (1e-5 * sqrt(234320) = 0.0048), the scale meta-training moves at. With ``--step-sizes``
(meta_study.py's ``WORK/runs/smooth_step_sizes.json``), round 2's smooth inner loop is checked too.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
from pathlib import Path

import torch
from torch.utils.data import default_collate

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from mvstta import CascadeDepthLoss, MetaAuxTrainer, PhotometricConsistencyLoss, Runtime, TTAConfig  # noqa: E402
from mvstta.adaptation import set_adaptation_mode  # noqa: E402
from mvstta.cli.train import primary_loss  # noqa: E402
from mvstta.data import open_dataset  # noqa: E402
from mvstta.models import get_backbone, load_checkpoint  # noqa: E402

#: name -> the inner loop (a TTAConfig's fields)
INNER = {
    "recipe: 3 steps of stage 1's regulariser, lr 1, max_step 0.006 (meta_study.py's candidates)":
        dict(steps=3, lr=1.0, params=r"^cost_regularization\.0\.", photo_stages=["stage1"], max_step=0.006),
    "the same, top_k 4 (every source view: no per-pixel choice)":
        dict(steps=3, lr=1.0, params=r"^cost_regularization\.0\.", photo_stages=["stage1"], max_step=0.006,
             top_k=4),
    "the same steps unbounded, lr 1e-3":
        dict(steps=3, lr=1e-3, params=r"^cost_regularization\.0\.", photo_stages=["stage1"]),
    "the shipped meta checkpoint's: 1 step of the last regulariser, lr 0.03, final depth":
        dict(steps=1, lr=0.03, params=r"^cost_regularization\.2\.", photo_stages=None),
    "the recipe, outer loss on stage 1 alone (stage weights 1, 0, 0: what the later stages' detached centres "
    "carry is out of the outer loss)":
        dict(steps=3, lr=1.0, params=r"^cost_regularization\.0\.", photo_stages=["stage1"], max_step=0.006,
             outer_stage_weights=(1.0, 0.0, 0.0)),
}
EPS = (1e-5, 1e-4, 1e-3, 5e-3)
#: round 2's inner loop of meta_study.py, with the per-tensor step sizes of --step-sizes
SMOOTH = "round 2's smooth stand-in: 3 plain steps of stage 1's regulariser, per-tensor step sizes (--step-sizes)"


def check(ds, indices: list[int], fields: dict) -> list[str]:
    model, ck = load_checkpoint("casmvsnet-cpu-baseline")
    set_adaptation_mode(model)
    fields = dict(fields)
    weights = fields.pop("outer_stage_weights", None)
    loss_fn = primary_loss("auto", ck["backbone"])[1] if weights is None else CascadeDepthLoss(weights)
    inner = TTAConfig(model_views=3, photo_views=2, **fields)
    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    trainer = MetaAuxTrainer.from_config(model, PhotometricConsistencyLoss(top_k=inner.top_k), loss_fn, opt, inner,
                                         vectorize=True, runtime=Runtime(onednn_forward=True),
                                         adapter=get_backbone(ck["backbone"]).adapter())
    batch = default_collate([ds[i] for i in indices])
    opt.zero_grad()
    base = trainer.compute_gradients(batch)["primary_loss"]
    g = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    norm = float(torch.sqrt(sum((v ** 2).sum() for v in g.values())))

    def plain() -> float:
        with torch.no_grad():
            out = model(batch["imgs"][:, :3], {k: v[:, :3] for k, v in batch["proj_matrices"].items()},
                        batch["depth_values"])
            return 2 * float(loss_fn(out, batch))  # a sum over the 2 samples, as the outer loss

    plain0, rows = plain(), []
    for eps in EPS:
        with torch.no_grad():
            for n, p in model.named_parameters():
                if n in g:
                    p -= eps * g[n] / norm
        opt.zero_grad()
        outer = trainer.compute_gradients(batch)["primary_loss"]
        supervised = plain()
        with torch.no_grad():
            for n, p in model.named_parameters():
                if n in g:
                    p += eps * g[n] / norm
        rows.append(f"| {indices} | {eps:g} | {base:.4f} | {outer - base:+.4f} | {-eps * norm:+.4f} | "
                    f"{supervised - plain0:+.5f} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="training scenes (e.g. meta_study.py's WORK/data/train)")
    ap.add_argument("--batches", type=int, default=3)
    ap.add_argument("--step-sizes", type=Path, help="JSON {tensor: step size} of round 2's smooth inner loop")
    args = ap.parse_args()
    inner = dict(INNER)
    if args.step_sizes is not None:
        import json

        inner[SMOOTH] = dict(steps=3, lr=1.0, params=r"^cost_regularization\.0\.", photo_stages=["stage1"],
                             step_sizes=json.loads(args.step_sizes.read_text()))
    torch.manual_seed(0)
    torch.set_num_threads(2)
    ds = open_dataset(args.data, num_views=3, extra_views=2, num_depth=192)
    step = max(1, len(ds) // (2 * args.batches))
    batches = [[2 * b * step, (2 * b + 1) * step] for b in range(args.batches)]
    sizes = f" --step-sizes {args.step_sizes}" if args.step_sizes is not None else ""
    lines = [f"# python benchmarks/meta_gradient_check.py --data {args.data} --batches {args.batches}{sizes}: "
             f"{datetime.date.today().isoformat()}, {platform.machine()}, 2 CPU threads, torch {torch.__version__}",
             "", "Outer loss: the primary loss after the inner steps, summed over a meta-batch of 2; change at "
             "theta - eps g/|g| against the first-order prediction -eps |g|; last column: the plain supervised "
             "loss's change along the same direction (summed over the 2 samples).", ""]
    for name, fields in inner.items():
        lines += [f"## {name}", "", "| samples | eps | outer loss | change | predicted | plain loss change |",
                  "|---|---|---|---|---|---|"]
        for indices in batches:
            lines += check(ds, indices, fields)
            print("\n".join(lines[-len(EPS):]), flush=True)
        lines.append("")
    out = ROOT / "benchmarks" / "outputs" / "meta_gradient_check.txt"
    out.write_text("\n".join(lines))
    print(out.read_text())


if __name__ == "__main__":
    main()
