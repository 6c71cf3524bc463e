"""The adaptation ``mvstta eval`` runs (private): the checkpoint's stored settings with the options applied, where
each came from, and the dataset with the views they ask for."""

from __future__ import annotations

import argparse
import dataclasses
import re
import warnings

from ..config import GUARD_FIELDS, ROWS_FIELDS, TTAConfig
from ..models.registry import tta_config
from ..runtime import Runtime
from ._data import dataset
from ._errors import CLIError

#: eval option -> TTAConfig field; an option left unset takes the checkpoint's stored value.
_TTA_OPTIONS = {"tta_steps": "steps", "tta_lr": "lr", "params": "params", "top_k": "top_k", "views": "model_views",
                "photo_views": "photo_views", "guard": "guard", "step_rule": "step_rule",
                "photo_stages": "photo_stages", "tta_adapt_scale": "adapt_scale",
                "tta_adapt_depths": "adapt_depths", "tta_adapt_crop": "adapt_crop",
                "sufficient_decrease": "sufficient_decrease", "backtracks": "backtracks",
                "tta_max_step": "max_step", "tta_max_step_rows": "max_step_rows", "tta_steps_rows": "steps_rows"}
#: eval options that set a field of the guard (`Guard`), not of the config itself
_GUARD_OPTIONS = {"sufficient_decrease", "backtracks"}
#: the views eval reads where neither an option nor the checkpoint says (a checkpoint without "tta" adapts with
#: TTAConfig's defaults, the recipe; --tta-steps 0 gives the plain model)
_FALLBACK = {"model_views": 3, "photo_views": 1}
#: ... on the DTU trees: the paper's N = 5 views for the model, and more source views for the loss (M > N - 1)
_FALLBACK_DTU = {"model_views": 5, "photo_views": 2}


def tta_settings(args: argparse.Namespace, ckpt: dict, layout: str = "folder") -> tuple[TTAConfig, dict[str, str]]:
    """The adaptation eval runs: the checkpoint's stored config with the given options applied, and where each
    field came from (``"option"``, ``"checkpoint"`` or ``"default"``)."""
    try:
        stored = tta_config(ckpt)
    except ValueError as e:
        raise CLIError(f"{args.checkpoint}: {e}") from None
    fallback = _FALLBACK_DTU if layout.startswith("dtu") else _FALLBACK
    base = stored.to_dict() if stored is not None else {**TTAConfig().to_dict(), **fallback}
    given = {field: getattr(args, opt) for opt, field in _TTA_OPTIONS.items() if getattr(args, opt, None) is not None}
    in_guard = {f: given.pop(f) for f in _GUARD_OPTIONS & set(given)}
    if "guard" in given or in_guard:  # --guard keeps the stored guard's fields; its options change them
        on = given.get("guard", base["guard"] is not None)
        if in_guard and not on:
            raise CLIError(f"--{min(in_guard).replace('_', '-')}: a setting of the guard, which is off "
                           f"({'--no-guard' if 'guard' in given else 'the checkpoint stores guard=None'})")
        given["guard"] = {**(base["guard"] or {}), **in_guard} if on else None
    if getattr(args, "continual", False):
        given["episodic"] = False
    if given.get("photo_stages") == ["auto"]:  # the adapter's choice, as TTAConfig's default
        given["photo_stages"] = "auto"
    if given.get("max_step") == 0:  # 0: steps not shortened, whatever the checkpoint stores
        given["max_step"] = None
    for field in ROWS_FIELDS:  # 0: the bound (the steps) at every size; auto: the adapter's
        if field in given:
            given[field] = rows_option(given[field], f"--tta-{field.replace('_', '-')}")
    k = getattr(args, "scene_samples", None)
    if k is not None:  # 0: per-sample adaptation, whatever the checkpoint stores
        given.update(scene_samples=k or None, episodic=not k and not getattr(args, "continual", False))
    sources = {k: "option" if k in given else ("checkpoint" if stored is not None else "default") for k in base}
    held = "checkpoint" if stored is not None and stored.guard is not None else "default"  # the guard's fields
    sources.update({k: "option" if k in in_guard else held for k in GUARD_FIELDS})
    try:
        return TTAConfig.from_dict(base, **given), sources
    except ValueError as e:
        raise CLIError(in_option_words(str(e), {**given, **in_guard})) from None


def add_rows_options(p: argparse.ArgumentParser) -> None:
    """The options of image rows at which the recipe changes with the image size (`rows_option` reads them)."""
    p.add_argument("--tta-max-step-rows", metavar="R",
                   help="the image height at which --tta-max-step is the bound (at H rows: T sqrt(H / R)); 0: T at "
                        "every size; auto: the adapter's choice, for the cascade family twice the height the "
                        "checkpoint was trained at (checkpoint's; auto without one)")
    p.add_argument("--tta-steps-rows", metavar="R",
                   help="the image height from which the steps double (2 x --tta-steps on images of R rows or "
                        "more); 0: the same steps at every size; auto: the adapter's choice, for the cascade family "
                        "four times the height the checkpoint was trained at (checkpoint's; auto without one)")


def rows_option(value: str, flag: str) -> int | str | None:
    """An option of image rows (``--tta-max-step-rows``, ``--tta-steps-rows``) as the field: ``"auto"``, ``None``
    for 0, else the int of rows."""
    if value == "auto":
        return value
    if not value.isdigit():  # also refuses a sign
        raise CLIError(f"{flag}: expected an int of image rows >= 0 or auto, got {value!r}")
    return int(value) or None


