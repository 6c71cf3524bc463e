"""Stand-ins with the module structure and call patterns of the five public MVS repositories (no public code here),
small enough for the tests: what the steps' shortcuts for unmodified code (`mvstta.adaptation.shortcuts`) must find.

* `CascadeStructure`: cascade-stereo's ``CascadeMVSNet``: ``self.feature(img)`` per view, one parameter-free
  ``DepthNet`` module called once per stage with that stage's regulariser passed as an argument (and an in-place
  eval path), each stage centred on the previous stage's detached depth, ``outputs["stageK"]`` the dict DepthNet
  returns, ``outputs.update(stage)``;
* `TransStructure`: TransMVSNet's: the same, with a feature transformer module after the features, stage 1's
  DepthNet returning ``(dict, view_weights)``, and each stage's depth set after DepthNet by argmax and gather;
* `GeoStructure`: GeoMVSNet's: a list of images, ``FeatureNet`` and ``CoarestFeatureNet`` per view, one
  ``StageNet`` per stage with ``regnet=`` passed, four stages at 1/8 ... 1, argmax depth, ``depth_hypo``;
* `FormerStructure`: MVSFormer++'s ``DINOv2MVSNet``: ``self.encoder(img)`` per view and ``self.decoder.forward``
  / ``self.fusions[k].forward`` called directly (no hooks fire), a features branch on ``self.training``, eval
  depth by a temperature softmax;
* `MVSNetStructure`: MVSNet_pytorch's: ``self.feature(img)`` per view, the variance cost volume built inline in
  ``forward``, ``self.cost_regularization`` on it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mvstta.models._common import homography_warp


def _combined(P):
    """``K @ E`` (B, 4, 4) of one view's ``(B, 2, 4, 4)`` cascade camera, as the public DepthNet builds it."""
    out = P[:, 0].clone()
    out[:, :3, :4] = torch.matmul(P[:, 1, :3, :3], P[:, 0, :3, :4])
    return out


class Features(nn.Module):
    """Three levels of features at 1/4, 1/2 and 1 of the image (FPN-like), each ``channels`` wide."""

    def __init__(self, channels=4, levels=(4, 2, 1)):
        super().__init__()
        self.levels = levels
        self.convs = nn.ModuleList(nn.Sequential(nn.Conv2d(3, channels, 3, padding=1), nn.BatchNorm2d(channels),
                                                 nn.ReLU()) for _ in levels)
        self.calls = 0

    def forward(self, img):
        self.calls += 1
        return {f"stage{k}": conv(F.avg_pool2d(img, f) if f > 1 else img)
                for k, (f, conv) in enumerate(zip(self.levels, self.convs), 1)}


class Regulariser(nn.Module):
    """A small 3D regulariser ``(B, C, D, h, w)`` -> ``(B, 1, D, h, w)`` with batch norm (a leaky ReLU: a ReLU
    can zero every channel of so small a network, and with it the depth's gradient)."""

    def __init__(self, channels=4):
        super().__init__()
        self.conv0 = nn.Sequential(nn.Conv3d(channels, 4, 3, padding=1), nn.BatchNorm3d(4), nn.LeakyReLU(0.1))
        self.prob = nn.Conv3d(4, 1, 3, padding=1)
        self.calls = 0

    def forward(self, x):
        self.calls += 1
        return self.prob(self.conv0(x))


def _variance(ref, warped, training):
    volume_sum, volume_sq_sum = ref, ref ** 2
    for w in warped:
        if training:
            volume_sum, volume_sq_sum = volume_sum + w, volume_sq_sum + w ** 2
        else:  # the public eval path: in place
            volume_sum += w
            volume_sq_sum += w.pow_(2)
    n = len(warped) + 1
    return volume_sq_sum.div_(n).sub_(volume_sum.div_(n).pow_(2))


