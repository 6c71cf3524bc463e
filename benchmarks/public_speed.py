"""The two lines on the unmodified public code: plain inference against `TTAWrapper` with the steps' shortcuts
found from the model's calls (the default) and without them (every step runs the whole model). Writes
benchmarks/outputs/NAME.json and docs/records/NAME.md (``--name``, default ``public_speed``).

    pip install einops torchvision   # MVSFormer++ and TransMVSNet need einops; cascade-stereo's and
                                     # TransMVSNet's modules import torchvision
    python benchmarks/public_speed.py --cascade-stereo ~/cascade-stereo --mvsnet ~/MVSNet_pytorch \
        [--transmvsnet ~/TransMVSNet] [--geomvsnet ~/GeoMVSNet] [--mvsformerpp ~/MVSFormerPlusPlus] \
        [--sizes 128x192 256x320] [--reps 5] [--variants NAME=JSON ...] [--name public_speed]

Each public repository is a local checkout given by path (never fetched; nothing of it is copied here). Each
family and size runs in a fresh subprocess: the public model with random weights (seed 0) and its
normalisation statistics calibrated on the scene (three forward passes in training mode, cumulative
averages), then eval mode; one procedural scene (`textured_plane_scene`, 4 views, seed 3, 192 hypotheses).
**First call**: a fresh copy of the model per variant, the wrapper's first call (the recipe's one-time
resolution, and with shortcuts their search). **Steady state**: after one call of each, plain inference, the
two lines with shortcuts and without them alternate ``--reps`` times (median and min-max seconds; the ratios
are of the medians, measured side by side in one process). Also: the steps taken and the photometric loss
before and after (with and without shortcuts), the largest difference of the two predictions, and the plan
the shortcuts found. ``--variants NAME=JSON``: more wrappers with shortcuts in the same alternation, each the two
lines with the JSON's keywords (`TTAConfig` fields; ``"runtime"``: `Runtime`'s), e.g.
``fwd='{"runtime": {"onednn_forward": true}}'``; the page gives their cost, steps, loss and the largest
difference of their depth from the default's (a setting that changes the steps changes the depth).
"""

from __future__ import annotations

import argparse
import copy
import datetime
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
FAMILIES = ("reference", "casmvsnet", "mvsnet", "transmvsnet", "geomvsnet", "mvsformerpp")
REPO_FLAG = {"reference": None, "casmvsnet": "cascade_stereo", "mvsnet": "mvsnet", "transmvsnet": "transmvsnet",
             "geomvsnet": "geomvsnet", "mvsformerpp": "mvsformerpp"}


def public_model(family: str, repo: Path) -> torch.nn.Module:
    """The public model of ``family`` from its checkout, unmodified, with the public DTU settings."""
    sys.path.insert(0, str(ROOT / "examples"))
    if family == "reference":  # the project's CasMVSNet, the public architecture with its own split, stop, resume
        from mvstta.models import CasMVSNet

        return CasMVSNet().eval()
    if family == "casmvsnet":
        from public_casmvsnet import public_model as cascade

        return cascade(repo, None)
    if family == "geomvsnet":
        from public_geomvsnet import public_model as geo

        return geo(repo, None)
    if family == "mvsformerpp":
        from public_mvsformer import public_model as former

        return former(repo, "config/mvsformer++.json", None, None)
    sys.path.insert(0, str(repo))
    if family == "mvsnet":
        from models.mvsnet import MVSNet

        return MVSNet(refine=False).eval()
    from models.TransMVSNet import TransMVSNet  # needs torchvision (its deformable convolutions) and einops

    return TransMVSNet(ndepths=[48, 32, 8], depth_interals_ratio=[4, 2, 1], cr_base_chs=[8, 8, 8]).eval()


def adapter(family: str, shortcuts: bool):
    from mvstta import CascadeAdapter, ExpectationDepth, GeoMVSNetAdapter, MVSFormerPPAdapter, ProjectionAdapter

    if family == "reference" and not shortcuts:
        return _whole_adapter()
    inner = {"reference": CascadeAdapter, "casmvsnet": CascadeAdapter, "transmvsnet": CascadeAdapter,
             "mvsnet": ProjectionAdapter, "geomvsnet": GeoMVSNetAdapter, "mvsformerpp": MVSFormerPPAdapter}[family]()
    inner.shortcuts = shortcuts
    return ExpectationDepth(inner) if family in ("transmvsnet", "geomvsnet") else inner


