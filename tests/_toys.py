"""Small models and helpers for the tests."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torch import Tensor, nn


def benchmark_module(name: str):
    """A module of ``benchmarks/`` (not installed with the package: the tests that check a benchmark's rule or
    switch import it from the checkout)."""
    import importlib

    folder = str(Path(__file__).resolve().parents[1] / "benchmarks")
    if folder not in sys.path:
        sys.path.insert(0, folder)
    return importlib.import_module(name)  # a benchmark that does not import is a failure, never a skip


class ScaledDepthToy(nn.Module):
    """Predicts ``depth = prior * (scale + 0.05 * tanh(mean(BN(conv(reference image)))))``.

    ``prior`` is a fixed depth map (a buffer), so the photometric loss has its minimum where the predicted
    depth equals the truth: ``scale`` near 1 when ``prior`` is the ground truth. It has batch norm (running
    statistics that a training-mode forward would update) and a dropout layer, and follows the cascade
    contract (``out["stageK"]`` and ``out["depth"]`` at the last stage's resolution).
    """

    def __init__(self, prior: Tensor, init_scale: float = 0.9, stage: str = "stage3") -> None:
        super().__init__()
        self.register_buffer("prior", prior.clone())
        self.scale = nn.Parameter(torch.tensor(float(init_scale), dtype=prior.dtype))
        self.conv = nn.Conv2d(3, 2, 3, padding=1).to(prior.dtype)
        self.bn = nn.BatchNorm2d(2).to(prior.dtype)
        self.drop = nn.Dropout(0.5)
        self.stage = stage
        self.calls: list[tuple[int, ...]] = []

    def forward(self, imgs: Tensor, proj_matrices, depth_values: Tensor) -> dict:
        self.calls.append(tuple(imgs.shape))
        h, w = self.prior.shape[-2:]
        ref = torch.nn.functional.interpolate(imgs[:, 0], size=(h, w), mode="bilinear", align_corners=False)
        feat = self.drop(self.bn(self.conv(ref)))
        corr = 0.05 * torch.tanh(feat.mean(dim=(1, 2, 3)))
        depth = self.prior * (self.scale + corr)[:, None, None]
        return {self.stage: {"depth": depth}, "depth": depth}


class ResampledPriorToy(ScaledDepthToy):
    """:class:`ScaledDepthToy` whose output follows the input's resolution, as an MVS network's does: the prior
    (the truth at full resolution) is taken at the images' size by nearest sampling, which at half size is every
    second pixel (the convention of rescaled cameras), so ``scale = 1`` is the photometric minimum at any size."""

    def forward(self, imgs: Tensor, proj_matrices, depth_values: Tensor) -> dict:
        self.calls.append(tuple(imgs.shape))
        size = tuple(imgs.shape[-2:])
        prior = torch.nn.functional.interpolate(self.prior[:, None], size=size, mode="nearest")[:, 0]
        feat = self.drop(self.bn(self.conv(imgs[:, 0])))
        depth = prior * (self.scale + 0.05 * torch.tanh(feat.mean(dim=(1, 2, 3))))[:, None, None]
        return {self.stage: {"depth": depth}, "depth": depth}


def op_counts(fn) -> dict[str, int]:
    """How many times each operator ran in ``fn()`` (``aten::...`` names), from the profiler's raw events: the
    profiler's ``key_averages()`` takes seconds for a run of many small ops, these a tenth of a second."""
    from collections import Counter

    from torch.profiler import profile

    with profile() as prof:
        fn()
    return dict(Counter(e.name() for e in prof.profiler.kineto_results.events()))


def snapshot(model: nn.Module) -> dict:
    """Everything TTA must leave untouched, cloned."""
    return {
        "params": {k: v.detach().clone() for k, v in model.named_parameters()},
        "buffers": {k: v.clone() for k, v in model.named_buffers()},
        "grads": {k: None if v.grad is None else v.grad.clone() for k, v in model.named_parameters()},
        "requires_grad": {k: v.requires_grad for k, v in model.named_parameters()},
        "training": {k: m.training for k, m in model.named_modules()},
    }


def assert_same_snapshot(a: dict, b: dict) -> None:
    for k in a["params"]:
        assert torch.equal(a["params"][k], b["params"][k]), f"parameter {k} changed"
    for k in a["buffers"]:
        assert torch.equal(a["buffers"][k], b["buffers"][k]), f"buffer {k} changed"
    for k in a["grads"]:
        ga, gb = a["grads"][k], b["grads"][k]
        assert (ga is None) == (gb is None), f".grad of {k} appeared or vanished"
        if ga is not None:
            assert torch.equal(ga, gb), f".grad of {k} changed"
    assert a["requires_grad"] == b["requires_grad"]
    assert a["training"] == b["training"]


#: The settings the tests of adaptation's mechanics (guard, step rules, costs) were written for: unbounded steps of
#: every parameter on the final depth's loss, the same steps at every size, 6 backtracks with a sufficient-decrease
#: condition (and, for :func:`wrapper`, PyTorch's backward passes). The library's defaults (the recipe) are tested
#: in tests/adaptation/test_plan.py.
MECHANICS = dict(params=None, photo_stages=None, max_step=None, steps_rows=None,
                 guard={"backtracks": 6, "sufficient_decrease": 0.5})


def _mechanics(fields: dict) -> dict:
    """:data:`MECHANICS` with ``fields`` in place of its own; a field of the guard given on its own (``backtracks=2``)
    changes that field of MECHANICS's guard (``guard=False`` turns it off)."""
    from mvstta.config import GUARD_FIELDS

    flat = {k: fields.pop(k) for k in GUARD_FIELDS if k in fields}
    if fields.get("guard") is True:  # on: MECHANICS's guard
        fields["guard"] = MECHANICS["guard"]
    out = {**MECHANICS, **fields}
    if flat and out["guard"] not in (None, False):  # without a guard its fields mean nothing
        out["guard"] = {**(vars(out["guard"]) if not isinstance(out["guard"], dict) else out["guard"]), **flat}
    return out


def wrapper(model, photo_loss=None, **fields):
    """``TTAWrapper(model, photo_loss, **fields)`` with :data:`MECHANICS` (`_mechanics`) and PyTorch's backward passes
    where ``fields`` do not say otherwise."""
    from mvstta import PYTORCH_RUNTIME, TTAWrapper

    return TTAWrapper(model, photo_loss, **{"runtime": PYTORCH_RUNTIME, **_mechanics(fields)})


def config(**fields):
    """``TTAConfig(**fields)`` with :data:`MECHANICS` (`_mechanics`) where ``fields`` do not say otherwise."""
    from mvstta import TTAConfig

    return TTAConfig(**_mechanics(fields))
