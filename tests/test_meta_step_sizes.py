"""Meta-learned per-tensor step sizes (Meta-SGD): their meta-gradient against independent computations."""

import math

import pytest
import torch
from torch.func import functional_call

from mvstta import CascadeDepthLoss, MetaAuxTrainer, PhotometricConsistencyLoss, TTAWrapper
from mvstta.adaptation import set_adaptation_mode

from .test_meta import _cascade_cams, _slice, _SmoothPhotoStandIn, _toy_batch


def _trainer(model, loss_fn, steps, lr, **kw):
    return MetaAuxTrainer(model, loss_fn, CascadeDepthLoss(), torch.optim.SGD(model.parameters(), lr=0.0),
                          inner_steps=steps, inner_lr=lr, learn_step_sizes=True, **kw)


def _reference_objective(model, batch, loss_fn, log_a: dict, steps: int, theta: dict | None = None):
    """Sum over samples of the primary loss after ``steps`` inner steps with step sizes ``exp(log_a)`` from
    ``theta`` (default: the model's, detached), written with ``torch.func.grad`` (independent of the library's
    inner loop), differentiable in ``log_a`` and ``theta``."""
    theta = theta if theta is not None else {k: v.detach() for k, v in model.named_parameters()}
    total = 0.0
    for b in range(batch["imgs"].shape[0]):
        imgs = batch["imgs"][b:b + 1]
        proj = {k: v[b:b + 1] for k, v in batch["proj_matrices"].items()}
        dv = batch["depth_values"][b:b + 1]
        K, E = _cascade_cams(proj)

        def photo(params, imgs=imgs, proj=proj, dv=dv, K=K, E=E):
            return loss_fn(functional_call(model, params, (imgs, proj, dv))["depth"], imgs, K, E)

        phi = dict(theta)
        for _ in range(steps):
            g = torch.func.grad(photo)(phi)
            phi = {k: phi[k] - log_a[k].exp() * g[k] for k in phi}
        out = functional_call(model, phi, (imgs, proj, dv))
        total = total + CascadeDepthLoss()(out, {"depth": _slice(batch["depth"], b), "mask": _slice(batch["mask"], b)})
    return total


def _setup(loss_fn, steps=2, lr=0.05):
    model, batch, _ = _toy_batch()
    set_adaptation_mode(model)  # batch norm on running statistics: the same function for every computation
    trainer = _trainer(model, loss_fn, steps, lr)
    with torch.no_grad():  # distinct step sizes per tensor, so that a mix-up shows
        for i, v in enumerate(trainer.log_step_sizes.values()):
            v.add_(0.3 * i)
    model.zero_grad(set_to_none=True)
    trainer.compute_gradients(batch)
    return model, batch, trainer


def test_step_size_gradient_matches_finite_differences_on_a_smooth_loss():
    loss_fn = _SmoothPhotoStandIn()
    model, batch, trainer = _setup(loss_fn)
    names = list(trainer.log_step_sizes)
    base = {k: v.detach().clone() for k, v in trainer.log_step_sizes.items()}
    eps = 1e-6
    for name in names:
        def at(delta, name=name):
            la = {k: (v + delta if k == name else v) for k, v in base.items()}
            return float(_reference_objective(model, batch, loss_fn, la, 2))
        fd = (at(eps) - at(-eps)) / (2 * eps)
        assert float(trainer.log_step_sizes[name].grad) == pytest.approx(fd, rel=1e-5, abs=1e-10), name
    assert any(abs(float(v.grad)) > 1e-6 for v in trainer.log_step_sizes.values())  # not vacuous


def test_step_size_and_theta_gradients_match_a_torch_func_reference_on_the_real_loss():
    loss_fn = PhotometricConsistencyLoss(top_k=2)
    model, batch, trainer = _setup(loss_fn, lr=1e-3)
    la = {k: v.detach().clone().requires_grad_(True) for k, v in trainer.log_step_sizes.items()}
    theta = dict(model.named_parameters())
    ref = _reference_objective(model, batch, loss_fn, la, 2, theta)
    grads = torch.autograd.grad(ref, [*la.values(), *theta.values()], allow_unused=True)
    for (name, v), g in zip(trainer.log_step_sizes.items(), grads[:len(la)]):
        torch.testing.assert_close(v.grad, g, rtol=1e-7, atol=1e-14, msg=name)
    for (name, p), g in zip(theta.items(), grads[len(la):]):
        want = torch.zeros_like(p) if g is None else g
        torch.testing.assert_close(p.grad if p.grad is not None else torch.zeros_like(p), want, rtol=1e-7,
                                   atol=1e-14, msg=name)


