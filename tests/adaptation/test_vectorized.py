"""MetaAuxTrainer(vectorize=True): the meta-batch's inner loops as one torch.func.vmap computation give the
loop's meta-gradient and logs; what vmap cannot run falls back to the loop."""

import pytest
import torch

from mvstta import CascadeDepthLoss, MetaAuxTrainer, PhotometricConsistencyLoss
from mvstta.adaptation import set_adaptation_mode
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import CasMVSNet

LAST = r"^cost_regularization\.2\."


def _batch():
    """Two samples (the second with an exposure change) for a small CasMVSNet, in float64."""
    s = textured_plane_scene(views=4, height=32, width=64, dtype=torch.float64, seed=3)
    two = lambda t: torch.cat([t, t]) if t.dim() else t  # noqa: E731
    batch = {k: ({s_: two(v_) for s_, v_ in v.items()} if isinstance(v, dict) else two(v))
             for k, v in s.items() if k in ("imgs", "proj_matrices", "depth_values", "depth", "mask")}
    batch["imgs"] = batch["imgs"] * torch.tensor([1.0, 0.8], dtype=torch.float64).view(2, 1, 1, 1, 1)
    return batch


def _model():
    torch.manual_seed(0)
    model = CasMVSNet(ndepths=(8, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4)).double()
    return set_adaptation_mode(model)


def _grads(model, batch, vectorize, loss=None, **kw):
    kw = {"inner_steps": 2, "inner_lr": 0.03, "model_views": 3, "params": LAST, **kw}
    trainer = MetaAuxTrainer(model, loss or PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0), vectorize=vectorize, **kw)
    model.zero_grad(set_to_none=True)
    logs = trainer.compute_gradients(batch)
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    grads.update({f"log_step_size.{n}": p.grad.clone() for n, p in trainer.log_step_sizes.items()
                  if p.grad is not None})
    return grads, logs, trainer


@pytest.mark.parametrize("first_order", [False, True])
@pytest.mark.parametrize("params", [LAST, None], ids=["last-regulariser", "all"])
def test_vectorized_meta_gradient_equals_the_loops(first_order, params):
    model, batch = _model(), _batch()
    loop, loop_logs, _ = _grads(model, batch, False, first_order=first_order, params=params)
    vec, vec_logs, trainer = _grads(model, batch, True, first_order=first_order, params=params)
    assert trainer.vectorize  # it did run vectorised
    assert sorted(loop) == sorted(vec) and len(loop) > 10
    for k in loop:
        torch.testing.assert_close(vec[k], loop[k], rtol=1e-9, atol=1e-12)
    for k in ("primary_loss", "inner_loss_0", "inner_loss_1", "skipped_inner", "skipped_outer"):
        assert vec_logs[k] == pytest.approx(loop_logs[k], rel=1e-9), k


def test_a_binding_max_step_gives_the_loops_meta_gradient_vectorised():
    import dataclasses

    model, batch = _model(), _batch()

    def grads(vectorize, max_step):
        base = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                              torch.optim.SGD(model.parameters(), lr=0.0), inner_steps=2, inner_lr=30.0,
                              model_views=3).inner
        trainer = MetaAuxTrainer.from_config(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                                             torch.optim.SGD(model.parameters(), lr=0.0),
                                             dataclasses.replace(base, max_step=max_step), vectorize=vectorize)
        model.zero_grad(set_to_none=True)
        trainer.compute_gradients(batch)
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    loop, vec, uncapped = grads(False, 1e-3), grads(True, 1e-3), grads(False, None)
    assert sorted(loop) == sorted(vec) and len(loop) > 10
    for k in loop:
        torch.testing.assert_close(vec[k], loop[k], rtol=1e-9, atol=1e-12)
    assert max(float((loop[k] - uncapped[k]).abs().max()) for k in loop) > 1e-6  # the cap did bind


def test_learned_step_sizes_get_the_loops_gradient():
    model, batch = _model(), _batch()
    loop, _, _ = _grads(model, batch, False, learn_step_sizes=True)
    vec, _, _ = _grads(model, batch, True, learn_step_sizes=True)
    steps = [k for k in loop if k.startswith("log_step_size.")]
    assert steps and sorted(loop) == sorted(vec)
    for k in loop:
        torch.testing.assert_close(vec[k], loop[k], rtol=1e-9, atol=1e-12)


def _count_feature_calls(model):
    calls = []
    model.feature.register_forward_pre_hook(lambda module, args: calls.append(tuple(args[0].shape)))
    return calls


@pytest.mark.parametrize("vectorize", [False, True])
def test_what_the_adapted_parameters_cannot_change_runs_once_per_sample(vectorize):
    """Only the last regulariser adapts: the features (and stages 1-2) are computed once per sample, with their
    graph, and shared by the 2 inner steps and the outer loss (3 forward passes). The meta-gradient stays the
    loop's and `higher`'s (the tests above and tests/test_meta.py)."""
    model, batch = _model(), _batch()
    calls = _count_feature_calls(model)
    _, logs, trainer = _grads(model, batch, vectorize)
    assert trainer.vectorize == vectorize and logs["skipped_inner"] == 0
    per_view = 1 if vectorize else 2  # vmap runs the two samples as one call
    assert len(calls) == 3 * per_view  # once per model view; unshared it would be 3 forward passes x 3 views
    calls.clear()
    _grads(model, batch, vectorize, params=None)  # every parameter adapts: nothing is constant
    assert len(calls) == 3 * 3 * per_view


