"""``mvstta train`` (supervised pre-training) and ``mvstta meta-train`` (meta-auxiliary training, Alg. 1)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

from ..adaptation.modes import set_adaptation_mode
from ..config import TTAConfig
from ..losses import CascadeDepthLoss, ExpectationDepthLoss, HypothesisCrossEntropyLoss, PhotometricConsistencyLoss
from ..meta import MetaAuxTrainer
from ..models.registry import BACKBONES, build_model, get_backbone, load_checkpoint, save_checkpoint
from ..runtime import Runtime
from . import _dist
from ._data import dataset
from ._errors import CLIError, reraise
from ._options import add_common, add_data_options, check_backbone, device_of
from ._records import check_apart, run_locked
from ._training import first_size, resume_state, rng_state, stop_together, training_loop

LOSSES = {"smooth-l1": CascadeDepthLoss, "expectation-l1": ExpectationDepthLoss,
          "cross-entropy": HypothesisCrossEntropyLoss}


def primary_loss(name: str, backbone: str):
    if name == "auto":
        name = "cross-entropy" if get_backbone(backbone).head == "argmax" else "smooth-l1"
    return name, LOSSES[name]()


def read_step_sizes(path: str | None) -> dict[str, float] | None:
    """``--step-sizes``: the JSON object in ``path`` ({parameter name: step size}), or ``None``."""
    if path is None:
        return None
    try:
        sizes = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CLIError(f"--step-sizes {path}: no such file") from None
    except (OSError, ValueError) as e:
        raise CLIError(f"--step-sizes {path}: not a readable JSON file ({e})") from None
    if not isinstance(sizes, dict):
        raise CLIError(f"--step-sizes {path}: must hold a JSON object {{parameter name: step size}}, "
                       f"got a {type(sizes).__name__}")
    return sizes  # its values are checked by TTAConfig


def runtime_of(args: argparse.Namespace) -> Runtime:
    """How meta-training's convolutions run, from ``--onednn-forward`` / ``--onednn-backward``."""
    return Runtime(onednn_backward=args.onednn_backward, onednn_forward=args.onednn_forward)


def task_shifts(strength: float, seed: int):
    """``training_loop``'s ``augment`` for ``--task-shift``: sample number ``k`` of the run gets the change drawn
    from ``(seed, k)``, whichever process runs it and however often the run was resumed."""
    from ..data.augment import check_strength, photometric_shift

    check_strength(strength, "--task-shift")

    def augment(batch: dict, numbers: list[int]) -> dict:
        imgs = batch["imgs"]
        shifted = [photometric_shift(imgs[b].cpu(), torch.Generator().manual_seed(seed * 1_000_003 + k),
                                     strength).to(imgs.device) for b, k in enumerate(numbers)]
        return {**batch, "imgs": torch.stack(shifted)}

    return augment


def add_train_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="supervised pre-training of a backbone",
                       description="Supervised pre-training. Resumes from OUT/last.pt when it exists.")
    p.add_argument("--data", required=True, help="training dataset folder (any layout the readers support)")
    p.add_argument("--out", required=True, help="output folder (last.pt, model.pt, config.json, log.csv)")
    p.add_argument("--backbone", default="casmvsnet-cpu", help=f"one of {', '.join(sorted(BACKBONES))}")
    p.add_argument("--iters", type=int, default=2000, help="training iterations (batches)")
    p.add_argument("--batch-size", type=int, default=2,
                   help="samples per iteration (the global batch under torchrun)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate, halved at 60%% and 80%% of --iters")
    p.add_argument("--loss", default="auto", choices=["auto", *LOSSES], help="primary loss (auto: by head)")
    p.add_argument("--save-every", type=int, default=50, help="checkpoint interval in iterations")
    add_data_options(p)
    add_common(p)
    p.set_defaults(func=run_train)