def test_step_sizes_train_stay_positive_save_and_reach_the_wrapper(tmp_path):
    model, batch, scene = _toy_batch()
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0), inner_steps=1, inner_lr=1e-3,
                             learn_step_sizes=True, step_size_lr=0.5)
    assert trainer.step_sizes() == pytest.approx({k: 1e-3 for k in trainer.param_names})
    for _ in range(2):
        trainer.step(batch)
    learned = trainer.step_sizes()
    assert all(v > 0 for v in learned.values()) and learned != pytest.approx({k: 1e-3 for k in learned})
    path = trainer.save(tmp_path / "meta.pt")
    state = torch.load(path, weights_only=True)
    assert state["tta"]["step_sizes"] == pytest.approx(learned)
    again = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                           torch.optim.SGD(model.parameters(), lr=0.0), inner_steps=1, inner_lr=1e-3,
                           learn_step_sizes=True, step_size_lr=0.5)
    again.load(path)
    assert again.step_sizes() == pytest.approx(learned)
    plain = MetaAuxTrainer(model, PhotometricConsistencyLoss(top_k=2), CascadeDepthLoss(),
                           torch.optim.SGD(model.parameters(), lr=0.0))
    with pytest.raises(ValueError, match="learned step sizes"):
        plain.load(path)
    tta = TTAWrapper.from_config(model.eval(), trainer.adapted_config())
    assert tta.config.step_sizes == pytest.approx(learned)
    out = tta(scene["imgs"], scene["proj_matrices"], scene["depth_values"])
    assert math.isfinite(out["tta"]["loss"][-1]) and out["tta"]["loss"][-1] <= out["tta"]["loss"][0]  # guarded


def test_bad_step_size_lr():
    model, _, _ = _toy_batch()
    with pytest.raises(ValueError, match="step_size_lr"):
        _trainer(model, PhotometricConsistencyLoss(), 1, 1e-3, step_size_lr=-1.0)


def test_learned_step_sizes_start_at_the_configs_step_sizes():
    from mvstta import TTAConfig
    from mvstta.models import TinyMVSNet

    model = TinyMVSNet().train()
    name = next(n for n, _ in model.named_parameters())
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0), learn_step_sizes=True,
                             inner=TTAConfig(steps=1, lr=1e-3, params=[name], step_sizes={name: 0.25}, max_step=None,
                                             photo_stages=None))
    assert trainer.step_sizes() == pytest.approx({name: 0.25})


def test_step_sizes_for_tensors_the_inner_loop_does_not_adapt_are_refused_by_name():
    from mvstta import TTAConfig
    from mvstta.models import TinyMVSNet

    model = TinyMVSNet().train()
    first, second = [n for n, _ in model.named_parameters()][:2]
    inner = TTAConfig(steps=1, lr=1e-3, params=[first], step_sizes={first: 0.1, second: 0.2}, max_step=None,
                      photo_stages=None)
    with pytest.raises(ValueError, match=rf"step_sizes names 1 tensors that the inner loop does not adapt "
                                         rf"\(params=\['{first}'\] selects 1\): {second}$"):
        MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                       torch.optim.SGD(model.parameters(), lr=0.0), inner=inner)


def test_a_meta_batch_whose_every_outer_loss_is_skipped_takes_no_optimizer_step():
    from mvstta.data.synthetic import textured_plane_scene
    from mvstta.models import TinyMVSNet

    model = TinyMVSNet().train()
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), lambda out, batch: torch.tensor(math.nan), opt)
    before = {k: v.clone() for k, v in model.named_parameters()}
    logs = trainer.step(textured_plane_scene(views=3, height=32, width=40))
    assert logs["skipped_outer"] == 1 and logs["step"] == 0 and trainer.step_count == 0 and not opt.state
    assert all(torch.equal(before[k], v) for k, v in model.named_parameters())
