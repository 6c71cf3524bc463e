"""MetaAuxTrainer(runtime=Runtime(onednn_forward=True)): the stride-1 3-D convolutions forward and backward on oneDNN,
inside torch.func.vmap sample by sample, give the meta-gradient of PyTorch's own convolutions (second order
included); the convolutions' calculus is checked in float64 (where the same autograd functions run PyTorch's
convolution inside), the kernels in float32."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.func import grad, vmap
from torch.profiler import profile, record_function

from mvstta import PYTORCH_RUNTIME, CascadeDepthLoss, MetaAuxTrainer, PhotometricConsistencyLoss, Runtime
from mvstta import onednn_conv3d as module
from mvstta.onednn_conv3d import Stride1Conv3d, onednn_conv3d

from ._toys import op_counts
from .adaptation.test_vectorized import LAST, _batch, _grads, _model


def _meta_loss(conv, x, w, b, per_sample_kernels: bool):
    """A second-order meta-loss of one 3-D convolution over a vmap batch: one inner step of ``w`` on a loss of
    ``conv(x)``, then an outer loss at the stepped kernel, summed over the samples."""
    def per_sample(w, b, x):
        inner = lambda w: (conv(x, w, b).tanh() ** 2).sum()  # noqa: E731
        phi = w - 0.1 * grad(inner)(w)
        return conv(x, phi, b).sin().sum()

    if per_sample_kernels:  # each sample its own kernel, as meta-training's inner steps give
        return vmap(per_sample, in_dims=(0, None, 0))(w, b, x).sum()
    return vmap(per_sample, in_dims=(None, None, 0))(w, b, x).sum()


@pytest.mark.parametrize("padding", [(1, 1, 1), (0, 0, 0), (2, 1, 0)])
@pytest.mark.parametrize("per_sample_kernels", [True, False], ids=["per-sample-kernels", "shared-kernel"])
def test_second_order_meta_gradient_through_vmap_equals_pytorchs_convolution(padding, per_sample_kernels):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 2, 3, 4, 6, 7, dtype=torch.float64, generator=g).requires_grad_()  # 3 samples of 2
    w = torch.randn(*((3,) if per_sample_kernels else ()), 4, 3, 3, 3, 3, dtype=torch.float64,
                    generator=g).requires_grad_()
    b = torch.randn(4, dtype=torch.float64, generator=g).requires_grad_()
    ours = _meta_loss(lambda x, w, b: Stride1Conv3d.apply(x, w, b, padding), x, w, b, per_sample_kernels)
    ref = _meta_loss(lambda x, w, b: F.conv3d(x, w, b, 1, padding), x, w, b, per_sample_kernels)
    torch.testing.assert_close(ours, ref, rtol=1e-12, atol=1e-12)
    for a, r in zip(torch.autograd.grad(ours, (x, w, b)), torch.autograd.grad(ref, (x, w, b))):
        torch.testing.assert_close(a, r, rtol=1e-10, atol=1e-10 * float(r.abs().max()))


def test_float32_runs_on_onednn_sample_by_sample_without_grouped_or_pytorch_backward_convolutions():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 1, 4, 6, 24, 32, generator=g).requires_grad_()
    w = torch.randn(2, 4, 4, 3, 3, 3, generator=g).requires_grad_()  # a kernel per sample
    b = torch.randn(4, generator=g).requires_grad_()
    ref = _meta_loss(lambda x, w, b: F.conv3d(x, w, b, 1, (1, 1, 1)), x, w, b, True)
    ref_grads = torch.autograd.grad(ref, (x, w, b))
    with profile(record_shapes=True) as prof, record_function("ours"):
        ours = _meta_loss(lambda x, w, b: Stride1Conv3d.apply(x, w, b, (1, 1, 1)), x, w, b, True)
        grads = torch.autograd.grad(ours, (x, w, b))
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-3)
    for a, r in zip(grads, ref_grads):
        torch.testing.assert_close(a, r, rtol=1e-3, atol=1e-4 * float(r.abs().max()))
    events = prof.key_averages(group_by_input_shape=True)
    onednn = [e for e in events if e.key == "aten::mkldnn_convolution"]
    assert onednn and not any(e.key in ("aten::convolution_backward", "aten::slow_conv3d_forward") for e in events)
    # one sample's 4 channels at a time, never vmap's grouped convolution of both samples' 8
    assert all(e.input_shapes[0][0] in (1, 4) and e.input_shapes[0][1] in (1, 4) for e in onednn)


@pytest.mark.parametrize("runtime", [Runtime(onednn_forward=True), Runtime(onednn_backward=True)],
                         ids=["forward-and-backward", "backward-only"])
def test_trainer_meta_gradient_equals_pytorchs_convolutions_float64_loop_and_vectorised(runtime, monkeypatch):
    # in float64 the convolutions are not eligible (float32 only): made eligible here, so that the trainer's
    # patched layers run the autograd functions (PyTorch's convolution inside them in float64) and their calculus
    # is what differs from the reference
    float32_only = module._on_cpu
    monkeypatch.setattr(module, "_on_cpu", lambda conv, x: float32_only(conv, x.float()))
    applied = []
    for fn in (module.Stride1Conv3d, module.BackwardOnly):
        monkeypatch.setattr(fn, "apply", (lambda a: lambda *args: applied.append(1) or a(*args))(fn.apply))
    batch = _batch()
    for vectorize in (False, True):
        ref, ref_logs, _ = _grads(_model(), batch, vectorize)
        assert not applied  # PyTorch's own convolutions by default
        ours, logs, trainer = _grads(_model(), batch, vectorize, runtime=runtime)
        assert trainer.runtime == runtime and trainer.vectorize == vectorize
        # backward-only: one-sample convolutions outside vmap only (in the loop, every inner and outer pass's)
        assert applied or (vectorize and not runtime.onednn_forward)
        applied.clear()
        assert sorted(ours) == sorted(ref) and len(ref) > 10
        for k in ref:
            torch.testing.assert_close(ours[k], ref[k], rtol=1e-9, atol=1e-12)
        assert logs["primary_loss"] == pytest.approx(ref_logs["primary_loss"], rel=1e-10)


@pytest.mark.parametrize("vectorize", [False, True], ids=["loop", "vectorized"])
def test_trainer_in_float32_runs_its_3d_convolutions_on_onednn_and_restores_the_model(vectorize):
    torch.manual_seed(0)
    batch = {k: ({s: t.float() for s, t in v.items()} if isinstance(v, dict) else v.float())
             for k, v in _batch().items()}
    counts, grads = {}, {}
    for flag in (False, True):
        model = _model().float()
        trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                                 torch.optim.SGD(model.parameters(), lr=0.0), inner_steps=1, inner_lr=0.03,
                                 model_views=3, params=LAST, vectorize=vectorize,
                                 runtime=Runtime(onednn_forward=True) if flag else PYTORCH_RUNTIME)
        counts[flag] = op_counts(lambda t=trainer: t.compute_gradients(batch))
        grads[flag] = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        assert not any("_conv_forward" in vars(m) for m in model.modules())
    # the stride-1 layers left PyTorch's convolution and its backward and double backward passes (the strided
    # ones and the transposed convolutions keep them)
    for key in ("aten::conv3d", "aten::convolution_backward", "aten::_convolution_double_backward"):
        assert 0 < counts[True][key] < counts[False][key], key
    assert counts[True]["aten::mkldnn_convolution"] > counts[False].get("aten::mkldnn_convolution", 0)
    # float32 rounding: the two kernels' meta-gradients differ by about 0.1 %, either one from float64's by 10-15 %
    # (rounding moves the photometric loss's top-K choices); the float64 test above checks the calculus
    assert float((grads[True] - grads[False]).norm() / grads[False].norm()) < 1e-2


def test_runtime_is_checked_and_an_error_restores_every_layer():
    model = _model()
    with pytest.raises(ValueError, match="runtime must be a Runtime, got bool"):
        MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                       torch.optim.SGD(model.parameters(), lr=0.0), runtime=True)
    conv = nn.Conv3d(2, 2, 3, padding=1)
    with pytest.raises(RuntimeError, match="boom"), onednn_conv3d(conv, forward="onednn"):
        assert "_conv_forward" in vars(conv)
        raise RuntimeError("boom")
    assert "_conv_forward" not in vars(conv)


def test_meta_train_onednn_option_is_recorded_and_a_run_resumes_with_the_other_setting(tmp_path):
    import json

    from mvstta.cli import main

    from .adaptation.test_vectorized import cli_base

    common, base = cli_base(tmp_path)
    out = tmp_path / "meta"
    args = ["meta-train", *common, "--init", str(base / "model.pt"), "--out", str(out), "--photo-views", "1",
            "--alpha", "0.03", "--params", LAST, "--vectorize", "--save-every", "1"]
    assert main([*args, "--iters", "1", "--onednn"]) == 0  # the older spelling of --onednn-forward
    assert json.loads((out / "config.json").read_text())["runtime"] == {"onednn_backward": False,
                                                                         "onednn_forward": True}
    assert main([*args, "--iters", "2"]) == 0  # the kernels a run uses are no setting of its result
    assert len((out / "log.csv").read_text().splitlines()) == 3


def test_the_kernel_benchmark_times_every_mode_of_every_layer(monkeypatch):
    from ._toys import benchmark_module

    kernels = benchmark_module("conv3d_kernels")
    monkeypatch.setattr(kernels, "LAYERS", [(2, 3, 3, 4, 5)])
    lines = kernels.rows(1)
    assert [line.split("|")[1].strip() for line in lines] == [
        "vmap, a kernel per sample", "batch of two, one kernel", "one sample at a time",
        "oneDNN, vmap, a kernel per sample"]
    assert all(line.startswith("2->3 channels at 3x4x5") and line.rstrip().endswith(")") for line in lines)
