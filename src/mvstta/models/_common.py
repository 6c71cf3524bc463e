"""Building blocks shared by the reference backbones (private)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def homography_warp(src_fea: Tensor, src_proj: Tensor, ref_proj: Tensor, depth_hyp: Tensor,
                    align_corners: bool = True) -> Tensor:
    """Warp source features onto the reference's depth hypotheses (plane sweep).

    The sampling grid is computed without gradient, as in the public MVSNet/CasMVSNet code; gradients reach
    the source features only.

    Args:
        src_fea: ``(B, C, h, w)``.
        src_proj, ref_proj: ``(B, 4, 4)`` combined projections ``K @ E`` at the features' resolution.
        depth_hyp: ``(B, D, h, w)`` per-pixel hypotheses, or ``(B, D)`` fronto-parallel planes.
        align_corners: ``grid_sample``'s convention. The coordinates are normalised for ``True`` (pixel 0 at
            -1, pixel ``w - 1`` at +1), as in the public code, whose torch (<= 1.2) sampled that way; ``False``
            is what the public code does unchanged under torch >= 1.3 (half a pixel off its own normalisation).

    Returns:
        ``(B, C, D, h, w)``.
    """
    B, C, h, w = src_fea.shape
    if depth_hyp.dim() == 2:
        depth_hyp = depth_hyp[:, :, None, None].expand(-1, -1, h, w)
    D = depth_hyp.shape[1]
    with torch.no_grad():
        proj = src_proj @ torch.linalg.inv(ref_proj)
        rot, trans = proj[:, :3, :3], proj[:, :3, 3:4]
        y, x = torch.meshgrid(torch.arange(h, dtype=src_fea.dtype, device=src_fea.device),
                              torch.arange(w, dtype=src_fea.dtype, device=src_fea.device), indexing="ij")
        xyz = torch.stack((x.reshape(-1), y.reshape(-1), torch.ones_like(x).reshape(-1)))  # (3, h*w)
        rot_xyz = rot @ xyz  # (B, 3, h*w)
        pts = rot_xyz[:, :, None] * depth_hyp.reshape(B, 1, D, h * w) + trans[:, :, None]  # (B, 3, D, h*w)
        z = pts[:, 2:3]
        z = torch.where(z.abs() > 1e-6, z, torch.full_like(z, 1e-6))
        uv = pts[:, :2] / z
        grid = torch.stack((uv[:, 0] / ((w - 1) / 2) - 1, uv[:, 1] / ((h - 1) / 2) - 1), dim=-1)  # (B, D, h*w, 2)
    # torch.cat of the one tensor: a copy whose layout grid_sample's vmap batching rule sizes correctly (under
    # torch.func.vmap, a conv output with per-sample weights came out with twice the batch: vectorised meta-
    # training with adapting features); outside vmap it is a copy of the features
    src_fea = torch.cat([src_fea])
    warped = F.grid_sample(src_fea, grid.reshape(B, D * h, w, 2), mode="bilinear", padding_mode="zeros",
                           align_corners=align_corners)
    return warped.reshape(B, C, D, h, w)


def variance_volume(ref: Tensor, warped: list[Tensor], inplace: bool = False) -> Tensor:
    """Variance cost volume ``mean(V_i^2) - mean(V_i)^2`` over the reference and the warped sources.

    Args:
        ref: ``(B, C, h, w)`` reference features.
        warped: ``(B, C, D, h, w)`` per source view.
        inplace: build it in place, as the public code's eval path does (breaks autograd; for the tests).

    Returns:
        ``(B, C, D, h, w)``.
    """
    n = len(warped) + 1
    D = warped[0].shape[2]
    ref_volume = ref.unsqueeze(2).repeat(1, 1, D, 1, 1)
    volume_sum, volume_sq_sum = ref_volume, ref_volume**2
    for w in warped:
        if inplace:
            volume_sum += w
            volume_sq_sum += w.pow_(2)
        else:
            volume_sum = volume_sum + w
            volume_sq_sum = volume_sq_sum + w**2
    if inplace:
        return volume_sq_sum.div_(n).sub_(volume_sum.div_(n).pow_(2))
    return volume_sq_sum / n - (volume_sum / n) ** 2


def regress_depth(prob: Tensor, depth_hyp: Tensor, head: str) -> Tensor:
    """Depth from a probability volume ``(B, D, h, w)``: soft-argmax (``"expectation"``) or winner-take-all
    (``"argmax"``, no gradient)."""
    if depth_hyp.dim() == 2:
        depth_hyp = depth_hyp[:, :, None, None].expand_as(prob)
    if head == "expectation":
        return (prob * depth_hyp).sum(1)
    return torch.gather(depth_hyp, 1, prob.argmax(1, keepdim=True)).squeeze(1)


def photometric_confidence(prob: Tensor) -> Tensor:
    """MVSNet's confidence: probability mass of the 4 hypotheses around the expected index, ``(B, h, w)``."""
    with torch.no_grad():
        D = prob.shape[1]
        sum4 = 4 * F.avg_pool3d(F.pad(prob.unsqueeze(1), (0, 0, 0, 0, 1, 2)), (4, 1, 1), stride=1).squeeze(1)
        idx = (prob * torch.arange(D, dtype=prob.dtype, device=prob.device).view(1, D, 1, 1)).sum(1)
        idx = idx.long().clamp(0, D - 1)
        return torch.gather(sum4, 1, idx.unsqueeze(1)).squeeze(1)


