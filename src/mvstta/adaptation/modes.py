"""The modes of the model's modules while it adapts: training mode with normalisation and dropout layers in
their inference behaviour (or the model's own modes), restored afterwards."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from torch import nn

# Modules that must keep their inference behaviour while the rest of the model runs in training mode:
# normalisation layers use (and never update) their running statistics, dropout stays off.
FROZEN_MODE_TYPES: tuple[type, ...] = (
    nn.modules.batchnorm._BatchNorm,
    nn.modules.instancenorm._InstanceNorm,
    nn.modules.dropout._DropoutNd,
    nn.AlphaDropout,
    nn.FeatureAlphaDropout,
)



class Modes:
    """The ``training`` flags of every module of a model as they were before `adaptation_mode`."""

    def __init__(self, model: nn.Module, own: bool = False) -> None:
        self.model, self.own_modes = model, own
        self.flags = [(m, m.training) for m in model.modules()]
        self._adapting: list[tuple[nn.Module, bool]] | None = None  # the flags set_adaptation_mode set

    def restore(self) -> None:
        for m, flag in self.flags:
            m.training = flag

    def adapt(self) -> None:
        """`set_adaptation_mode` (with ``own``: the model's own flags); from the second time on, the flags it
        set the first time (the same modules: an adapting call holds the model's lock)."""
        if self.own_modes:
            self.restore()
        elif self._adapting is None:
            set_adaptation_mode(self.model)
            self._adapting = [(m, m.training) for m, _ in self.flags]
        else:
            for m, flag in self._adapting:
                m.training = flag

    @contextmanager
    def own(self) -> Iterator[None]:
        """Inside `adaptation_mode`: the model in its own modes for a while (a prediction), then back."""
        self.restore()
        try:
            yield
        finally:
            self.adapt()


@contextmanager
def adaptation_mode(model: nn.Module, own: bool = False) -> Iterator[Modes]:
    """Run ``model`` in training mode with normalisation and dropout layers in eval mode (``own``: in the modes
    it has, those it predicts in); restore every module's ``training`` flag afterwards, also on error. Yields the
    saved flags (`Modes`).

    Training mode avoids the in-place eval-mode paths of public MVS code that break autograd; normalisation
    layers keep their running statistics (used, never updated), as at inference. An adapter whose model's
    prediction mode is differentiable asks for ``own`` (`adapt_in_own_mode`).
    """
    modes = Modes(model, own)
    try:
        modes.adapt()
        yield modes
    finally:
        modes.restore()


def set_adaptation_mode(model: nn.Module) -> nn.Module:
    """The mode of `adaptation_mode`, set and left in place (meta-training with frozen normalisation)."""
    model.train()
    for m in model.modules():
        if isinstance(m, FROZEN_MODE_TYPES):
            m.eval()
    return model
