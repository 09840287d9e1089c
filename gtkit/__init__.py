"""gtkit: ground truth and uncertainty-aware FBG shape estimation for continuum manipulators.

The public API is loaded lazily (``gtkit.extract`` pulls in the Rust core, ``gtkit.train``
pulls in torch) so that importing gtkit, and ``gtkit --help``, stay fast.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> "module:attribute"
_API = {
    "StereoCalib": "gtkit.camera:StereoCalib",
    "load_stereo": "gtkit.camera:load_stereo",
    "save_stereo": "gtkit.camera:save_stereo",
    "GtkitError": "gtkit.errors:GtkitError",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    target = _API.get(name)
    if target is None:
        raise AttributeError(f"module 'gtkit' has no attribute {name!r}")
    module_name, attr = target.split(":")
    value = getattr(importlib.import_module(module_name), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
