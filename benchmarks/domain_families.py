"""The settings ``domain_sweep.py`` measures (models, families of adaptation settings, validation splits) and how
one is chosen for the shipped checkpoint (``choose``)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from adaptation_page import SHIFTED, TITLES, mean_over, paired, split_runtime  # noqa: E402
from adaptation_sweep import ARMIJO, COARSE, STAGES, cfg  # noqa: E402
from run_experiments import BEFORE_RECIPE_RUNTIME  # noqa: E402

from mvstta import Runtime, TTAConfig  # noqa: E402
from mvstta.models import shipped_checkpoint, tta_config  # noqa: E402
from mvstta.models.registry import read_checkpoint  # noqa: E402

#: outer learning rates of the meta-training aligned with the coarse adaptation (adaptation_sweep.meta_coarse)
COARSE_BETAS = (1e-5, 1e-4)
#: those models by name: (beta, the weight of the primary loss before the steps in the outer loss or None, the
#: shipped checkpoint they start from)
COARSE_MODELS = {**{f"meta-coarse{b:g}": (b, None, "casmvsnet-cpu-baseline") for b in COARSE_BETAS},
                 **{f"meta-coarse-start{b:g}": (b, 1.0, "casmvsnet-cpu-baseline") for b in COARSE_BETAS},
                 "meta-coarse-start-from-meta1e-05": (1e-5, 1.0, "casmvsnet-cpu-meta")}
TITLES.update({f"meta-coarse{b:g}": f"meta-trained for the coarse adaptation (β = {b:g}), CasMVSNet-cpu"
               for b in COARSE_BETAS})
TITLES.update({f"meta-coarse-start{b:g}": f"meta-trained for 2 coarse steps, L_pri(θ) kept (β = {b:g})"
               for b in COARSE_BETAS})
TITLES["meta-coarse-start-from-meta1e-05"] = "from the shipped meta model: 2 coarse steps, L_pri(θ) kept (β = 1e-05)"

MODELS = {"meta": "casmvsnet-cpu-meta", "supervised": "casmvsnet-cpu-baseline",
          "mvs-meta": None, "mvs-supervised": None,  # MVSNet-cpu: trained in WORK (adaptation_sweep.mvsnet_models)
          **dict.fromkeys(COARSE_MODELS)}  # trained in WORK (adaptation_sweep.meta_coarse)
CASCADES = ("meta", "supervised", *COARSE_MODELS)
#: the later layers of stage 1's regulariser (CostRegNet.LAYERS): the decoder, and the bottleneck with it
LATER = {"dec": r"^cost_regularization\.0\.(conv7|conv9|conv11|prob)\.",
         "bneck": r"^cost_regularization\.0\.(conv5|conv6|conv7|conv9|conv11|prob)\."}
GUARD6 = dict(max_coverage_drop=0.01, sufficient_decrease=ARMIJO, backtracks=6)
COV = dict(max_coverage_drop=0.01, backtracks=3)  # the shipped meta checkpoint's guard
# family: (plot style, legend, TTAConfig fields, whether it is for the cascade models or for MVSNet-cpu)
FAMILIES = {
    "stages-armijo6": ("s-", "guarded (coverage + sufficient decrease, 6 backtracks)",
                       dict(photo_stages=STAGES, **GUARD6), True),
    "stages-plain": ("o--", "plain SGD (no guard)", dict(photo_stages=STAGES, guard=False), True),
    "stages-cov": ("^:", "the shipped meta checkpoint's guard (coverage, 3 backtracks, no sufficient decrease)",
                   dict(photo_stages=STAGES, **COV), True),
    "cov-armijo6": ("s-", "guarded (coverage + sufficient decrease, 6 backtracks)", GUARD6, False),
    "plain": ("o--", "plain SGD (no guard)", dict(guard=False), False),
    **{f"coarse{k}-cov": (mark, f"coarse: stage 1's regulariser on stage 1's depth, {k} steps, the shipped guard",
                          dict(**COARSE, steps=k, **COV), True)
       for k, mark in ((6, "D-."), (3, "v-."), (2, "x-."))},
    **{f"coarse6-cov-cap{t:g}": (mark, f"coarse, 6 steps, the shipped guard, each step at most {t:g} of its tensor's "
                                 "norm (max_step)", dict(**COARSE, steps=6, **COV, max_step=t), True)
       for t, mark in ((0.01, "P-"), (0.003, "*-"), (0.03, "h-"))},
    **{f"coarse{k}-cov-cap{t:g}": (mark, f"coarse, {k} steps, the shipped guard, each step at most {t:g} of its "
                                   "tensor's norm: the shipped bound's travel (6 x 0.003) in fewer steps",
                                   dict(**COARSE, steps=k, **COV, max_step=t), True)
       for k, t, mark in ((2, 0.009, "X-"), (3, 0.006, "p-"))},
    **{f"coarse{k}-cov-cap{t:g}-onednn": (mark, f"coarse, {k} steps, the shipped guard, each step at most {t:g} of "
                                          "its tensor's norm, the backward passes of the 3-D convolutions on oneDNN "
                                          "(onednn_backward)",
                                          dict(**COARSE, steps=k, **COV, max_step=t, onednn_backward=True), True)
       for k, t, mark in ((6, 0.003, "*:"), (3, 0.006, "p:"))},
    "coarse3-cov-cap0.006-onednn-fwd": ("p--", "the shipped setting (coarse, 3 steps of at most 0.006 of each "
                                        "tensor's norm, backward passes on oneDNN) with the steps' forward passes "
                                        "on oneDNN too (onednn_forward)",
                                        dict(**COARSE, steps=3, **COV, max_step=0.006, onednn_backward=True,
                                             onednn_forward=True), True),
    **{f"cov-cap{t:g}": (mark, f"the shipped guard, each step at most {t:g} of its tensor's norm (max_step)",
                         dict(**COV, max_step=t), False)
       for t, mark in ((0.01, "P-"), (0.003, "*-"))},
    **{f"coarse{k}-{part}-cap0.03": (mark, f"coarse, stage 1's {words} only, {k} steps, max_step 0.03",
                                     {**COARSE, **COV, "params": LATER[part], "steps": k, "max_step": 0.03}, True)
       for k, part, words, mark in ((6, "dec", "decoder", "<-"), (8, "dec", "decoder", ">-"),
                                    (6, "bneck", "bottleneck and decoder", "d-"))},
}
def config(family: str, alpha: float) -> TTAConfig:
    """2 steps over every parameter (unless the family says otherwise), N = 3, 2 extra source views; the family's
    loss and guard."""
    return cfg(lr=alpha, **split_runtime(FAMILIES[family][2])[0])


def runtime(family: str) -> dict:
    """The wrapper's runtime options the family runs with: PyTorch's backward passes unless it says otherwise."""
    return {**BEFORE_RECIPE_RUNTIME, **split_runtime(FAMILIES[family][2])[1]}


def shipped_is(family: str, alpha: float) -> bool:
    """Whether the shipped meta checkpoint adapts, per sample, as ``config(family, alpha)`` does."""
    ours = tta_config(read_checkpoint(shipped_checkpoint(MODELS["meta"])))  # run with the wrapper's defaults
    return (dataclasses.replace(ours, scene_samples=None, episodic=True) == config(family, alpha)
            and {**Runtime().to_dict(), **runtime(family)} == Runtime().to_dict())


def shipped_among(cells: list[tuple[str, float]]) -> tuple[str, float] | None:
    """The setting of ``cells`` the shipped meta checkpoint adapts with (per sample), if one is."""
    return next((c for c in cells if applies(c[0], "meta") and shipped_is(*c)), None)


def choose(results: dict, cells: list[tuple[str, float]], split: str = "val", rule: str = "mean",
           alphas: list[float] = ()) -> tuple[str, float] | None:
    """The meta-trained model's setting chosen on ``split``'s scenes. Candidates: the families that make no shifted
    domain worse in mean at any of their measured alphas (a step size that transfers, not one lucky alpha).
    ``rule="mean"``: the candidate setting with the lowest mean rel. ``rule="interval"``: the same among the
    candidate families measured at every alpha of ``alphas`` whose every domain's 95 % interval lies at or below
    zero at every one of them (the worst domain helped beyond the scene-to-scene spread, whatever the step size),
    falling back to ``"mean"`` over all candidates when no family is such."""
    none = results.get((split, "meta", "none", None))
    measured = {c: res for c in cells if (res := results.get((split, "meta", *c))) is not None}
    deltas = {c: domain_deltas(res, none) for c, res in measured.items()}
    harmless = {c for c, d in deltas.items() if max(v[0] for v in d.values()) <= 0}
    ok = [c for c in measured if all(d in harmless for d in measured if d[0] == c[0])]
    if rule == "interval":
        clear = [c for c in ok if all((c[0], a) in measured and max(v[2] for v in deltas[(c[0], a)].values()) <= 0
                                      for a in alphas)]
        ok = clear or ok
    return min(ok, key=lambda c: mean_over(measured[c])) if ok else None


RULES = {"mean": "among the families that make no shifted domain worse in mean at any of their measured α, the "
                 "meta-trained model's setting with the lowest mean rel",
         "interval": "among the families measured at every α of `--alphas` that make no shifted domain worse in "
                     "mean at any α and keep every domain's 95 % interval at or below zero at every α, the "
                     "meta-trained model's setting with the lowest mean rel; if no family is such, the same among "
                     "the families that make no domain worse in mean"}

SPLIT_TITLES = {"test": "Test scenes (seeds 3000+)", "val": "Validation scenes (seeds 2000+, 5 per domain)",
                "val2": "Fresh validation scenes (seeds 4000+, 10 per domain)"}


def settings(families: list[str], alphas: list[float], pairs: list[tuple[str, float]]) -> list[tuple[str, float]]:
    """The (family, alpha) settings of a run: every family at every alpha, then each extra pair."""
    out = [(f, a) for f in families for a in alphas]
    return out + [p for p in pairs if p not in out]


def pair(text: str) -> tuple[str, float]:
    """``FAMILY:ALPHA`` of ``--pairs``."""
    fam, _, alpha = text.partition(":")
    if fam not in FAMILIES or not alpha:
        raise argparse.ArgumentTypeError(f"{text!r}: expected FAMILY:ALPHA with FAMILY one of {', '.join(FAMILIES)}")
    return fam, float(alpha)


def applies(family: str, model: str) -> bool:
    return FAMILIES[family][3] == (model in CASCADES)


def domain_deltas(res: dict, none: dict) -> dict[str, tuple[float, float, float]]:
    """Per shifted domain, the paired change of mean rel against no adaptation with its interval."""
    return {d: paired(res, none, [d]) for d in SHIFTED}
