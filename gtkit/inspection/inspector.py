"""Look at the ground truth: a 3-D view of triangulated centrelines and a per-frame overlay.

Two views, both meant for a person deciding whether the extraction can be trusted:

* :func:`inspect_markers` reads ``markers.parquet`` (and ``markers.frames.parquet`` beside it)
  and builds a 3-D scene in the **left camera frame, mm**: the centreline of every chosen
  frame, substituted markers in their own colour, the last good shape of each rejected frame
  greyed, both cameras as frusta, and the bending plane fitted by SVD over all shown markers.
  The scene is always written as files any viewer opens (``points.ply``, ``lines.ply``,
  ``plane.ply``), a PNG rendered without a display, and ``summary.json``; where a display exists
  an interactive open3d window opens as well.
* :func:`overlay_frame` draws one stereo pair with what the extraction saw: detected blobs,
  the chain's order numbers, epipolar curves of the other view's markers and the 3-D points
  reprojected through the full distortion model, so a bad frame shows where it went wrong.

open3d (the ``gtkit[3d]`` extra) writes the PLY files and drives the window;
when it cannot be imported (on Debian it needs ``libusb-1.0-0``) every entry point raises a
one-line :class:`~gtkit.errors.GtkitError` naming the missing library. See ``docs/inspect.md``.

This module is the public face of :mod:`gtkit.inspection`; the work is in its siblings:
:mod:`.params` (parameters, colours, open3d), :mod:`.frames` (reading and selecting frames),
:mod:`.view3d` (:func:`inspect_markers`), :mod:`.plyfiles`, :mod:`.views` (the renderers),
:mod:`.overlay` (:func:`overlay_frame`) and :mod:`.rerun_log`.
"""

from __future__ import annotations

from ..formats.markers import FrameInfo, frames_path, read_frames_table, read_markers
from ..geometry import BendingPlane, camera_frustum, epipolar_curves, fit_bending_plane
from .frames import (
    FrameShape,
    parse_frame_selection,
    read_shapes,
    select_frames,
    shapes_of,
    worth_inspecting,
)
from .overlay import draw_overlay, find_pair, overlay_frame
from .params import (
    COLOUR_GHOST,
    COLOUR_LEFT_CAMERA,
    COLOUR_OUTLIER,
    COLOUR_PLANE,
    COLOUR_RIGHT_CAMERA,
    COLOUR_SUBSTITUTED,
    IMAGE_SUFFIXES,
    InspectParams,
    display_available,
    require_open3d,
)
from .view3d import InspectResult, inspect_markers

__all__ = [
    "BendingPlane",
    "COLOUR_GHOST",
    "COLOUR_LEFT_CAMERA",
    "COLOUR_OUTLIER",
    "COLOUR_PLANE",
    "COLOUR_RIGHT_CAMERA",
    "COLOUR_SUBSTITUTED",
    "FrameInfo",
    "FrameShape",
    "IMAGE_SUFFIXES",
    "InspectParams",
    "InspectResult",
    "camera_frustum",
    "display_available",
    "draw_overlay",
    "epipolar_curves",
    "find_pair",
    "fit_bending_plane",
    "frames_path",
    "inspect_markers",
    "overlay_frame",
    "parse_frame_selection",
    "read_frames_table",
    "read_markers",
    "read_shapes",
    "require_open3d",
    "select_frames",
    "shapes_of",
    "worth_inspecting",
]
