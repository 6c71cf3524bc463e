"""Is guarded adaptation worse than the plain model on any shifted domain, at any step size? The step-size sweep of
``adaptation_sweep.py`` per domain, on every reference view of its test scenes; writes
docs/records/adaptation_domains.md and docs/records/img/adaptation_domains.png.

    python benchmarks/domain_sweep.py [--work /tmp/mvstta_sweep] [--models meta supervised mvs-meta mvs-supervised]
        [--families stages-armijo6 stages-plain stages-cov cov-armijo6 plain coarse6-cov ...]
        [--alphas 0.001 0.01 0.1 1 10] [--pairs stages-cov:0.01] [--refs 0 1 2 3 4 5 6 7] [--splits test val val2]
        [--page-only] [--ship] [--choose-on val|val2] [--rule mean|interval] [--out docs/records/adaptation_domains.md]
        [--discussion benchmarks/discussions/domain_sweep_discussion.md] [--title TITLE]

``adaptation_sweep.py`` scores reference view 0 of 10 test scenes per domain: 10 samples, too few to tell a domain's
mean change of a few hundredths of rel from scene-to-scene noise. Here every one of a scene's 8 views is a reference
view once (80 samples per domain; intervals are still bootstraps over the 10 scenes, of the paired change of each
scene's mean). Same data, models and settings as ``adaptation_sweep.py`` (its work folder is reused; the MVSNet-cpu
models are trained there as it trains them when they are missing, and so are ``meta-coarse1e-05`` and
``meta-coarse0.0001``, CasMVSNet-cpu meta-trained from the shipped supervised checkpoint with the inner loop of the
coarse adaptation, outer learning rate 1e-5 or 1e-4: ``adaptation_sweep.meta_coarse``, and
``meta-coarse-start1e-05`` / ``meta-coarse-start0.0001``, the same with the primary loss before the steps added
to the outer loss, ``--primary-at-start 1``, and ``meta-coarse-start-from-meta1e-05``, that recipe at 1e-5 from
the shipped meta checkpoint); ``--splits val`` scores the
validation scenes the same way, ``--splits val2`` 10 fresh validation scenes per domain (seeds 4000+, rendered
when first asked for). Families, 2 steps over every parameter: for CasMVSNet-cpu (``meta``, ``supervised``)
``stages-armijo6`` - the per-stage photometric loss with the library's guard (coverage check, sufficient decrease
0.5, 6 backtracks) - and ``stages-plain``, the same steps unguarded (the paper's plain SGD), and ``stages-cov``, the
guard the shipped meta checkpoint carries (coverage check, 3 backtracks, no sufficient-decrease condition); for
MVSNet-cpu (``mvs-meta``, ``mvs-supervised``, one stage) ``cov-armijo6`` and ``plain``, the same on the final depth.
And for CasMVSNet-cpu ``coarseK-cov`` (K = 6, 3, 2): K steps of stage 1's regulariser alone on the photometric loss
of stage 1's depth, with the shipped guard (the cheap setting of speed.py: the steps stop after stage 1), and
``coarse6-cov-capT`` (T = 0.003, 0.01, 0.03), the same 6 steps each at most T of its tensor's norm (``max_step``);
for MVSNet-cpu ``cov-capT`` (T = 0.003, 0.01), its 2 steps with the shipped guard and the same bound; and
``coarseK-dec-cap0.03`` (K = 6, 8) / ``coarse6-bneck-cap0.03``, the coarse steps adapting only the decoder (or the
bottleneck and decoder) of stage 1's regulariser, each step at most 0.03 of its tensor's norm (speed.py's cheapest
settings: the regulariser's earlier layers run once per sample); and ``coarse2-cov-cap0.009`` /
``coarse3-cov-cap0.006``, the shipped bound's travel (6 x 0.003 of each tensor's norm) in 2 or 3 steps; and
``coarse6-cov-cap0.003-onednn`` / ``coarse3-cov-cap0.006-onednn``, the shipped setting and the 3-step one with the
3-D convolutions' backward passes on oneDNN (``TTAWrapper(onednn_backward=True)``); and
``coarse3-cov-cap0.006-onednn-fwd``, the 3-step one with the steps' forward passes on oneDNN too
(``TTAWrapper(onednn_forward=True)``). A
family is run for the models it applies to, at every ``--alphas`` (and at the alpha of each ``--pairs
FAMILY:ALPHA``, a setting to compare against); ``--out`` and ``--discussion`` write a page of some families on its
own. ``--ship`` stores the setting chosen on the validation scenes of ``--choose-on`` in the shipped meta checkpoint,
by ``--rule`` (``choose``): ``mean``, among the families that make no shifted domain worse in mean at any of their
measured alphas, the meta-trained model's setting with the lowest mean rel; ``interval``, the same among the
families that also keep every domain's interval at or below zero at every alpha of ``--alphas`` (if there is one).
Results are cached per model, setting and domain in WORK, so an interrupted run continues; the page lists what was
measured.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import adaptation_sweep  # noqa: E402
from adaptation_page import SHIFTED  # noqa: E402
from adaptation_sweep import evaluate, make_data, mvsnet_models  # noqa: E402
from domain_families import (  # noqa: E402
    CASCADES,
    COARSE_MODELS,
    FAMILIES,
    MODELS,
    RULES,
    SPLIT_TITLES,
    applies,
    choose,
    config,
    pair,
    runtime,
    settings,
)
from domain_page import write_page  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/mvstta_sweep", type=Path)
    ap.add_argument("--models", nargs="+", default=["meta", "supervised", "mvs-meta", "mvs-supervised"],
                    choices=list(MODELS))
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    ap.add_argument("--alphas", nargs="+", type=float, default=[0.001, 0.01, 0.1, 1.0, 10.0])
    ap.add_argument("--pairs", nargs="+", type=pair, default=[], metavar="FAMILY:ALPHA",
                    help="settings to compare against, beyond every family at every alpha")
    ap.add_argument("--refs", nargs="+", type=int, default=list(range(8)))
    ap.add_argument("--splits", nargs="+", default=["test"], choices=list(SPLIT_TITLES))
    ap.add_argument("--choose-on", default="val", choices=["val", "val2"],
                    help="the validation scenes the setting is chosen on (val2: fresh ones, seeds 4000+)")
    ap.add_argument("--rule", default="mean", choices=list(RULES), help="how the setting is chosen (see choose)")
    ap.add_argument("--page-only", action="store_true", help="write the page from what is cached, run nothing new")
    ap.add_argument("--ship", action="store_true", help="store the setting chosen on validation in the shipped meta "
                    "checkpoint (per sample: scene_adaptation.py --ship chooses per-scene settings for it)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "records" / "adaptation_domains.md",
                    help="the page (its plot: img/<its name>.png beside it)")
    ap.add_argument("--discussion", type=Path,
                    default=ROOT / "benchmarks" / "discussions" / "domain_sweep_discussion.md",
                    help="the reading appended to the page")
    ap.add_argument("--title", default="Adaptation per domain: every reference view of the test scenes")
    args = ap.parse_args()
    started = time.perf_counter()
    torch.manual_seed(0)
    make_data(args.work, ("train", "val", "test", *(s for s in args.splits if s == "val2")))
    refs = tuple(args.refs)
    tag = "refs" + "".join(map(str, refs))
    results: dict = {}

    ckpts = dict(MODELS)
    if any(m not in CASCADES for m in args.models):  # trains them when missing (not with --page-only)
        ckpts.update(mvsnet_models(args.work, train=not args.page_only))
    for m, (b, w, init) in COARSE_MODELS.items():
        if m in args.models:
            ckpts[m] = adaptation_sweep.meta_coarse(args.work, b, train=not args.page_only, primary_at_start=w,
                                                    init=init)

    def run(split: str, m: str, fam: str, a: float | None) -> None:
        name = f"domains_{m}_{fam}_{a:g}_{tag}" if a is not None else f"domains_{m}_none_{tag}"
        cache = args.work / "sweep" / name / split
        if args.page_only and not all((cache / f"{d}.json").is_file() for d in SHIFTED):
            return
        conf = config(fam, a) if a is not None else None
        results[(split, m, fam, a)] = {d: evaluate(args.work, name, ckpts[m], split, d, conf, refs,
                                                   runtime(fam) if a is not None else None) for d in SHIFTED}

    cells = settings(args.families, args.alphas, args.pairs)
    for split in args.splits:
        for m in args.models:  # in the order given: the guarded family first, it is what the page is about
            run(split, m, "none", None)
            for fam, a in [c for c in cells if applies(c[0], m)]:
                run(split, m, fam, a)
    models = [m for m in args.models if any((s, m, "none", None) in results for s in SPLIT_TITLES)]
    if args.ship and (chosen := choose(results, cells, args.choose_on, args.rule, args.alphas)) is not None:
        from adaptation_sweep import ship

        # per sample (episodic, no scene_samples): per-scene settings were chosen for another setting, and
        # scene_adaptation.py --ship chooses them again for this one
        ship(MODELS["meta"], config(*chosen))
    command = "python benchmarks/domain_sweep.py " + shlex.join(a for a in sys.argv[1:] if a != "--page-only")
    write_page(results, models, cells, refs, time.perf_counter() - started, command.strip(),
               args.work, args.out, args.discussion, args.title, args.choose_on, args.rule, args.alphas)


if __name__ == "__main__":
    main()
