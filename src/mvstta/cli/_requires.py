"""What a command needs beyond the core install (private), checked before any work."""

from __future__ import annotations

import importlib.util

from ._errors import CLIError

#: per extra of the package, the modules it brings and their PyPI packages
EXTRAS = {"fusion": {"plyfile": "plyfile", "scipy": "scipy"}, "colmap": {"pycolmap": "pycolmap"}}


def require(command: str, extra: str) -> None:
    """Refuse ``command`` (one line naming the missing packages and the ``pip install`` that brings them) when a
    module of ``extra`` is not installed; nothing is imported."""
    missing = [package for module, package in EXTRAS[extra].items() if importlib.util.find_spec(module) is None]
    if missing:
        raise CLIError(f"{command} needs {' and '.join(missing)}, not installed here: pip install "
                       f"\"mvstta[{extra}]\" (or pip install {' '.join(missing)})")
