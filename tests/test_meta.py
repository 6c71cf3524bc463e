import copy
import dataclasses

import higher
import pytest
import torch

from mvstta import CascadeDepthLoss, MetaAuxTrainer, PhotometricConsistencyLoss
from mvstta.data.synthetic import textured_plane_scene
from mvstta.geometry import decompose_projection
from mvstta.models import TinyMVSNet

from ._toys import ScaledDepthToy


def _toy_batch():
    """Two samples of one scene, the second with an exposure change; the toy's prior is the true depth."""
    s = textured_plane_scene(views=4, dtype=torch.float64, seed=3)
    batch = {
        "imgs": torch.cat([s["imgs"], s["imgs"] * 0.8]),
        "proj_matrices": {k: v.expand(2, *v.shape[1:]).clone() for k, v in s["proj_matrices"].items()},
        "depth_values": s["depth_values"].expand(2, -1).clone(),
        "depth": {"stage3": s["depth"]["stage3"].expand(2, -1, -1).clone()},
        "mask": {"stage3": s["mask"]["stage3"].expand(2, -1, -1).clone()},
    }
    model = ScaledDepthToy(s["depth"]["stage3"], init_scale=0.93).train()
    model.drop.p = 0.0
    return model, batch, s


def _projection_batch(batch_size=2):
    s = textured_plane_scene(views=3, batch=batch_size, layout="projection", dtype=torch.float64, seed=5)
    return s


def _trainer_grads(model, batch, *, first_order, inner_steps, inner_lr, model_views=None, params=None):
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0), inner_steps=inner_steps,
                             inner_lr=inner_lr, first_order=first_order, model_views=model_views, params=params)
    model.zero_grad(set_to_none=True)
    logs = trainer.compute_gradients(batch)
    grads = {n: (p.grad.clone() if p.grad is not None else torch.zeros_like(p)) for n, p in model.named_parameters()}
    return grads, logs


def _higher_grads(model, batch, cams, *, first_order, inner_steps, inner_lr, model_views=None, params=None):
    """Independent meta-gradient with `higher` (differentiable SGD; ``params``: the names the inner SGD updates)."""
    loss_fn, primary = PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss()
    model = copy.deepcopy(model)
    model.zero_grad(set_to_none=True)
    names = [n for n, _ in model.named_parameters()]
    total = {n: torch.zeros_like(p) for n, p in model.named_parameters()}
    B = batch["imgs"].shape[0]
    for b in range(B):
        imgs = batch["imgs"][b:b + 1]
        n = model_views or imgs.shape[1]
        proj = batch["proj_matrices"]
        proj = {k: v[b:b + 1] for k, v in proj.items()} if isinstance(proj, dict) else proj[b:b + 1]
        sub = {k: v[:, :n] for k, v in proj.items()} if isinstance(proj, dict) else proj[:, :n]
        dv = batch["depth_values"][b:b + 1]
        K, E = cams(proj)
        sample = {"depth": _slice(batch["depth"], b), "mask": _slice(batch["mask"], b)}
        inner_opt = torch.optim.SGD([p for name, p in model.named_parameters() if params is None or name in params],
                                    lr=inner_lr)
        with higher.innerloop_ctx(model, inner_opt, copy_initial_weights=False,
                                  track_higher_grads=not first_order) as (fmodel, diffopt):
            for _ in range(inner_steps):
                out = fmodel(imgs[:, :n], sub, dv)
                diffopt.step(loss_fn(out["depth"], imgs, K, E))
            out = fmodel(imgs[:, :n], sub, dv)
            pri = primary(out, sample)
            if first_order:
                grads = torch.autograd.grad(pri, list(fmodel.parameters()), allow_unused=True)
                for name, g in zip(names, grads):
                    if g is not None:
                        total[name] += g
            else:
                pri.backward()
    if not first_order:
        for name, p in model.named_parameters():
            if p.grad is not None:
                total[name] += p.grad
    return total


