"""MVSFormerPPAdapter against a stand-in with MVSFormer++'s public call and output contract, its regularisers'
gradient checkpointing call and its two depth heads (no public code here)."""

import warnings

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


class CheckpointedCostReg(nn.Module):
    """MVSFormer++'s ``CostRegNet.forward``: ``cp.checkpoint(self.forward_once, x)``, ``use_reentrant`` not
    passed (``reentrant``: pass it; ``checkpointed=False``: the same model without checkpointing)."""

    def __init__(self, channels: int, reentrant: bool | None = None, checkpointed: bool = True):
        super().__init__()
        self.conv = nn.Conv3d(channels, 4, 3, padding=1)
        self.prob = nn.Conv3d(4, 1, 1)
        self.reentrant, self.checkpointed = reentrant, checkpointed

    def forward(self, x):
        import torch.utils.checkpoint as cp

        if not self.checkpointed:
            return self.forward_once(x)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch asks for use_reentrant; the public code does not pass it
            if self.reentrant is None:
                return cp.checkpoint(self.forward_once, x)
            return cp.checkpoint(self.forward_once, x, use_reentrant=self.reentrant)

    def forward_once(self, x):
        return self.prob(torch.relu(self.conv(x)))


class MVSFormerStandIn(nn.Module):
    """MVSFormer++'s ``DINOv2MVSNet`` contract: ``forward(imgs (B, V, 3, H, W) ImageNet-normalised,
    proj_matrices stage1..stage4 (B, V, 2, 4, 4), depth_values (B, D), tmp)``; per stage a cost volume
    ``(B, C, D, h, w)`` into a checkpointed regulariser, ``prob_volume_pre`` (its logits), ``prob_volume``,
    ``depth`` (training: argmax + gather; eval: ``softmax(prob_volume_pre * tmp)`` expectation), per-pixel
    ``depth_values``; the top level holds the last stage's and ``refined_depth``."""

    def __init__(self, planes=(8, 8, 8, 4), channels=3, **reg):
        super().__init__()
        self.features = nn.ModuleList(nn.Conv2d(3, channels, 3, padding=1) for _ in planes)
        self.regs = nn.ModuleList(CheckpointedCostReg(channels, **reg) for _ in planes)
        self.planes = planes
        self.seen = []

    def forward(self, imgs, proj_matrices, depth_values, tmp=(5.0, 5.0, 5.0, 1.0)):
        assert torch.is_tensor(imgs) and imgs.dim() == 5 and list(proj_matrices) == list(STAGES)
        self.seen.append((imgs, proj_matrices))
        ref = imgs[:, 0]
        B, _, H, W = ref.shape
        out = {}
        for k, (name, f) in enumerate(STAGES.items()):
            h, w, D = H // f, W // f, self.planes[k]
            idx = torch.linspace(0, depth_values.shape[1] - 1, D).round().long()
            hyp = depth_values[:, idx].view(B, D, 1, 1).expand(B, D, h, w)
            feat = self.features[k](F.interpolate(ref, size=(h, w), mode="bilinear"))
            volume = feat.unsqueeze(2) * (hyp / hyp.mean()).unsqueeze(1)
            pre = self.regs[k](volume).squeeze(1)
            prob = torch.softmax(pre, 1)
            if self.training:
                depth = torch.gather(hyp, 1, prob.argmax(1, keepdim=True)).squeeze(1)
            else:
                depth = (torch.softmax(pre * tmp[k], 1) * hyp).sum(1)
            out[name] = {"depth": depth, "prob_volume": prob, "prob_volume_pre": pre, "depth_values": hyp,
                         "photometric_confidence": prob.max(1)[0]}
        out.update(out["stage4"])
        out["refined_depth"] = out["depth"]
        return out


def _pair(**reg):
    """The stand-in with checkpointing (``reg``) and the same weights without it, in eval mode, float64."""
    torch.manual_seed(0)
    ours = MVSFormerStandIn(**reg).double().eval()
    plain = MVSFormerStandIn(checkpointed=False).double().eval()
    plain.load_state_dict(ours.state_dict())
    return ours, plain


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


