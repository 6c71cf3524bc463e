"""MetaAuxTrainer(primary_at_start=w): each sample's outer loss is L_pri(phi_b) + w * L_pri(theta). Its gradient
must be the paper's meta-gradient (w = 0) plus w times the plain supervised gradient at theta, computed here by an
ordinary forward and backward pass of the model, in the loop and vectorised."""

import json

import pytest
import torch

from mvstta import CascadeDepthLoss, MetaAuxTrainer, PhotometricConsistencyLoss

from .adaptation.test_vectorized import LAST, _batch, _model, cli_base


def _grads(model, batch, vectorize, w, **kw):
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0), inner_steps=2, inner_lr=3.0,
                             model_views=3, params=LAST, vectorize=vectorize, primary_at_start=w, **kw)
    model.zero_grad(set_to_none=True)
    logs = trainer.compute_gradients(batch)
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}, logs, trainer


def _supervised(model, batch):
    """Sum over samples of the primary loss of the model itself on its first 3 views, and its gradient."""
    model.zero_grad(set_to_none=True)
    total = 0.0
    for b in range(batch["imgs"].shape[0]):
        proj = {k: v[b:b + 1, :3] for k, v in batch["proj_matrices"].items()}
        out = model(batch["imgs"][b:b + 1, :3], proj, batch["depth_values"][b:b + 1])
        sample = {key: {k: v[b:b + 1] for k, v in batch[key].items()} for key in ("depth", "mask")}
        loss = CascadeDepthLoss()(out, sample)
        loss.backward()
        total += float(loss.detach())
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}, total


@pytest.mark.parametrize(("vectorize", "first_order"), [(False, False), (True, False), (False, True)],
                         ids=["loop", "vectorized", "loop-first-order"])
def test_outer_gradient_is_the_meta_gradient_plus_w_times_the_supervised_one(vectorize, first_order):
    model, batch, w = _model(), _batch(), 0.7
    meta, meta_logs, _ = _grads(model, batch, vectorize, 0.0, first_order=first_order)
    ours, logs, trainer = _grads(model, batch, vectorize, w, first_order=first_order)
    sup, sup_total = _supervised(model, batch)
    assert trainer.vectorize == vectorize and logs["skipped_outer"] == 0
    assert len(sup) > 10 and set(ours) == set(sup) | set(meta)
    for k in ours:
        expected = meta.get(k, 0.0) + w * sup.get(k, torch.zeros_like(ours[k]))
        torch.testing.assert_close(ours[k], expected, rtol=1e-9, atol=1e-12)
    assert logs["primary_loss"] == pytest.approx(meta_logs["primary_loss"], rel=1e-12)
    assert logs["primary_loss_start"] == pytest.approx(sup_total, rel=1e-9)
    assert "primary_loss_start" not in meta_logs
    assert abs(logs["primary_loss_start"] - logs["primary_loss"]) > 1e-6 * logs["primary_loss"]  # steps moved it


@pytest.mark.parametrize("w", [-0.5, float("nan"), float("inf"), True, "1"])
def test_bad_weight_is_refused_by_name(w):
    model = _model()
    with pytest.raises(ValueError, match=r"primary_at_start must be a finite float >= 0"):
        MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                       torch.optim.SGD(model.parameters(), lr=0.0), primary_at_start=w)


def test_meta_train_option_is_recorded_saved_and_changes_the_run(tmp_path, capsys):
    from mvstta.cli import main

    common, base = cli_base(tmp_path)
    runs = {}
    for flag in ([], ["--primary-at-start", "1"]):
        out = tmp_path / ("start" if flag else "paper")
        assert main(["meta-train", *common, "--init", str(base / "model.pt"), "--out", str(out), "--iters", "2",
                     "--photo-views", "1", "--alpha", "0.03", "--params", LAST, "--beta", "1e-2", *flag]) == 0
        runs[bool(flag)] = out
    assert json.loads((runs[True] / "config.json").read_text())["primary_at_start"] == 1.0
    assert json.loads((runs[False] / "config.json").read_text())["primary_at_start"] is None
    assert torch.load(runs[True] / "last.pt", weights_only=True)["primary_at_start"] == 1.0
    weights = [torch.load(runs[v] / "model.pt", weights_only=True)["model"] for v in (False, True)]
    assert any(not torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    # resuming with another weight is refused, naming the setting
    assert main(["meta-train", *common, "--init", str(base / "model.pt"), "--out", str(runs[True]), "--iters", "3",
                 "--photo-views", "1", "--alpha", "0.03", "--params", LAST, "--beta", "1e-2",
                 "--primary-at-start", "2"]) == 2
    assert "primary_at_start" in capsys.readouterr().err