def _slice(x, b):
    return {k: v[b:b + 1] for k, v in x.items()} if isinstance(x, dict) else x[b:b + 1]


def _cascade_cams(proj):
    P = proj["stage3"]
    return P[:, :, 1, :3, :3], P[:, :, 0]


@pytest.mark.parametrize("first_order", [False, True], ids=["second_order", "first_order"])
def test_meta_gradient_matches_higher_on_tinymvsnet(first_order):
    torch.manual_seed(0)
    s = _projection_batch()
    model = TinyMVSNet(layout="projection", base_channels=2).double().train()
    kw = dict(first_order=first_order, inner_steps=2, inner_lr=5.0)
    ours, _ = _trainer_grads(model, s, **kw)
    ref = _higher_grads(model, s, decompose_projection, **kw)
    flat_ours = torch.cat([g.flatten() for g in ours.values()])
    flat_ref = torch.cat([ref[n].flatten() for n in ours])
    assert flat_ref.abs().sum() > 0
    torch.testing.assert_close(flat_ours, flat_ref, rtol=1e-6, atol=1e-10)
    other, _ = _trainer_grads(model, s, **{**kw, "first_order": not first_order})
    flat_other = torch.cat([g.flatten() for g in other.values()])
    assert (flat_other - flat_ours).abs().max() > 1e-3 * flat_ours.abs().max()  # the orders really differ


@pytest.mark.parametrize("first_order", [False, True], ids=["second_order", "first_order"])
def test_meta_gradient_matches_higher_on_cascade_toy_with_model_views(first_order):
    model, batch, _ = _toy_batch()
    kw = dict(first_order=first_order, inner_steps=2, inner_lr=1e-3, model_views=3)
    ours, _ = _trainer_grads(model, batch, **kw)
    ref = _higher_grads(model, batch, _cascade_cams, **kw)
    for n in ours:
        torch.testing.assert_close(ours[n], ref[n], rtol=1e-7, atol=1e-12)


def _vector(model):
    return torch.nn.utils.parameters_to_vector(model.parameters()).detach().clone()


def _inner_update(model, batch, b, inner_lr, inner_steps, loss_fn, cams):
    """phi_b by plain autograd (first-order values only), returned as a model copy."""
    m = copy.deepcopy(model)
    imgs = batch["imgs"][b:b + 1]
    proj = {k: v[b:b + 1] for k, v in batch["proj_matrices"].items()}
    K, E = cams(proj)
    for _ in range(inner_steps):
        loss = loss_fn(m(imgs, proj, batch["depth_values"][b:b + 1])["depth"], imgs, K, E)
        grads = torch.autograd.grad(loss, list(m.parameters()), allow_unused=True)
        with torch.no_grad():
            for p, g in zip(m.parameters(), grads):
                if g is not None:
                    p -= inner_lr * g
    return m


def _primary(m, batch, b):
    imgs = batch["imgs"][b:b + 1]
    proj = {k: v[b:b + 1] for k, v in batch["proj_matrices"].items()}
    out = m(imgs, proj, batch["depth_values"][b:b + 1])
    return CascadeDepthLoss()(out, {"depth": _slice(batch["depth"], b), "mask": _slice(batch["mask"], b)})


class _SmoothPhotoStandIn(torch.nn.Module):
    """A smooth stand-in for the photometric loss (same call), depending on depth and images.

    The real loss samples images bilinearly, whose derivative jumps wherever a sample crosses a pixel: the
    meta-objective is then not differentiable at the scale finite differences probe (its second-order term
    along the warp is zero almost everywhere). The meta-gradient machinery is checked on this smooth loss;
    the real loss is checked against `higher` above.
    """

    def forward(self, depth, imgs, intrinsics, extrinsics):
        target = 2.0 + imgs[:, 1:].mean(dim=(1, 2))
        return ((depth - target) ** 2).mean() + 0.1 * (depth ** 3).mean() * imgs[:, 0].mean()