def add_meta_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("meta-train", help="meta-auxiliary training from a checkpoint (paper Alg. 1)",
                       description="Meta-auxiliary training (Eq. 11-12). Resumes from OUT/last.pt when it exists.")
    p.add_argument("--data", required=True, help="training dataset folder")
    p.add_argument("--init", required=True, help="checkpoint to start from (model.pt of mvstta train)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--iters", type=int, default=200, help="meta-iterations (200 in the paper)")
    p.add_argument("--batch-size", type=int, default=2, help="meta-batch size B")
    p.add_argument("--inner-steps", type=int, default=1, help="inner photometric steps per sample")
    p.add_argument("--alpha", type=float, default=1e-4, help="inner learning rate")
    p.add_argument("--beta", type=float, default=1e-4, help="outer (meta) learning rate, Adam")
    p.add_argument("--first-order", action="store_true", help="drop second-order terms")
    p.add_argument("--vectorize", action="store_true",
                   help="run a meta-batch's inner loops as one torch.func.vmap computation (same meta-gradient up "
                        "to float rounding; falls back to one sample after another where vmap cannot run)")
    p.add_argument("--onednn-forward", "--onednn", action=argparse.BooleanOptionalAction, default=False,
                   help="on the CPU, run the stride-1 3-D convolutions forward and backward as oneDNN convolutions "
                        "(same meta-gradient up to float rounding; faster for cost volumes with few channels; off "
                        "by default)")
    p.add_argument("--onednn-backward", action=argparse.BooleanOptionalAction, default=False,
                   help="on the CPU, run only the backward passes of one-sample 3-D convolutions outside vmap on "
                        "oneDNN (off by default)")
    p.add_argument("--params", help="regex of the parameters the inner loop adapts (default: all)")
    p.add_argument("--primary-at-start", type=float, metavar="W",
                   help="add W times the primary loss of the model before its inner steps to each sample's outer "
                        "loss (default: the paper's outer loss alone)")
    p.add_argument("--step-rule", default="sgd", choices=["sgd", "relative"],
                   help="inner step rule: sgd (phi - alpha g) or relative (phi - alpha |phi| g/|g| per tensor)")
    p.add_argument("--learn-step-sizes", action="store_true",
                   help="learn one inner step size per adapted tensor (Meta-SGD), starting at --alpha (or "
                        "--step-sizes)")
    p.add_argument("--step-size-lr", type=float, help="outer learning rate of the learned log step sizes "
                                                        "(default: --beta)")
    p.add_argument("--step-sizes", metavar="FILE",
                   help="JSON file of per-tensor inner step sizes ({parameter name: step size}), in place of "
                        "--alpha for those tensors (TTAConfig.step_sizes; with --learn-step-sizes, where they "
                        "start; default: --alpha for every tensor)")
    p.add_argument("--task-shift", type=float, metavar="S",
                   help="give each sample's views one random global change of gamma, contrast, saturation and "
                        "hue of strength S (mvstta.data.augment.photometric_shift), drawn from --seed and the "
                        "sample's place in the run (default: none)")
    p.add_argument("--photo-stages", nargs="+", metavar="STAGE",
                   help="cascade stages the photometric loss scores (default: the final depth only)")
    p.add_argument("--max-step", type=float, metavar="T",
                   help="shorten every inner step to at most T times its tensor's norm (TTAConfig.max_step; "
                        "stored for test time; default: no bound)")
    p.add_argument("--tta-steps", type=int, default=2,
                   help="adaptation steps stored in the checkpoint for test time (default: 2)")
    p.add_argument("--top-k", type=int, default=3, help="top-K source views of the photometric loss")
    p.add_argument("--loss", default="auto", choices=["auto", *LOSSES], help="primary loss (auto: by head)")
    p.add_argument("--bn", default="frozen", choices=["frozen", "train"],
                   help="batch norm during meta-training: frozen (running statistics, as at test-time adaptation; "
                        "default) or train (batch statistics, updated)")
    p.add_argument("--save-every", type=int, default=20, help="checkpoint interval in meta-iterations")
    add_data_options(p, views=3, photo_views=1)
    add_common(p)
    p.set_defaults(func=run_meta)


