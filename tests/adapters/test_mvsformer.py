"""MVSFormerPPAdapter against a stand-in with MVSFormer++'s public call and output contract (no public code here)."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from mvstta import (
    CascadeDepthLoss,
    ExpectationDepth,
    MetaAuxTrainer,
    MVSFormerPPAdapter,
    PhotometricConsistencyLoss,
    TTAWrapper,
)
from mvstta.adapters.mvsformer import IMAGENET_MEAN, IMAGENET_STD

from .._toys import assert_same_snapshot, snapshot
from .test_geomvsnet import STAGES, _run, _scene


class MVSFormerStandIn(nn.Module):
    """MVSFormer++'s ``DINOv2MVSNet`` contract: ``forward(imgs (B, V, 3, H, W) ImageNet-normalised,
    proj_matrices stage1..stage4 (B, V, 2, 4, 4), depth_values (B, D), tmp)``; per stage ``depth`` (training:
    argmax + gather; eval: temperature-softmax expectation), ``prob_volume``, per-pixel ``depth_values``; the
    top level holds the last stage's and ``refined_depth``."""

    def __init__(self, planes=(8, 8, 8, 4)):
        super().__init__()
        self.logits = nn.ModuleList(nn.Conv2d(3, d, 3, padding=1) for d in planes)
        self.seen = []

    def forward(self, imgs, proj_matrices, depth_values, tmp=(5.0, 5.0, 5.0, 1.0)):
        assert torch.is_tensor(imgs) and imgs.dim() == 5 and list(proj_matrices) == list(STAGES)
        self.seen.append((imgs, proj_matrices))
        ref = imgs[:, 0]
        B, _, H, W = ref.shape
        out = {}
        for k, (name, f) in enumerate(STAGES.items()):
            h, w = H // f, W // f
            D = self.logits[k].out_channels
            idx = torch.linspace(0, depth_values.shape[1] - 1, D).round().long()
            hyp = depth_values[:, idx].view(B, D, 1, 1).expand(B, D, h, w)
            logits = self.logits[k](F.interpolate(ref, size=(h, w), mode="bilinear"))
            prob = torch.softmax(logits, 1)
            if self.training:
                depth = torch.gather(hyp, 1, prob.argmax(1, keepdim=True)).squeeze(1)
            else:
                depth = (torch.softmax(logits * tmp[k], 1) * hyp).sum(1)
            stage = {"depth": depth, "prob_volume": prob, "depth_values": hyp, "photometric_confidence": prob.max(1)[0]}
            out[name] = stage
        out.update(out["stage4"])
        out["refined_depth"] = out["depth"]
        return out


def test_the_model_sees_imagenet_normalised_images_and_four_stages_of_cameras():
    s = _scene()
    model = MVSFormerStandIn().double().eval()
    _run(TTAWrapper(model, PhotometricConsistencyLoss(), steps=0, adapter=MVSFormerPPAdapter()), s)
    imgs, projs = model.seen[-1]
    mean = torch.tensor(IMAGENET_MEAN, dtype=imgs.dtype).view(1, 1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=imgs.dtype).view(1, 1, 3, 1, 1)
    torch.testing.assert_close(imgs * std + mean, s["imgs"])
    for name, f in STAGES.items():
        want = s["intrinsics"].clone()
        want[..., :2, :] /= f
        torch.testing.assert_close(projs[name][:, :, 1, :3, :3], want)


def test_tta_lowers_the_loss_leaves_the_model_untouched_and_needs_expectation_depth():
    torch.manual_seed(0)
    s = _scene()
    model = MVSFormerStandIn().double().eval()
    before = snapshot(model)
    info = _run(TTAWrapper(model, PhotometricConsistencyLoss(), steps=3, lr=1.0,
                           adapter=ExpectationDepth(MVSFormerPPAdapter())), s)["tta"]
    assert info["steps"] >= 1 and info["loss"][-1] < info["loss"][0]
    assert_same_snapshot(before, snapshot(model))
    with pytest.warns(UserWarning, match="does not depend on the adapted parameters"):
        plain = _run(TTAWrapper(model, PhotometricConsistencyLoss(), steps=2, adapter=MVSFormerPPAdapter()), s)
    assert plain["tta"]["no_gradient"]  # adaptation runs in training mode: argmax depth


def test_one_meta_training_step_changes_the_parameters():
    torch.manual_seed(0)
    s = _scene()
    model = MVSFormerStandIn().double().train()
    start = {k: v.clone() for k, v in model.state_dict().items()}
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.1), inner_steps=1, inner_lr=0.5,
                             adapter=ExpectationDepth(MVSFormerPPAdapter()))
    trainer.step({**s, "depth": s["depth"]["stage3"], "mask": s["mask"]["stage3"]})
    assert any(not torch.equal(start[k], v) for k, v in model.state_dict().items())