def test_second_order_meta_gradient_matches_finite_differences():
    model, batch, _ = _toy_batch()
    loss_fn = _SmoothPhotoStandIn()
    lr, steps = 0.05, 2

    def grads(first_order):
        trainer = MetaAuxTrainer(model, loss_fn, CascadeDepthLoss(), torch.optim.SGD(model.parameters(), lr=0.0),
                                 inner_steps=steps, inner_lr=lr, first_order=first_order)
        model.zero_grad(set_to_none=True)
        trainer.compute_gradients(batch)
        return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten()
                          for p in model.parameters()])

    g, g_fo = grads(False), grads(True)
    theta = _vector(model)

    def objective(vec):
        m = copy.deepcopy(model)
        torch.nn.utils.vector_to_parameters(vec, m.parameters())
        return sum(float(_primary(_inner_update(m, batch, b, lr, steps, loss_fn, _cascade_cams), batch, b).detach())
                   for b in range(2))

    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        v = torch.randn(theta.shape, generator=gen, dtype=theta.dtype)
        eps = 1e-5
        fd = (objective(theta + eps * v) - objective(theta - eps * v)) / (2 * eps)
        assert float(g @ v) == pytest.approx(fd, rel=1e-6, abs=1e-10)
        # Non-vacuous: the first-order approximation is measurably different here.
        assert abs(float(g_fo @ v) - fd) > 100 * abs(float(g @ v) - fd)


def test_first_order_meta_gradient_matches_finite_differences_at_phi():
    model, batch, _ = _toy_batch()
    loss_fn = PhotometricConsistencyLoss(top_k=2)
    lr, steps = 3e-3, 2
    fo, _ = _trainer_grads(model, batch, first_order=True, inner_steps=steps, inner_lr=lr)
    g = torch.cat([fo[n].flatten() for n, _ in model.named_parameters()])
    phis = [_inner_update(model, batch, b, lr, steps, loss_fn, _cascade_cams) for b in range(2)]
    gen = torch.Generator().manual_seed(1)
    v = torch.randn(g.shape, generator=gen, dtype=g.dtype)
    eps = 1e-6

    def at(b, sign):
        m = copy.deepcopy(phis[b])
        torch.nn.utils.vector_to_parameters(_vector(phis[b]) + sign * eps * v, m.parameters())
        return float(_primary(m, batch, b).detach())

    fd = sum((at(b, 1) - at(b, -1)) / (2 * eps) for b in range(2))
    assert float(g @ v) == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_step_updates_parameters_and_logs_floats():
    torch.manual_seed(0)
    s = _projection_batch()
    model = TinyMVSNet(layout="projection").double().train()
    before = _vector(model)
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.Adam(model.parameters(), lr=1e-3), inner_steps=2, inner_lr=1.0)
    logs = trainer.step(s)
    assert set(logs) >= {"primary_loss", "inner_loss_0", "inner_loss_1", "skipped_inner", "skipped_outer", "step"}
    assert all(isinstance(v, float) for v in logs.values())
    assert logs["step"] == 1.0 and trainer.step_count == 1
    after = _vector(model)
    assert not torch.equal(before, after) and torch.isfinite(after).all()


def test_zero_inner_steps_is_plain_supervised_training():
    model, batch, _ = _toy_batch()
    ours, _ = _trainer_grads(model, batch, first_order=False, inner_steps=0, inner_lr=1e-3)
    m = copy.deepcopy(model)
    total = sum(_primary(m, batch, b) for b in range(2))
    total.backward()
    for n, p in m.named_parameters():
        torch.testing.assert_close(ours[n], p.grad if p.grad is not None else torch.zeros_like(p))


