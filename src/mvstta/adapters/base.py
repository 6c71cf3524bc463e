"""Adapters: the small objects that know how to call one family of MVS models.

An adapter answers four questions for the library, so that a model is never forked:

1. how to call the model (`ModelAdapter.call`, default ``model(imgs, proj_matrices, depth_values)``);
2. how to give it only its first ``N`` views (`ModelAdapter.select_views`);
3. where the depth the photometric loss should see is, with the cameras at that depth's resolution
   (`ModelAdapter.photo_targets`);
4. whether a batch of inputs is well formed (`ModelAdapter.validate`);
5. how the family adapts by default (`ModelAdapter.recipe`).

Write your own by subclassing `ModelAdapter` (see ``docs/adapters.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from torch import Tensor

from .. import _checks
from ..config import COARSEST_REGULARIZER
from ..geometry.cameras import decompose_projection, scale_intrinsics, split_cascade, stage_keys

__all__ = ["CascadeAdapter", "ModelAdapter", "ModelSplit", "PhotoTarget", "ProjectionAdapter", "auto_adapter"]

ModelFn = Callable[..., dict]


class PhotoTarget(NamedTuple):
    """One depth map for the photometric loss and the cameras at its resolution.

    Attributes:
        depth: ``(B, h, w)`` depth of the reference view.
        intrinsics: ``(B, V, 3, 3)`` K of every view at ``(h, w)``.
        extrinsics: ``(B, V, 4, 4)`` world-to-camera of every view.
        weight: multiplier of this target's loss.
    """

    depth: Tensor
    intrinsics: Tensor
    extrinsics: Tensor
    weight: float = 1.0


class ModelSplit(NamedTuple):
    """What adaptation may compute once per sample: ``prefix(imgs, proj_matrices, depth_values)`` (the model's
    first ``N`` views) runs once, without a graph, and every step then calls the model with
    ``keyword=<its result>`` so that the model skips that part.

    The prefix must use no adapted parameter and its result must not depend on one (e.g. a later stage that sees
    an earlier stage's depth detached); the output with the prefix must equal the output without it.
    """

    prefix: Callable[[Tensor, Any, Tensor], Any]
    keyword: str = "prefix"


class ModelAdapter:
    """Base class and protocol of an adapter. Subclasses override what differs from the default contract.

    The default `call` is the MVSNet-family signature ``model(imgs, proj_matrices, depth_values, **kw)``
    with ``imgs`` ``(B, V, 3, H, W)`` and ``depth_values`` ``(B, D)``.

    Attributes:
        size_multiple: image heights and widths the model accepts are multiples of this (32 for the cascade and
            MVSNet families); reduced-resolution adaptation (``TTAConfig.adapt_scale``) rounds to it.
        adapt_in_own_mode: the adaptation steps run the model in the modes it predicts in (``True``: its
            prediction's depth is differentiable there, e.g. MVSFormer++ in eval mode, so the steps, the guard and
            the prediction score the same function), instead of in training mode with normalisation and dropout
            in eval mode (``False``, the default: public CasMVSNet-style code has eval-mode paths that break
            autograd or give a different depth head).
        shortcuts: where neither the adapter nor the model offers a `split`, the steps find the model's own
            shortcuts from its module calls at the first call (``True``, the default): the calls that finish
            before the first adapted module runs once per sample, the steps end after the scored stages, the
            prediction continues from the kept candidate's; each kept only where it gives the model's own
            outputs. ``False``: every step runs the whole model.
    """

    size_multiple: int = 32
    adapt_in_own_mode: bool = False
    shortcuts: bool = True

    def call(self, model: ModelFn, imgs: Tensor, proj_matrices: Any, depth_values: Tensor, **kwargs: Any) -> dict:
        """Run ``model`` (the user's module, or a functional stand-in with the same signature) on the inputs.

        Returns the model's output dict, possibly post-processed (see `ExpectationDepth`).

        Raises:
            ValueError: the model looked up a stage ``"stageK"`` that the cascade cameras lack (naming it and the
                stages given), or returned no dict.
        """
        try:
            out = model(imgs, proj_matrices, depth_values, **kwargs)
        except KeyError as e:
            key = e.args[0] if e.args else None
            if isinstance(proj_matrices, Mapping) and isinstance(key, str) and key.startswith("stage") \
                    and key not in proj_matrices:
                raise ValueError(f"the model reads proj_matrices[{key!r}], which the input lacks (it holds "
                                 f"{list(proj_matrices)}): give the cameras of every stage the model has") from e
            raise
        if not isinstance(out, Mapping):
            raise ValueError(f"the model must return a dict of outputs, got {type(out).__name__}")
        return out


    def select_views(self, proj_matrices: Any, n: int) -> Any:
        """The camera input restricted to its first ``n`` views."""
        raise NotImplementedError

    def recipe(self, model: Any, proj_matrices: Any) -> dict[str, Any]:
        """The family's default adaptation of ``model``, in the manner of peft's ``target_modules=None``: what the
        wrapper uses where its config says ``"auto"``, as `TTAConfig` fields: ``"params"``, and
        optionally ``"photo_stages"`` (without it: the coarsest stage where the coarsest stage's regulariser
        adapts, else the final depth). The generic default, for a model the adapter cannot read: every parameter
        adapts (``params=None``) on the loss of the final depth, and the wrapper says so in one warning.
        `CascadeAdapter` and `ProjectionAdapter` adapt the coarsest stage's cost regulariser
        (``params="coarsest-regularizer"``), so on that stage's loss."""
        return {"params": None}

    def photo_targets(self, outputs: Mapping, proj_matrices: Any) -> list[PhotoTarget]:
        """Depth map(s) in ``outputs`` to score, each with the cameras of *all* views at its resolution."""
        raise NotImplementedError

    def split(self, model: Any, adapted: Sequence[str]) -> ModelSplit | None:
        """What adaptation of the parameters named ``adapted`` may compute once per sample (a
        `ModelSplit`), or ``None``: every step runs the whole model. The default asks the model's own
        ``adaptation_split(adapted)`` (the reference CasMVSNet and MVSNet have one); override it to offer a
        split for a model you cannot change."""
        offer = getattr(model, "adaptation_split", None)
        return offer(list(adapted)) if callable(offer) else None

    def truncation(self, model: Any) -> Mapping[str, Any] | None:
        """Keyword arguments with which ``model`` computes only what `photo_targets` reads, for the
        adaptation steps (the prediction still runs the whole model), or ``None``: the steps run the whole
        model. The default offers none; `CascadeAdapter` asks the model's ``adaptation_stop(stages)``
        when the loss scores only earlier stages."""
        return None

    def resume(self, model: Any, prefix: Any, outputs: Mapping) -> Any | None:
        """A prefix (of `split`) with which ``model`` continues after ``outputs``, a forward pass that
        `truncation` stopped, computed in the model's own mode at the parameters of the prediction: the
        prediction then does not compute those stages again. ``None``: the prediction runs the model after
        ``prefix``. The default asks the model's own ``adaptation_resume(prefix, outputs)`` (the reference
        CasMVSNet has one)."""
        offer = getattr(model, "adaptation_resume", None)
        return offer(prefix, outputs) if callable(offer) else None

    def rescale(self, proj_matrices: Any, sx: float, sy: float) -> Any:
        """The camera input for images resized by ``sx`` horizontally and ``sy`` vertically (every K's first
        row times ``sx``, second row times ``sy``: `scale_intrinsics`); needed only for
        reduced-resolution adaptation."""
        raise NotImplementedError(f"{type(self).__name__} does not implement rescale(); reduced-resolution "
                                  "adaptation (adapt_scale < 1) needs it")

    def camera_sets(self, proj_matrices: Any) -> list[tuple[str, Tensor, Tensor]]:
        """``(name, K (B, V, 3, 3), E (B, V, 4, 4))`` for every resolution the input carries (for validation)."""
        raise NotImplementedError

    def validate(self, imgs: Tensor, proj_matrices: Any, depth_values: Tensor) -> None:
        """Raise ``ValueError`` naming the tensor, its shape and what was expected, for malformed inputs."""
        _checks.check_images(imgs, "imgs")
        B, V = imgs.shape[:2]
        for name, K, E in self.camera_sets(proj_matrices):
            if K.shape[0] != B or E.shape[0] != B:
                raise ValueError(f"{name} has batch size {K.shape[0]}, imgs {tuple(imgs.shape)} has {B}")
            if K.shape[1] != V:
                raise ValueError(
                    f"number of views differs: imgs {tuple(imgs.shape)} has {V} views but {name} has {K.shape[1]}"
                )
            _checks.check_intrinsics(K, f"{name} intrinsics")
            _checks.check_extrinsics(E, f"{name} extrinsics")
        _checks.check_depth_values(depth_values, B, "depth_values")


def _split_cascade(P: Tensor, name: str) -> tuple[Tensor, Tensor]:
    _checks.check_tensor(P, name)
    if P.dim() != 5 or tuple(P.shape[2:]) != (2, 4, 4):
        raise ValueError(f"{name} must have shape (B, V, 2, 4, 4) (extrinsic, intrinsic), got {tuple(P.shape)}")
    return split_cascade(P)


class CascadeAdapter(ModelAdapter):
    """Adapter for the cascade layout (CasMVSNet, TransMVSNet, UniMVSNet, MVSFormer++, ...).

    ``proj_matrices`` is ``{"stage1": P1, "stage2": P2, ...}``, each ``(B, V, 2, 4, 4)`` with
    ``P[:, :, 0]`` the world-to-camera extrinsic and ``P[:, :, 1, :3, :3]`` the K of that stage's resolution.
    A bare ``(B, V, 2, 4, 4)`` tensor is accepted as a single stage. Outputs hold ``out["stageK"]["depth"]``
    and the final depth at ``out["depth"]``.

    Args:
        stages: stages whose depth the photometric loss scores, each with its own K and the images resized
            to its resolution. ``None`` (default) scores only the final depth ``out["depth"]`` with the last
            stage's cameras. Scoring every stage lets all stage regularisers adapt (the public CasMVSNet
            detaches each stage's depth before the next).
        stage_weights: per-stage multipliers of the loss, same length as ``stages``.

    Examples:
        >>> adapter = CascadeAdapter()
        >>> P = torch.eye(4).expand(1, 3, 2, 4, 4).clone()
        >>> adapter.select_views({"stage1": P}, 2)["stage1"].shape
        torch.Size([1, 2, 2, 4, 4])
    """

    def __init__(self, stages: Sequence[str] | None = None, stage_weights: Sequence[float] | None = None) -> None:
        self.stages = list(stages) if stages is not None else None
        if stage_weights is not None and (self.stages is None or len(stage_weights) != len(self.stages)):
            raise ValueError(f"stage_weights {stage_weights} needs one weight per entry of stages {stages}")
        self.stage_weights = [float(w) for w in stage_weights] if stage_weights is not None else None

    @staticmethod
    def _as_dict(proj_matrices: Any) -> dict[str, Tensor]:
        if isinstance(proj_matrices, Tensor):
            return {"stage1": proj_matrices}
        if not isinstance(proj_matrices, Mapping) or not proj_matrices:
            raise ValueError(
                "proj_matrices for the cascade layout must be a non-empty dict {'stage1': (B, V, 2, 4, 4), ...}, "
                f"got {type(proj_matrices).__name__}"
            )
        stages = stage_keys(proj_matrices)
        if len(stages) != len(proj_matrices):
            other = sorted(str(k) for k in proj_matrices if k not in stages)
            raise ValueError(f"proj_matrices for the cascade layout must be keyed 'stage1', 'stage2', ...; got {other}")
        return {k: proj_matrices[k] for k in stages}


    def select_views(self, proj_matrices: Any, n: int) -> Any:
        if isinstance(proj_matrices, Tensor):
            return proj_matrices[:, :n]
        return {k: v[:, :n] for k, v in proj_matrices.items()}

    def recipe(self, model: Any, proj_matrices: Any) -> dict[str, Any]:
        """The coarsest stage's cost regulariser, on the photometric loss of that stage's depth (or of the stages
        set on the adapter)."""
        return {"params": COARSEST_REGULARIZER}

    def truncation(self, model: Any) -> Mapping[str, Any] | None:
        """With ``stages`` set, the model's own ``adaptation_stop(stages)`` (the reference CasMVSNet stops after
        the last scored stage when that is not its last), else ``None``."""
        offer = getattr(model, "adaptation_stop", None)
        return offer(list(self.stages)) if self.stages is not None and callable(offer) else None

    def rescale(self, proj_matrices: Any, sx: float, sy: float) -> Any:
        def one(P: Tensor) -> Tensor:
            P = P.clone()
            P[..., 1, :3, :3] = scale_intrinsics(P[..., 1, :3, :3], sx, sy)
            return P

        if isinstance(proj_matrices, Tensor):
            return one(proj_matrices)
        return {k: one(v) for k, v in proj_matrices.items()}

    def camera_sets(self, proj_matrices: Any) -> list[tuple[str, Tensor, Tensor]]:
        out = []
        views = None
        for k, P in self._as_dict(proj_matrices).items():
            K, E = _split_cascade(P, f"proj_matrices[{k!r}]")
            if views is not None and P.shape[1] != views:
                raise ValueError(f"proj_matrices[{k!r}] {tuple(P.shape)} has {P.shape[1]} views, other stages {views}")
            views = P.shape[1]
            out.append((f"proj_matrices[{k!r}]", K, E))
        return out

    def photo_targets(self, outputs: Mapping, proj_matrices: Any) -> list[PhotoTarget]:
        projs = self._as_dict(proj_matrices)
        last = list(projs)[-1]
        if self.stages is None:
            if "depth" not in outputs:
                raise ValueError(f"model outputs lack 'depth', got keys {sorted(outputs)}")
            K, E = _split_cascade(projs[last], f"proj_matrices[{last!r}]")
            return [PhotoTarget(outputs["depth"], K, E)]
        targets = []
        weights = self.stage_weights or [1.0] * len(self.stages)
        for s, w in zip(self.stages, weights):
            if s not in projs:
                raise ValueError(f"stage {s!r} is not in proj_matrices (stages {list(projs)})")
            if s in outputs and isinstance(outputs[s], Mapping) and "depth" in outputs[s]:
                depth = outputs[s]["depth"]
            elif s == last and "depth" in outputs:
                depth = outputs["depth"]
            else:
                raise ValueError(f"model outputs lack {s!r}['depth'], got keys {sorted(outputs)}")
            K, E = _split_cascade(projs[s], f"proj_matrices[{s!r}]")
            targets.append(PhotoTarget(depth, K, E, w))
        return targets


class ProjectionAdapter(ModelAdapter):
    """Adapter for the single projection layout (MVSNet, R-MVSNet-style models).

    ``proj_matrices`` is ``(B, V, 4, 4)`` holding ``K @ [R | t]`` with K at the depth map's resolution (1/4 of
    the image in MVSNet); the final depth is ``out["depth"]``.

    Examples:
        >>> ProjectionAdapter().select_views(torch.eye(4).expand(2, 5, 4, 4), 3).shape
        torch.Size([2, 3, 4, 4])
    """

    @staticmethod
    def _check(proj_matrices: Any) -> Tensor:
        _checks.check_tensor(proj_matrices, "proj_matrices")
        if proj_matrices.dim() != 4 or tuple(proj_matrices.shape[2:]) != (4, 4):
            raise ValueError(
                f"proj_matrices for the single layout must have shape (B, V, 4, 4), got {tuple(proj_matrices.shape)}"
            )
        return proj_matrices


    def select_views(self, proj_matrices: Any, n: int) -> Any:
        return proj_matrices[:, :n]

    def recipe(self, model: Any, proj_matrices: Any) -> dict[str, Any]:
        """The cost regulariser of the model's one stage, on the loss of the final depth."""
        return {"params": COARSEST_REGULARIZER}

    def rescale(self, proj_matrices: Any, sx: float, sy: float) -> Any:
        P = self._check(proj_matrices).clone()  # K @ [R | t]: K's rows scale with the projection's rows
        P[..., 0, :] *= sx
        P[..., 1, :] *= sy
        return P

    def camera_sets(self, proj_matrices: Any) -> list[tuple[str, Tensor, Tensor]]:
        P = self._check(proj_matrices)
        _checks.check_finite(P, "proj_matrices")
        _checks.check_intrinsics(P[..., :3, :3], "proj_matrices[..., :3, :3] (K @ R)")
        K, E = decompose_projection(P)
        return [("proj_matrices", K, E)]

    def photo_targets(self, outputs: Mapping, proj_matrices: Any) -> list[PhotoTarget]:
        if "depth" not in outputs:
            raise ValueError(f"model outputs lack 'depth', got keys {sorted(outputs)}")
        K, E = decompose_projection(self._check(proj_matrices))
        return [PhotoTarget(outputs["depth"], K, E)]


def auto_adapter(proj_matrices: Any) -> ModelAdapter:
    """Choose the adapter from the camera input's layout.

    * dict of per-stage ``(B, V, 2, 4, 4)``, or one ``(B, V, 2, 4, 4)`` tensor: `CascadeAdapter`;
    * ``(B, V, 4, 4)`` tensor: `ProjectionAdapter`.

    Raises:
        ValueError: for any other layout, with what was found.
    """
    if isinstance(proj_matrices, Mapping):
        return CascadeAdapter()
    if isinstance(proj_matrices, Tensor):
        if proj_matrices.dim() == 5 and tuple(proj_matrices.shape[2:]) == (2, 4, 4):
            return CascadeAdapter()
        if proj_matrices.dim() == 4 and tuple(proj_matrices.shape[2:]) == (4, 4):
            return ProjectionAdapter()
        raise ValueError(
            f"proj_matrices {tuple(proj_matrices.shape)} is in no known layout: expected (B, V, 4, 4) "
            "(single) or (B, V, 2, 4, 4) / a dict of them per stage (cascade); pass adapter= for other models"
        )
    raise ValueError(
        f"proj_matrices of type {type(proj_matrices).__name__} is in no known layout; pass adapter= for this model"
    )