class DepthNet(nn.Module):
    """cascade-stereo's ``DepthNet``: no parameters; the stage's regulariser comes as an argument."""

    def __init__(self, view_weights=False):
        super().__init__()
        self.view_weights = view_weights

    def forward(self, features, proj_matrices, depth_values, num_depth, cost_regularization, view_weights=None):
        projs = torch.unbind(proj_matrices, 1)
        ref, ref_proj = features[0], _combined(projs[0])
        ref_volume = ref.unsqueeze(2).repeat(1, 1, num_depth, 1, 1)
        warped = [homography_warp(f, _combined(p), ref_proj, depth_values) for f, p in zip(features[1:], projs[1:])]
        cost = cost_regularization(_variance(ref_volume, warped, self.training)).squeeze(1)
        prob = F.softmax(cost, dim=1)
        out = {"prob_volume": prob, "depth_values": depth_values,
               "photometric_confidence": prob.max(1)[0]}
        if not self.view_weights:
            out["depth"] = (prob * depth_values).sum(1)
            return out
        return (out, prob.mean(1, keepdim=True)) if view_weights is None else out


def _hypotheses(depth_values, prev, ndepth, interval, shape):
    B, h, w = shape
    if prev is None:
        lo, hi = depth_values[:, 0], depth_values[:, -1]
        t = torch.linspace(0, 1, ndepth, dtype=depth_values.dtype)
        return (lo[:, None] + (hi - lo)[:, None] * t).view(B, ndepth, 1, 1).expand(B, ndepth, h, w).contiguous()
    prev = F.interpolate(prev.unsqueeze(1), (h, w), mode="bilinear", align_corners=False).squeeze(1)
    offsets = (torch.arange(ndepth, dtype=prev.dtype) - ndepth / 2) * interval
    return (prev.unsqueeze(1) + offsets.view(1, -1, 1, 1)).clamp_min(1e-3)


class CascadeStructure(nn.Module):
    """cascade-stereo's ``CascadeMVSNet`` structure: ``forward(imgs, proj_matrices, depth_values)``."""

    transformer = False

    def __init__(self, ndepths=(8, 4, 4), channels=4):
        super().__init__()
        self.ndepths = ndepths
        self.feature = Features(channels)
        if self.transformer:
            self.FMT_with_pathway = nn.Conv2d(channels, channels, 1)
        self.cost_regularization = nn.ModuleList(Regulariser(channels) for _ in ndepths)
        self.DepthNet = DepthNet(view_weights=self.transformer)

    def forward(self, imgs, proj_matrices, depth_values):
        interval = float(depth_values[0, -1] - depth_values[0, 0]) / depth_values.size(1)
        features = [self.feature(imgs[:, v]) for v in range(imgs.size(1))]
        if self.transformer:
            features = [{k: self.FMT_with_pathway(f) for k, f in feat.items()} for feat in features]
        outputs, depth, view_weights = {}, None, None
        for k, nd in enumerate(self.ndepths):
            name = f"stage{k + 1}"
            fs = [feat[name] for feat in features]
            B, _, h, w = fs[0].shape
            hyp = _hypotheses(depth_values, None if depth is None else depth.detach(), nd,
                              interval * (4, 2, 1)[k], (B, h, w))
            if self.transformer and view_weights is None:
                stage, view_weights = self.DepthNet(fs, proj_matrices[name], hyp, nd, self.cost_regularization[k])
            elif self.transformer:
                stage = self.DepthNet(fs, proj_matrices[name], hyp, nd, self.cost_regularization[k],
                                      view_weights=view_weights)
            else:
                stage = self.DepthNet(fs, proj_matrices[name], hyp, nd, self.cost_regularization[k])
            if self.transformer:  # winner-take-all depth, set after DepthNet
                index = torch.argmax(stage["prob_volume"], dim=1, keepdim=True)
                stage["depth"] = torch.gather(stage["depth_values"], 1, index).squeeze(1)
            depth = stage["depth"]
            outputs[name] = stage
            outputs.update(stage)
        return outputs


