"""A user's own scene from photos alone: ``mvstta colmap --photos``, then ``mvstta eval --fuse`` plain and adapted,
each fused cloud scored against the ground truth after aligning the recovered cameras to the true ones; writes
docs/records/own_scene.md.

    python benchmarks/own_scene.py [--work /tmp/mvstta_own_scene] [--scenes 4] [--size 192 256] [--views 8]
        [--checkpoint casmvsnet-cpu-baseline]

Rule, fixed before the run: nothing is chosen here. The commands run as a user runs them, with their defaults
(structure from motion with COLMAP's SIMPLE_RADIAL camera, one per set, exhaustive matching; eval's recipe; the
public CasMVSNet filter). Data: ``mvstta synth`` of the four shifted domains, ``--scenes`` each, seeds 9100+ (used
by no other record), only the photos given to ``mvstta colmap``. Each scene is brought into the true frame once, for
both clouds: the similarity (Umeyama) between its recovered and its true camera centres, refined by 30 rounds of
similarity ICP of its sparse points onto the true cloud (the closest 80 % of pairs each round). Both clouds are
then scored against the true depth maps back-projected: F-score at 1 % of the median true depth (0 for a mode
that fused no point), accuracy and completeness up to 10 % (over the scenes where both modes fused a cloud). Per
domain and over all scenes: the mean, and the 95 % paired bootstrap interval over scenes of adapted minus plain. A
scene whose photos do not all register is scored on the views that did; one that fails to reconstruct, or registers
fewer photos than eval's three views, is listed and left out. Each stage is skipped when its output exists, so a
stopped run continues.

A pilot on one scene per domain of seeds 9000+ (not scored) fixed the two choices above: the camera centres alone
leave a misalignment of 1.3 to 1.8 % of the median depth, above the F-score's threshold (the ICP brings the sparse
points' median distance to 0.1 to 0.3 %), and the plain model fused no point on one scene.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from mvstta.cli.tune import interval  # noqa: E402
from mvstta.data import read_cam, read_pair, read_pfm  # noqa: E402
from mvstta.fusion import read_ply  # noqa: E402
from mvstta.metrics.pointcloud import cloud_metrics  # noqa: E402

SHIFTED = ["weak_texture", "lighting", "outdoor", "noisy"]
SEED = 9100
MODES = {"plain": ["--tta-steps", "0"], "adapted": []}
SHOWN = [("fscore", "F-score (%)", True), ("accuracy", "accuracy", False), ("completeness", "completeness", False)]


def mvstta(*args) -> tuple[float, subprocess.CompletedProcess]:
    """Run a command of the CLI; its wall time and result."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "mvstta.cli", *map(str, args)], capture_output=True, text=True,
                         cwd=ROOT)
    return time.perf_counter() - t0, res


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)`` minimising ``|dst - (s R src + t)|^2`` over points ``(N, 3)`` (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(1).mean())
    return s, R, mu_d - s * R @ mu_s


def centre(E: np.ndarray) -> np.ndarray:
    return -E[:3, :3].T @ E[:3, 3]


def truth_of(scene: Path) -> tuple[dict[str, np.ndarray], np.ndarray, float]:
    """The true camera centres by image name, the true cloud (every true depth pixel back-projected) and the median
    true depth."""
    centres, clouds, depths = {}, [], []
    for v in sorted(read_pair(scene / "pair.txt")):
        cam = read_cam(scene / "cams" / f"{v:08d}_cam.txt")
        name = next((scene / "images").glob(f"{v:08d}.*")).name
        centres[name] = centre(cam.extrinsic)
        d = read_pfm(scene / "depths" / f"{v:08d}.pfm")
        r, c = np.nonzero(d > 0)
        z = d[r, c]
        X = np.linalg.inv(cam.intrinsic) @ np.stack([c * z, r * z, z])
        clouds.append((np.linalg.inv(cam.extrinsic) @ np.vstack([X, np.ones(len(z))]))[:3].T)
        depths.append(z)
    return centres, np.concatenate(clouds), float(np.median(np.concatenate(depths)))


def alignment(data: Path, own: Path, name: str) -> dict:
    """The scene's similarity into the true frame (camera centres, then ICP of the sparse points), the true cloud
    and the median true depth."""
    from scipy.spatial import cKDTree

    from mvstta.colmap import read_model

    record = json.loads((own / name / "colmap.json").read_text())
    true_centres, gt, median = truth_of(data / name)
    got = np.stack([centre(read_cam(own / name / "cams" / f"{v['view']:08d}_cam.txt").extrinsic)
                    for v in record["views"]])
    want = np.stack([true_centres[v["name"]] for v in record["views"]])
    s, R, t = umeyama(got, want)
    residual = float(np.linalg.norm(s * got @ R.T + t - want, axis=1).max() / median)
    sparse = np.array([p.xyz for p in read_model(own / name / "sparse").points3D.values()])
    tree = cKDTree(gt)
    for _ in range(30):
        d, i = tree.query(s * sparse @ R.T + t)
        keep = d <= np.percentile(d, 80)
        s, R, t = umeyama(sparse[keep], gt[i[keep]])
    d, _ = tree.query(s * sparse @ R.T + t)
    return {"s": s, "R": R, "t": t, "gt": gt, "median": median, "registered": len(record["views"]),
            "photos": len(true_centres), "centre_residual": residual, "sparse_residual": float(np.median(d) / median)}


