"""The adapter contract: the small object that knows how to call one family of MVS models, so that a model is
never forked (`ModelAdapter`), and what it hands the library (`PhotoTarget`, `ModelSplit`).

The contract has three parts:

1. **required**, four calls: how to call the model (`ModelAdapter.call`, default
   ``model(imgs, proj_matrices, depth_values)``), how to give it only its first ``N`` views (`select_views`), the
   cameras of every resolution the input carries, for validation (`camera_sets`; `validate` checks a batch with
   them), and where the depth the photometric loss scores is, with the cameras at its resolution
   (`photo_targets`);
2. **optional speed hooks**, four calls and one switch: the cameras for resized images, for steps at reduced
   resolution (`rescale`), what the steps compute once per sample (`split`), where they stop (`truncation`),
   where the prediction continues (`resume`), and whether the steps may find those shortcuts from the model's own
   calls where no split is offered (`shortcuts`);
3. **the recipe**, data: what adapts by default (`recipe`, which may read the model's `training_size`), the
   image-size multiple (`size_multiple`) and the modes the steps run in (`adapt_in_own_mode`).

The families' adapters are one file each: `cascade` (CasMVSNet and the cascade layout), `projection` (MVSNet),
`geomvsnet`, `mvsformer`, and `expectation` (an argmax head's depth as an expectation, around any of them).
Write your own by subclassing `ModelAdapter` (see ``docs/adapters.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from torch import Tensor

from .. import _checks

__all__ = ["ModelAdapter", "ModelSplit", "PhotoTarget", "training_size"]

ModelFn = Callable[..., dict]


def training_size(model: Any) -> tuple[int, int] | None:
    """The image size ``(H, W)`` a model declares it was trained at (its attribute ``training_size``, which
    `mvstta.models.load_checkpoint` sets from an mvstta checkpoint that records it), or ``None``: a recipe may
    depend on it (`CascadeAdapter.recipe`).

    Raises:
        ValueError: the attribute is set but not two positive ints.
    """
    size = getattr(model, "training_size", None)
    if size is None:
        return None
    if not (isinstance(size, (tuple, list)) and len(size) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in size)):
        raise ValueError(f"{type(model).__name__}.training_size must be (H, W), two ints >= 1 (the image size it "
                         f"was trained at), or None; got {size!r}")
    return int(size[0]), int(size[1])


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
    """Base class and protocol of an adapter. Subclasses override what differs from the default contract, in three
    parts (the module's docstring): the four required calls `call`, `select_views`, `camera_sets` and
    `photo_targets` (`validate` checks a batch with `camera_sets`); the optional speed hooks `rescale`, `split`,
    `truncation`, `resume` and the switch ``shortcuts``; the recipe, `recipe` with ``size_multiple`` and
    ``adapt_in_own_mode``.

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

    # ---- required: how to call the model and where its depth and cameras are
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

    def camera_sets(self, proj_matrices: Any) -> list[tuple[str, Tensor, Tensor]]:
        """``(name, K (B, V, 3, 3), E (B, V, 4, 4))`` for every resolution the input carries (for validation)."""
        raise NotImplementedError

    def photo_targets(self, outputs: Mapping, proj_matrices: Any) -> list[PhotoTarget]:
        """Depth map(s) in ``outputs`` to score, each with the cameras of *all* views at its resolution."""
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

    # ---- optional speed hooks: what the steps may skip
    def rescale(self, proj_matrices: Any, sx: float, sy: float) -> Any:
        """The camera input for images resized by ``sx`` horizontally and ``sy`` vertically (every K's first
        row times ``sx``, second row times ``sy``: `scale_intrinsics`); needed only for
        reduced-resolution adaptation."""
        raise NotImplementedError(f"{type(self).__name__} does not implement rescale(); reduced-resolution "
                                  "adaptation (adapt_scale < 1) needs it")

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

    # ---- the recipe: how the family adapts by default
    def recipe(self, model: Any, proj_matrices: Any) -> dict[str, Any]:
        """The family's default adaptation of ``model``, in the manner of peft's ``target_modules=None``: what the
        wrapper uses where its config says ``"auto"``, as `TTAConfig` fields: ``"params"``, and
        optionally ``"photo_stages"`` (without it: the coarsest stage where the coarsest stage's regulariser
        adapts, else the final depth), ``"max_step_rows"`` and ``"steps_rows"`` (without them: the bound and the
        steps at every size). The generic default, for a model the adapter cannot read: every parameter
        adapts (``params=None``) on the loss of the final depth, and the wrapper says so in one warning.
        `CascadeAdapter` and `ProjectionAdapter` adapt the coarsest stage's cost regulariser
        (``params="coarsest-regularizer"``), so on that stage's loss."""
        return {"params": None}