class TransStructure(CascadeStructure):
    """TransMVSNet's structure."""

    transformer = True


class StageNet(nn.Module):
    """GeoMVSNet's ``StageNet``: no parameters; ``regnet`` comes as an argument; argmax depth."""

    def forward(self, stage_idx, features, proj_matrices, depth_hypo, regnet):
        projs = torch.unbind(proj_matrices, 1)
        ref_proj = _combined(projs[0])
        D = depth_hypo.shape[1]
        ref_volume = features[0].unsqueeze(2).repeat(1, 1, D, 1, 1)
        warped = [homography_warp(f, _combined(p), ref_proj, depth_hypo) for f, p in zip(features[1:], projs[1:])]
        prob = F.softmax(regnet(_variance(ref_volume, warped, True)).squeeze(1), dim=1)
        depth = torch.gather(depth_hypo, 1, prob.max(1, keepdim=True)[1]).squeeze(1)
        return {"depth": depth, "photometric_confidence": prob.max(1)[0], "depth_hypo": depth_hypo,
                "prob_volume": prob}


class GeoStructure(nn.Module):
    """GeoMVSNet's structure: ``forward(imgs (list), proj_matrices, intrinsics_matrices, depth_values (B, 2))``."""

    def __init__(self, planes=(8, 4, 4, 4), channels=4):
        super().__init__()
        self.planes = planes
        self.FeatureNet = Features(channels, levels=(8, 4, 2, 1))
        self.CoarestFeatureNet = Features(channels, levels=(8, 4, 2, 1))
        self.RegNet_stages = nn.ModuleList(Regulariser(channels) for _ in planes)
        self.StageNet = StageNet()

    def forward(self, imgs, proj_matrices, intrinsics_matrices, depth_values, filename=None):
        features, coarsest = [], []
        for img in imgs:
            features.append(self.FeatureNet(img))
            coarsest.append(self.CoarestFeatureNet(img))
        outputs, stage = {}, None
        for k, D in enumerate(self.planes):
            name = f"stage{k + 1}"
            fs = [f[name] for f in (coarsest if k == 0 else features)]
            B, _, h, w = fs[0].shape
            if stage is None:
                t = torch.linspace(0, 1, D, dtype=fs[0].dtype).view(1, D, 1, 1)
                inv_max, inv_min = 1 / depth_values[:, 1].view(B, 1, 1, 1), 1 / depth_values[:, 0].view(B, 1, 1, 1)
                hypo = (1 / (inv_max + (inv_min - inv_max) * t)).expand(B, D, h, w)
            else:
                prev = F.interpolate(stage["depth"].detach().unsqueeze(1), (h, w), mode="bilinear").squeeze(1)
                hypo = prev.unsqueeze(1) * (1 + 0.02 * (torch.arange(D, dtype=prev.dtype) - D / 2)).view(1, D, 1, 1)
            stage = self.StageNet(k, fs, proj_matrices[name], depth_hypo=hypo, regnet=self.RegNet_stages[k])
            stage["depth_filtered"] = stage["depth"]
            outputs[name] = stage
            outputs.update(stage)
        return outputs


class Fusion(nn.Module):
    """MVSFormer++'s per-stage fusion: the cost volume and its regulariser; eval depth by a temperature
    softmax of the logits, training depth by argmax."""

    def __init__(self, channels):
        super().__init__()
        self.cost_reg = Regulariser(channels)

    def forward(self, features, proj_matrices, depth_samples, tmp=1.0):
        projs = torch.unbind(proj_matrices, 1)
        ref_proj = _combined(projs[0])
        D = depth_samples.shape[1]
        ref_volume = features[:, 0].unsqueeze(2).repeat(1, 1, D, 1, 1)
        warped = [homography_warp(features[:, v], _combined(projs[v]), ref_proj, depth_samples)
                  for v in range(1, features.shape[1])]
        pre = self.cost_reg(_variance(ref_volume, warped, True)).squeeze(1)
        prob = torch.softmax(pre, 1)
        if self.training:
            depth = torch.gather(depth_samples, 1, prob.argmax(1, keepdim=True)).squeeze(1)
        else:
            depth = (torch.softmax(pre * tmp, 1) * depth_samples).sum(1)
        return {"depth": depth, "prob_volume": prob, "prob_volume_pre": pre, "depth_values": depth_samples,
                "photometric_confidence": prob.max(1)[0]}