def _whole_adapter():
    from mvstta import CascadeAdapter

    class Whole(CascadeAdapter):
        """The reference model run whole in every step: no split, no stop, no shortcuts."""

        shortcuts = False

        def split(self, model, adapted):
            return None

    return Whole()


def calibrate(model: torch.nn.Module, call) -> None:
    """Normalisation statistics from the scene: three passes in training mode, cumulative averages."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    with torch.no_grad():
        for _ in range(3):
            call(model)
    model.eval()


def variant(text: str) -> tuple[str, dict]:
    """``NAME=JSON`` of ``--variants``: the name and the wrapper's keywords."""
    name, sep, spec = text.partition("=")
    try:
        kw = json.loads(spec) if sep and name else None
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"--variants {text!r}: the part after '=' is not JSON ({e})") from None
    if not isinstance(kw, dict):
        raise argparse.ArgumentTypeError(f"--variants {text!r}: give NAME=JSON, the JSON an object of TTAWrapper "
                                         "keywords")
    if name in ("plain", "shortcuts", "whole"):
        raise argparse.ArgumentTypeError(f"--variants {text!r}: {name!r} names a column already; choose another")
    return name, kw


def child(family: str, repo: Path, size: tuple[int, int], reps: int, variants: dict[str, dict] | None = None
          ) -> dict:
    from mvstta import PhotometricConsistencyLoss, Runtime, TTAWrapper
    from mvstta.adaptation.shortcuts import routes
    from mvstta.data.synthetic import textured_plane_scene

    warnings.simplefilter("ignore")
    torch.manual_seed(0)
    with warnings.catch_warnings():
        model = public_model(family, repo)
    layout = "projection" if family == "mvsnet" else "cascade"
    s = textured_plane_scene(views=4, height=size[0], width=size[1], seed=3, num_depth=192, layout=layout)
    inputs = (s["imgs"], s["proj_matrices"], s["depth_values"])

    def plain(m):
        return adapter(family, True).call(m, *inputs)

    calibrate(model, plain)
    first = {}
    for name, short in (("shortcuts", True), ("whole", False)):
        fresh = copy.deepcopy(model)
        tta = TTAWrapper(fresh, PhotometricConsistencyLoss(), adapter=adapter(family, short))
        t = time.perf_counter()
        tta(*inputs)
        first[name] = time.perf_counter() - t
    fast = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter(family, True))
    whole = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter(family, False))
    runs = {"plain": lambda: _no_grad(plain, model), "shortcuts": lambda: fast(*inputs),
            "whole": lambda: whole(*inputs)}
    for name, kw in (variants or {}).items():
        kw = dict(kw)
        rt = Runtime(**kw.pop("runtime", {}))
        other = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=adapter(family, True), runtime=rt, **kw)
        runs[name] = lambda other=other: other(*inputs)
    seconds = {k: [] for k in runs}
    outs = {}
    for k, fn in runs.items():
        outs[k] = fn()  # one call each before timing
    for _ in range(reps):
        for k, fn in runs.items():
            t = time.perf_counter()
            outs[k] = fn()
            seconds[k].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in seconds.items()}
    plan = next(iter(routes(model)), None)
    a, b = outs["shortcuts"], outs["whole"]
    return {
        "family": family, "size": list(size), "reps": reps,
        "seconds": {k: {"median": med[k], "min": min(v), "max": max(v)} for k, v in seconds.items()},
        "ratio": {"shortcuts": med["shortcuts"] / med["plain"], "whole": med["whole"] / med["plain"]},
        "first_call": {k: v / med["plain"] for k, v in first.items()},
        "steps": {"shortcuts": a["tta"]["steps"], "whole": b["tta"]["steps"]},
        "loss": {"shortcuts": a["tta"]["loss"], "whole": b["tta"]["loss"]},
        "depth_max_difference": float((a["depth"] - b["depth"]).abs().max()),
        "depth_equal": bool(torch.equal(a["depth"], b["depth"])),
        "plan": None if plan is None else {"cached": list(plan.cached), "stops": [list(x[:3]) for x in plan.stops],
                                           "resume": plan.resume},
        "params": fast.plan.config.params, "runtime": fast.runtime.to_dict(),
        "variants": {k: {"spec": v, "ratio": med[k] / med["plain"], "steps": outs[k]["tta"]["steps"],
                         "loss": outs[k]["tta"]["loss"],
                         "depth_max_difference": float((outs[k]["depth"] - a["depth"]).abs().max())}
                     for k, v in (variants or {}).items()},
    }