def dataset_for(args: argparse.Namespace, backbone: str, config: TTAConfig, sources: dict[str, str],
                need_gt: str | None = None):
    """The dataset with the views ``config`` asks for, and the config. Loss-only views (``photo_views``) that no
    option set and the scenes' ``pair.txt`` lack are lowered to the views every entry lists (they serve only the
    loss), said once; ``--photo-views`` given is kept, and too many is an error. ``need_gt``: the command that
    needs ground truth (`dataset`), or ``None``."""
    if config.photo_views == 0 or sources.get("photo_views") in ("option", "given"):
        return dataset(args, backbone, need_gt=need_gt, views=config.model_views,
                       extra_views=config.photo_views), config
    ds = dataset(args, backbone, need_gt=need_gt, views=config.model_views, extra_views=0)
    listed = min(len(src) for scene in ds.scenes for src in ds.pairs(scene).values())
    have = listed - (config.model_views - 1)
    if have < config.photo_views:
        warnings.warn(f"{args.data}: pair.txt lists only {listed} source views for some reference view: the loss "
                      f"uses {have} view(s) beyond the model's {config.model_views}, not {config.photo_views} (from "
                      f"the {sources['photo_views']}; they serve only the loss; --photo-views sets them)",
                      stacklevel=2)
        config = dataclasses.replace(config, photo_views=have)
        sources["photo_views"] = "the scenes' views"
    if config.photo_views == 0:
        return ds, config
    return dataset(args, backbone, need_gt=need_gt, views=config.model_views, extra_views=config.photo_views), config


def in_option_words(message: str, given) -> str:
    """A TTAConfig (or wrapper) error in the command line's words: the field it starts with (``"params must ..."``,
    ``"params='x' matches ..."``) as the option that set it (or as the checkpoint's stored value, where no option
    did). ``given``: the fields options set."""
    field = re.match(r"[a-z_]*", message).group()
    options = {f: "--" + o.replace("_", "-") for o, f in _TTA_OPTIONS.items()}
    if field not in options:
        return message
    rest = message[len(field):]
    rest = rest[1:] if rest.startswith("=") else rest.removeprefix(" ")
    if field in given:
        return f"{options[field]}: {rest}" if not message[len(field):].startswith("=") else f"{options[field]} {rest}"
    return f"the checkpoint's stored {field} (set it with {options[field]}): {rest}"


def runtime_options(args: argparse.Namespace) -> Runtime:
    """The wrapper's `Runtime` with eval's options applied."""
    return Runtime(**{k: v if getattr(args, k, None) is None else getattr(args, k)
                      for k, v in Runtime().to_dict().items()})


def describe_settings(config: TTAConfig, sources: dict[str, str], runtime: Runtime | None = None) -> str:
    """One line for the user: which adaptation runs, where its settings came from, and how it runs."""
    if config.steps == 0:
        return f"adaptation: none (steps=0, from {sources['steps']}); the model sees {config.model_views} views"
    shown = ("steps", "steps_rows", "lr", "step_rule", "max_step", "max_step_rows", "guard", "params", "photo_stages",
             "adapt_scale", "adapt_depths", "adapt_crop", "top_k", "model_views", "photo_views", "episodic",
             "scene_samples")
    parts = [f"{k}={getattr(config, k)!r} ({sources[k]})" for k in shown if k != "guard" or config.guard is None]
    if config.guard is not None:  # the guard's fields each with where it came from
        at = shown.index("guard")
        parts[at:at] = [f"guard.{k}={getattr(config.guard, k)!r} ({sources.get(k, sources['guard'])})"
                        for k in GUARD_FIELDS]
    parts += [f"{k}={v!r} (runtime)" for k, v in (runtime.to_dict() if runtime else {}).items()]
    if config.step_sizes:
        parts.append(f"learned step sizes for {len(config.step_sizes)} tensors ({sources['step_sizes']})")
    return "adaptation: " + ", ".join(parts)


class TunedSizes:
    """Says once when a sample's images differ in size from the validation images ``mvstta tune`` chose the
    checkpoint's recipe on (``tuned_on``, which tune stores in the checkpoint): by more than `SIZE_TOLERANCE`
    on a side from every one of them."""

    def __init__(self, checkpoint: str, tuned_on: dict | None, enabled: bool = True) -> None:
        self.checkpoint, self.tuned_on = checkpoint, tuned_on if enabled else None

    def check(self, row: dict) -> None:
        if not self.tuned_on or "height" not in row:
            return
        size = (row["height"], row["width"])
        sizes = sorted(tuple(s) for s in self.tuned_on["image_sizes"])
        if any(all(abs(a / b - 1) <= SIZE_TOLERANCE for a, b in zip(size, s)) for s in sizes):
            return
        warnings.warn(f"{self.checkpoint}: its recipe was chosen by mvstta tune on validation images of "
                      f"{', '.join(f'{h}x{w}' for h, w in sizes)} ({self.tuned_on.get('data', '?')}); "
                      f"{row['scene']} view {row['ref_view']} is {size[0]}x{size[1]}: the choice may not hold at "
                      "another size (docs/settings.md); run mvstta tune on validation scenes of this size",
                      stacklevel=2)
        self.tuned_on = None  # once


#: how much a side may differ from a tuned size before eval says so
SIZE_TOLERANCE = 0.2


def check_stages(config: TTAConfig, ds, sources: dict[str, str]) -> None:
    """Before the first sample: stages the loss is asked to score must be the data's (every sample would fail)."""
    stages = config.photo_stages
    if not isinstance(stages, list):
        return
    have = [f"stage{k}" for k in range(1, ds.stages + 1)] if ds.layout == "cascade" else []
    unknown = [s for s in stages if s not in have]
    if unknown:
        where = "--photo-stages" if sources.get("photo_stages") == "option" else "the checkpoint's photo_stages"
        got = f"stages {', '.join(have)}" if have else "no stages (a single-stage backbone)"
        raise CLIError(f"{where} {' '.join(stages)}: the backbone's cameras have {got}")