class FormerStructure(nn.Module):
    """MVSFormer++'s ``DINOv2MVSNet`` structure: ``forward(imgs, proj_matrices (4 stages), depth_values, tmp)``."""

    def __init__(self, planes=(8, 4, 4, 4), channels=4):
        super().__init__()
        self.planes = planes
        self.encoder = Features(channels, levels=(8, 4, 2, 1))
        self.decoder = nn.Conv2d(channels, channels, 1)
        self.fusions = nn.ModuleList(Fusion(channels) for _ in planes)

    def forward(self, imgs, proj_matrices, depth_values, tmp=(5.0, 5.0, 5.0, 1.0)):
        B, V = imgs.shape[:2]
        if not self.training:  # the public eval path computes features view by view
            feats = [self.encoder(imgs[:, v]) for v in range(V)]
            features = {k: torch.stack([self.decoder.forward(f[k]) for f in feats], 1) for k in feats[0]}
        else:
            f = self.encoder(imgs.reshape(B * V, *imgs.shape[2:]))
            features = {k: self.decoder.forward(x).reshape(B, V, *x.shape[1:]) for k, x in f.items()}
        outputs, stage = {}, None
        for k, D in enumerate(self.planes):
            name = f"stage{k + 1}"
            fs = features[name]
            h, w = fs.shape[-2:]
            if stage is None:
                lo, hi = depth_values[:, 0], depth_values[:, -1]
                t = torch.linspace(0, 1, D, dtype=fs.dtype)
                samples = (lo[:, None] + (hi - lo)[:, None] * t).view(B, D, 1, 1).expand(B, D, h, w)
            else:
                prev = F.interpolate(stage["depth"].detach().unsqueeze(1), (h, w), mode="bilinear").squeeze(1)
                samples = prev.unsqueeze(1) * (1 + 0.02 * (torch.arange(D, dtype=prev.dtype) - D / 2)).view(1, D, 1, 1)
            stage = self.fusions[k].forward(fs, proj_matrices[name], samples, tmp=tmp[k])
            outputs[name] = stage
            outputs.update(stage)
        outputs["refined_depth"] = stage["depth"]
        return outputs


class MVSNetStructure(nn.Module):
    """MVSNet_pytorch's structure: ``forward(imgs, proj_matrices (B, V, 4, 4) at 1/4, depth_values (B, D))``."""

    def __init__(self, channels=4):
        super().__init__()
        self.feature = Features(channels, levels=(4,))
        self.cost_regularization = Regulariser(channels)

    def forward(self, imgs, proj_matrices, depth_values):
        imgs, projs = torch.unbind(imgs, 1), torch.unbind(proj_matrices, 1)
        features = [self.feature(img)["stage1"] for img in imgs]
        D = depth_values.shape[1]
        ref_volume = features[0].unsqueeze(2).repeat(1, 1, D, 1, 1)
        warped = [homography_warp(f, p, projs[0], depth_values) for f, p in zip(features[1:], projs[1:])]
        cost = self.cost_regularization(_variance(ref_volume, warped, self.training)).squeeze(1)
        prob = F.softmax(cost, dim=1)
        depth = (prob * depth_values.view(*depth_values.shape, 1, 1)).sum(1)
        return {"depth": depth, "photometric_confidence": prob.max(1)[0]}
