"""A model with another call signature, adapted in one screenful of code.

A GeoMVSNet-like model takes a list of per-view images, per-stage intrinsics and extrinsics separately, and only
``(min, max)`` of the depth range. ``GeoLikeAdapter`` translates; ``TTAWrapper`` then works unchanged.

    python examples/custom_adapter.py
"""

import torch

from mvstta import COARSEST_REGULARIZER, ModelAdapter, PhotometricConsistencyLoss, PhotoTarget, TTAWrapper
from mvstta.data.synthetic import textured_plane_scene
from mvstta.geometry import finest_stage
from mvstta.models import TinyMVSNet


class GeoLikeModel(torch.nn.Module):
    """A model with another signature: model(images: list, cams: dict, depth_range: (B, 2))."""

    def __init__(self):
        super().__init__()
        self.net = TinyMVSNet()

    def forward(self, images, cams, depth_range):
        proj = {}
        for stage, K in cams["intrinsics"].items():
            P = torch.zeros(*K.shape[:2], 2, 4, 4, dtype=K.dtype)
            P[:, :, 0], P[:, :, 1, :3, :3], P[:, :, 1, 3, 3] = cams["extrinsics"], K, 1.0
            proj[stage] = P
        hyp = torch.linspace(0, 1, 32, dtype=depth_range.dtype)
        depth_values = depth_range[:, :1] + hyp * (depth_range[:, 1:] - depth_range[:, :1])
        out = self.net(torch.stack(images, 1), proj, depth_values)
        return {"depth": out["depth"], "stages": out}


class GeoLikeAdapter(ModelAdapter):
    """proj_matrices = {"intrinsics": {stage: (B, V, 3, 3)}, "extrinsics": (B, V, 4, 4)}."""

    def call(self, model, imgs, proj_matrices, depth_values, **kwargs):
        depth_range = torch.stack([depth_values[:, 0], depth_values[:, -1]], 1)
        return model(list(imgs.unbind(1)), proj_matrices, depth_range)

    def select_views(self, proj_matrices, n):
        return {"intrinsics": {k: v[:, :n] for k, v in proj_matrices["intrinsics"].items()},
                "extrinsics": proj_matrices["extrinsics"][:, :n]}

    def camera_sets(self, proj_matrices):
        E = proj_matrices["extrinsics"]
        return [(f"intrinsics[{k!r}]", K, E) for k, K in proj_matrices["intrinsics"].items()]

    def photo_targets(self, outputs, proj_matrices):
        K_final = proj_matrices["intrinsics"][finest_stage(proj_matrices["intrinsics"])]  # the final depth's K
        return [PhotoTarget(outputs["depth"], K_final, proj_matrices["extrinsics"])]

    def recipe(self, model, proj_matrices):
        # What adapts by default: the regulariser of the one depth this adapter shows (found at the first call).
        # Without this method, the generic default: every parameter, and a warning saying so.
        return {"params": COARSEST_REGULARIZER}


def main():
    scene = textured_plane_scene(views=4, height=32, width=40)
    cams = {"intrinsics": {k: v[:, :, 1, :3, :3] for k, v in scene["proj_matrices"].items()},
            "extrinsics": scene["extrinsics"]}
    tta = TTAWrapper(GeoLikeModel().eval(), PhotometricConsistencyLoss(), adapter=GeoLikeAdapter(),
                     model_views=3)  # not the default: the model sees 3 views, the loss all 4
    out = tta(scene["imgs"], cams, scene["depth_values"])
    print(out["depth"].shape, out["tta"]["steps"], tta.plan.config.params)


if __name__ == "__main__":
    main()
