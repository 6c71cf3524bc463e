"""Checkpoints in the public CasMVSNet / MVSNet key layout load into the reference backbones (without the public
code: the layout is built here from the module structure, independently of the library's renaming)."""

import pytest
import torch
from torch import nn

from mvstta.cli import main
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import build_model, load_public_checkpoint


def _public_layout(model, mvsnet=False):
    """Our state dict under the public names: a conv+BN block (``nn.Sequential`` of a conv and a batch norm)
    is a public wrapper with ``.conv`` and ``.bn`` (in the public MVSNet, its transposed-conv blocks are plain
    ``nn.Sequential`` too, so their names stay); the public MVSNet names its feature layers ``conv0`` ..
    ``conv6`` and ``feature``."""
    names = {}
    for prefix, module in model.named_modules():
        kids = list(module.children())
        if isinstance(module, nn.Sequential) and len(kids) >= 2 and isinstance(kids[0], nn.modules.conv._ConvNd) \
                and isinstance(kids[1], nn.modules.batchnorm._BatchNorm) \
                and not (mvsnet and isinstance(kids[0], nn.ConvTranspose3d)):
            for n, _ in kids[0].named_parameters():
                names[f"{prefix}.0.{n}"] = f"{prefix}.conv.{n}"
            for n in kids[1].state_dict():
                names[f"{prefix}.1.{n}"] = f"{prefix}.bn.{n}"
    out = {}
    for k, v in model.state_dict().items():
        pub = names.get(k, k)
        if mvsnet and pub.startswith("feature.net."):
            idx, rest = pub[len("feature.net."):].split(".", 1)
            pub = f"feature.feature.{rest}" if idx == "7" else f"feature.conv{idx}.{rest}"
        out[pub] = v.clone()
    return out


def _randomise(model):
    torch.manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return model.eval()