def score_scene(align: dict, evaluated: Path, name: str) -> dict:
    """The scene's fused cloud against the truth, in the true frame (F-score 0 where eval fused no point)."""
    ply = evaluated / f"{name}.ply"
    if not ply.is_file():
        return {"fscore": 0.0, "points": 0}
    points, _ = read_ply(ply)
    aligned = align["s"] * points.astype(np.float64) @ align["R"].T + align["t"]
    median = align["median"]
    m = cloud_metrics(aligned, align["gt"], 0.01 * median, max_dist=0.1 * median, density=0.002 * median)
    return {**m, "points": len(points)}


#: eval's views per sample (its default): a scene with fewer registered photos is listed and left out
MIN_VIEWS = 3


def _registered(scene: Path) -> int:
    return len(json.loads((scene / "colmap.json").read_text())["views"])


def run(work: Path, scenes: int, size: tuple[int, int], views: int, checkpoint: str) -> dict:
    data, own = work / "data", work / "own"
    settings = {"scenes": scenes, "size": list(size), "views": views, "checkpoint": checkpoint, "seed": SEED}
    made = work / "settings.json"
    if made.exists() and json.loads(made.read_text()) != settings:
        raise SystemExit(f"{work} holds a run with other settings {made.read_text()}: give another --work")
    made.write_text(json.dumps(settings))
    if not data.exists():
        _, res = mvstta("synth", "--out", work / "data.partial", "--presets", *SHIFTED, "--scenes", scenes, "--views",
                        views, "--size", *size, "--seed", SEED)
        if res.returncode:
            raise SystemExit(res.stderr[-2000:])
        (work / "data.partial").rename(data)
    times = json.loads((work / "times.json").read_text()) if (work / "times.json").exists() else {}
    failed = {}
    names = [f"{d}_{SEED + i:05d}" for d in SHIFTED for i in range(scenes)]
    for name in names:
        if (own / name).exists() or name in times.get("failed", {}):
            continue
        seconds, res = mvstta("colmap", "--photos", data / name / "images", "--out", own, "--scene", name)
        if res.returncode:
            failed[name] = res.stderr.strip().splitlines()[-1]
        else:
            times.setdefault("colmap", {})[name] = seconds
        times.setdefault("failed", {}).update(failed)
        (work / "times.json").write_text(json.dumps(times, indent=2))
    done = [n for n in names if (own / n).exists() and _registered(own / n) >= MIN_VIEWS]
    for n in names:
        if (own / n).exists() and n not in done:
            times.setdefault("failed", {})[n] = (f"only {_registered(own / n)} photos registered, fewer than eval's "
                                                 f"{MIN_VIEWS} views")
    for mode, extra in MODES.items():
        out = work / f"eval_{mode}"
        if not (out / "fusion.json").exists():
            resume = ["--resume"] if (out / "samples.jsonl").exists() else []
            seconds, res = mvstta("eval", "--data", own, "--scenes", *done, "--checkpoint", checkpoint, "--out", out,
                                  "--fuse", "--no-pictures", *extra, *resume)
            if res.returncode:
                raise SystemExit(res.stderr[-3000:])
            times.setdefault("eval", {})[mode] = seconds
            (work / "times.json").write_text(json.dumps(times, indent=2))
    aligned = {n: alignment(data, own, n) for n in done}
    scores = {mode: {n: score_scene(aligned[n], work / f"eval_{mode}", n) for n in done} for mode in MODES}
    alignments = {n: {k: v for k, v in a.items() if k in ("registered", "photos", "centre_residual",
                                                        "sparse_residual")} for n, a in aligned.items()}
    per_sample = {mode: json.loads((work / f"eval_{mode}" / "metrics.json").read_text())["summary"]
                  ["seconds_per_sample"] for mode in MODES}
    return {"scores": scores, "alignments": alignments, "times": times, "per_sample": per_sample, "done": done,
            "names": names}


def rows(result: dict) -> list[dict]:
    out = []
    for label, domains in [(d, [d]) for d in SHIFTED] + [("all", SHIFTED)]:
        every = [n for n in result["done"] if n.rsplit("_", 1)[0] in domains]
        row = {"domain": label, "scenes": len(every)}
        for key, _, _ in SHOWN:
            scenes = [n for n in every if all(key in result["scores"][m][n] for m in MODES)]
            plain = [result["scores"]["plain"][n][key] for n in scenes]
            adapted = [result["scores"]["adapted"][n][key] for n in scenes]
            deltas = [a - p for a, p in zip(adapted, plain)]
            row[key] = (statistics.fmean(plain), statistics.fmean(adapted), statistics.fmean(deltas),
                        interval(deltas) if len(deltas) > 1 else (float("nan"), float("nan")),
                        len(scenes)) if scenes else None
        out.append(row)
    return out


