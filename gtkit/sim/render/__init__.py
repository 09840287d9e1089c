"""Frames of the simulated bench: the two cameras' views of the CDM, and chessboard sets.

Everything is rendered through the *true* camera model of :func:`gtkit.sim.rig.make_rig`, lens
distortion included, so that the other stages (calibration, marker extraction) can be checked
against exact ground truth:

* every pixel ``(u, v)`` (column, row; origin at the centre of the top-left pixel) is mapped to
  its viewing ray by inverting the OpenCV distortion model (``cv2.undistortPoints`` run to
  convergence, then bilinear interpolation of that smooth map for sub-pixel samples);
* surfaces are intersected analytically with those rays (table plane, tube cylinder, obstacle
  cylinder, probe capsule, chessboard plane), and small or sharp features (marker dots,
  distractors, chessboard edges, obstacle silhouette) are anti-aliased by averaging a Fibonacci
  lattice of sub-pixel samples (a rank-1 lattice: every sample has its own row and column, so an
  axis-aligned edge is resolved in 1/N steps, see Niederreiter, *Random Number Generation and
  Quasi-Monte Carlo Methods*, 1992, ch. 5);
* image formation: radiance (a lamp with inverse-square fall-off, Lambert plus Blinn-Phong
  shading, contact shadows) -> lens vignetting -> Gaussian optical blur -> sensor noise (shot
  noise with variance ``DN / gain`` plus read noise, seeded) -> 8-bit quantisation.

Speed: the table, lighting, vignetting, obstacle and the rigid shaft behind the CDM's base are
static for a rig and an obstacle placement; they are rendered once, blurred, and cached. A frame
re-renders only the region of interest around the tube and markers (blurring it with the same
kernel, so the paste is exact) and then adds fresh noise to the whole image.

Units: bench and camera coordinates in mm, image coordinates in px, radiance in digital numbers
(DN, 0..255 before noise and clipping). Colours are given in OpenCV's BGR order.

Modules: :mod:`.params` (:class:`RenderStyle`, :class:`Scene`, :class:`BoardSpec`),
:mod:`.optics` (rays, caches, lighting, table, sensor noise), :mod:`.layers` (tube, obstacle,
static setup, marker dots), :mod:`.hardcases` (occlusion, probe, glare, distractor),
:mod:`.scene` (:func:`render_pair`) and :mod:`.board` (chessboard calibration sets).
"""

from __future__ import annotations

import importlib
from typing import Any

# Public name -> submodule. Resolved on first use (PEP 562), so importing one submodule does not
# run the others and the package's __init__ imports none of its submodules at load time.
_LAZY = {
    "HARD_CASES": "params",
    "BoardSpec": "params",
    "RenderStyle": "params",
    "Scene": "params",
    "clear_caches": "optics",
    "render_pair": "scene",
    "BoardPoseRange": "board",
    "board_poses": "board",
    "render_board_view": "board",
    "render_calibration_set": "board",
    "write_image": "board",
    "write_png": "board",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'gtkit.sim.render' has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
