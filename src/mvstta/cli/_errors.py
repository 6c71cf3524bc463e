"""What the commands say when something is wrong: a user error in one line (`CLIError`), the traceback with
--debug, and the library's argument names in the command line's words."""

from __future__ import annotations

import os
import re
import sys


class CLIError(Exception):
    """A user error: printed as one line without a traceback, exit status 2. ``quiet``: exit with the status but
    print nothing (under torchrun, a rank that stops with an error rank 0 prints)."""

    def __init__(self, message: str, quiet: bool = False):
        super().__init__(message)
        self.quiet = quiet


#: an environment variable that, set to 1, makes errors show their traceback (as --debug)
DEBUG_ENV = "MVSTTA_DEBUG"


_debug = False


def set_debug(on: bool) -> None:
    global _debug
    _debug = bool(on) or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def reraise(error: BaseException) -> None:
    """Raise ``error`` again with --debug (its traceback shown); otherwise return, and the caller reports it."""
    if _debug:
        raise error


def fail(message: str, code: int = 2) -> int:
    sys.stderr.write(f"mvstta: error: {message}\n")
    return code


#: the datasets' argument names in their messages -> the command line's options
_OPTION_NAMES = {"num_views=": "--views ", "extra_views=": "--photo-views ", "lower num_views or extra_views":
                 "lower --views or --photo-views (without them the views come from the checkpoint's stored "
                 "settings: --views is the model's, --photo-views the loss's extra views)",
                 "num_depth=": "--num-depth ", "image_size=": "--image-size "}


#: the datasets' arguments that are named without "=" in their messages (``num_depth must be ...``)
_BARE_NAMES = {"num_depth": "--num-depth", "interval_scale": "--interval-scale", "image_size": "--image-size"}


def option_names(message: str) -> str:
    """A library message in the command line's words: its argument names as the options that set them."""
    for name, option in _OPTION_NAMES.items():
        message = message.replace(name, option)
    return re.sub(r"\b(" + "|".join(_BARE_NAMES) + r")\b(?!=)", lambda m: _BARE_NAMES[m.group(1)], message)


def leading_option(message: str, options: dict[str, str]) -> str | None:
    """An options object's error (``"min_views must be ..."``, ``"camera_model: unknown ..."``) with the field it
    starts with written as the option that sets it (``options``: field -> option); ``None`` where it starts with
    none of them."""
    field = re.match(r"[a-z_]*", message).group()
    return options[field] + message[len(field):] if field in options else None
