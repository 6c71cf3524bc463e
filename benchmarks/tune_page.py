"""``mvstta tune`` as a user runs it, and what its choice does on scenes it did not see: docs/records/tune.md.

    python benchmarks/tune_page.py [--work /tmp/mvstta_tune] [--checkpoint casmvsnet-cpu-baseline]
        [--sizes 96x128 192x256] [--scenes 3] [--refs 0 2 4]

Per image size: ``mvstta synth`` renders fresh validation scenes (seeds 7000+, used by no other benchmark) and
the test scenes (seeds 3000+) of the four shifted domains; ``mvstta tune`` chooses a recipe for the checkpoint on
the validation scenes (its rule, fixed in ``mvstta.cli.tune``); ``mvstta eval`` then runs the tuned checkpoint
and plain inference (``--tta-steps 0``) on the test scenes. The page gives the tune table, the choice, and on
test the change in mean rel per scene (paired, with its 95 % bootstrap interval over scenes) and per domain, and
the time over plain inference. Every command is a subprocess with ``--resume``: an interrupted run continues.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from run_experiments import bootstrap  # noqa: E402

from mvstta.cli.tune import scene_means  # noqa: E402

SHIFTED = ["weak_texture", "lighting", "outdoor", "noisy"]
#: validation seeds 7000+: 6000+ were seen by the first run, under the rule before (every scene no worse in mean)
SEEDS = {"val": 7000, "test": 3000}


def mvstta(*argv) -> None:
    """One ``mvstta`` command as a user types it; its output passes through."""
    subprocess.run([sys.executable, "-m", "mvstta", *map(str, argv)], check=True)


def scenes(work: Path, split: str, size: tuple[int, int], n: int) -> Path:
    root = work / f"{size[0]}x{size[1]}" / split
    if not root.is_dir():
        mvstta("synth", "--out", root, "--presets", *SHIFTED, "--scenes", n, "--views", 5, "--size", *size,
               "--seed", SEEDS[split])
    return root


def evaluation(data: Path, checkpoint, out: Path, refs: list[int], *extra) -> dict:
    if not (out / "metrics.json").is_file():
        mvstta("eval", "--data", data, "--checkpoint", checkpoint, "--out", out, "--no-files", "--refs", *refs,
               *(["--resume"] if out.exists() else []), *extra)
    return json.loads((out / "metrics.json").read_text())


def one_size(args, size: tuple[int, int]) -> list[str]:
    val, test = scenes(args.work, "val", size, args.scenes), scenes(args.work, "test", size, args.scenes)
    tuned = args.work / f"{size[0]}x{size[1]}" / "tuned"
    if not (tuned / "tune.json").is_file():
        mvstta("tune", "--data", val, "--checkpoint", args.checkpoint, "--out", tuned, "--refs", *args.refs,
               *(["--resume"] if tuned.exists() else []))
    tune = json.loads((tuned / "tune.json").read_text())
    runs = args.work / f"{size[0]}x{size[1]}" / "test_runs"
    plain = evaluation(test, args.checkpoint, runs / "plain", args.refs, "--tta-steps", 0)
    ours = evaluation(test, tuned / "model.pt", runs / "tuned", args.refs)
    a, b = scene_means(ours["samples"]), scene_means(plain["samples"])
    deltas = {k: a[k] - b[k] for k in b}
    mean, lo, hi = bootstrap(list(deltas.values()))
    by_domain = {d: statistics.fmean(v for k, v in deltas.items() if k.startswith(d + "_")) for d in SHIFTED}
    ratio = (statistics.median(s["seconds"] for s in ours["samples"])
             / statistics.median(s["seconds"] for s in plain["samples"]))
    table = [line for line in (tuned / "tune.md").read_text().splitlines() if line.startswith("|")]
    return [
        f"## {size[0]}×{size[1]}",
        "",
        f"`mvstta tune` on {len(deltas)} validation scenes (seeds {SEEDS['val']}+), reference views "
        f"{' '.join(map(str, args.refs))}:",
        "",
        *table,
        "",
        f"Chosen: **{tune['chosen']}**" + (" (no candidate qualifies: no adaptation)" if tune["chosen"] == "plain"
                                            else ""),
        "",
        f"On the {len(deltas)} test scenes (seeds {SEEDS['test']}+), the tuned checkpoint in `mvstta eval` against "
        f"plain inference: mean rel {statistics.fmean(b.values()):.3f} → {statistics.fmean(a.values()):.3f}, "
        f"change per scene {mean:+.3f} [{lo:+.3f}, {hi:+.3f}] (95 % bootstrap over scenes; "
        f"{sum(d > 0 for d in deltas.values())} of {len(deltas)} scenes worse); per domain "
        + ", ".join(f"{d} {v:+.3f}" for d, v in by_domain.items())
        + f"; {ratio:.2f}× plain inference's median seconds per sample (separate passes).",
        "",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_tune"))
    ap.add_argument("--checkpoint", default="casmvsnet-cpu-baseline")
    ap.add_argument("--sizes", nargs="+", default=["96x128", "192x256"])
    ap.add_argument("--scenes", type=int, default=3, help="scenes per domain and split")
    ap.add_argument("--refs", type=int, nargs="+", default=[0, 2, 4])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "records" / "tune.md")
    args = ap.parse_args()
    torch.set_num_threads(2)
    sections = [line for s in args.sizes for line in one_size(args, tuple(int(x) for x in s.split("x")))]
    command = "python benchmarks/tune_page.py " + " ".join(sys.argv[1:])
    lines = [
        "# Choosing the recipe for your model: `mvstta tune`",
        "",
        f"Generated by `{command.strip()}` on {datetime.date.today()}, {platform.machine()}, 2 CPU cores, torch "
        f"{torch.__version__}. Model: `{args.checkpoint}` (the stand-in for your own trained model). "
        + __doc__.split("\n\n")[2].replace("\n", " ").replace("``", "`"),
        "",
        "The rule (`mvstta.cli.tune`, fixed before these runs): among the candidates whose change in mean rel from "
        "plain inference has its 95 % bootstrap interval over the validation scenes below zero and that take at "
        "most 2× plain inference's median seconds per sample, the one with the lowest mean rel over scenes; none: "
        "no adaptation. Candidates: the library's defaults, 2 and 1 steps, step bounds 0.003 and 0.012 of each "
        "tensor's norm, the steps at half resolution.",
        "",
        "*The rule before* (`benchmarks/discussions/tune_every_scene_run.md`). The "
        "first run (validation seeds 6000+, the same test scenes, 2026-12-21) asked that no validation scene be "
        "worse in mean (now `--every-scene`). At 96×128 every candidate made 3 or 4 of the 12 scenes worse "
        "while lowering the mean rel by 0.64 to 2.15 (the defaults by 2.00, 15 %), so it chose no adaptation; at "
        "192×256 it chose 2 steps, the one candidate with no scene worse (the defaults: −1.88, one scene +0.03 "
        "worse), which on the test scenes lowered mean rel from 12.369 to 11.656 (2 of 12 scenes worse). With 3 "
        "samples a scene, one scene worse in mean is within the noise of a clear gain; the rule now asks that "
        "the gain be beyond the spread over scenes, and the run below is on fresh validation scenes.",
        "",
        *sections,
    ]
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
