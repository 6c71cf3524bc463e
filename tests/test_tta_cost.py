"""What adaptation costs: reduced-resolution steps (``adapt_scale``), a window of the images (``adapt_crop``), fewer
hypotheses (``adapt_depths``) and no repeated passes."""

import pytest
import torch

from mvstta import (
    CascadeAdapter,
    ExpectationDepth,
    PhotometricConsistencyLoss,
    ProjectionAdapter,
    TTAWrapper,
)
from mvstta.adaptation import at_crop, at_depths, at_scale, photometric_objective, prepare
from mvstta.adapters import ModelAdapter
from mvstta.data.synthetic import textured_plane_scene
from mvstta.geometry import compose_projection, decompose_projection, scale_intrinsics
from mvstta.models import MVSNet, TinyMVSNet

from ._toys import ResampledPriorToy, assert_same_snapshot, benchmark_module, config, snapshot, wrapper
from .test_tta import _run, _toy


def _adapter(layout, multiple=8):
    adapter = CascadeAdapter() if layout == "cascade" else ProjectionAdapter()
    adapter.size_multiple = multiple
    return adapter


def _assert_the_photometric_minimum(adapter, task, depth):
    """``depth`` scaled by 1 has the lowest photometric loss on ``task`` of the factors 0.94 .. 1.06, clearly."""
    loss_fn = PhotometricConsistencyLoss()

    def loss_at(factor):
        return float(photometric_objective(loss_fn, adapter, {"depth": depth * factor}, task.imgs,
                                           task.proj_matrices))

    factors = [0.94, 0.96, 0.98, 0.99, 1.0, 1.01, 1.02, 1.04, 1.06]
    losses = [loss_at(f) for f in factors]
    assert min(range(len(factors)), key=losses.__getitem__) == factors.index(1.0), losses
    assert losses[factors.index(1.0)] < 0.8 * min(losses[0], losses[-1]), losses


@pytest.mark.parametrize("layout", ["cascade", "projection"])
def test_half_resolution_task_warps_with_the_true_depth(layout):
    """At half resolution pixel (x, y) is full-resolution pixel (2x, 2y) (the MVSNet convention for scaling K),
    so the true depth there is the full-resolution truth at every second pixel; the rescaled cameras must make
    it the photometric minimum."""
    H, W = (64, 96) if layout == "cascade" else (128, 192)  # the single layout's depth is at 1/4
    scene = textured_plane_scene(views=3, height=H, width=W, seed=3, layout=layout, dtype=torch.float64)
    adapter = _adapter(layout)
    task = prepare(adapter, scene["imgs"], scene["proj_matrices"], scene["depth_values"], None, None)
    small = at_scale(task, 0.5)
    assert small.imgs.shape[-2:] == (H // 2, W // 2) and small.model_imgs.shape == small.imgs.shape
    gt = scene["depth"]["stage3"] if layout == "cascade" else scene["depth"]
    gt_small = gt[..., ::2, ::2]
    _assert_the_photometric_minimum(adapter, small, gt_small)
    if layout == "projection":  # the projection's rows scale as K's: the same as composing a scaled K
        K, E = decompose_projection(scene["proj_matrices"])
        torch.testing.assert_close(small.proj_matrices, compose_projection(scale_intrinsics(K, 0.5), E))


def test_sizes_round_to_the_adapters_multiple_and_full_scale_is_the_task_itself():
    scene = textured_plane_scene(views=3, height=96, width=128)
    task = prepare(CascadeAdapter(), scene["imgs"], scene["proj_matrices"], scene["depth_values"], None, None)
    assert at_scale(task, 1.0) is task
    assert at_scale(task, 0.99) is task  # rounds back to (96, 128)
    small = at_scale(task, 0.5)  # 48 -> 64 (multiple of 32), 64 -> 64: per-axis ratios 2/3 and 1/2
    assert small.imgs.shape[-2:] == (64, 64)
    K = small.proj_matrices["stage3"][0, 0, 1, :2, :2].diagonal()
    K0 = scene["proj_matrices"]["stage3"][0, 0, 1, :2, :2].diagonal()
    torch.testing.assert_close(K / K0, torch.tensor([64 / 128, 64 / 96]))
    assert at_scale(task, 0.01).imgs.shape[-2:] == (32, 32)  # never below one multiple


def _recorded(model):
    shapes = []
    model.register_forward_pre_hook(lambda m, args: shapes.append(tuple(args[0].shape[-2:])))
    return shapes


def test_reduced_resolution_adapts_small_predicts_full_and_lowers_the_full_resolution_loss():
    scene = textured_plane_scene(views=4, height=64, width=96, seed=1, dtype=torch.float64)
    model = ResampledPriorToy(scene["depth"]["stage3"], init_scale=0.9).eval()
    before = snapshot(model)
    shapes = _recorded(model)
    loss_fn = PhotometricConsistencyLoss()
    plain = _run(wrapper(model, loss_fn, steps=0, adapter=_adapter("cascade")), scene)
    shapes.clear()
    cfg = config(steps=3, lr=1e-3, adapt_scale=0.5)
    out = _run(TTAWrapper.from_config(model, cfg, loss_fn, adapter=_adapter("cascade")), scene)
    info = out["tta"]
    assert info["steps"] == 3 and info["loss"][-1] < info["loss"][0]
    assert shapes[:-1] == [(32, 48)] * (len(shapes) - 1) and shapes[-1] == (64, 96)
    assert out["depth"].shape == plain["depth"].shape == (1, 64, 96)

    def full_loss(o):
        return float(loss_fn(o["depth"].detach(), scene["imgs"], scene["intrinsics"], scene["extrinsics"]))

    # what was learnt at half resolution holds at full: the depth moves toward the truth, the loss falls
    gt = scene["depth"]["stage3"]
    assert (out["depth"] - gt).abs().mean() < 0.8 * (plain["depth"] - gt).abs().mean()
    assert full_loss(out) < 0.9 * full_loss(plain), (full_loss(out), full_loss(plain))
    assert_same_snapshot(before, snapshot(model))


def test_full_scale_is_the_default_path_and_expectation_depth_keeps_the_multiple():
    model, scene = _toy()
    a = _run(wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=1e-3), scene)
    b = _run(TTAWrapper.from_config(model, config(steps=2, lr=1e-3, adapt_scale=1.0)), scene)
    assert torch.equal(a["depth"], b["depth"]) and a["tta"]["loss"] == b["tta"]["loss"]
    inner = CascadeAdapter()
    inner.size_multiple = 4
    assert ExpectationDepth(inner).size_multiple == 4 and ExpectationDepth().size_multiple == 32