def check_head(head: str) -> str:
    if head not in ("expectation", "argmax"):
        raise ValueError(f"head must be 'expectation' or 'argmax', got {head!r}")
    return head


class ConvBnReLU(nn.Sequential):
    """Conv2d (no bias) + BatchNorm2d + ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, pad: int = 1) -> None:
        super().__init__(nn.Conv2d(cin, cout, kernel, stride, pad, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class ConvBnReLU3D(nn.Sequential):
    """Conv3d (no bias) + BatchNorm3d + ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, pad: int = 1) -> None:
        super().__init__(nn.Conv3d(cin, cout, kernel, stride, pad, bias=False), nn.BatchNorm3d(cout),
                         nn.ReLU(inplace=True))


class DeconvBnReLU3D(nn.Sequential):
    """ConvTranspose3d (stride 2, no bias) + BatchNorm3d + ReLU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False),
                         nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class CostRegNet(nn.Module):
    """The MVSNet/CasMVSNet 3D U-Net cost regulariser: ``(B, C, D, h, w)`` -> ``(B, D, h, w)`` logits.

    D, h and w must be divisible by 8 (three stride-2 levels). Its layers run in the order of `LAYERS`
    (the decoder's adds the encoder output of `SKIPS`); ``forward(x, state)`` resumes after the layers
    whose outputs ``state`` (from `state`) holds: what adaptation of later layers computes once.
    """

    LAYERS = ("conv0", "conv1", "conv2", "conv3", "conv4", "conv5", "conv6", "conv7", "conv9", "conv11", "prob")
    SKIPS = {"conv7": "conv4", "conv9": "conv2", "conv11": "conv0"}

    def __init__(self, in_channels: int, base: int = 8, prob_bias: bool = False) -> None:
        super().__init__()
        self.conv0 = ConvBnReLU3D(in_channels, base)
        self.conv1 = ConvBnReLU3D(base, base * 2, stride=2)
        self.conv2 = ConvBnReLU3D(base * 2, base * 2)
        self.conv3 = ConvBnReLU3D(base * 2, base * 4, stride=2)
        self.conv4 = ConvBnReLU3D(base * 4, base * 4)
        self.conv5 = ConvBnReLU3D(base * 4, base * 8, stride=2)
        self.conv6 = ConvBnReLU3D(base * 8, base * 8)
        self.conv7 = DeconvBnReLU3D(base * 8, base * 4)
        self.conv9 = DeconvBnReLU3D(base * 4, base * 2)
        self.conv11 = DeconvBnReLU3D(base * 2, base)
        self.prob = nn.Conv3d(base, 1, 3, stride=1, padding=1, bias=prob_bias)

    def forward(self, x: Tensor, state: dict[str, Tensor] | None = None) -> Tensor:
        return self._run(x, dict(state or {}), self.LAYERS)["prob"].squeeze(1)

    def state(self, x: Tensor, layers: int) -> dict[str, Tensor]:
        """The outputs of the first ``layers`` of `LAYERS` on ``x``, for ``forward(x, state)``."""
        return self._run(x, {}, self.LAYERS[:layers])

    def _run(self, x: Tensor, out: dict[str, Tensor], names: tuple[str, ...]) -> dict[str, Tensor]:
        """``out`` with the outputs of the layers ``names`` (in order) that it does not hold yet."""
        for name in names:
            if name not in out:
                y = getattr(self, name)(x)
                out[name] = y if name not in self.SKIPS else out[self.SKIPS[name]] + y
            x = out[name]
        return out
