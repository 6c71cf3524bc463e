"""What the CPU's 3-D convolution backend does to plain inference and to the cost of adaptation. Writes
docs/records/conv_backend.md.

    python benchmarks/conv_backend.py [--work /tmp/tta_cost] [--reps 5]

For a batch of one sample PyTorch's CPU dispatch sends most 3-D convolutions of a cost-volume regulariser with few
channels to its unfold-based convolution (`aten::slow_conv3d_forward`, and `aten::convolution_backward` on the same
path) instead of oneDNN (`aten::mkldnn_convolution`): its heuristic takes oneDNN for one sample only when kernels
are wider than 3 or when batch × channels × the first two spatial sizes exceed 20,480. This script times the
shipped meta-trained CasMVSNet-cpu, plain and adapting with the settings of `_cost_parts.SETTINGS` (the shipped one
and variants of it; those that differ only in `onednn_backward`, which this script pins off, once), with every
`nn.Conv3d` dispatched by each backend of `_one_dnn.BACKENDS`
(*default*: PyTorch's dispatch; *oneDNN backward*: PyTorch's forward passes, the stride-1 convolutions'
backward passes on oneDNN; *oneDNN forward*: forward passes on oneDNN; *oneDNN forward and backward*: the
stride-1 convolutions' backward passes too; the transposed convolutions stay on PyTorch's path in all three), at
96x128 and 224x352 on the 4 procedural samples of cost_scaling.md (one per shifted domain, N = 3 model views + 2
for the loss). One process per size; every sample runs each mode with each backend, one after the other (the
backend order reversed on every other sample), `--reps` times: median and min-max of the seconds per sample over
the repetitions, ratios of the medians. The same process then profiles one pass over the samples of plain
inference and of the shipped setting with each backend (`torch.profiler`, self CPU time per op) and compares each
backend's outputs with the default's on the first repetition; a further process per size times the pieces of an
adapting call of the shipped setting in each backend (`_cost_parts.py`'s instrumentation; `--reps` passes over
the samples, each sample run by every backend in turn, the order reversed every other time).
"""

from __future__ import annotations

import datetime
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cost_parts  # noqa: E402
import tta_cost  # noqa: E402
from _cost_parts import SETTINGS  # noqa: E402
from _one_dnn import BACKENDS, use_backend  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZES = [(96, 128), (224, 352)]
PROFILED = ["plain", "shipped"]
#: the backend is this script's choice: the library's own option (``TTAWrapper(onednn_backward=...)``) stays off
PYTORCH_DISPATCH = {"onednn_backward": False}
#: ``_cost_parts.SETTINGS`` as this script runs them (the option pinned off), each distinct setting once
RUN: dict[str, dict] = {}
for _name, _fields in SETTINGS.items():
    if {**_fields, **PYTORCH_DISPATCH} not in RUN.values():
        RUN[_name] = {**_fields, **PYTORCH_DISPATCH}


# ------------------------------------------------------------------------------------------------ child side
def _profile(run) -> list[tuple[str, float]]:
    """(op, share of self CPU time) of one ``run()``, the largest first."""
    from torch.profiler import profile

    with profile() as prof:
        run()
    ops = [(e.key, e.self_cpu_time_total) for e in prof.key_averages()]
    total = sum(t for _, t in ops)
    return [(k, t / total) for k, t in sorted(ops, key=lambda o: -o[1]) if t > 0]


def child_time(job: dict) -> dict:
    model, tta, batches = tta_cost._setup(job)
    wrappers = {name: _cost_parts.variant(model, tta, fields) for name, fields in RUN.items()}

    def call(mode: str, b: dict) -> dict:
        return tta_cost._call("plain" if mode == "plain" else "tta", model, wrappers.get(mode), b, job["views"])

    modes = ["plain", *wrappers]
    for backend in BACKENDS:  # warm-up: each shape's first call of each backend
        use_backend(backend)
        for b in batches:
            for mode in modes:
                call(mode, b)
    times = {f"{m} | {k}": [] for m in modes for k in BACKENDS}
    outs: dict[str, list] = {key: [] for key in times}
    for rep in range(job["reps"]):
        for i, b in enumerate(batches):
            for mode in modes:
                for backend in (BACKENDS if i % 2 == 0 else BACKENDS[::-1]):
                    use_backend(backend)
                    t0 = time.perf_counter()
                    out = call(mode, b)
                    times[f"{mode} | {backend}"].append(time.perf_counter() - t0)
                    if rep == 0:
                        outs[f"{mode} | {backend}"].append(out)
    n = len(batches)
    per_rep = {key: [statistics.fmean(v[r * n:(r + 1) * n]) for r in range(job["reps"])] for key, v in times.items()}
    from mvstta.metrics import depth_metrics

    def rel(out: dict, b: dict) -> float:
        return float(depth_metrics(out["depth"].detach(), b["depth"]["stage3"], b["mask"]["stage3"])["rel"][0])

    same = {}
    for key, v in outs.items():  # each backend's outputs against the default's on each sample
        mode = key.split(" | ")[0]
        a = outs[f"{mode} | default"]
        taken = [[(x["tta"]["steps"], x["tta"]["rejected"]) for x in u] for u in (a, v)] if mode != "plain" else None
        same[key] = {"max_abs_depth_diff": max(float((x["depth"] - y["depth"]).abs().max()) for x, y in zip(a, v)),
                     "rel": statistics.fmean(rel(y, b) for y, b in zip(v, batches)),
                     "samples_with_other_steps": None if taken is None else sum(x != y for x, y in zip(*taken))}
    profiles = {}
    for backend in BACKENDS:
        use_backend(backend)
        for mode in PROFILED:
            profiles[f"{mode} | {backend}"] = _profile(lambda m=mode: [call(m, b) for b in batches])[:4]
    use_backend("default")
    return {"per_rep": per_rep, "same": same, "profiles": profiles, "samples": n, "threads": torch.get_num_threads()}


