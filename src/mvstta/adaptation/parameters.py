"""Which parameters adapt and how they are substituted in the model for one call (shared by adaptation,
meta-training and the command line)."""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from torch import Tensor, nn
from torch.func import functional_call
from torch.nn.utils.stateless import _reparametrize_module

if TYPE_CHECKING:
    from ..adapters.base import ModelAdapter

ParamSpec = str | Sequence[str] | None


def select_parameter_names(model: nn.Module, params: ParamSpec) -> list[str]:
    """Names of the parameters that adapt.

    * ``None``: every parameter with ``requires_grad`` (all of them for a freshly built model);
    * a string: a regular expression, matched with `re.search` against each parameter's full name;
    * a sequence of strings: each is a parameter name or a module prefix (``"reg.stage3"`` selects
      ``reg.stage3.*``), as peft's ``target_modules``.

    Raises:
        ValueError: a pattern or name that selects nothing, listing some available names.
    """
    named = dict(model.named_parameters())
    if not named:
        raise ValueError(f"{type(model).__name__} has no parameters to adapt")
    if params is None:
        names = [n for n, p in named.items() if p.requires_grad]
        if not names:
            raise ValueError(f"every parameter of {type(model).__name__} has requires_grad=False; pass params=")
        return names
    hint = ", ".join(list(named)[:8]) + (", ..." if len(named) > 8 else "")
    if isinstance(params, str):
        try:
            rx = re.compile(params)
        except re.error as e:
            raise ValueError(f"params={params!r} is not a valid regular expression: {e}") from None
        names = [n for n in named if rx.search(n)]
        if not names:
            raise ValueError(f"params={params!r} matches no parameter of {type(model).__name__} (names: {hint})")
        return names
    names: list[str] = []
    for entry in params:
        if not isinstance(entry, str):
            raise ValueError(f"params entries must be strings (names or module prefixes), got {entry!r}")
        hits = [n for n in named if n == entry or n.startswith(entry + ".")]
        if not hits:
            raise ValueError(f"params entry {entry!r} names no parameter or module of {type(model).__name__} "
                             f"(names: {hint})")
        names.extend(h for h in hits if h not in names)
    return names


#: the keyword arguments with which `call_with` runs the model with its steps' shortcuts (`mvstta._shortcuts`): the
#: sample's `Shortcuts`, and whether to end the pass after the scored stages; the model never sees them
SHORTCUTS, STOP = "mvstta_shortcuts", "mvstta_stop"


def call_with(model: nn.Module, adapter: ModelAdapter, tensors: Mapping[str, Tensor], imgs: Tensor,
              proj_matrices: Any, depth_values: Tensor, kwargs: Mapping[str, Any], tie_weights: bool = True) -> dict:
    """Run the model through the adapter with ``tensors`` (parameters and buffers) substituted (``tie_weights``:
    also under the other names of tied tensors, as `functional_call`)."""

    def model_fn(*args: Any, **kw: Any) -> Any:
        shortcuts, stop = kw.pop(SHORTCUTS, None), bool(kw.pop(STOP, False))
        call = lambda: functional_call(model, dict(tensors), args, kw, strict=False, tie_weights=tie_weights)  # noqa: E731
        return call() if shortcuts is None else shortcuts.run(call, stop)

    return adapter.call(model_fn, imgs, proj_matrices, depth_values, **kwargs)


def theta_and_fixed(model: nn.Module, names: Sequence[str], detached: bool
                    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """``theta``, the parameters ``names`` of ``model``, and ``fixed``, its other parameters and its buffers:
    ``detached`` (test time: detached parameters, cloned buffers, so that a module writing a buffer writes the
    copy), or the module's own tensors (meta-training: the graph reaches them)."""
    named = dict(model.named_parameters())
    theta = {k: named[k].detach() if detached else named[k] for k in names}
    fixed = {k: p.detach() if detached else p for k, p in named.items() if k not in theta}
    fixed.update({k: b.clone() if detached else b for k, b in model.named_buffers()})
    return theta, fixed


@contextmanager
def substituted(model: nn.Module, tensors: Mapping[str, Tensor]) -> Iterator[bool]:
    """Inside: ``tensors`` (parameters and buffers, by name; tied names follow) in place of the module's own, as
    `functional_call` substitutes them for one call; afterwards (also after an exception) the
    module's own again. Yields whether the module ties tensors (one under several names): only then must each
    call inside look for the other names of what it substitutes (``InnerLoop(tie_weights=)``).

    An adapting call substitutes the tensors that do not adapt once, instead of at every forward pass: for a
    model of some hundred tensors each pass saves a millisecond or two."""
    named = [*model.named_parameters(remove_duplicate=False), *model.named_buffers(remove_duplicate=False)]
    tied = len({id(t) for _, t in named}) < len(named)
    with _reparametrize_module(model, dict(tensors), tie_weights=tied, strict=False):
        yield tied
