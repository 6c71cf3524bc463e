"""What the CPU's 3-D convolution backend does to plain inference and to the cost of adaptation. Writes
docs/conv_backend.md.

    python benchmarks/conv_backend.py [--work /tmp/tta_cost] [--reps 5]

For a batch of one sample PyTorch's CPU dispatch sends most 3-D convolutions of a cost-volume regulariser with few
channels to its unfold-based convolution (`aten::slow_conv3d_forward`) instead of oneDNN (`aten::mkldnn_convolution`):
its heuristic takes oneDNN for one sample only when kernels are wider than 3 or when batch × channels × the first
two spatial sizes exceed 20,480. This script times the shipped meta-trained CasMVSNet-cpu, plain and adapting with
the settings of `_cost_parts.SETTINGS` (the shipped one and two cheaper variants of it), with every `nn.Conv3d`
dispatched as PyTorch does (*default*) and with its forward pass sent to oneDNN (*oneDNN*, `one_dnn_conv3d`; the
backward passes and the transposed convolutions stay as PyTorch dispatches them), at 96x128 and 224x352 on the
4 procedural samples of cost_scaling.md (one per shifted domain, N = 3 model views + 2 for the loss). One process
per size; every sample runs each mode with each backend, one after the other (the backend order alternating from
sample to sample), `--reps` times: median and min-max of the seconds per sample over the repetitions, ratios of
the medians. The same process then profiles one pass over the samples of plain inference and of the 3-step variant
with each backend (`torch.profiler`, self CPU time per op) and compares the outputs of the two backends.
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
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tta_cost  # noqa: E402
from _cost_parts import SETTINGS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZES = [(96, 128), (224, 352)]
BACKENDS = ["default", "oneDNN"]
PROFILED = ["plain", "shipped, steps=3, max_step=0.006"]
_DEFAULT: list = []  # nn.Conv3d._conv_forward before one_dnn_conv3d replaced it


def _one_dnn_forward(self: nn.Conv3d, input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None):
    if (input.device.type == "cpu" and input.dtype == torch.float32 and self.padding_mode == "zeros"
            and not isinstance(self.padding, str) and not torch._C._functorch.is_batchedtensor(input)):
        return torch.mkldnn_convolution(input.contiguous(), weight.contiguous(), bias, self.padding, self.stride,
                                        self.dilation, self.groups)
    return _DEFAULT[0](self, input, weight, bias)


def one_dnn_conv3d(on: bool) -> None:
    """Every ``nn.Conv3d`` forward pass on float32 CPU tensors through oneDNN (``on``), or as PyTorch dispatches
    it (the default), switched in this process. Autograd differentiates either (twice, too); other devices,
    dtypes, padding modes and ``vmap``-batched inputs keep PyTorch's dispatch."""
    if not _DEFAULT:
        _DEFAULT.append(nn.Conv3d._conv_forward)
    nn.Conv3d._conv_forward = _one_dnn_forward if on else _DEFAULT[0]


# ------------------------------------------------------------------------------------------------ child side
def _wrappers(model, tta) -> dict:
    from mvstta import TTAConfig, TTAWrapper

    return {name: TTAWrapper.from_config(model, TTAConfig.from_dict({**tta.config.to_dict(), **fields}))
            for name, fields in SETTINGS.items()}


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
    wrappers = _wrappers(model, tta)

    def call(mode: str, b: dict) -> dict:
        return tta_cost._call("plain" if mode == "plain" else "tta", model, wrappers.get(mode), b, job["views"])

    modes = ["plain", *wrappers]
    for backend in BACKENDS:  # warm-up: each shape's first call of each backend
        one_dnn_conv3d(backend == "oneDNN")
        for b in batches:
            for mode in modes:
                call(mode, b)
    times = {f"{m} | {k}": [] for m in modes for k in BACKENDS}
    outs: dict[str, list] = {key: [] for key in times}
    for rep in range(job["reps"]):
        for i, b in enumerate(batches):
            for mode in modes:
                for backend in (BACKENDS if i % 2 == 0 else BACKENDS[::-1]):
                    one_dnn_conv3d(backend == "oneDNN")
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
    for mode in modes:  # the two backends' outputs on each sample
        a, o = outs[f"{mode} | default"], outs[f"{mode} | oneDNN"]
        taken = [[(x["tta"]["steps"], x["tta"]["rejected"]) for x in v] for v in (a, o)] if mode != "plain" else None
        steps = None if taken is None else sum(x != y for x, y in zip(*taken))
        same[mode] = {"max_abs_depth_diff": max(float((x["depth"] - y["depth"]).abs().max()) for x, y in zip(a, o)),
                      "rel": [statistics.fmean(rel(x, b) for x, b in zip(v, batches)) for v in (a, o)],
                      "samples_with_other_steps": steps}
    profiles = {}
    for backend in BACKENDS:
        one_dnn_conv3d(backend == "oneDNN")
        for mode in PROFILED:
            profiles[f"{mode} | {backend}"] = _profile(lambda m=mode: [call(m, b) for b in batches])[:4]
    one_dnn_conv3d(False)
    return {"per_rep": per_rep, "same": same, "profiles": profiles, "samples": n, "threads": torch.get_num_threads()}


# ----------------------------------------------------------------------------------------------- parent side
def main() -> None:
    args = tta_cost.cost_args(__doc__, 5, "conv_backend.md")
    if args.child:
        print(json.dumps(child_time(json.loads(args.child))))
        return
    results = {}
    for size in SIZES:
        job = {"backbone": "casmvsnet-cpu", "views": 3, "data": str(tta_cost.data_dir(args.work, size)),
               "reps": args.reps}
        results[size] = tta_cost.run_child(job, args.work / "runs" / f"conv_backend_{size[0]}x{size[1]}.json",
                                           script=__file__)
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
                  "| mode | default s / sample | oneDNN s / sample | default / oneDNN | × plain, default | "
                  "× plain, oneDNN | rel, default → oneDNN | max \\|Δ depth\\| between backends | "
                  "samples whose steps or rejections differ |", "|---|---|---|---|---|---|---|---|---|"]
        for mode, same in r["same"].items():
            d, o = r["per_rep"][f"{mode} | default"], r["per_rep"][f"{mode} | oneDNN"]
            other = "" if same["samples_with_other_steps"] is None else \
                f"{same['samples_with_other_steps']} of {r['samples']}"
            lines.append(f"| {mode} | {med(d)} | {med(o)} | {t[f'{mode} | default'] / t[f'{mode} | oneDNN']:.2f} | "
                         f"{t[f'{mode} | default'] / t['plain | default']:.2f}× | "
                         f"{t[f'{mode} | oneDNN'] / t['plain | oneDNN']:.2f}× | "
                         f"{same['rel'][0]:.3f} → {same['rel'][1]:.3f} | {same['max_abs_depth_diff']:.1e} | {other} |")
        lines += ["", "Where the time goes (one profiled pass over the samples; the four ops with the most self "
                  "CPU time, as shares of it):", "", "| mode | backend | ops |", "|---|---|---|"]
        for key, ops in r["profiles"].items():
            mode, backend = key.split(" | ")
            lines.append(f"| {mode} | {backend} | " + ", ".join(f"`{k}` {s:.0%}" for k, s in ops) + " |")
        lines.append("")
    discussion = ROOT / "benchmarks" / "conv_backend_discussion.md"
    if discussion.is_file():
        lines += [discussion.read_text().strip(), ""]
    lines += ["Commands run for the data (WORK is `--work`):", "", "```", *sorted(set(tta_cost.COMMANDS)), "```", ""]
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
