"""The plan of adaptation: the recipe a `TTAConfig` describes, made concrete for one model and its inputs.

`resolve_plan` replaces a config's ``"auto"`` fields (``params``, ``photo_stages``, ``max_step_rows``,
``steps_rows``) by the adapter's recipe (``ModelAdapter.recipe``) and the structural
``params="coarsest-regularizer"`` by the module prefixes `coarsest_regularizer` finds, selects the adapted
parameters and picks the adapter that scores the chosen stages: a frozen `Plan`. The config itself is left as it
was given.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from ..adapters.base import ModelAdapter
from ..config import AUTO, COARSEST_REGULARIZER, ROWS_FIELDS, TTAConfig, loss_top_k
from .parameters import select_parameter_names
from .stages import scored_stages, with_photo_stages
from .structure import coarsest_regularizer
from .task import Task, autograd_copies

__all__ = ["Plan", "leaves_choice", "needs_inputs", "requested", "resolve_plan"]


@dataclass(frozen=True)
class Plan:
    """What a wrapper adapts, chosen once.

    Attributes:
        config: the concrete recipe: the config as given, with ``"auto"`` and ``"coarsest-regularizer"`` replaced
            by the adapter's choice (``params`` as module prefixes, ``photo_stages`` as stage keys or ``None``) and,
            for a config of TTAConfig's defaults, the adapter's other recipe fields where the user gave none.
        param_names: the adapted parameters, in the model's order.
        adapter: the adapter that scores ``config.photo_stages`` (``None``: the one the camera layout picks at each
            call).
        note: where ``"auto"`` fell back to the generic default (every parameter on the final depth's loss), one
            line saying so; else ``None``.
    """

    config: TTAConfig
    param_names: tuple[str, ...]
    adapter: ModelAdapter | None
    note: str | None = None


def requested(config: TTAConfig | None, fields: Mapping[str, Any], photo_loss: Any = None
              ) -> tuple[TTAConfig, set[str] | None]:
    """The config a wrapper is asked for, ``config`` (``None``: TTAConfig's defaults) with ``fields`` in place of
    its own (``top_k`` from the loss's where a config of defaults gives none), and the fields the user gave for
    a config of defaults (``None`` for a whole config, taken as it is).

    Raises:
        ValueError: an invalid field, named as `TTAConfig` names it.
    """
    fields = dict(fields)
    if config is None and "top_k" not in fields and loss_top_k(photo_loss) is not None:
        fields["top_k"] = loss_top_k(photo_loss)
    try:
        return TTAConfig.from_dict((config or TTAConfig()).to_dict(), **fields), (set(fields) if config is None
                                                                                    else None)
    except ValueError as e:
        raise ValueError(f"TTAWrapper: {e}") from None


def leaves_choice(config: TTAConfig) -> bool:
    """Whether ``config`` leaves a choice to the model's adapter (``"auto"``, ``"coarsest-regularizer"``; the bound's
    scaling only where there is a bound, the steps' only where there are steps)."""
    return (AUTO in (config.params, config.photo_stages) or config.params == COARSEST_REGULARIZER
            or (config.max_step_rows == AUTO and config.max_step is not None)
            or (config.steps_rows == AUTO and config.steps > 0))


def needs_inputs(config: TTAConfig, given: set[str] | None) -> bool:
    """Whether the plan of ``config`` is made at the first call, from the model's inputs: the config leaves a choice
    to the adapter, or it is TTAConfig's defaults (``given``: the fields the user gave), whose other fields the
    adapter's recipe may set."""
    return leaves_choice(config) or given is not None


def resolve_plan(config: TTAConfig, model: nn.Module, adapter: ModelAdapter | None, task: Task | None = None,
                 given: set[str] | None = None) -> Plan:
    """The plan of ``config`` for ``model``: at once where `needs_inputs` is false (the parameters it names
    checked), else on the first call's ``task``.

    Args:
        config: as the user gave it.
        adapter: the user's adapter (``None``: the task's, from the camera layout).
        task: the first call's inputs (`prepare`), needed where `needs_inputs`.
        given: for a config of TTAConfig's defaults, the fields the user gave: the adapter's recipe sets the
            others it names. ``None``: the config as it is (only what it leaves to the adapter is chosen).

    Raises:
        ValueError: ``params`` selects nothing, or ``step_sizes`` names a tensor that does not adapt.
    """
    note = None
    if needs_inputs(config, given):
        if task is None:
            raise ValueError("this config's plan is made from the model's inputs: give the first call's task")
        with autograd_copies():
            t = task.for_autograd()
            config, note = _concrete(config, model, t.adapter, t.model_imgs, t.model_proj, t.depth_values,
                                     t.kwargs, given)
        adapter = adapter or (task.adapter if config.photo_stages else None)
    names = adapted_names(model, config)
    return Plan(config, tuple(names), with_photo_stages(adapter, config.photo_stages), note)


def adapted_names(model: nn.Module, config: TTAConfig) -> list[str] | None:
    """The parameters ``config.params`` selects (``None`` where it leaves them to the adapter), with its
    ``step_sizes`` checked against them."""
    if config.params in (AUTO, COARSEST_REGULARIZER):
        return None
    names = select_parameter_names(model, config.params)
    unknown = sorted(set(config.step_sizes or {}) - set(names))
    if unknown:
        shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
        raise ValueError(f"step_sizes names {unknown}, which are not adapted parameters of "
                         f"{type(model).__name__} (adapted: {shown})")
    return names


def _concrete(config: TTAConfig, model: nn.Module, adapter: ModelAdapter, imgs: Tensor, proj_matrices: Any,
              depth_values: Tensor, kwargs: Mapping[str, Any], given: set[str] | None
              ) -> tuple[TTAConfig, str | None]:
    """``config`` with ``params`` and ``photo_stages`` concrete for ``model`` on these inputs (the model's views),
    and, where ``"auto"`` gave the generic default (every parameter, the final depth), one line saying so.

    ``photo_stages="auto"`` is the adapter's recipe's where it names one; else the coarsest stage where the
    coarsest stage's regulariser adapts (and the adapter scores no stages of its own); else ``None``, the final
    depth (or the adapter's own stages). ``max_step_rows="auto"`` and ``steps_rows="auto"`` are the recipe's where
    it names them, else ``None`` (the bound and the steps at every size)."""
    recipe = adapter.recipe(model, proj_matrices)
    extra = {k: v for k, v in recipe.items() if k not in _AUTO_FIELDS and given is not None and k not in given}
    config = TTAConfig.from_dict(config.to_dict(), **extra)
    params = recipe.get("params") if config.params == AUTO else config.params
    stages, coarsest = config.photo_stages, None
    if params == COARSEST_REGULARIZER:
        found, coarsest = coarsest_regularizer(model, adapter, imgs, proj_matrices, depth_values, kwargs)
        params = found or None
    if stages == AUTO:
        stages = recipe["photo_stages"] if "photo_stages" in recipe else (
            [coarsest] if coarsest and params is not None and not scored_stages(adapter) else None)
    note = None
    if config.params in (AUTO, COARSEST_REGULARIZER) and params is None:
        n = sum(1 for p in model.parameters() if p.requires_grad)
        note = (f"mvstta: adapting all {n} parameter tensors of {type(model).__name__} on the final depth's "
                f"photometric loss, the generic default ({type(adapter).__name__} names no coarsest-stage cost "
                "regulariser in it); pass params= to choose")
    rows = {k: recipe.get(k) if getattr(config, k) == AUTO else getattr(config, k) for k in ROWS_FIELDS}
    return dataclasses.replace(config, params=params, photo_stages=stages, **rows), note


#: the recipe's fields that a config's ``"auto"`` takes (the others a config of defaults takes where not given)
_AUTO_FIELDS = ("params", "photo_stages", *ROWS_FIELDS)