def _keep_schedule(sched, milestones: list[int], start: int, saved_iters: int | None, iters: int, out: Path) -> None:
    """A run resumed with another ``--iters``: its learning-rate milestones (60 % and 80 % of ``--iters``) become
    the new ones when no decay has happened before ``start`` under either (the run is then the one a fresh run
    with the new ``--iters`` makes); otherwise the change is refused."""
    if saved_iters is None or saved_iters == iters:
        return
    old = sorted(sched.milestones)
    if start >= min(old[0], milestones[0]):
        raise CLIError(f"{out / 'last.pt'} was trained for --iters {saved_iters}: its learning rate already "
                       f"followed milestones {old} (60 % and 80 % of --iters) up to iteration {start}, which "
                       f"--iters {iters} would put at {milestones}; finish with --iters {saved_iters}, or use "
                       "another --out")
    from collections import Counter

    sched.milestones = Counter(milestones)
    if _dist.is_main():
        print(f"--iters {iters} (was {saved_iters}): the learning rate will halve at iterations {milestones}")


def run_train(args: argparse.Namespace) -> int:
    check_apart(Path(args.data), Path(args.out))
    return run_locked(Path(args.out), lambda: _train(args))


def run_meta(args: argparse.Namespace) -> int:
    check_apart(Path(args.data), Path(args.out))
    return run_locked(Path(args.out), lambda: _meta(args))


def _train(args: argparse.Namespace) -> int:
    backbone = check_backbone(args.backbone)
    device = device_of(args.device)
    out = Path(args.out)
    loss_name, loss_fn = primary_loss(args.loss, backbone)
    config = {"command": "train", "backbone": backbone, "data": str(Path(args.data).resolve()), "iters": args.iters,
              "batch_size": args.batch_size, "lr": args.lr, "loss": loss_name, "views": args.views,
              "num_depth": args.num_depth, "interval_scale": args.interval_scale,
              "image_size": list(args.image_size) if args.image_size else None, "scenes": args.scenes,
              "split": args.split, "seed": args.seed, "save_every": args.save_every}
    ds = dataset(args, backbone, need_gt="mvstta train learns from ground-truth depth", extra_views=0)
    config["interval_scale"] = ds.interval_scale  # the value used (the layout's default unless given)
    torch.manual_seed(args.seed)
    model = build_model(backbone).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    milestones = [int(0.6 * args.iters), int(0.8 * args.iters)]
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones, gamma=0.5)
    start = 0
    state = resume_state(out, config)
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["rng"]["torch"])
        start = int(state["step"])
        _keep_schedule(sched, milestones, start, state["config"].get("iters"), args.iters, out)
        if _dist.is_main():
            print(f"resuming {out / 'last.pt'} at iteration {start}/{args.iters}")

    # Under torchrun: DistributedDataParallel averages the gradients of the per-process means, i.e. the mean
    # over the global batch (batch norm statistics stay per process, as DDP without SyncBatchNorm).
    net = torch.nn.parallel.DistributedDataParallel(model) if _dist.world() > 1 else model

    def train_step(batch: dict) -> dict[str, float]:
        failure = None
        try:  # a rank that fails here stops the others before the gradients' all-reduce would leave them waiting
            loss = loss_fn(net(batch["imgs"], batch["proj_matrices"], batch["depth_values"]), batch)
            if not torch.isfinite(loss):
                failure = "non-finite training loss; lower --lr"
        except (ValueError, RuntimeError) as e:
            reraise(e)
            failure = f"{type(e).__name__}: {e}"
        stop_together(failure, f"iteration {sched.last_epoch + 1}", out)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        return {"loss": float(loss.detach()), "lr": opt.param_groups[0]["lr"]}

    def save_last(done: int, log: list[dict]) -> None:
        save_checkpoint(out / "last.pt", model, backbone, config, optimizer=opt.state_dict(),
                        scheduler=sched.state_dict(), step=done, rng=rng_state(), log=log)

    training_loop(args, ds, out, config, start, f"train {backbone}", train_step, save_last,
                  lambda logs: {"loss": logs["loss"]}, history=state.get("log") if state else None)
    if _dist.is_main():
        save_checkpoint(out / "model.pt", model, backbone, config, step=args.iters, training_size=first_size(ds))
        print(f"wrote {out / 'model.pt'}")
    return 0


