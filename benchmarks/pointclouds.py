"""Does test-time adaptation improve the fused point cloud? Plain inference against the recipe (the two lines'
defaults), fused with the public CasMVSNet filter's defaults, on the shifted-domain test scenes; writes
docs/records/pointclouds.md and docs/records/img/pointclouds.png.

    python benchmarks/pointclouds.py [--work /tmp/mvstta_pointclouds] [--scenes 12] [--size 96 128]
        [--checkpoint casmvsnet-cpu-baseline] [--public CASCADE_STEREO_CHECKOUT]

Data: ``mvstta synth`` of the four shifted domains, ``--scenes`` scenes each, 8 views, seeds 3000+ (the standard
test scenes of docs/records/recipe.md). Each domain is evaluated twice with ``mvstta eval --fuse`` on every
reference view:
``--tta-steps 0`` (plain inference) and with the checkpoint's adaptation (the shipped supervised checkpoint holds
no settings: the library's defaults, the recipe). Metrics per scene from ``fusion.json`` (its ground truth: the
scene's ground-truth depth maps back-projected; F-score at 1 % of the median ground-truth depth); per domain the
mean over scenes and the 95 % paired bootstrap interval over scenes of the change. ``--public`` also runs the
public ``filter_depth`` on the plain outputs (``benchmarks/public_fusion.py``). Each eval is resumable and skipped
when its ``fusion.json`` exists; an eval folder without it (a finished eval) is fused again.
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from mvstta.cli.tune import interval  # noqa: E402

SHIFTED = ["weak_texture", "lighting", "outdoor", "noisy"]
METRICS = [("accuracy", "accuracy", False), ("completeness", "completeness", False), ("overall", "overall", False),
           ("fscore", "F-score (%)", True)]
SEED = 3000


def mvstta(*args: str) -> None:
    cmd = [sys.executable, "-m", "mvstta.cli", *map(str, args)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{res.stderr[-3000:]}")


def run(work: Path, scenes: int, size: tuple[int, int], checkpoint: str) -> dict:
    data = work / "data"
    if not data.exists():
        mvstta("synth", "--out", work / "data.partial", "--presets", *SHIFTED, "--scenes", scenes, "--views", 8,
               "--size", *size, "--seed", SEED)
        (work / "data.partial").rename(data)
    results = {}
    for domain in SHIFTED:
        names = [f"{domain}_{SEED + i:05d}" for i in range(scenes)]
        for mode, extra in (("plain", ["--tta-steps", "0"]), ("adapted", [])):
            out = work / f"{domain}_{mode}"
            if (out / "metrics.json").exists() and not (out / "fusion.json").exists():  # evaluated: fuse again
                mvstta("fuse", out)
            elif not (out / "fusion.json").exists():
                resume = ["--resume"] if (out / "samples.jsonl").exists() else []
                mvstta("eval", "--data", data, "--checkpoint", checkpoint, "--out", out, "--scenes", *names,
                       "--fuse", *extra, *resume)
            results[domain, mode] = json.loads((out / "fusion.json").read_text())
            results[domain, mode]["eval"] = json.loads((out / "metrics.json").read_text())["summary"]
    return results


def domain_rows(results: dict) -> list[dict]:
    rows = []
    for domain in SHIFTED:
        plain, adapted = results[domain, "plain"]["scenes"], results[domain, "adapted"]["scenes"]
        scenes = sorted(s for s in plain if "metrics" in plain[s] and "metrics" in adapted.get(s, {}))
        row = {"domain": domain, "scenes": len(scenes),
               "points": (statistics.fmean(plain[s]["points"] for s in scenes),
                          statistics.fmean(adapted[s]["points"] for s in scenes)),
               "s_per_view": statistics.fmean(plain[s]["seconds_per_view"] for s in scenes),
               "rel": (results[domain, "plain"]["eval"]["rel"], results[domain, "adapted"]["eval"]["rel"])}
        for key, _, _ in METRICS:
            a = [plain[s]["metrics"][key] for s in scenes]
            b = [adapted[s]["metrics"][key] for s in scenes]
            deltas = [y - x for x, y in zip(a, b)]
            row[key] = {"plain": statistics.fmean(a), "adapted": statistics.fmean(b),
                        "delta": statistics.fmean(deltas), "interval": interval(deltas),
                        "better": sum(d < 0 for d in deltas) if key != "fscore" else sum(d > 0 for d in deltas)}
        rows.append(row)
    return rows


def plot(path: Path, work: Path, domain: str, scene: str) -> None:
    """Plain and adapted clouds of one scene seen from its view 0, each point coloured by its distance to the
    ground truth (the same scale in both)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.spatial import cKDTree

    from mvstta.data.io import read_cam
    from mvstta.fusion import ground_truth_cloud, ply_name, read_ply

    folder = work / f"{domain}_plain" / scene
    gt = ground_truth_cloud(folder)
    cam = read_cam(folder / "cams" / "00000000_cam.txt")
    clouds = {m: read_ply(work / f"{domain}_{m}" / ply_name(scene))[0] for m in ("plain", "adapted")}
    errors = {m: cKDTree(gt).query(p)[0] for m, p in clouds.items()}
    vmax = float(np.percentile(np.concatenate(list(errors.values())), 95))
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), constrained_layout=True)
    for ax, (m, pts) in zip(axes, clouds.items()):
        c = pts @ cam.extrinsic[:3, :3].T + cam.extrinsic[:3, 3]
        uv = c @ cam.intrinsic.T
        front = c[:, 2] > 0
        sc = ax.scatter(uv[front, 0] / uv[front, 2], uv[front, 1] / uv[front, 2], c=errors[m][front], s=0.3,
                        cmap="viridis", vmin=0, vmax=vmax)
        ax.set_title(f"{m}: {len(pts)} points, mean error {errors[m].mean():.3g}")
        ax.invert_yaxis()
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(sc, ax=axes, label="distance to the ground truth (scene units)", shrink=0.8)
    fig.suptitle(f"{scene}: fused clouds seen from view 0")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def reading(rows: list[dict]) -> list[str]:
    """Per metric, the domains where the change is beyond the scene-to-scene spread (its interval on one side
    of 0) for the better, for the worse, and within it."""
    out = []
    for key, name, higher in METRICS:
        better = [r["domain"] for r in rows if (r[key]["interval"][0] > 0 if higher else r[key]["interval"][1] < 0)]
        worse = [r["domain"] for r in rows if (r[key]["interval"][1] < 0 if higher else r[key]["interval"][0] > 0)]
        within = [r["domain"] for r in rows if r["domain"] not in better + worse]
        out.append(f"* {name}: better beyond the spread in {', '.join(better) or 'no domain'}; worse beyond it in "
                   f"{', '.join(worse) or 'no domain'}; within it in {', '.join(within) or 'no domain'}.")
    return out