def page(result: dict, cmd: str) -> str:
    date = datetime.date.today().isoformat()
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    t = result["times"]
    colmap = list(t.get("colmap", {}).values())
    n = len(result["done"])
    lines = ["# Your own scene from photos alone", "",
             f"Measured {date} on {machine} with `{cmd}` (`benchmarks/own_scene.py`).", "",
             "Question: from photos alone (`mvstta colmap --photos`, then `mvstta eval --fuse`), does the two "
             "lines' recipe still give a better point cloud than plain inference when the cameras come from "
             "structure from motion, and what does each command cost? Rule, fixed before the run: nothing is "
             "chosen; the commands run with their defaults; a claim needs the 95 % paired bootstrap interval over "
             "scenes to exclude zero. Each scene is brought into the true frame once for both clouds (the "
             "similarity between the recovered and the true camera centres, refined by similarity ICP of its "
             "sparse points onto the true surface); the clouds are scored against the true depth maps "
             "back-projected (F-score at 1 % of the median true depth, 0 for a mode that fused no point; accuracy "
             "and completeness where both modes fused a cloud). The full rule and the pilot that fixed the "
             "alignment are in the script's docstring.", "",
             "## Reconstruction", "",
             f"{n} of {len(result['names'])} scenes reconstructed with at least {MIN_VIEWS} photos and scored; "
             + (f"structure from motion {statistics.fmean(colmap):.1f} s per scene (min {min(colmap):.1f}, max "
                f"{max(colmap):.1f}) for {result['views']} photos of {result['size'][1]}x{result['size'][0]}"
                if colmap else "none timed") + ".", "",
             "Residuals are shares of the scene's median true depth: the largest camera-centre distance after "
             "the centres' similarity, and the sparse points' median distance to the true surface after the ICP.",
             "", "| scene | photos registered | camera-centre residual | sparse-point residual | points fused, "
             "plain / adapted |", "|---|---|---|---|---|"]
    for name in result["names"]:
        if name in t.get("failed", {}):
            lines.append(f"| {name} | failed: {t['failed'][name].removeprefix('mvstta: error: ')} | — | — | — |")
        elif name in result["alignments"]:
            a = result["alignments"][name]
            pts = " / ".join(str(result["scores"][m][name]["points"]) for m in MODES)
            lines.append(f"| {name} | {a['registered']} / {a['photos']} | {a['centre_residual']:.4f} | "
                         f"{a['sparse_residual']:.4f} | {pts} |")
    lines += ["", "## Plain against adapted", "",
              "Per domain: the mean over scenes, plain → adapted, and the change [95 % interval over scenes] "
              "(F-score: higher is better; accuracy and completeness in the true scene's units, lower is "
              "better).", "",
              "| domain | scenes | " + " | ".join(label for _, label, _ in SHOWN) + " |",
              "|---|---|" + "---|" * len(SHOWN)]
    for r in rows(result):
        cells = []
        for key, _, _ in SHOWN:
            if r[key] is None:
                cells.append("—")
                continue
            p, a, d, (lo, hi), k = r[key]
            cells.append(f"{p:.3g} → {a:.3g}, {d:+.3g} [{lo:+.3g}, {hi:+.3g}]"
                         + (f" ({k} scenes)" if k != r["scenes"] else ""))
        lines.append(f"| {r['domain']} | {r['scenes']} | " + " | ".join(cells) + " |")
    ev = t.get("eval", {})
    ps = result["per_sample"]
    lines += ["", "## Cost", "",
              f"eval over the {n} scenes ({n * result['views']} samples), fusion included: plain "
              f"{ev.get('plain', float('nan')):.0f} s, adapted {ev.get('adapted', float('nan')):.0f} s; per sample "
              f"{ps['plain']:.2f} s plain and {ps['adapted']:.2f} s adapted ({ps['adapted'] / ps['plain']:.2f}x), "
              "measured one after the other in this run.", ""]
    discussion = ROOT / "benchmarks" / "discussions" / "own_scene_discussion.md"
    if discussion.is_file():
        lines += ["## Reading", "", discussion.read_text().strip(), ""]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/mvstta_own_scene"))
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--size", type=int, nargs=2, default=[192, 256])
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--checkpoint", default="casmvsnet-cpu-baseline")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "records" / "own_scene.md")
    a = p.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    result = run(a.work, a.scenes, tuple(a.size), a.views, a.checkpoint)
    result.update(size=a.size, views=a.views)
    cmd = "python benchmarks/own_scene.py " + " ".join(sys.argv[1:])
    a.out.write_text(page(result, cmd.strip()))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