@pytest.mark.parametrize("backbone,layout", [("casmvsnet", "cascade"), ("mvsnet", "projection")])
def test_a_public_training_checkpoint_gives_the_same_model(tmp_path, backbone, layout):
    src = _randomise(build_model(backbone))
    public = _public_layout(src, mvsnet=backbone == "mvsnet")
    if backbone == "casmvsnet":  # facts of the public architecture (cascade-stereo's CascadeMVSNet)
        assert len(public) == 238 and tuple(public["feature.conv0.0.conv.weight"].shape) == (8, 3, 3, 3)
        assert tuple(public["cost_regularization.2.conv7.conv.weight"].shape) == (64, 32, 3, 3, 3)
        assert "feature.inner1.bias" in public and "cost_regularization.0.prob.weight" in public
        saved = {"epoch": 15, "model": public, "optimizer": {"state": {}, "param_groups": []}}
    else:  # MVSNet_pytorch saves the DataParallel wrapper: every key starts with module.
        assert len(public) == 106 and tuple(public["feature.feature.weight"].shape) == (32, 32, 3, 3)
        assert "cost_regularization.conv7.0.weight" in public and "cost_regularization.prob.bias" in public
        saved = {"epoch": 15, "model": {f"module.{k}": v for k, v in public.items()}, "optimizer": {}}
    torch.save(saved, tmp_path / "model_000015.ckpt")
    model, ckpt = load_public_checkpoint(tmp_path / "model_000015.ckpt", backbone)
    assert ckpt["backbone"] == backbone and not model.training
    for k, v in src.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k
    scene = textured_plane_scene(views=3, height=64, width=96, num_depth=48, layout=layout)
    with torch.no_grad():
        a = src(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
        b = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    assert torch.equal(a, b)
    torch.save(public, tmp_path / "bare.pth")  # a bare state dict loads too
    assert torch.equal(load_public_checkpoint(tmp_path / "bare.pth", backbone)[0](
        scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"], a)


def test_every_key_is_mapped_or_reported(tmp_path):
    public = _public_layout(build_model("casmvsnet"))
    cases = {
        "extra": ({**public, "feature.extra.weight": torch.ones(1)}, r"1 keys that map to no weight: \['feature.extra"),
        "missing": ({k: v for k, v in public.items() if not k.startswith("cost_regularization.2.prob")},
                    r"1 weights that nothing fills: \['cost_regularization.2.prob.weight'\]"),
        "shape": ({**public, "feature.out1.weight": torch.ones(2, 2)},
                  r"shapes that differ: \['feature.out1.weight \(2, 2\) -> feature.out1.weight \(32, 32, 1, 1\)"),
        "not tensors": ({"model": {"a": 1}}, "expected a state dict of tensors"),
        "collision": ({**public, **{k.replace(".conv.weight", ".0.weight"): v for k, v in public.items()
                                    if k.endswith(".conv.weight")}},
                      r"keys that map to the same weight: \[.\S+\.conv\.weight and \S+\.0\.weight -> "),
    }
    for name, (sd, message) in cases.items():
        torch.save(sd, tmp_path / f"{name}.ckpt")
        with pytest.raises(ValueError, match=message):
            load_public_checkpoint(tmp_path / f"{name}.ckpt", "casmvsnet")
    with pytest.raises(ValueError, match="public checkpoints load into CasMVSNet or MVSNet"):
        load_public_checkpoint(tmp_path / "extra.ckpt", "tiny")


def test_eval_accepts_a_public_checkpoint_with_its_backbone(tmp_path, capsys):
    src = _randomise(build_model("casmvsnet-cpu"))
    torch.save({"epoch": 1, "model": _public_layout(src)}, tmp_path / "public.ckpt")
    data = tmp_path / "data"
    assert main(["synth", "--out", str(data), "--presets", "lighting", "--scenes", "1", "--views", "4", "--size",
                 "64", "64", "--seed", "3"]) == 0
    args = ["eval", "--data", str(data), "--checkpoint", str(tmp_path / "public.ckpt"), "--out", str(tmp_path / "e"),
            "--views", "3", "--photo-views", "0", "--max-samples", "1", "--no-files"]
    capsys.readouterr()
    assert main(args) == 2
    assert "give --backbone casmvsnet or mvsnet" in capsys.readouterr().err
    assert main(args + ["--backbone", "casmvsnet-cpu"]) == 0
    assert "adaptation: steps=3 (default)" in capsys.readouterr().out  # no stored settings: the defaults
    assert main([*args, "--backbone", "casmvsnet-cpu", "--tta-steps", "0", "--overwrite"]) == 0
    assert "adaptation: none" in capsys.readouterr().out


def test_the_public_warp_convention_as_it_runs_under_modern_torch():
    """The public warp normalises for align_corners=True and calls grid_sample with the default (False since
    torch 1.3): pixel x then samples at x * w / (w - 1) - 0.5. On a ramp feature f(x) = x with the identity
    homography, ours (True) gives x exactly, the public convention under modern torch that shifted position."""
    from mvstta.models._common import homography_warp

    h, w = 6, 11
    ramp = torch.arange(w, dtype=torch.float64).expand(1, 1, h, w).clone()
    P = torch.eye(4, dtype=torch.float64)[None]
    depth = torch.full((1, 2), 3.0, dtype=torch.float64)
    x = torch.arange(w, dtype=torch.float64)
    ours = homography_warp(ramp, P, P, depth)[0, 0, 0, 2]
    torch.testing.assert_close(ours, x)
    public = homography_warp(ramp, P, P, depth, align_corners=False)[0, 0, 0, 2]
    torch.testing.assert_close(public[1:-1], (x * w / (w - 1) - 0.5)[1:-1])
    model = build_model("casmvsnet-cpu")
    assert model.warp_align_corners and not build_model("mvsnet-cpu").__class__(warp_align_corners=False) \
        .warp_align_corners


def test_a_state_dict_container_and_the_warp_convention_as_given(tmp_path):
    """{"state_dict": sd} (what some public scripts save) loads the same weights; warp_align_corners=False is
    what the model then uses and what the checkpoint records."""
    src = _randomise(build_model("casmvsnet"))
    torch.save({"state_dict": _public_layout(src)}, tmp_path / "sd.ckpt")
    model, ckpt = load_public_checkpoint(tmp_path / "sd.ckpt", "casmvsnet", warp_align_corners=False)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in src.state_dict().items())
    assert model.warp_align_corners is False and ckpt["config"]["warp_align_corners"] is False
    scene = textured_plane_scene(views=3, height=64, width=96, num_depth=48)
    src.warp_align_corners = False
    with torch.no_grad():
        same = src(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
        got = model(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
        src.warp_align_corners = True
        other = src(scene["imgs"], scene["proj_matrices"], scene["depth_values"])["depth"]
    assert torch.equal(got, same) and not torch.equal(got, other)