def test_bad_scales_and_adapters_without_rescale_are_named():
    for bad in (0, -0.5, 1.5, float("nan"), "0.5"):
        with pytest.raises(ValueError, match="adapt_scale"):
            config(adapt_scale=bad)

    class NoRescale(ModelAdapter):
        size_multiple = 4

        def select_views(self, proj_matrices, n):
            return CascadeAdapter().select_views(proj_matrices, n)

        def camera_sets(self, proj_matrices):
            return CascadeAdapter().camera_sets(proj_matrices)

        def photo_targets(self, outputs, proj_matrices):
            return CascadeAdapter().photo_targets(outputs, proj_matrices)

    scene = textured_plane_scene(views=3, height=32, width=48)
    tta = TTAWrapper.from_config(TinyMVSNet().eval(), config(steps=1, adapt_scale=0.5), adapter=NoRescale())
    with pytest.raises(NotImplementedError, match="NoRescale does not implement rescale"):
        _run(tta, scene)


def test_steps_cost_one_forward_each_and_the_last_candidate_is_the_prediction():
    """No repeated passes: 2 guarded steps = forward at theta, forward at step 1 (its gradient too), and the
    step-2 candidate, which is the prediction; its loss is the last reported loss (not computed again). (Plain
    guarded steps, no sufficient-decrease condition: every step that lowers the loss is taken.)"""
    torch.manual_seed(0)
    model, scene = _toy()
    loss_fn = PhotometricConsistencyLoss()
    calls = []
    loss_fn.register_forward_pre_hook(lambda m, args: calls.append(1))
    model.calls.clear()
    out = _run(TTAWrapper.from_config(model, config(steps=2, lr=1e-3, sufficient_decrease=0.0), loss_fn), scene)
    assert out["tta"]["rejected"] == 0 and len(model.calls) == 3 and len(calls) == 3
    with torch.no_grad():
        expected = float(loss_fn(out["depth"], scene["imgs"], scene["intrinsics"], scene["extrinsics"]))
    assert out["tta"]["loss"][-1] == pytest.approx(expected, rel=1e-12)