def _meta(args: argparse.Namespace) -> int:
    device = device_of(args.device)
    out = Path(args.out)
    try:
        init_model, init = load_checkpoint(args.init)
    except (FileNotFoundError, ValueError) as e:
        raise CLIError(str(e)) from None
    backbone = init["backbone"]
    loss_name, loss_fn = primary_loss(args.loss, backbone)
    config = {"command": "meta-train", "backbone": backbone, "init": str(Path(args.init).resolve()),
              "data": str(Path(args.data).resolve()), "iters": args.iters, "batch_size": args.batch_size,
              "inner_steps": args.inner_steps, "alpha": args.alpha, "beta": args.beta,
              "first_order": args.first_order, "vectorize": args.vectorize,
              "runtime": runtime_of(args).to_dict(),
              "params": args.params,
              "primary_at_start": args.primary_at_start, "top_k": args.top_k, "loss": loss_name,
              "bn": args.bn, "step_rule": args.step_rule, "learn_step_sizes": args.learn_step_sizes,
              "step_size_lr": args.step_size_lr, "step_sizes": read_step_sizes(args.step_sizes),
              "task_shift": args.task_shift, "tta_steps": args.tta_steps,
              "photo_stages": args.photo_stages, "max_step": args.max_step,
              "views": args.views, "photo_views": args.photo_views, "num_depth": args.num_depth,
              "interval_scale": args.interval_scale, "image_size": list(args.image_size) if args.image_size else None,
              "scenes": args.scenes, "split": args.split, "seed": args.seed, "save_every": args.save_every}
    ds = dataset(args, backbone, need_gt="mvstta meta-train learns from ground-truth depth")
    config["interval_scale"] = ds.interval_scale  # the value used (the layout's default unless given)
    torch.manual_seed(args.seed)
    model = init_model.to(device)
    if args.bn == "frozen":  # normalisation (and dropout) in eval mode: the rule of test-time adaptation
        set_adaptation_mode(model)
    else:
        model.train()
    opt = torch.optim.Adam(model.parameters(), lr=args.beta)
    try:
        inner = TTAConfig(steps=args.inner_steps, lr=args.alpha, params=args.params, model_views=args.views,
                          top_k=args.top_k, photo_views=args.photo_views, step_rule=args.step_rule,
                          photo_stages=args.photo_stages, max_step=args.max_step, max_step_rows=None,
                          step_sizes=config["step_sizes"])
        trainer = MetaAuxTrainer.from_config(model, PhotometricConsistencyLoss(top_k=args.top_k), loss_fn, opt,
                                             inner, first_order=args.first_order, vectorize=args.vectorize,
                                             runtime=runtime_of(args),
                                             adapter=get_backbone(backbone).adapter(),
                                             learn_step_sizes=args.learn_step_sizes, step_size_lr=args.step_size_lr,
                                             primary_at_start=args.primary_at_start or 0.0)
        TTAConfig(steps=args.tta_steps)  # checked before the work starts
        augment = None if args.task_shift is None else task_shifts(args.task_shift, args.seed)
    except ValueError as e:
        message = str(e)
        if args.step_sizes is not None and message.startswith("step_sizes "):
            message = f"--step-sizes {args.step_sizes}: {message.removeprefix('step_sizes ')}"
        raise CLIError(message) from None
    start = 0
    state = resume_state(out, config)
    if state is not None:
        trainer.load_state_dict(state)
        torch.set_rng_state(state["rng"]["torch"])
        start = int(state.get("iteration", state["step"]))
        if _dist.is_main():
            print(f"resuming {out / 'last.pt'} at meta-iteration {start}/{args.iters}")

    def save_last(done: int, log: list[dict]) -> None:
        trainer.save(out / "last.pt", backbone=backbone, config=config, iteration=done, rng=rng_state(), log=log)

    training_loop(args, ds, out, config, start, f"meta-train {backbone}", trainer.step, save_last,
                  lambda logs: {"primary": logs["primary_loss"], "photo": logs.get("inner_loss_0", float("nan"))},
                  every=10, history=state.get("log") if state else None,
                  augment=augment)
    tta = dataclasses.replace(trainer.adapted_config(), steps=args.tta_steps)  # what eval and the demo use
    if _dist.is_main():
        save_checkpoint(out / "model.pt", model, backbone, config, tta=tta, step=args.iters,
                        training_size=first_size(ds))
        print(f"wrote {out / 'model.pt'}")
    return 0
