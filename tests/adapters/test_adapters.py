import math

import pytest
import torch

from mvstta import (
    CascadeAdapter,
    ExpectationDepth,
    PhotometricConsistencyLoss,
    ProjectionAdapter,
    auto_adapter,
    compose_projection,
    decompose_projection,
)
from mvstta.adaptation import adaptation_mode, photometric_objective
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import TinyMVSNet


def _rotation(axis_angle):
    a = torch.as_tensor(axis_angle, dtype=torch.float64)
    theta = a.norm()
    k = a / theta
    Kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(theta) * Kx + (1 - math.cos(theta)) * Kx @ Kx


@pytest.mark.parametrize("seed", range(5))
def test_decompose_inverts_compose(seed):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[300.0, 0.5, 80.0], [0.0, 280.0, 60.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K[:2] *= 0.5 + torch.rand(1, generator=g, dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64)
    E[:3, :3] = _rotation(torch.rand(3, generator=g, dtype=torch.float64) * 2 - 1)
    E[:3, 3] = torch.rand(3, generator=g, dtype=torch.float64) * 4 - 2
    K2, E2 = decompose_projection(compose_projection(K, E))
    torch.testing.assert_close(K2, K)
    torch.testing.assert_close(E2, E)


def test_auto_adapter_picks_layout():
    s = textured_plane_scene(views=3)
    assert isinstance(auto_adapter(s["proj_matrices"]), CascadeAdapter)
    assert isinstance(auto_adapter(s["proj_matrices"]["stage1"]), CascadeAdapter)
    assert isinstance(auto_adapter(textured_plane_scene(views=3, layout="projection")["proj_matrices"]),
                      ProjectionAdapter)
    with pytest.raises(ValueError, match="no known layout"):
        auto_adapter(torch.zeros(1, 3, 3, 4))
    with pytest.raises(ValueError, match="no known layout"):
        auto_adapter([1, 2])


def test_cascade_select_views_and_targets():
    s = textured_plane_scene(views=4)
    a = CascadeAdapter()
    assert [tuple(P.shape[:2]) for P in a.select_views(s["proj_matrices"], 4).values()] == [(1, 4)] * 3
    sub = a.select_views(s["proj_matrices"], 2)
    assert all(v.shape[1] == 2 for v in sub.values())
    out = {"stage1": {"depth": s["depth"]["stage1"]}, "stage3": {"depth": s["depth"]["stage3"]},
           "depth": s["depth"]["stage3"]}
    (t,) = a.photo_targets(out, s["proj_matrices"])
    assert t.depth is out["depth"]
    torch.testing.assert_close(t.intrinsics, s["intrinsics"])  # stage3 K is the full-resolution K
    per_stage = CascadeAdapter(stages=["stage1", "stage3"], stage_weights=[0.5, 1.0]).photo_targets(
        out, s["proj_matrices"])
    assert [t.weight for t in per_stage] == [0.5, 1.0]
    K1 = s["intrinsics"].clone()
    K1[..., :2, :] /= 4
    torch.testing.assert_close(per_stage[0].intrinsics, K1)
    with pytest.raises(ValueError, match="stage2"):
        CascadeAdapter(stages=["stage2"]).photo_targets(out, s["proj_matrices"])


def test_projection_layout_gives_the_same_loss_as_true_cameras():
    s = textured_plane_scene(views=3, layout="projection", dtype=torch.float64)
    (t,) = ProjectionAdapter().photo_targets({"depth": s["depth"]}, s["proj_matrices"])
    K4 = s["intrinsics"].clone()
    K4[..., :2, :] /= 4
    torch.testing.assert_close(t.intrinsics, K4)
    torch.testing.assert_close(t.extrinsics, s["extrinsics"])
    loss = PhotometricConsistencyLoss()
    torch.testing.assert_close(loss(t.depth, s["imgs"], t.intrinsics, t.extrinsics),
                               loss(s["depth"], s["imgs"], K4, s["extrinsics"]))


@pytest.mark.parametrize("layout", ["cascade", "projection"])
def test_expectation_adapter_gives_argmax_model_a_gradient(layout):
    torch.manual_seed(0)
    s = textured_plane_scene(views=3, layout=layout)
    model = TinyMVSNet(layout=layout, head="argmax").eval()
    loss_fn = PhotometricConsistencyLoss()
    params = list(model.parameters())
    for adapter, expect_grad in ((auto_adapter(s["proj_matrices"]), False), (ExpectationDepth(), True)):
        with adaptation_mode(model):
            out = adapter.call(model, s["imgs"], s["proj_matrices"], s["depth_values"])
            loss = photometric_objective(loss_fn, adapter, out, s["imgs"], s["proj_matrices"])
        if not loss.requires_grad:
            grads = [torch.zeros_like(p) for p in params]
        else:
            grads = [torch.zeros_like(p) if g is None else g
                     for p, g in zip(params, torch.autograd.grad(loss, params, allow_unused=True))]
        total = sum(float(g.abs().sum()) for g in grads)
        assert (total > 0) == expect_grad, (adapter, total)
    # The expectation replaces depth and keeps the argmax one.
    out = ExpectationDepth().call(model, s["imgs"], s["proj_matrices"], s["depth_values"])
    assert "depth_argmax" in out
    torch.testing.assert_close(out["depth"], (out["prob_volume"] * out["depth_values"]).sum(1))


def test_expectation_adapter_needs_prob_volume():
    s = textured_plane_scene(views=3)
    with pytest.raises(ValueError, match="prob_volume"):
        ExpectationDepth().call(lambda i, p, d: {"depth": torch.ones(1, 32, 40)}, s["imgs"], s["proj_matrices"],
                                s["depth_values"])


def _bad(key, fn):
    s = textured_plane_scene(views=3)
    s = {k: (dict(v) if isinstance(v, dict) else v) for k, v in s.items()}
    s[key] = fn(s[key])
    return s


@pytest.mark.parametrize(
    "key, fn, match",
    [
        ("imgs", lambda x: x[:, :2], r"number of views differs: imgs \(1, 2, 3, 32, 40\)"),
        ("imgs", lambda x: x[0], r"imgs must have shape \(B, V, 3, H, W\)"),
        ("imgs", lambda x: x.index_fill(3, torch.tensor([0]), float("nan")), "imgs .* non-finite"),
        ("depth_values", lambda x: x.flip(1), "depth_values .* not strictly increasing"),
        ("depth_values", lambda x: x - 100, "depth_values .* non-positive"),
        ("depth_values", lambda x: x[0], r"depth_values must have shape \(B, D\)"),
        ("proj_matrices", lambda x: {**x, "stage2": x["stage2"] * 0}, r"proj_matrices\['stage2'\] intrinsics"),
        ("proj_matrices", lambda x: {**x, "stage1": x["stage1"][..., :3]}, r"proj_matrices\['stage1'\]"),
    ],
)
def test_validate_rejects_bad_inputs(key, fn, match):
    s = _bad(key, fn)
    with pytest.raises(ValueError, match=match):
        CascadeAdapter().validate(s["imgs"], s["proj_matrices"], s["depth_values"])


def test_validate_single_layout_singular():
    s = textured_plane_scene(views=3, layout="projection")
    P = s["proj_matrices"].clone()
    P[0, 1, :3, :3] = 0
    with pytest.raises(ValueError, match="singular"):
        ProjectionAdapter().validate(s["imgs"], P, s["depth_values"])