def _no_grad(fn, model):
    with torch.no_grad():
        return fn(model)


def runtime_words(rows: list[dict]) -> str:
    """How the default's steps ran (`Runtime`), where the rows recorded it (those before 2026-12-24's onednn_cost
    round did not: the steps' backward passes on oneDNN, their forward passes PyTorch's)."""
    said = {", ".join(f"{k}={v}" for k, v in sorted(r["runtime"].items())) for r in rows if "runtime" in r}
    return f", `Runtime({said.pop()})`" if len(said) == 1 else ""


def record(rows: list[dict], argv: list[str], skipped: dict[str, str], date: str, where: str) -> str:
    lines = [
        "# The two lines on the unmodified public code",
        "",
        f"`python benchmarks/public_speed.py {shlex.join(argv)}` ({date}; {where}). The public "
        "models with random weights and normalisation statistics calibrated on one procedural scene (4 views, "
        "192 hypotheses); `TTAWrapper(model, PhotometricConsistencyLoss())` with the library's defaults (3 guarded "
        "steps of the coarsest stage's regulariser" + runtime_words(rows) + "); seconds per call as multiples of "
        "plain inference, median "
        "(min-max) of the repeats, alternating in one process. *With shortcuts*: the default, what the steps "
        "compute once and skip found from the model's calls (`ModelAdapter.shortcuts`); *whole model*: every step "
        "runs the whole model (`shortcuts = False`). First call: a fresh model, the wrapper's first call. *reference*: "
        "the project's CasMVSNet (`mvstta.models.CasMVSNet()`, the public architecture), whose own split, stop "
        "and resume are its shortcuts.",
        "",
        "| family | size | plain s | with shortcuts | whole model | first call (shortcuts / whole) | steps | "
        "loss before -> after | depth difference | computed once; stops after |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s, p = r["seconds"], r["plan"]
        pl = s["plain"]["median"]

        def rel(k, s=s, pl=pl):
            return f"{s[k]['median'] / pl:.2f}x ({s[k]['min'] / pl:.2f}-{s[k]['max'] / pl:.2f})"

        loss = r["loss"]["shortcuts"]
        diff = "0 (equal)" if r["depth_equal"] else f"{r['depth_max_difference']:.2e}"
        names = [] if p is None else p["cached"] if len(p["cached"]) <= 6 else [
            *p["cached"][:2], f"... ({len(p['cached'])} modules)", *p["cached"][-4:]]
        where = "-" if p is None else (", ".join(names) or "nothing") + "; " + (
            ", ".join(f"{st[1]} call {st[2]} ({st[0]})" for st in p["stops"]) or "no stop") + (
            ", resumes" if p["resume"] else "")
        lines.append(f"| {r['family']} | {r['size'][0]}x{r['size'][1]} | {pl:.3f} | {rel('shortcuts')} | "
                     f"{rel('whole')} | {r['first_call']['shortcuts']:.2f}x / {r['first_call']['whole']:.2f}x | "
                     f"{r['steps']['shortcuts']} / {r['steps']['whole']} | {loss[0]:.5f} -> {loss[-1]:.5f} | {diff} | "
                     f"{where} |")
    little = [r for r in rows if r["ratio"]["shortcuts"] > 0.9 * r["ratio"]["whole"]]
    if little:
        lines += ["", "Where the shortcuts save less than a tenth of the whole model's cost: " + "; ".join(
            f"{r['family']} at {r['size'][0]}x{r['size'][1]} ({r['ratio']['shortcuts']:.2f}x against "
            f"{r['ratio']['whole']:.2f}x)" for r in little) + ". What they cannot skip is the adapted regulariser "
            "itself, forward and backward in every step, and what the model's own `forward` computes inline"
            + (" (the public MVSNet's one 3-D U-Net over all hypotheses is most of its plain inference; the "
               "variance of the warped features is inline)." if any(r["family"] == "mvsnet" for r in little)
               else ".")]
    others = [(r, k, v) for r in rows for k, v in r.get("variants", {}).items()]
    if others:
        lines += ["", "Other settings (`--variants`), with shortcuts, in the same alternation: the two lines with "
                  "these keywords.", "", "| family | size | setting | keywords | time / plain | steps | loss before "
                  "-> after | largest depth difference from the default's |", "|---|---|---|---|---|---|---|---|"]
        for r, k, v in others:
            t, pl = r["seconds"][k], r["seconds"]["plain"]["median"]
            lines.append(f"| {r['family']} | {r['size'][0]}x{r['size'][1]} | {k} | `{json.dumps(v['spec'])}` | "
                         f"{t['median'] / pl:.2f}x ({t['min'] / pl:.2f}-{t['max'] / pl:.2f}) | {v['steps']} | "
                         f"{v['loss'][0]:.5f} -> {v['loss'][-1]:.5f} | {v['depth_max_difference']:.2e} |")
    if skipped:
        lines += ["", "Not measured: " + "; ".join(f"{k} ({v})" for k, v in skipped.items()) + "."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in FAMILIES[1:]:
        ap.add_argument(f"--{REPO_FLAG[f].replace('_', '-')}", type=Path, help=f"checkout of the public {f} code")
    ap.add_argument("--sizes", nargs="+", default=["128x192", "256x320"])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--variants", nargs="+", type=variant, default=[], metavar="NAME=JSON",
                    help="more settings with shortcuts, timed beside the default (TTAWrapper keywords as JSON)")
    ap.add_argument("--name", default="public_speed",
                    help="the results' name: benchmarks/outputs/NAME.json and docs/records/NAME.md")
    ap.add_argument("--record-only", action="store_true", help="write the record page from the saved results")
    ap.add_argument("--child", nargs=4, metavar=("FAMILY", "REPO", "H", "W"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        family, repo, h, w = args.child
        print(json.dumps(child(family, Path(repo), (int(h), int(w)), args.reps, dict(args.variants))))
        return
    out_json, record_page = HERE / "outputs" / f"{args.name}.json", ROOT / "docs" / "records" / f"{args.name}.md"
    if args.record_only:
        saved = json.loads(out_json.read_text())
        record_page.write_text(record(saved["rows"], saved["argv"], saved["skipped"], saved["date"],
                                      saved["machine"]))
        return
    rows, skipped = [], {}
    for family in args.families:
        repo = getattr(args, REPO_FLAG[family]) if REPO_FLAG[family] else ROOT
        if repo is None:
            skipped[family] = "no checkout given"
            continue
        for size in args.sizes:
            h, w = (int(x) for x in size.split("x"))
            cmd = [sys.executable, __file__, "--child", family, str(repo), str(h), str(w), "--reps", str(args.reps),
                   *(["--variants", *(f"{k}={json.dumps(v)}" for k, v in args.variants)] if args.variants else [])]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode:
                skipped[family] = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "failed"
                print(f"{family} {size}: {skipped[family]}", file=sys.stderr)
                break
            row = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"{family} {size}: {row['ratio']}", file=sys.stderr)
    argv = [a if not Path(a).is_absolute() else Path(a).name.split("+")[-1].upper() for a in sys.argv[1:]]
    saved = {"rows": rows, "skipped": skipped, "argv": argv, "date": datetime.date.today().isoformat(),
             "machine": machine()}
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(saved, indent=1) + "\n")
    record_page.write_text(record(rows, argv, skipped, saved["date"], saved["machine"]))


def machine() -> str:
    return (f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, threads "
            f"{torch.get_num_threads()}")


if __name__ == "__main__":
    main()