def test_concurrent_calls_equal_sequential_ones_and_leave_the_model_untouched():
    """Adaptation swaps parameters and modes on the module; two threads (one wrapper, or two around one model)
    must not see each other's."""
    import threading

    torch.manual_seed(0)
    model = TinyMVSNet().eval()
    before = snapshot(model)
    scenes = [textured_plane_scene(views=3, height=32, width=40, seed=s) for s in range(4)]
    wrappers = [wrapper(model, PhotometricConsistencyLoss(), steps=2, lr=0.05) for _ in range(2)]
    expected = [_run(wrappers[0], sc)["depth"] for sc in scenes]
    results: dict = {}
    start = threading.Barrier(4)

    def work(k):
        start.wait()
        for rep in range(3):
            for j, sc in enumerate(scenes):
                results[(k, rep, j)] = _run(wrappers[k % 2], sc)["depth"]

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 * 3 * 4
    for (k, rep, j), depth in results.items():
        assert torch.equal(depth, expected[j]), (k, rep, j)
    assert_same_snapshot(before, snapshot(model))


def test_inputs_the_model_cannot_take_are_named_before_any_work():
    model = TinyMVSNet().eval()
    scene = textured_plane_scene(views=3, height=32, width=40)
    tta = wrapper(model, PhotometricConsistencyLoss(), steps=1)
    with pytest.raises(ValueError, match="empty batch"):
        tta(scene["imgs"][:0], {k: v[:0] for k, v in scene["proj_matrices"].items()}, scene["depth_values"][:0])
    with pytest.raises(ValueError, match="imgs are torch.float32 but the model's parameter .* is torch.float64"):
        wrapper(TinyMVSNet().double().eval(), PhotometricConsistencyLoss(), steps=1)(
            scene["imgs"], scene["proj_matrices"], scene["depth_values"])

    on_meta = TinyMVSNet().to("meta").eval()  # another device, without a GPU
    with pytest.raises(ValueError, match="imgs are on cpu but the model's parameter .* is on meta"):
        wrapper(on_meta, PhotometricConsistencyLoss(), steps=1)(scene["imgs"], scene["proj_matrices"],
                                                                    scene["depth_values"])

    class Channel(torch.nn.Module):  # depth (B, 1, h, w)
        def __init__(self):
            super().__init__()
            self.inner = TinyMVSNet()

        def forward(self, *args):
            out = self.inner(*args)
            return {**out, "depth": out["depth"][:, None]}

    with pytest.raises(ValueError, match=r"scored depth has shape \(1, 1, 32, 40\); expected \(B, h, w\)"):
        _run(wrapper(Channel().eval(), PhotometricConsistencyLoss(), steps=1), scene)


def test_nonpositive_depth_is_flagged_and_warned():
    model, scene = _toy()
    with torch.no_grad():
        model.prior[..., :4] *= -1  # some pixels behind the camera
    with pytest.warns(UserWarning, match="depth <= 0"):
        info = _run(wrapper(model, PhotometricConsistencyLoss(), steps=1, lr=1e-3), scene)["tta"]
    assert info["nonpositive_depth"] == pytest.approx(4 / model.prior.shape[-1], rel=1e-6)
    assert _run(wrapper(_toy()[0], PhotometricConsistencyLoss(), steps=1, lr=1e-3), scene)["tta"][
        "nonpositive_depth"] == 0


def test_the_cost_benchmarks_parts_count_each_pass_where_the_guard_runs_it():
    """benchmarks/_cost_parts.py times the pieces of an adapting call inside it; each piece must be counted once
    per call (the guard's pass counts: a first gradient, then per kept step a candidate forward, its loss, its
    backward unless it is the last, each rejected candidate a forward and a loss), and the wrapper must be its
    own again afterwards."""
    import warnings
    from collections import defaultdict

    import mvstta.adaptation.call as call
    import mvstta.adaptation.steps as inner

    parts = benchmark_module("_cost_parts")
    before = (inner.InnerLoop.outputs, inner.photometric_objective, call.with_shared_prefix, call._predict)
    model, scene = _toy(init=0.97)
    seconds, calls = defaultdict(float), defaultdict(int)
    with parts.instrumented(seconds, calls), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = _run(wrapper(model, PhotometricConsistencyLoss(), steps=3, lr=0.003), scene)
    info = out["tta"]
    assert info["steps"] == 3 and info["rejected"] > 0  # every step kept after backtracking: the counts below
    assert calls["forward"] == calls["loss"] == 1 + 3 + info["rejected"]
    assert calls["update"] == 3 + info["rejected"]
    assert calls["backward"] == 3  # the first gradient and the two kept candidates before the last
    assert "predict" not in calls  # the last candidate, kept, is the prediction
    assert all(seconds[k] > 0 for k in calls)
    assert before == (inner.InnerLoop.outputs, inner.photometric_objective, call.with_shared_prefix, call._predict)


