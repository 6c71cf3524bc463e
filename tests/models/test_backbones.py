"""Every backbone x its adapter: contract, a guarded step that does not raise the loss, model untouched, a meta
step works."""

import pytest
import torch

from mvstta import (
    CascadeDepthLoss,
    ExpectationDepth,
    ExpectationDepthLoss,
    HypothesisCrossEntropyLoss,
    MetaAuxTrainer,
    PhotometricConsistencyLoss,
    TTAWrapper,
    auto_adapter,
)
from mvstta.adaptation import adaptation_mode, photometric_objective
from mvstta.adaptation.guard import NOISE
from mvstta.data import FolderDataset
from mvstta.data.synthetic import render_scene, write_scene
from mvstta.models import CasMVSNet, MVSNet, TinyMVSNet

from .._toys import assert_same_snapshot, config, snapshot

SMALL_CAS = dict(ndepths=(16, 8, 8), base_channels=4, cr_base_channels=(4, 4, 4))

BACKBONES = {
    "casmvsnet": (lambda: CasMVSNet(**SMALL_CAS), "cascade", None, CascadeDepthLoss()),
    "casmvsnet_argmax": (lambda: CasMVSNet(head="argmax", **SMALL_CAS), "cascade", ExpectationDepth,
                         ExpectationDepthLoss()),
    "mvsnet": (lambda: MVSNet(base_channels=4, cr_base_channels=4), "projection", None, CascadeDepthLoss()),
    "mvsnet_refine": (lambda: MVSNet(refine=True, base_channels=4, cr_base_channels=4), "projection", None,
                      CascadeDepthLoss()),
    "tiny_cascade": (lambda: TinyMVSNet(), "cascade", None, CascadeDepthLoss()),
    "tiny_projection": (lambda: TinyMVSNet(layout="projection"), "projection", None, CascadeDepthLoss()),
    "tiny_argmax": (lambda: TinyMVSNet(head="argmax"), "cascade", ExpectationDepth, HypothesisCrossEntropyLoss()),
}


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    write_scene(render_scene("train", seed=11, views=5, height=64, width=96), root, "scene")
    return root


def _batch(root, layout):
    ds = FolderDataset(root, num_views=3, extra_views=1, num_depth=64, layout=layout)
    from torch.utils.data import default_collate

    return default_collate([ds[0], ds[1]])


def _grad_sq_norm(model, adapter, batch, n):
    imgs, proj = batch["imgs"], batch["proj_matrices"]
    params = [p for p in model.parameters()]
    with adaptation_mode(model):
        out = adapter.call(model, imgs[:, :n], adapter.select_views(proj, n), batch["depth_values"])
        loss = photometric_objective(PhotometricConsistencyLoss(), adapter, out, imgs, proj)
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return float(loss.detach()), sum(float((g**2).sum()) for g in grads if g is not None)


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_backbone_with_its_adapter(name, scene_root):
    torch.manual_seed(0)
    make, layout, adapter_cls, primary = BACKBONES[name]
    model = make().eval()
    batch = _batch(scene_root, layout)
    adapter = adapter_cls() if adapter_cls else auto_adapter(batch["proj_matrices"])
    n = 3
    imgs, proj, dv = batch["imgs"], batch["proj_matrices"], batch["depth_values"]

    # Output contract.
    out = adapter.call(model, imgs[:, :n], adapter.select_views(proj, n), dv)
    B, _, _, H, W = imgs.shape
    expect_hw = (H, W) if layout == "cascade" else (H // 4, W // 4)
    assert out["depth"].shape == (B, *expect_hw) and torch.isfinite(out["depth"]).all()
    assert torch.allclose(out["prob_volume"].sum(1), torch.ones(B, *expect_hw), atol=1e-5)
    hyp = out["depth_values"]
    assert ((out["depth"] >= hyp.min(1).values - 1e-3) & (out["depth"] <= hyp.max(1).values + 1e-3)).all()
    if layout == "cascade":
        for k, s in (("stage1", 4), ("stage2", 2), ("stage3", 1)):
            assert out[k]["depth"].shape == (B, H // s, W // s)
        assert torch.equal(out["depth"], out["stage3"]["depth"])

    # TTA takes a guarded step along the negative gradient, which does not raise the photometric loss. On these
    # untrained models the step's change of the loss is about 1e-6 of it (float noise for some: NOISE), so the
    # test asks for what the guard promises, not for a decrease that another thread schedule could undo.
    loss0, g2 = _grad_sq_norm(model, adapter, batch, n)
    assert g2 > 0
    lr = 1e-5 * loss0 / g2  # untrained models are rough: a step the first-order term dominates
    before = snapshot(model)
    # (no sufficient-decrease condition: an untrained cascade's loss is far from its first-order model even at
    # this step, the later stages' hypotheses following the earlier depth, which the gradient does not see)
    tta = TTAWrapper.from_config(model, config(steps=1, lr=lr, model_views=n, sufficient_decrease=0.0),
                                 adapter=adapter)
    with pytest.warns(UserWarning, match="adapts a batch of 2 samples as one"):  # the joint loss is what is tested
        res = tta(imgs, proj, dv)
    assert res["tta"]["steps"] == 1
    assert res["tta"]["loss"][0] == pytest.approx(loss0, rel=1e-4)
    assert res["tta"]["loss"][1] <= res["tta"]["loss"][0] * (1 + NOISE)
    assert_same_snapshot(before, snapshot(model))

    # One meta-training step changes the parameters and keeps them finite.
    model.train()
    theta = torch.nn.utils.parameters_to_vector(model.parameters()).detach().clone()
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), primary, torch.optim.Adam(model.parameters(), 1e-3),
                             inner_steps=1, inner_lr=lr, adapter=adapter, model_views=n)
    logs = trainer.step(batch)
    after = torch.nn.utils.parameters_to_vector(model.parameters()).detach()
    assert logs["skipped_outer"] == 0 and torch.isfinite(torch.tensor(logs["primary_loss"]))
    assert not torch.equal(theta, after) and torch.isfinite(after).all()