def test_with_batch_norm_updating_its_statistics_every_forward_pass_runs_the_whole_model():
    """Sharing would change how often the running statistics update: as many updates as forward passes."""
    model, batch = _model(), _batch()
    model.train()
    bn = model.feature.conv0[0][1]
    tracked = int(bn.num_batches_tracked)
    calls = _count_feature_calls(model)
    _grads(model, batch, False)
    assert len(calls) == 2 * 3 * 3 and int(bn.num_batches_tracked) - tracked == 2 * 3 * 3


class _NaNForDarkImages(PhotometricConsistencyLoss):
    """Non-finite for the darker sample (a branch-free, per-sample condition vmap can run)."""

    def forward(self, depth, imgs, intrinsics, extrinsics, return_maps=False):
        loss = super().forward(depth, imgs, intrinsics, extrinsics)
        return torch.where(imgs.mean() < 0.9 * self.bright, torch.nan, 1.0) * loss


def test_a_sample_whose_inner_loss_is_not_finite_keeps_theta_as_in_the_loop():
    model, batch = _model(), _batch()
    loss = _NaNForDarkImages(top_k=2)
    loss.bright = float(batch["imgs"][0].mean())
    loop, loop_logs, _ = _grads(model, batch, False, loss=loss)
    vec, vec_logs, trainer = _grads(model, batch, True, loss=loss)
    assert trainer.vectorize and loop_logs["skipped_inner"] == vec_logs["skipped_inner"] == 1
    assert vec_logs["inner_loss_0"] == pytest.approx(loop_logs["inner_loss_0"], rel=1e-9)
    for k in loop:
        torch.testing.assert_close(vec[k], loop[k], rtol=1e-9, atol=1e-12)


def test_what_vmap_cannot_run_falls_back_to_the_loop_with_one_warning():
    model, batch = _model(), _batch()
    model.train()  # batch norm updating its running statistics in place: vmap refuses it
    state = {k: v.clone() for k, v in model.state_dict().items()}
    loop, _, _ = _grads(model, batch, False)
    model.load_state_dict(state)
    with pytest.warns(UserWarning, match=r"vectorize=True.*run one after another"):
        vec, _, trainer = _grads(model, batch, True)
    assert not trainer.vectorize
    for k in loop:
        torch.testing.assert_close(vec[k], loop[k], rtol=1e-9, atol=1e-12)


def cli_base(tmp_path):
    """A one-scene training set and a CasMVSNet-cpu trained on it for one iteration, for ``mvstta meta-train``
    tests: ``(the options every command shares, the trained model.pt)``."""
    from mvstta.cli import main

    data = tmp_path / "train"
    assert main(["synth", "--out", str(data), "--presets", "train", "--scenes", "1", "--views", "4", "--size", "32",
                 "64", "--seed", "10"]) == 0
    base = tmp_path / "base"
    common = ["--data", str(data), "--views", "3", "--num-depth", "16", "--batch-size", "2"]
    assert main(["train", *common, "--out", str(base), "--iters", "1", "--backbone", "casmvsnet-cpu"]) == 0
    return common, base


def test_meta_train_vectorize_option_is_recorded_and_trains(tmp_path):
    import json

    from mvstta.cli import main

    common, base = cli_base(tmp_path)
    runs = {}
    for flag in ([], ["--vectorize"]):
        out = tmp_path / ("vec" if flag else "loop")
        assert main(["meta-train", *common, "--init", str(base / "model.pt"), "--out", str(out), "--iters", "2",
                     "--photo-views", "1", "--alpha", "0.03", "--params", LAST, *flag]) == 0
        runs[bool(flag)] = out
    assert json.loads((runs[True] / "config.json").read_text())["vectorize"] is True
    logs = [(runs[v] / "log.csv").read_text().splitlines()[1:] for v in (False, True)]
    primary = [[float(r.split(",")[1]) for r in rows] for rows in logs]
    assert primary[0] == pytest.approx(primary[1], rel=1e-3)  # float32: the same up to rounding


def test_the_vectorised_inner_loop_doubles_its_steps_where_the_loop_does():
    from mvstta import TTAConfig

    model, batch = _model(), _batch()
    inner = TTAConfig(steps=1, lr=0.03, params=LAST, model_views=3, top_k=2, photo_stages=None, max_step=None,
                      max_step_rows=None, steps_rows=32)  # 32-row images: two steps
    logs = {}
    for vectorize in (False, True):
        trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                                 torch.optim.SGD(model.parameters(), lr=0.0), vectorize=vectorize, inner=inner)
        model.zero_grad(set_to_none=True)
        logs[vectorize] = trainer.compute_gradients(batch)
    assert trainer.vectorize  # it did run vectorised
    assert sorted(k for k in logs[True] if k.startswith("inner_loss_")) == ["inner_loss_0", "inner_loss_1"]
    for k in ("primary_loss", "inner_loss_0", "inner_loss_1"):
        assert logs[True][k] == pytest.approx(logs[False][k], rel=1e-9), k