def test_the_cost_benchmarks_pieces_of_single_samples_average_to_the_pieces_per_sample():
    """conv_backend.py times every sample in each backend in turn (one time_parts result per sample); their mean
    must be the per-sample mean of the pieces, a piece missing from a sample counting as no time there."""
    parts = benchmark_module("_cost_parts")
    one = {"ms": {"forward": 10.0, "backward": 4.0}, "calls": {"forward": 3, "backward": 2}, "tta_ms": 20.0,
           "plain_ms": 5.0, "rejected": 0}
    two = {"ms": {"forward": 14.0, "backward": 6.0, "predict": 8.0}, "calls": {"forward": 4, "backward": 2,
                                                                              "predict": 1},
           "tta_ms": 36.0, "plain_ms": 7.0, "rejected": 1}
    assert parts.mean_parts([one, two]) == {
        "ms": {"backward": 5.0, "forward": 12.0, "predict": 4.0}, "calls": {"backward": 2, "forward": 3.5,
                                                                           "predict": 0.5},
        "tta_ms": 28.0, "plain_ms": 6.0, "rejected": 0.5}


def test_the_cost_benchmarks_cuda_page_is_written_from_its_cached_results_without_a_gpu(tmp_path, monkeypatch):
    """benchmarks/tta_cost.py --device cuda: a GPU run's results (one JSON per child, keeping the card's name) must
    write its page on a machine without a GPU, marked with the card and the command; the page of ``--device cuda``
    is cost_scaling_cuda.md."""
    import json
    import sys

    tc = benchmark_module("tta_cost")
    parts = benchmark_module("_cost_parts")
    pieces = {k: 1.0 for k, _, _ in parts.PARTS}
    for h, w in tc.PARTS_SIZES:
        (tmp_path / "data" / f"{h}x{w}").mkdir(parents=True)  # the data exist: nothing to render
        for setting in parts.SETTINGS:
            cached = tmp_path / "runs_cuda" / tc.parts_cache((h, w), setting)
            cached.parent.mkdir(exist_ok=True)
            cached.write_text(json.dumps({"ms": pieces, "calls": pieces, "tta_ms": 25.0, "plain_ms": 10.0,
                                          "rejected": 0.5, "threads": 2, "card": "NVIDIA H100 80GB HBM3"}))
    page = tmp_path / "page.md"
    monkeypatch.setattr(sys, "argv", ["tta_cost.py", "--device", "cuda", "--work", str(tmp_path), "--sections",
                                      "parts", "--out", str(page)])
    tc.main()
    text = page.read_text()
    assert text.startswith("# How the cost of adaptation scales (NVIDIA H100 80GB HBM3)")
    assert "`python benchmarks/tta_cost.py --reps 3 --device cuda --sections parts`" in text
    assert text.count("| 25.0 (2.50×) |") == len(tc.PARTS_SIZES) * len(parts.SETTINGS)
    monkeypatch.setattr(sys, "argv", ["tta_cost.py", "--device", "cuda"])
    assert tc.cost_args(tc.__doc__, 3, "cost_scaling.md", ("time", "parts", "meta")).out.name == "cost_scaling_cuda.md"


def test_the_cost_benchmarks_cache_the_shipped_settings_rows_under_that_setting(monkeypatch):
    """A re-shipped checkpoint is measured again: the parts cache's name changes with the shipped setting."""
    from mvstta import TTAWrapper

    tc = benchmark_module("tta_cost")
    names = []
    for steps in (6, 3):
        monkeypatch.setattr(TTAWrapper, "from_checkpoint",
                            classmethod(lambda cls, *a, s=steps, **k: type("W", (), {"config": config(steps=s)})))
        names.append(tc.parts_cache((96, 128), "shipped"))
    assert names[0] != names[1] and all(n.startswith("parts_96x128_") and n.endswith("_shipped.json") for n in names)