def write_page(args: argparse.Namespace, rows: list[dict], public: str | None) -> None:
    date = datetime.date.today().isoformat()
    machine = f"{platform.machine()}, {__import__('os').cpu_count()} cores, Python {platform.python_version()}"
    cmd = f"python benchmarks/pointclouds.py --scenes {args.scenes} --size {args.size[0]} {args.size[1]}" + (
        " --public CHECKOUT" if public else "")
    lines = ["# Point clouds: does adaptation improve the fused cloud?", "",
             f"Measured {date} on {machine} with `{cmd}` (`benchmarks/pointclouds.py`).", "",
             f"The shifted-domain test scenes (seeds {SEED}+, 8 views, {args.size[0]}x{args.size[1]}), "
             f"`{args.checkpoint}` evaluated on every reference view by `mvstta eval --fuse`: plain inference "
             "(`--tta-steps 0`) and the checkpoint's adaptation (the library's defaults, the recipe), each fused with "
             "the public CasMVSNet filter's defaults (confidence > 0.9, at least 5 of the 7 source views within 1 px "
             "and 0.01 relative depth). Ground truth: the scenes' ground-truth depth maps back-projected. Accuracy "
             "and completeness are mean distances in scene units (lower is better; distances from 10 % of the median "
             "ground-truth depth on are left out), the F-score is at 1 % of the median ground-truth depth. Each cell "
             "is the mean over the domain's scenes; *change* is adapted minus plain with its 95 % paired bootstrap "
             "interval over scenes; *scenes better* counts the scenes the adaptation improved.", "",
             "| domain | scenes | metric | plain | adapted | change [95 % interval] | scenes better |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        for key, name, _ in METRICS:
            m = r[key]
            lines.append(f"| {r['domain']} | {r['scenes']} | {name} | {m['plain']:.4g} | {m['adapted']:.4g} | "
                         f"{m['delta']:+.4g} [{m['interval'][0]:+.4g}, {m['interval'][1]:+.4g}] | "
                         f"{m['better']} of {r['scenes']} |")
    lines += ["", "## Reading", ""] + reading(rows)
    lines += ["", "| domain | points per scene, plain | adapted | depth rel, plain | adapted | fusion s/view |",
              "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['domain']} | {r['points'][0]:.0f} | {r['points'][1]:.0f} | {r['rel'][0]:.3f} | "
                     f"{r['rel'][1]:.3f} | {r['s_per_view']:.3f} |")
    lines += ["", "![plain and adapted clouds](img/pointclouds.png)", ""]
    if public:
        lines += ["## Against the public filter", "",
                  "The unmodified public `filter_depth` (alibaba/cascade-stereo, `CasMVSNet/test.py`) on the same "
                  f"plain outputs of the `{SHIFTED[0]}` scenes (`benchmarks/public_fusion.py`), with its defaults. "
                  "*Pixels decided differently*: the pixels one filter keeps and the other does not, over every "
                  "reference view. The kept points' coordinates can differ slightly (the last column): the public "
                  "code samples the source depth with `cv2.remap`, whose bilinear weights are fixed-point (1/32 "
                  "pixel), mvstta with exact weights, and the averaged depth follows.", "", public, ""]
    (ROOT / "docs" / "records" / "pointclouds.md").write_text("\n".join(lines))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/mvstta_pointclouds"))
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--size", type=int, nargs=2, default=[96, 128])
    ap.add_argument("--checkpoint", default="casmvsnet-cpu-baseline")
    ap.add_argument("--public", type=Path, default=None, help="a checkout of alibaba/cascade-stereo")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    results = run(args.work, args.scenes, tuple(args.size), args.checkpoint)
    rows = domain_rows(results)
    (ROOT / "docs" / "records" / "img").mkdir(exist_ok=True)
    worst = max(rows, key=lambda r: r["overall"]["plain"])
    plot(ROOT / "docs" / "records" / "img" / "pointclouds.png", args.work, worst["domain"],
         f"{worst['domain']}_{SEED:05d}")
    public = None
    if args.public:
        table = args.work / "public_fusion.md"
        subprocess.run([sys.executable, str(ROOT / "benchmarks" / "public_fusion.py"), "--public", str(args.public),
                        "--out", str(args.work / f"{SHIFTED[0]}_plain"), "--result", str(table)], check=True,
                       capture_output=True)
        public = "\n".join(table.read_text().splitlines()[2:])
    write_page(args, rows, public)
    print((ROOT / "docs" / "records" / "pointclouds.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