@pytest.mark.parametrize("first_order", [False, True], ids=["second_order", "first_order"])
def test_meta_gradient_with_selected_inner_params_matches_higher(first_order):
    """The inner loop adapts only ``params``; the reference's inner SGD updates only those tensors."""
    torch.manual_seed(0)
    s = _projection_batch()
    model = TinyMVSNet(layout="projection", base_channels=2).double().train()
    names = [n for n, _ in model.named_parameters()]
    chosen = names[len(names) // 2:]
    kw = dict(first_order=first_order, inner_steps=2, inner_lr=5.0)
    ours, _ = _trainer_grads(model, s, **kw, params=chosen)
    ref = _higher_grads(model, s, decompose_projection, **kw, params=chosen)
    flat_ours = torch.cat([ours[n].flatten() for n in names])
    torch.testing.assert_close(flat_ours, torch.cat([ref[n].flatten() for n in names]), rtol=1e-6, atol=1e-10)
    every = _higher_grads(model, s, decompose_projection, **kw)  # the unrestricted inner loop differs
    assert (torch.cat([every[n].flatten() for n in names]) - flat_ours).abs().max() > 1e-3 * flat_ours.abs().max()


def test_inner_params_selection_limits_the_inner_loop():
    model, batch, _ = _toy_batch()
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0), inner_steps=1, inner_lr=1e-3,
                             params=["scale"])
    assert trainer.param_names == ["scale"]
    model.zero_grad(set_to_none=True)
    trainer.compute_gradients(batch)
    assert model.conv.weight.grad is not None  # the outer gradient still reaches every parameter


def test_resume_matches_uninterrupted_run(tmp_path):
    torch.manual_seed(0)
    s = _projection_batch()

    def make():
        torch.manual_seed(1)
        model = TinyMVSNet(layout="projection").double().train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        return model, MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(), opt,
                                     inner_steps=1, inner_lr=1.0)

    straight_model, straight = make()
    for _ in range(3):
        straight.step(s)
    model_a, a = make()
    for _ in range(2):
        a.step(s)
    path = a.save(tmp_path / "ckpt" / "meta.pt")
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    model_b, b = make()
    b.load(path)
    assert b.step_count == 2
    b.step(s)
    assert torch.equal(_vector(model_b), _vector(straight_model))
    for (n, x), (_, y) in zip(model_b.named_buffers(), straight_model.named_buffers()):
        assert torch.equal(x, y), n
    state = torch.load(path, weights_only=True)
    assert state["tta"]["steps"] == 1


def test_bad_input():
    model, batch, _ = _toy_batch()
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0))
    with pytest.raises(ValueError, match="batch lacks 'imgs'"):
        trainer.step({k: v for k, v in batch.items() if k != "imgs"})
    with pytest.raises(ValueError, match="number of views differs"):
        trainer.step({**batch, "imgs": batch["imgs"][:, :3]})
    with pytest.raises(ValueError, match="no meta-training checkpoint"):
        trainer.load("/nonexistent/meta.pt")
    with pytest.raises(ValueError, match="inner_lr"):
        MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                       torch.optim.SGD(model.parameters(), lr=0.0), inner_lr=-1.0)


def test_data_parallel_gradients_sum_over_ranks(tmp_path):
    import torch.multiprocessing as mp

    from . import _dist_worker

    if not torch.distributed.is_available():
        pytest.skip("torch.distributed not available")
    out_file = tmp_path / "grads.pt"
    mp.spawn(_dist_worker.run, args=(2, str(tmp_path / "init"), str(out_file)), nprocs=2, join=True)
    dist_grads = torch.load(out_file, weights_only=True)
    model, batch, trainer = _dist_worker.make()
    model.zero_grad(set_to_none=True)
    trainer.compute_gradients(batch)  # one process, whole meta-batch
    def grad(p):
        return torch.zeros_like(p) if p.grad is None else p.grad

    for n, p in model.named_parameters():
        torch.testing.assert_close(dist_grads[n], grad(p), rtol=1e-9, atol=1e-12)
    # Non-vacuous: one rank's shard alone differs from the sum.
    model.zero_grad(set_to_none=True)
    trainer.compute_gradients(_dist_worker.shard(batch, 0))
    assert any(not torch.allclose(dist_grads[n], grad(p)) for n, p in model.named_parameters())