def test_fewer_depth_hypotheses_in_the_steps_and_the_prediction_with_all_of_them():
    """``adapt_depths``: every call of the steps sees the subsampled hypotheses (the first and the last kept), the
    prediction all of them, and the prediction is the model's own output at the adapted parameters."""
    torch.manual_seed(0)
    scene = textured_plane_scene(views=3, height=32, width=64, seed=2, layout="projection", num_depth=32)
    model = MVSNet(base_channels=4, cr_base_channels=4).eval()
    seen = []
    model.register_forward_pre_hook(lambda m, args: seen.append(args[2]))
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), adapt_depths=0.25, episodic=False, lr=1e-3,
                     max_step=None, params=r"^cost_regularization\.")
    out = _run(tta, scene)
    assert out["tta"]["steps"] >= 1
    full = scene["depth_values"]
    assert torch.equal(seen[-1], full)  # the prediction
    assert all(torch.equal(d, full[:, [0, 4, 9, 13, 18, 22, 27, 31]]) for d in seen[:-1]), [d.shape for d in seen]
    with torch.no_grad():  # the same model, its regulariser at the adapted parameters, every hypothesis
        own = torch.func.functional_call(model, {**dict(model.named_parameters()), **tta.adapted_parameters()},
                                         (scene["imgs"], scene["proj_matrices"], full))
    torch.testing.assert_close(out["depth"], own["depth"], rtol=1e-6, atol=1e-6)
    task = prepare(ProjectionAdapter(), scene["imgs"], scene["proj_matrices"], full, None, None)
    assert at_depths(task, 1.0) is task and at_depths(task, 0.99) is task  # 31.7 rounds back to 32
    for bad in (0, -0.5, 1.5, float("nan"), "0.5"):
        with pytest.raises(ValueError, match="adapt_depths"):
            config(adapt_depths=bad)


@pytest.mark.parametrize("layout", ["cascade", "projection"])
def test_the_top_left_window_warps_with_the_true_depth_and_the_cameras_unchanged(layout):
    """A window that starts at pixel (0, 0) is the same pixels at every resolution, so the true depth cut to it is
    the photometric minimum of the cut task with the cameras as given."""
    H, W = (64, 96) if layout == "cascade" else (128, 192)  # the single layout's depth is at 1/4
    scene = textured_plane_scene(views=3, height=H, width=W, seed=3, layout=layout, dtype=torch.float64)
    adapter = _adapter(layout)
    task = prepare(adapter, scene["imgs"], scene["proj_matrices"], scene["depth_values"], None, None)
    small = at_crop(task, 0.5)
    h, w = H // 2, W // 2
    assert small.imgs.shape[-2:] == (h, w) and small.model_imgs.shape == small.imgs.shape
    assert torch.equal(small.imgs, scene["imgs"][..., :h, :w]) and small.proj_matrices is task.proj_matrices
    gt = scene["depth"]["stage3"] if layout == "cascade" else scene["depth"]
    stride = 1 if layout == "cascade" else 4  # image pixels per depth pixel
    gt_small = gt[..., : h // stride, : w // stride]
    _assert_the_photometric_minimum(adapter, small, gt_small)
    assert at_crop(task, 1.0) is task and at_crop(task, 0.99) is task  # rounds back to the whole image


def test_steps_on_a_window_and_the_prediction_on_the_whole_images():
    """``adapt_crop``: every call of the steps sees the images' top-left window, the prediction the whole images,
    and the prediction is the model's own output at the adapted parameters."""
    torch.manual_seed(0)
    scene = textured_plane_scene(views=3, height=64, width=128, seed=2, layout="projection", num_depth=32)
    model = MVSNet(base_channels=4, cr_base_channels=4).eval()
    seen = []
    model.register_forward_pre_hook(lambda m, args: seen.append(args[0].shape[-2:]))
    tta = TTAWrapper(model, PhotometricConsistencyLoss(), adapt_crop=0.5, episodic=False, lr=1e-3,
                     max_step=None, params=r"^cost_regularization\.")
    out = _run(tta, scene)
    assert out["tta"]["steps"] >= 1 and out["depth"].shape[-2:] == (16, 32)
    assert seen[-1] == (64, 128) and all(s == (32, 64) for s in seen[:-1]), seen
    with torch.no_grad():  # the same model, its regulariser at the adapted parameters, on the whole images
        own = torch.func.functional_call(model, {**dict(model.named_parameters()), **tta.adapted_parameters()},
                                         (scene["imgs"], scene["proj_matrices"], scene["depth_values"]))
    torch.testing.assert_close(out["depth"], own["depth"], rtol=1e-6, atol=1e-6)
    assert tta.adapted_parameters() and any(not torch.equal(p, dict(model.named_parameters())[n])
                                            for n, p in tta.adapted_parameters().items())
    for bad in (0, -0.5, 1.5, float("nan"), "0.5"):
        with pytest.raises(ValueError, match="adapt_crop"):
            config(adapt_crop=bad)