@pytest.mark.parametrize("reentrant", [None, True, False])
@pytest.mark.parametrize("caller_no_grad", [False, True])
def test_steps_through_checkpointed_regularisers_equal_the_same_model_without_checkpointing(reentrant,
                                                                                          caller_no_grad):
    s = _scene()
    ours, plain = _pair(reentrant=reentrant)
    settings = dict(steps=2, lr=0.5, guard=False, max_step=None, params=None, photo_stages=["stage1", "stage4"])
    outs = []
    for model in (ours, plain):
        tta = TTAWrapper(model, PhotometricConsistencyLoss(), adapter=MVSFormerPPAdapter(), **settings)
        with torch.no_grad() if caller_no_grad else torch.enable_grad():
            outs.append(_run(tta, s))
    (a, b) = outs
    assert a["tta"]["steps"] == b["tta"]["steps"] == 2
    assert a["tta"]["loss"] == pytest.approx(b["tta"]["loss"], rel=1e-10)
    torch.testing.assert_close(a["depth"], b["depth"], rtol=1e-10, atol=1e-12)
    with torch.no_grad():
        assert not torch.equal(a["depth"], ours(_normalised(s), *_cameras_and_depths(s))["depth"])  # it adapted
    import torch.utils.checkpoint as cp

    assert cp.checkpoint.__module__ == "torch.utils.checkpoint"  # restored after the call


def _normalised(s):
    mean = torch.tensor(IMAGENET_MEAN, dtype=s["imgs"].dtype).view(1, 1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=s["imgs"].dtype).view(1, 1, 3, 1, 1)
    return (s["imgs"] - mean) / std


def _cameras_and_depths(s):
    from mvstta.adapters.geomvsnet import four_stage_cameras

    return four_stage_cameras(s["proj_matrices"]), s["depth_values"]


def test_the_two_lines_adapt_in_eval_mode_and_the_last_loss_is_the_predictions():
    torch.manual_seed(0)
    s = _scene()
    model = MVSFormerStandIn().double().eval()
    before = snapshot(model)
    loss = PhotometricConsistencyLoss()
    tta = TTAWrapper(model, loss, adapter=MVSFormerPPAdapter())  # the defaults: the recipe
    out = _run(tta, s)
    info = out["tta"]
    assert tta.plan.config.params == ["regs.0"] and tta.plan.config.photo_stages == ["stage1"]
    assert info["steps"] >= 1 and info["loss"][-1] < info["loss"][0]
    # the last reported loss is that of the returned prediction, recomputed here from its stage 1
    cams = _cameras_and_depths(s)[0]["stage1"]  # (B, V, 2, 4, 4): extrinsics, intrinsics at stage 1's size
    K, E = cams[:, :, 1, :3, :3], cams[:, :, 0]
    recomputed = float(loss(out["stage1"]["depth"], s["imgs"], K, E))
    assert info["loss"][-1] == pytest.approx(recomputed, rel=1e-9)
    assert_same_snapshot(before, snapshot(model))
    assert not model.training


def test_expectation_depth_takes_the_models_temperatures():
    s = _scene()
    model = MVSFormerStandIn().double()
    with torch.no_grad():
        own = model.eval()(_normalised(s), *_cameras_and_depths(s))
        ours = ExpectationDepth(MVSFormerPPAdapter()).call(model.train(), s["imgs"], s["proj_matrices"],
                                                           s["depth_values"])
    for name in STAGES:  # in training mode the model's depth is argmax; the expectation is its eval-mode depth
        torch.testing.assert_close(ours[name]["depth"], own[name]["depth"])
    torch.testing.assert_close(ours["depth"], own["depth"])
    assert not torch.equal(ours["stage1"]["depth"], ours["stage1"]["depth_argmax"])


def test_one_meta_training_step_through_checkpointing_changes_the_parameters_and_keeps_them_finite():
    torch.manual_seed(0)
    s = _scene()
    model = MVSFormerStandIn(reentrant=None).double().train()
    start = {k: v.clone() for k, v in model.state_dict().items()}
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.1), inner_steps=1, inner_lr=0.5,
                             adapter=ExpectationDepth(MVSFormerPPAdapter()))
    trainer.step({**s, "depth": s["depth"]["stage3"], "mask": s["mask"]["stage3"]})
    assert any(not torch.equal(start[k], v) for k, v in model.state_dict().items())
    assert all(torch.isfinite(v).all() for v in model.state_dict().values())
