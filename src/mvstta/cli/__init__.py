"""The ``mvstta`` command line: synth, train, meta-train, eval, fuse, tune, colmap, demo."""

from __future__ import annotations

import argparse
import gc
import signal
import sys

from ._dist import process_group
from ._errors import CLIError, fail, set_debug


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__
    from .colmap import add_colmap_parser
    from .demo import add_demo_parser
    from .evaluate import add_eval_parser
    from .fuse import add_fuse_parser
    from .synth import add_synth_parser
    from .train import add_meta_parser, add_train_parser
    from .tune import add_tune_parser

    p = argparse.ArgumentParser(prog="mvstta", description="Test-time adaptation for multi-view stereo (MVS-TTA).")
    p.add_argument("--version", action="version", version=f"mvstta {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    add_demo_parser(sub)
    add_synth_parser(sub)
    add_train_parser(sub)
    add_meta_parser(sub)
    add_eval_parser(sub)
    add_fuse_parser(sub)
    add_tune_parser(sub)
    add_colmap_parser(sub)
    for command in sub.choices.values():
        command.formatter_class = _WithDefaults
    return p


class _WithDefaults(argparse.HelpFormatter):
    """Help that shows each option's default, unless its text already says it or there is none to show."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if not action.option_strings or "default" in text or action.default in (None, False, True, argparse.SUPPRESS):
            return text
        value = " ".join(map(str, action.default)) if isinstance(action.default, (list, tuple)) else action.default
        return f"{text} (default: {str(value).replace('%', '%%')})"


#: the commands that continue an interrupted run only when asked (the others continue from what they find)
_RESUMED_BY_FLAG = ("eval", "tune")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    set_debug(getattr(args, "debug", False))
    previous, hook = _terminate_as_interrupt(), None
    try:
        with process_group(str(getattr(args, "device", "cpu"))):  # torchrun: one process of many
            return int(args.func(args) or 0)
    except CLIError as e:
        return 2 if e.quiet else fail(str(e))
    except KeyboardInterrupt:
        hook, sys.unraisablehook = sys.unraisablehook, _after_interrupt  # until what it cut short is collected
        again = "with --resume added" if args.command in _RESUMED_BY_FLAG else "again"
        return fail(f"interrupted; what was saved is consistent: run the same command {again} to resume")
    except (ValueError, OSError, RuntimeError) as e:  # a file or input the command could not use
        from ._errors import reraise

        reraise(e)
        if _lost_peer(e):  # under torchrun: another process stopped first and printed why
            return fail("another process of this torchrun run stopped first (its message says why); this one lost "
                        f"its connection to it ({type(e).__name__})")
        return fail(f"{type(e).__name__}: {e} (--debug shows the traceback)")
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if hook is not None:
            gc.collect()
            sys.unraisablehook = hook


def _after_interrupt(unraisable) -> None:
    """Drops the errors of finalizers (``__del__``) while an interrupted command ends: an object whose construction
    or use the interrupt cut short (a half-opened image reader) fails again when it is collected, and Python would
    print that traceback under the one-line message."""


def _lost_peer(error: BaseException) -> bool:
    """Whether ``error`` is a collective failing because another process of the group is gone."""
    import torch.distributed as dist

    return isinstance(error, getattr(dist, "DistError", ())) or "Connection closed by peer" in str(error)


def _terminate_as_interrupt():
    """SIGTERM (a scheduler stopping the job, ``kill``) ends a command as Ctrl-C does: through the same cleanup and
    its one-line message; returns the handler it replaced (``None`` off the main thread, where none is set)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, interrupt)


if __name__ == "__main__":
    sys.exit(main())
