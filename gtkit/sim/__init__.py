"""The rig simulator: a virtual CDM bench that records exactly like the real one.

Modules: :mod:`~gtkit.sim.rig` (true cameras and bench), :mod:`~gtkit.sim.mechanics`
(tendon-driven pseudo-rigid-body CDM with hysteresis and obstacle contact),
:mod:`~gtkit.sim.fbg_model` (Eq. 1 FBG peaks), :mod:`~gtkit.sim.timing` (shared clock),
:mod:`~gtkit.sim.protocol` (experiments and presets), :mod:`~gtkit.sim.render` (frames and
chessboards), :mod:`~gtkit.sim.recording` (``simulate()``, which writes it all) and
:mod:`~gtkit.sim.tables` (synthetic training tables from a known bending model, for tests and
benchmarks). Submodules are imported on demand so ``import gtkit.sim`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "simulate": "gtkit.sim.recording",
    "SimConfig": "gtkit.sim.recording",
    "MechanicsParams": "gtkit.sim.mechanics",
    "Cdm": "gtkit.sim.mechanics",
    "ShapeTable": "gtkit.sim.mechanics",
    "FbgParams": "gtkit.sim.fbg_model",
    "TimingParams": "gtkit.sim.timing",
    "ProtocolParams": "gtkit.sim.protocol",
    "make_rig": "gtkit.sim.rig",
    "make_synthetic_table": "gtkit.sim.tables",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'gtkit.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
