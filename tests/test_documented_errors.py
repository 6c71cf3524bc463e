"""Every error the docs promise, each with the message that names what was wrong (they had no test before)."""

import re

import pytest
import torch

from mvstta import CascadeAdapter, CascadeDepthLoss, MetaAuxTrainer, PhotometricConsistencyLoss, TTAWrapper
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import TinyMVSNet


def _scene():
    return textured_plane_scene(views=3)


def _replace(P, stage, fn):
    P = {k: v.clone() for k, v in P.items()}
    fn(P[stage])
    return P


def _call(imgs, P, dv):
    model = TinyMVSNet().eval()
    model.calls = []
    model.register_forward_pre_hook(lambda m, a: model.calls.append(1))
    with pytest.raises(ValueError) as e:
        TTAWrapper(model, PhotometricConsistencyLoss(), steps=1)(imgs, P, dv)
    assert model.calls == []  # raised before any work
    return str(e.value)


def _set_last_row(P):
    P[:, :, 0, 3, :] = torch.tensor([0.0, 0.0, 1.0, 1.0])


def _zero_rotation(P):
    P[:, 1, 0, :3, :3] = 0.0


CASES = {
    "images and cameras of different batch sizes": (
        lambda s: (torch.cat([s["imgs"]] * 2), s["proj_matrices"], s["depth_values"]),
        r"proj_matrices['stage1'] has batch size 1, imgs (2, 3, 3, 32, 40) has 2"),
    "fewer than 2 hypotheses": (
        lambda s: (s["imgs"], s["proj_matrices"], s["depth_values"][:, :1]),
        "depth_values (1, 1) needs at least 2 depth hypotheses"),
    "one view": (
        lambda s: (s["imgs"][:, :1], {k: v[:, :1] for k, v in s["proj_matrices"].items()}, s["depth_values"]),
        "imgs (1, 1, 3, 32, 40) holds 1 view(s); a reference and >= 1 source needed"),
    "non-homogeneous extrinsic": (
        lambda s: (s["imgs"], _replace(s["proj_matrices"], "stage3", _set_last_row), s["depth_values"]),
        "proj_matrices['stage3'] extrinsics (1, 3, 4, 4) must be homogeneous 4x4 matrices"),
    "singular extrinsic": (
        lambda s: (s["imgs"], _replace(s["proj_matrices"], "stage3", _zero_rotation), s["depth_values"]),
        "proj_matrices['stage3'] extrinsics (1, 3, 4, 4) has a singular rotation block"),
    "stages with different view counts": (
        lambda s: (s["imgs"], {**s["proj_matrices"], "stage1": s["proj_matrices"]["stage1"][:, :2]},
                   s["depth_values"]),
        "has 3 views, other stages 2"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_malformed_inputs_are_named_before_any_work(case):
    make, message = CASES[case]
    assert message in _call(*make(_scene())), case


def test_constructor_arguments_that_make_no_sense():
    with pytest.raises(ValueError, match=re.escape("stage_weights [1, 2] needs one weight per entry of stages")):
        CascadeAdapter(stages=["stage1"], stage_weights=[1, 2])
    for bad in ([], [-1.0], [float("nan")], "12", [1.0, "x"]):
        with pytest.raises(ValueError, match="stage_weights must be a non-empty sequence of finite numbers >= 0"):
            CascadeDepthLoss(stage_weights=bad)
    for name in ("reproj_weight", "ssim_weight", "smooth_weight", "grad_weight"):
        with pytest.raises(ValueError, match=f"{name} must be >= 0"):
            PhotometricConsistencyLoss(**{name: -1.0})


def test_meta_training_errors(tmp_path):
    s = _scene()
    model = TinyMVSNet().eval()
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0), model_views=5)
    with pytest.raises(ValueError, match=re.escape("model_views=5 but imgs (1, 3, 3, 32, 40) holds only 3 views")):
        trainer.step(s)
    ok = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                        torch.optim.SGD(model.parameters(), lr=0.0))
    path = tmp_path / "meta.pt"
    ok.save(path)
    state = torch.load(path, weights_only=True)
    del state["optimizer"]
    torch.save(state, path)
    with pytest.raises(ValueError, match="meta-training state lacks 'optimizer'"):
        ok.load(path)


class _ReadsStage2(TinyMVSNet):
    def forward(self, imgs, proj_matrices, depth_values):
        proj_matrices["stage2"]  # the public cascade code looks its stages up by name
        return super().forward(imgs, proj_matrices, depth_values)


def test_a_stage_the_model_reads_and_the_cameras_lack_is_named():
    s = _scene()
    P = {"stage1": s["proj_matrices"]["stage1"]}
    with pytest.raises(ValueError, match=re.escape("the model reads proj_matrices['stage2'], which the input lacks "
                                                   "(it holds ['stage1'])")):
        TTAWrapper(_ReadsStage2().eval(), PhotometricConsistencyLoss(), steps=1, params=None)(s["imgs"], P,
                                                                                               s["depth_values"])


def test_inputs_that_require_grad_adapt_without_a_warning():
    import warnings

    s = _scene()
    imgs = s["imgs"].clone().requires_grad_(True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = TTAWrapper(TinyMVSNet().eval(), PhotometricConsistencyLoss(top_k=2))(imgs, s["proj_matrices"],
                                                                                     s["depth_values"])
    assert [str(w.message) for w in caught] == []
    assert not out["depth"].requires_grad


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_inputs_are_named_before_any_work(dtype):
    s = _scene()
    msg = _call(s["imgs"].to(dtype), s["proj_matrices"], s["depth_values"])
    assert msg.startswith(f"imgs (1, 3, 3, 32, 40) is {dtype}: the photometric loss and the camera algebra need "
                          "float32 or float64")
    P = {k: v.to(dtype) for k, v in s["proj_matrices"].items()}
    assert f"is {dtype}" in _call(s["imgs"], P, s["depth_values"]) and "proj_matrices['stage1']" in _call(
        s["imgs"], P, s["depth_values"])


def test_a_near_singular_intrinsic_says_against_what_its_det_is_small():
    """A skew of 1e6 leaves det(K) at fx * fy (not small in itself, and K is invertible): the message says it is
    ill-conditioned, its det small against the matrix's largest entry cubed."""
    s = _scene()
    P = _replace(s["proj_matrices"], "stage1", lambda P: P[:, 1, 1, 0, 1].fill_(1e6))
    msg = _call(s["imgs"], P, s["depth_values"])
    assert "is singular or ill-conditioned at index (0, 1): its det" in msg
    assert "below 1e-12 of its largest entry cubed (1e+06^3)" in msg