@pytest.mark.parametrize("first_order", [False, True], ids=["second_order", "first_order"])
def test_casmvsnet_meta_gradient_of_the_last_regulariser_recipe_matches_higher(first_order):
    """The shipped recipe's inner loop (the last regulariser adapts) on the reference CasMVSNet: the meta-gradient
    of every parameter, the features' included, equals `higher`'s."""
    from mvstta.adaptation import set_adaptation_mode
    from mvstta.models import CasMVSNet

    from .adaptation.test_vectorized import LAST, _batch

    torch.manual_seed(0)
    model = set_adaptation_mode(CasMVSNet(ndepths=(8, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4)).double())
    batch = _batch()
    names = [n for n, _ in model.named_parameters() if n.startswith("cost_regularization.2.")]
    kw = dict(first_order=first_order, inner_steps=2, inner_lr=0.03, model_views=3)
    ours, _ = _trainer_grads(model, batch, **kw, params=LAST)
    ref = _higher_grads(model, batch, _cascade_cams, **kw, params=names)
    assert any(float(ours[n].abs().sum()) > 0 for n in ours if n.startswith("feature."))
    for n in ours:
        torch.testing.assert_close(ours[n], ref[n], rtol=1e-7, atol=1e-12)


def test_the_inner_loop_as_a_config_is_the_same_call_and_not_mixed_with_its_keywords():
    from mvstta import TTAConfig
    from mvstta.models import TinyMVSNet

    model = TinyMVSNet()
    args = (model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(), torch.optim.SGD(model.parameters(), 0.1))
    inner = TTAConfig(steps=2, lr=0.5, params=None, photo_stages=None, max_step=None, max_step_rows=None,
                      steps_rows=None, top_k=2)
    a, b = MetaAuxTrainer(*args, inner=inner), MetaAuxTrainer.from_config(*args, inner)
    assert a.inner == b.inner == inner and a.param_names == b.param_names
    # the steps' doubling on large images is read as the steps at every size (meta-training sees the training size)
    assert MetaAuxTrainer(*args, inner=dataclasses.replace(inner, steps_rows="auto")).inner == inner
    assert MetaAuxTrainer(*args, inner=dataclasses.replace(inner, steps_rows=16)).inner.steps_at(32) == 4
    # without a bound its scaling is moot; with one it is the adapter's choice, which a trainer does not make
    assert MetaAuxTrainer(*args, inner=dataclasses.replace(inner, max_step_rows="auto")).inner.max_step_rows == "auto"
    with pytest.raises(ValueError, match="max_step_rows='auto' leave"):
        MetaAuxTrainer(*args, inner=dataclasses.replace(inner, max_step=0.01, max_step_rows="auto"))
    assert MetaAuxTrainer(*args, inner_steps=2, inner_lr=0.5).inner == inner  # top_k read from the loss
    with pytest.raises(ValueError, match="not both"):
        MetaAuxTrainer(*args, inner=inner, inner_steps=3)
    with pytest.raises(ValueError, match="inner must be a TTAConfig"):
        MetaAuxTrainer(*args, inner={"steps": 2})


def test_the_inner_loop_doubles_its_steps_from_the_rows_its_config_gives():
    from mvstta import TTAConfig

    torch.manual_seed(0)
    model = TinyMVSNet()
    batch = textured_plane_scene(views=3, height=32, width=40, batch=2, seed=1)
    for rows, inner_losses in ((32, 2), (33, 1)):  # 32-row images: from 32 rows on, twice the one step
        inner = TTAConfig(steps=1, lr=0.5, params=None, photo_stages=None, max_step=None, max_step_rows=None,
                          steps_rows=rows, top_k=2)
        trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                                 torch.optim.SGD(model.parameters(), 0.0), inner=inner)
        logs = trainer.step(batch)
        inner = sorted(k for k in logs if k.startswith("inner_loss_"))
        assert inner == [f"inner_loss_{k}" for k in range(inner_losses)]
