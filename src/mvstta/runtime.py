"""How the steps run on this machine (`Runtime`): beside the recipe a `TTAConfig` holds, not part of it."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

__all__ = ["PYTORCH_RUNTIME", "RUNTIME_FIELDS", "Runtime", "runtime_not_a_field"]


@dataclass(frozen=True)
class Runtime:
    """How the steps run on this machine: beside the recipe a `TTAConfig` holds, not part of it (a checkpoint
    does not prescribe it; a config saved while these were its fields reads back without them,
    `TTAConfig.from_dict`). ``TTAWrapper(..., runtime=Runtime(...))`` and ``MetaAuxTrainer(..., runtime=...)``
    take it; both change nothing on other devices than the CPU.

    Attributes:
        onednn_backward: on the CPU, the backward passes through one-sample, stride-1 ``nn.Conv3d`` layers run as
            oneDNN convolutions instead of PyTorch's slow unfold path; every forward pass stays PyTorch's own
            (plain inference and the prediction equal to the bit), the gradients equal to float rounding.
        onednn_forward: the forward passes that build a graph run those convolutions on oneDNN too (and so their
            backward passes, whatever ``onednn_backward`` says): at test time the steps' passes (those without a
            graph, plain inference and the prediction, stay PyTorch's), whose losses and gradients then differ
            from PyTorch's at float rounding, which can move a guard decision; in meta-training every pass, for
            any batch and inside ``vmap``.

    The wrapper's default is ``Runtime()`` (the steps' passes on oneDNN); the trainer's `PYTORCH_RUNTIME`
    (PyTorch's own convolutions everywhere).

    Examples:
        >>> Runtime(), Runtime().onednn
        (Runtime(onednn_backward=True, onednn_forward=True), True)
        >>> Runtime(onednn_forward="yes")
        Traceback (most recent call last):
        ...
        ValueError: Runtime: onednn_forward must be True or False, got 'yes'
    """

    onednn_backward: bool = True
    onednn_forward: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            if not isinstance(getattr(self, f.name), bool):
                raise ValueError(f"Runtime: {f.name} must be True or False, got {getattr(self, f.name)!r}")

    @property
    def onednn(self) -> bool:
        """Whether any convolution runs on oneDNN."""
        return self.onednn_backward or self.onednn_forward

    def to_dict(self) -> dict[str, bool]:
        return asdict(self)


#: PyTorch's own convolutions everywhere (`MetaAuxTrainer`'s default)
PYTORCH_RUNTIME = Runtime(onednn_backward=False, onednn_forward=False)
RUNTIME_FIELDS = frozenset(f.name for f in fields(Runtime))


def runtime_not_a_field(names: list[str]) -> str:
    """The error for runtime options given where recipe fields go."""
    return (f"{', '.join(names)}: how the steps run, not part of the recipe a TTAConfig holds; pass "
            f"runtime=Runtime({names[0]}=...) to TTAWrapper / MetaAuxTrainer")
