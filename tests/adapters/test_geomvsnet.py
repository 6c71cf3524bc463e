"""GeoMVSNetAdapter against a stand-in with GeoMVSNet's public call and output contract (no public code here)."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from mvstta import (
    CascadeDepthLoss,
    ExpectationDepth,
    GeoMVSNetAdapter,
    MetaAuxTrainer,
    PhotometricConsistencyLoss,
    TTAWrapper,
)
from mvstta.adapters.geomvsnet import geomvsnet_cameras
from mvstta.data.synthetic import textured_plane_scene

from .._toys import assert_same_snapshot, snapshot

STAGES = {"stage1": 8, "stage2": 4, "stage3": 2, "stage4": 1}


class GeoStandIn(nn.Module):
    """GeoMVSNet's contract: ``forward(imgs: list of (B, 3, H, W), proj_matrices: 4 stages (B, V, 2, 4, 4),
    intrinsics_matrices: 4 stages (B, 3, 3), depth_values: (B, 2))``; per stage ``depth`` by argmax + gather
    over inverse-depth hypotheses ``depth_hypo`` (B, D, h, w), ``prob_volume``, ``photometric_confidence``;
    the top level holds the last stage's. A 3x3 conv of the reference image gives the logits."""

    def __init__(self, planes=8):
        super().__init__()
        self.logits = nn.ModuleList(nn.Conv2d(3, planes, 3, padding=1) for _ in STAGES)
        self.seen = []

    def forward(self, imgs, proj_matrices, intrinsics_matrices, depth_values, filename=None):
        assert isinstance(imgs, list) and all(i.dim() == 4 for i in imgs)
        assert list(proj_matrices) == list(STAGES) and list(intrinsics_matrices) == list(STAGES)
        assert depth_values.shape == (imgs[0].shape[0], 2)
        self.seen.append((proj_matrices, intrinsics_matrices, depth_values))
        ref = imgs[0]
        B, _, H, W = ref.shape
        outputs = {}
        for k, (name, f) in enumerate(STAGES.items()):
            h, w = H // f, W // f
            D = self.logits[k].out_channels
            t = torch.linspace(0, 1, D, dtype=ref.dtype, device=ref.device).view(1, D, 1, 1)
            inv_max, inv_min = 1 / depth_values[:, 1].view(B, 1, 1, 1), 1 / depth_values[:, 0].view(B, 1, 1, 1)
            depth_hypo = (1 / (inv_max + (inv_min - inv_max) * t)).expand(B, D, h, w)
            prob = torch.softmax(self.logits[k](F.interpolate(ref, size=(h, w), mode="bilinear")), 1)
            depth = torch.gather(depth_hypo, 1, prob.argmax(1, keepdim=True)).squeeze(1)
            stage = {"depth": depth, "photometric_confidence": prob.max(1)[0], "depth_hypo": depth_hypo,
                     "prob_volume": prob}
            outputs[name] = stage
            outputs.update(stage)
        return outputs


def _scene():
    return textured_plane_scene(views=4, height=64, width=64, seed=3, dtype=torch.float64)


def _run(tta, s):
    return tta(s["imgs"], s["proj_matrices"], s["depth_values"])


def test_cameras_are_the_finest_stage_scaled_as_the_public_loader_scales_them():
    s = _scene()
    projs, K = geomvsnet_cameras(s["proj_matrices"])
    full = s["intrinsics"]  # (B, V, 3, 3) at full resolution
    for name, f in STAGES.items():
        want = full.clone()
        want[..., :2, :] /= f
        torch.testing.assert_close(projs[name][:, :, 1, :3, :3], want)
        torch.testing.assert_close(projs[name][:, :, 0], s["extrinsics"])
        torch.testing.assert_close(K[name], want[:, 0])  # the reference view's
    # a hand-worked case: fx 100, cx 20 at full resolution is fx 12.5, cx 2.5 at 1/8 and 50, 10 at 1/2
    P = torch.zeros(1, 2, 2, 4, 4)
    P[:, :, 0] = torch.eye(4)
    P[:, :, 1, :3, :3] = torch.tensor([[100.0, 0, 20], [0, 110, 16], [0, 0, 1]])
    projs, K = geomvsnet_cameras({"stage1": P * 0, "stage3": P})  # the finest (last) stage counts
    assert projs["stage1"][0, 1, 1, 0, 0] == 12.5 and projs["stage1"][0, 1, 1, 0, 2] == 2.5
    assert K["stage3"][0, 0, 0] == 50 and K["stage3"][0, 1, 2] == 8 and K["stage4"][0, 1, 1] == 110


def test_tta_through_the_adapter_lowers_the_loss_and_leaves_the_model_untouched():
    torch.manual_seed(0)
    s = _scene()
    model = GeoStandIn().double().eval()
    before = snapshot(model)
    with pytest.warns(UserWarning, match="adapting all 8 parameter tensors of GeoStandIn"):  # it has no regulariser
        out = _run(TTAWrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1.0,
                              adapter=ExpectationDepth(GeoMVSNetAdapter())), s)
    info = out["tta"]
    assert info["steps"] >= 1 and info["loss"][-1] < info["loss"][0] and not info["no_gradient"]
    assert out["depth"].shape == (1, 64, 64) and "depth_argmax" in out
    assert_same_snapshot(before, snapshot(model))
    _, _, dv = model.seen[-1]
    torch.testing.assert_close(dv, torch.stack([s["depth_values"][:, 0], s["depth_values"][:, -1]], 1))


def test_without_expectation_depth_the_wrapper_reports_no_gradient():
    s = _scene()
    with pytest.warns(UserWarning, match="does not depend on the adapted parameters"), \
            pytest.warns(UserWarning, match="adapting all 8 parameter tensors of GeoStandIn"):
        info = _run(TTAWrapper(GeoStandIn().double().eval(), PhotometricConsistencyLoss(), steps=2,
                               adapter=GeoMVSNetAdapter()), s)["tta"]
    assert info["no_gradient"] and info["steps"] == 0


def test_one_meta_training_step_changes_the_parameters():
    torch.manual_seed(0)
    s = _scene()
    model = GeoStandIn().double().train()
    start = {k: v.clone() for k, v in model.state_dict().items()}
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.1), inner_steps=1, inner_lr=0.5,
                             adapter=ExpectationDepth(GeoMVSNetAdapter()))
    batch = {**s, "depth": s["depth"]["stage3"], "mask": s["mask"]["stage3"]}  # the final depth, full resolution
    logs = trainer.step(batch)
    assert logs["primary_loss"] == logs["primary_loss"]
    assert any(not torch.equal(start[k], v) for k, v in model.state_dict().items())


def test_sizes_not_divisible_by_64_are_named():
    s = textured_plane_scene(views=3, height=32, width=64)
    with pytest.raises(ValueError, match=r"GeoMVSNet needs H and W divisible by 64.*\(1, 3, 3, 32, 64\)"):
        _run(TTAWrapper(GeoStandIn().eval(), PhotometricConsistencyLoss(), steps=1,
                        adapter=ExpectationDepth(GeoMVSNetAdapter())), s)
