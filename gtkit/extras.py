"""Optional dependencies: which ``gtkit[...]`` extra provides what, and one message when missing.

The core install (``pip install gtkit``: calibrate, extract, pair, inspect's PNG, ``live`` with
an ONNX model) carries no torch and no open3d. Heavier parts come as extras::

    gtkit[train]   torch + onnx   train, evaluate, run, .pt models, ONNX export
    gtkit[3d]      open3d         inspect's PLY files and window
    gtkit[rerun]   rerun-sdk      inspect --rerun
    gtkit[igtl]    pyigtl         live --igtl (OpenIGTLink to 3D Slicer)
    gtkit[all]     all of the above

:func:`require` is the one place that turns a missing module into that one-line message (a
:class:`MissingExtraError`, which the CLI prints without a traceback);
:func:`missing_extra_message` serves the CLI's last-resort handler for a bare
``ModuleNotFoundError`` raised deeper down.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import GtkitError

# top-level import name -> (pip distribution, gtkit extra)
EXTRAS: dict[str, tuple[str, str]] = {
    "torch": ("torch", "train"),
    "onnx": ("onnx", "train"),
    "open3d": ("open3d", "3d"),
    "rerun": ("rerun-sdk", "rerun"),
    "pyigtl": ("pyigtl", "igtl"),
    "onnxruntime": ("onnxruntime", "onnx"),
}


class MissingExtraError(GtkitError):
    """An optional dependency is not installed; the message names the extra to install."""


def missing_extra_message(module: str, purpose: str | None = None) -> str | None:
    """The one-line hint for a missing top-level module, or None if gtkit does not know it."""
    top = module.split(".")[0]
    if top not in EXTRAS:
        return None
    dist, extra = EXTRAS[top]
    what = f"{purpose} needs" if purpose else "this needs"
    return f"{what} {dist}, which is not installed: pip install 'gtkit[{extra}]'"


def require(module: str, purpose: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming the extra that provides it.

    Args:
        module: import name, e.g. ``"rerun"``.
        purpose: what needs it, for the message, e.g. ``"gtkit inspect --rerun"``.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        # Only the module asked for (or its own top-level package) counts as "not installed";
        # a dependency missing *inside* it is a broken install and keeps its own message.
        if exc.name is None or exc.name.split(".")[0] != module.split(".")[0]:
            raise
        msg = missing_extra_message(module, purpose) or f"{purpose} needs {module}"
        raise MissingExtraError(msg) from None
