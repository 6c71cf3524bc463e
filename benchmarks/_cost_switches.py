"""Switches of ``tta_cost.py``'s child processes: each lever of the library switched off (the code before it) or
back on, in this process only, so that a lever is timed beside the default in the same process."""

from __future__ import annotations

from contextlib import contextmanager


def _kornia_filters(on: bool) -> None:
    """The photometric loss's SSIM window and image gradients from kornia's convolutions (``on``) or from the
    library's stencils (the default), switched in this process."""
    from kornia.filters import spatial_gradient
    from kornia.metrics import ssim

    import mvstta.losses.photometric as photometric
    import mvstta.losses.stencils as stencils

    photometric.ssim_map = (lambda a, b, window, first=None: ssim(a, b, window, max_val=1.0)) if on else \
        stencils.ssim_map
    photometric.central_differences = (lambda x: spatial_gradient(x, mode="diff")) if on else \
        stencils.central_differences


_ORIGINALS: list = []  # CasMVSNet's compute_prefix and adaptation_resume, before _prefix_levers replaced them


def _prefix_levers(on: bool) -> None:
    """The cascade's split with the first adapted stage's cost volume and regulariser layers, and the prediction
    continuing after the kept last candidate's stages (``on``: the default), or with the features and earlier
    stages only and the prediction running from stage 1 again (the code before them), switched in this process."""
    from mvstta.models.casmvsnet import CasMVSNet

    if not _ORIGINALS:
        _ORIGINALS.extend([CasMVSNet.compute_prefix, CasMVSNet.adaptation_resume])
    compute, resume = _ORIGINALS
    CasMVSNet.compute_prefix = compute if on else (
        lambda self, imgs, proj, dv, stages, cost=False, layers=0: compute(self, imgs, proj, dv, stages))
    CasMVSNet.adaptation_resume = resume if on else None


_SCORED: list = []  # mvstta.adaptation.objective.scored, before _coverage_warp replaced it


def _coverage_warp(on: bool) -> None:
    """The guard's covered share from a warp of its own at every evaluation (``on``: the code before
    2026-12-18) or read from the photometric loss's visibility mask (the default), switched in this process."""
    import mvstta.adaptation.objective as objective

    if not _SCORED:
        _SCORED.append(objective.scored)

    def separate(photo_loss, target, views, coverage, static=None):
        if coverage is not None:
            coverage.append(objective.covered_share(target.depth, target.intrinsics, target.extrinsics))
        return _SCORED[0](photo_loss, target, views, None, static)

    objective.scored = separate if on else _SCORED[0]


def _levers_off(what: str) -> None:
    """Switch off, in this child process, the levers of the meta-iteration named in ``what`` (``LEVERS_OFF``)."""
    _kornia_filters("kornia filters" in what)
    if "no shared prefix" in what:
        import mvstta.adaptation.vectorized as vectorized
        import mvstta.meta as meta

        meta.shared_split = vectorized.shared_split = lambda *args: None


_SMALL: list = []  # mvstta.adaptation.update.plain and Modes.adapt, before _small_op_levers replaced them


def _small_op_levers(on: bool) -> None:
    """The test-time inner loop's small operations on every tensor at once (``on``: the default): the update of
    all adapted tensors as ``torch._foreach`` operations, the finiteness check as one reduction per tensor, the
    adaptation mode set again from the flags it set first; or tensor by tensor and module by module (the code
    before 2026-12-18), switched in this process. Either gives the same numbers to the last bit."""
    import mvstta.adaptation.modes as modes
    import mvstta.adaptation.steps as steps
    import mvstta.adaptation.update as update

    if not _SMALL:
        _SMALL.extend([update.plain, modes.Modes.adapt])
    plain, adapt = _SMALL
    update.plain = steps.plain = plain if on else (lambda tensors: False)  # the step and the finiteness check
    modes.Modes.adapt = adapt if on else (lambda self: modes.set_adaptation_mode(self.model))


_ONCE: list = []  # mvstta.adaptation.call.substituted, InnerLoop.outputs, objective._keeps_parts before _once_levers
_PER_PASS: list[dict] = []  # the tensors that do not adapt, for every forward pass (the lever off)


@contextmanager
def _per_pass(model, tensors):
    """In place of ``substituted``: nothing substituted for the call; every forward pass substitutes ``tensors``."""
    _PER_PASS.append(dict(tensors))
    try:
        yield True
    finally:
        _PER_PASS.pop()


def _once_levers(on: bool) -> None:
    """The tensors that do not adapt substituted once per adapting call and the photometric loss's parts that the
    depth cannot change computed once per sample (``on``: the default), or both at every forward pass and every
    evaluation (the code before 2026-12-18), switched in this process. Either gives the same numbers to the last
    bit."""
    import mvstta.adaptation.call as call
    import mvstta.adaptation.objective as objective
    import mvstta.adaptation.steps as inner

    if not _ONCE:
        _ONCE.extend([call.substituted, inner.InnerLoop.outputs, objective._keeps_parts])
    substituted, outputs, keeps = _ONCE

    def every_pass(self, params):
        return outputs(self, {**_PER_PASS[-1], **params} if _PER_PASS else params)

    call.substituted = substituted if on else _per_pass
    inner.InnerLoop.outputs = outputs if on else every_pass
    objective._keeps_parts = keeps if on else (lambda photo_loss, target: False)


def _test_levers(mode: str) -> None:
    """Every test-time lever as ``mode`` (a mode of ``tta_cost.py``'s N = 3 rows) names it: ``"tta"`` leaves them
    all as the library has them, ``"tta, kornia filters"`` switches kornia's filters on, ``"tta, ... off"`` or
    ``"tta, coverage warp"`` the lever named off."""
    _kornia_filters("kornia" in mode)
    _prefix_levers("prefix levers off" not in mode)
    _coverage_warp("coverage warp" in mode)
    _small_op_levers("small-op levers off" not in mode)
    _once_levers("once-per-sample levers off" not in mode)