def child_parts(job: dict) -> dict:
    """The pieces of an adapting call of the shipped setting in each backend (a process of its own)."""
    model, tta, batches = tta_cost._setup(job)
    wrapper = _cost_parts.variant(model, tta, RUN[PROFILED[1]])
    adapt = lambda b: tta_cost._call("tta", model, wrapper, b, job["views"])  # noqa: E731
    plain = lambda b: tta_cost._call("plain", model, None, b, job["views"])  # noqa: E731
    for backend in BACKENDS:  # warm-up
        use_backend(backend)
        for b in batches:
            adapt(b)
            plain(b)
    runs: dict[str, list[dict]] = {backend: [] for backend in BACKENDS}
    for rep in range(job["reps"]):  # sample by sample, every backend in turn (the order reversed every other time)
        for i, b in enumerate(batches):
            for backend in BACKENDS[::-1] if (rep * len(batches) + i) % 2 else BACKENDS:
                use_backend(backend)
                runs[backend].append(_cost_parts.time_parts(adapt, plain, [b], 1))
    use_backend("default")
    return {backend: _cost_parts.mean_parts(r) for backend, r in runs.items()}


# ----------------------------------------------------------------------------------------------- parent side
def main() -> None:
    args = tta_cost.cost_args(__doc__, 5, "conv_backend.md")
    if args.device != "cpu":
        raise SystemExit("conv_backend.py compares the CPU's convolution backends: it runs on the CPU only")
    if args.child:
        job = json.loads(args.child)
        print(json.dumps((child_parts if job.get("kind") == "parts" else child_time)(job)))
        return
    results = {}
    for size in SIZES:
        job = {"backbone": "casmvsnet-cpu", "views": 3, "data": str(tta_cost.data_dir(args.work, size)),
               "reps": args.reps}
        key = f"{size[0]}x{size[1]}_{tta_cost.shipped_key()}"  # rows of one shipped setting, never another's
        results[size] = tta_cost.run_child(job, args.work / "runs" / f"conv_backend_{key}.json", script=__file__)
        results[size]["parts"] = tta_cost.run_child(
            {**job, "kind": "parts"}, args.work / "runs" / f"conv_backend_parts_{key}.json", script=__file__)
    write_page(args, results)


def write_page(args, results: dict) -> None:
    med = tta_cost.med
    threads = {r["threads"] for r in results.values()}
    lines = ["# The CPU's 3-D convolution backend and the cost of adaptation", "",
             f"Generated by `python benchmarks/conv_backend.py --reps {args.reps}` on {datetime.date.today()}, "
             f"{platform.machine()}, 2 CPU cores, `torch.get_num_threads()` = "
             f"{', '.join(map(str, sorted(threads)))}, torch {torch.__version__} (cached processes are not rerun). "
             + __doc__.split("\n\n")[2].replace("\n", " ").replace("``", "`"), ""]
    for (h, w), r in results.items():
        t = {k: statistics.median(v) for k, v in r["per_rep"].items()}
        lines += [f"## {h}×{w}", "",
                  "| mode | backend | s / sample | default / this | × plain, this backend | rel | max \\|Δ depth\\| "
                  "against default | samples whose steps or rejections differ from default |",
                  "|---|---|---|---|---|---|---|---|"]
        for key, same in r["same"].items():
            mode, backend = key.split(" | ")
            other = "" if same["samples_with_other_steps"] is None or backend == "default" else \
                f"{same['samples_with_other_steps']} of {r['samples']}"
            diff = "" if backend == "default" else f"{same['max_abs_depth_diff']:.1e}"
            lines.append(f"| {mode} | {backend} | {med(r['per_rep'][key])} | {t[f'{mode} | default'] / t[key]:.2f} | "
                         f"{t[key] / t[f'plain | {backend}']:.2f}× | {same['rel']:.3f} | {diff} | {other} |")
        lines += ["", "Where the time goes (one profiled pass over the samples; the four ops with the most self "
                  "CPU time, as shares of it):", "", "| mode | backend | ops |", "|---|---|---|"]
        for key, ops in r["profiles"].items():
            mode, backend = key.split(" | ")
            lines.append(f"| {mode} | {backend} | " + ", ".join(f"`{k}` {s:.0%}" for k, s in ops) + " |")
        if "parts" in r:
            lines += ["", f"The pieces of an adapting call of `{PROFILED[1]}` in each backend (`_cost_parts.py`'s "
                      "instrumentation, in a process of its own, each sample run by every backend in turn, plain "
                      "inference alternating; columns as in [cost_scaling.md](cost_scaling.md)'s parts table, the "
                      "*setting* column naming the backend; cells: ms per sample, share of plain inference in that "
                      "backend, calls per sample):", "",
                      *_cost_parts.parts_table({(f"{h}×{w}", k): v for k, v in r["parts"].items()})[len(
                          _cost_parts.PARTS) + 2:]]
        lines.append("")
    discussion = ROOT / "benchmarks" / "discussions" / "conv_backend_discussion.md"
    if discussion.is_file():
        lines += [discussion.read_text().strip(), ""]
    lines += ["Commands run for the data (WORK is `--work`):", "", "```", *sorted(set(tta_cost.COMMANDS)), "```", ""]
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