def test_parameter_counts_match_the_public_models():
    cas = CasMVSNet()
    assert sum(p.numel() for p in cas.parameters()) == 934_304
    assert sum(p.numel() for p in cas.feature.parameters()) == 48_920
    assert sum(p.numel() for p in cas.cost_regularization.parameters()) == 885_384
    assert sum(p.numel() for p in MVSNet().parameters()) == 338_129
    assert sum(p.numel() for p in MVSNet(refine=True).parameters()) == 358_195


@pytest.mark.parametrize("make", [lambda: CasMVSNet(**SMALL_CAS), lambda: MVSNet(base_channels=4, cr_base_channels=4)],
                         ids=["casmvsnet", "mvsnet"])
def test_eval_mode_is_autograd_safe(make, scene_root):
    model = make().eval()
    layout = "cascade" if isinstance(model, CasMVSNet) else "projection"
    b = _batch(scene_root, layout)
    out = model(b["imgs"], b["proj_matrices"], b["depth_values"])
    out["depth"].sum().backward()  # the public code's in-place eval path would raise here
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


def test_cascade_hypotheses_follow_the_previous_stage(scene_root):
    torch.manual_seed(0)
    model = CasMVSNet(**SMALL_CAS).eval()
    b = _batch(scene_root, "cascade")
    out = model(b["imgs"], b["proj_matrices"], b["depth_values"])
    dv = b["depth_values"]
    interval = (dv[:, -1] - dv[:, 0]) / dv.shape[1]
    # Stage 1 spans [depth_min, depth_max]; stage 2 is centred on the (upsampled) stage-1 depth with
    # 8 hypotheses 2 x interval apart, covering D/2 intervals either side.
    h1 = out["stage1"]["depth_values"]
    torch.testing.assert_close(h1[:, 0], dv[:, :1, None].expand_as(h1[:, 0]))
    torch.testing.assert_close(h1[:, -1], dv[:, -1:, None].expand_as(h1[:, -1]))
    h2 = out["stage2"]["depth_values"]
    centre = torch.nn.functional.interpolate(out["stage1"]["depth"][:, None], size=h2.shape[-2:], mode="bilinear",
                                             align_corners=False)[:, 0]
    half = 8 / 2 * 2.0 * interval.view(-1, 1, 1)
    torch.testing.assert_close(h2[:, 0], (centre - half).clamp_min(1e-6))
    torch.testing.assert_close(h2[:, -1], centre + half)


def test_argmax_head_has_no_depth_gradient_and_returns_hypotheses(scene_root):
    model = CasMVSNet(head="argmax", **SMALL_CAS).eval()
    b = _batch(scene_root, "cascade")
    out = model(b["imgs"], b["proj_matrices"], b["depth_values"])
    assert not out["depth"].requires_grad
    idx = out["prob_volume"].argmax(1, keepdim=True)
    torch.testing.assert_close(out["depth"], torch.gather(out["depth_values"], 1, idx)[:, 0])


def test_bad_input_messages():
    b = render_scene("train", seed=0, views=2, height=40, width=40)
    del b
    with pytest.raises(ValueError, match="divisible by 32"):
        CasMVSNet(**SMALL_CAS)(torch.rand(1, 2, 3, 40, 40), {}, torch.ones(1, 8))
    with pytest.raises(ValueError, match="multiple of 8"):
        CasMVSNet(ndepths=(48, 32, 4))
    with pytest.raises(ValueError, match=r"\(B, V, 4, 4\)"):
        MVSNet()(torch.rand(1, 2, 3, 32, 32), torch.eye(4).expand(1, 2, 2, 4, 4), torch.ones(1, 8))
