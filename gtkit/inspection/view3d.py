"""The 3-D view of ``gtkit inspect``: :func:`inspect_markers` builds the scene in the left camera
frame (mm) from ``markers.parquet`` and its frame table: the centreline of every chosen frame,
substituted markers in their own colour, the last good shape of each rejected frame greyed,
both cameras as frusta and the bending plane (:func:`gtkit.geometry.fit_bending_plane`, the
training table's plane). It writes the PLY files, a PNG and ``summary.json``, and opens an
open3d window where a display exists."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..formats.markers import (
    FrameInfo,
    frames_path,
    read_frames_table,
)
from ..geometry import BendingPlane, camera_frustum, fit_bending_plane
from ..io import write_json_atomic
from .frames import FrameShape, _thin, read_shapes, select_frames, worth_inspecting
from .params import (
    COLOUR_GHOST,
    COLOUR_LEFT_CAMERA,
    COLOUR_RIGHT_CAMERA,
    COLOUR_SUBSTITUTED,
    InspectParams,
    display_available,
    require_open3d,
)
from .plyfiles import _col, _LineBuilder, _plane_mesh, _to_u8, _write_o3d, _write_plys_numpy
from .views import _frame_colours, _render_matplotlib, _render_open3d, _Scene, _show_window

# --------------------------------------------------------------------------------------------
# the 3-D view


@dataclass(frozen=True)
class InspectResult:
    """What :func:`inspect_markers` made.

    Attributes:
        frames: the frames drawn (after thinning), recording order.
        rejected: ``(frame, reason)`` of every rejected frame in the selection.
        n_substituted_markers: substituted markers drawn.
        plane: the fitted bending plane, or None (fewer than 3 points or collinear).
        points_ply, lines_ply: written PLY files; plane_ply None when there is no plane.
        png: the rendered view; summary: ``summary.json``.
        window: True when an interactive window was opened.
        thinned_from: number of frames selected before thinning to ``max_frames``.
    """

    frames: list[str]
    rejected: list[tuple[str, str]]
    n_substituted_markers: int
    plane: BendingPlane | None
    points_ply: Path
    lines_ply: Path
    plane_ply: Path | None
    png: Path
    summary: Path
    window: bool = False
    thinned_from: int = 0
    ghosts: dict[str, str] = field(default_factory=dict)


# Long (~120 lines, 30 of them the docstring) on purpose: the stage's steps in order, each a helper.
def inspect_markers(
    markers_path: str | os.PathLike[str],
    *,
    frames: slice | Sequence[str | int] | None = None,
    calib: Any = None,
    out_dir: str | os.PathLike[str],
    show: bool | None = None,
    params: InspectParams | None = None,
) -> InspectResult:
    """Draw the triangulated centrelines of the chosen frames in 3-D.

    Args:
        markers_path: ``markers.parquet`` (extract schema); the frame table
            ``markers.frames.parquet`` beside it, when present, gives rejected frames and
            their reasons.
        frames: a slice (frame numbers, see :func:`select_frames`), a list of frame names, or
            None for all frames (thinned evenly to ``params.max_frames``).
        calib: a :class:`~gtkit.camera.StereoCalib` or a path to ``stereo.yaml``; when given
            both cameras are drawn as frusta. None: no cameras.
        out_dir: folder for ``points.ply`` (one vertex per shown marker, frame order then
            marker, with ``marker``, ``frame_index`` and ``substituted`` properties),
            ``lines.ply`` (centrelines, grey ghosts of rejected frames, frusta),
            ``plane.ply`` (the bending-plane quad), ``view.png`` and ``summary.json``.
        show: open an interactive open3d window: True forces, False never, None when
            ``$DISPLAY``/``$WAYLAND_DISPLAY`` is set. Files are written either way.
        params: drawing parameters (:class:`InspectParams`).

    A rejected frame has no markers; its **last good shape** (the nearest earlier frame in the
    recording that was not rejected) is drawn greyed in the PNG and ``lines.ply`` and named in
    the legend and ``summary.json``; a rejected frame with no earlier good frame is only listed.

    Raises:
        GtkitError: open3d cannot be imported; InputError: unreadable inputs or an empty
            selection.
    """
    params = params or InspectParams()
    o3d = _open3d_or_none(show, params)
    markers_path = Path(markers_path)
    out = Path(out_dir)
    shapes = read_shapes(markers_path)
    ftable = frames_path(markers_path)
    info = read_frames_table(ftable) if ftable.is_file() else None
    order, status = _frame_order(shapes, info)
    if calib is not None and not hasattr(calib, "project"):
        from ..camera import load_stereo

        calib = load_stereo(calib)

    selected, shown = _select(order, frames, params.max_frames)

    def is_rejected(f: str) -> bool:
        return (f in status and status[f].status == "rejected") or f not in shapes

    good = [f for f in shown if not is_rejected(f)]
    rejected = [
        (f, status[f].reason if f in status else "no markers") for f in shown if is_rejected(f)
    ]
    ghosts = _ghosts(order, {f for f, _ in rejected}, is_rejected)
    geo = _collect(good, shapes, ghosts, calib, params)
    try:
        plane: BendingPlane | None = fit_bending_plane(
            geo.points, margin_mm=params.plane_margin_mm, min_aspect=params.plane_min_aspect
        )
    except InputError:  # fewer than 3 markers, or a straight CDM: nothing to draw
        plane = None

    out.mkdir(parents=True, exist_ok=True)
    points_ply, lines_ply, plane_ply = out / "points.ply", out / "lines.ply", out / "plane.ply"
    pc, line_set = _write_plys(o3d, points_ply, lines_ply, plane_ply, geo, plane)

    n_sub = int(sum(int(s.sum()) for s in geo.sub_l))
    title = _title(markers_path, frames, selected, shown, good, rejected, n_sub)
    png = out / "view.png"
    scene = _Scene(
        shapes=[shapes[f] for f in good],
        colours=geo.colours,
        ghosts=ghosts,
        shapes_by_name=shapes,
        rejected=rejected,
        plane=plane,
        calib=calib,
        title=title,
    )
    if params.png_renderer == "open3d":
        _render_open3d(png, points_ply, lines_ply, plane_ply if plane is not None else None, params)
    else:
        _render_matplotlib(png, scene, params)

    summary = _write_summary(
        out / "summary.json",
        markers_path,
        selected,
        shown,
        good,
        rejected,
        ghosts,
        shapes,
        plane,
        worth_inspecting(ftable) if info is not None else None,
        {"points": points_ply, "lines": lines_ply, "plane": plane_ply, "png": png},
    )

    window = (display_available() if show is None else bool(show)) and o3d is not None
    if window:
        _show_window(o3d, pc, line_set, plane, title)
    return InspectResult(
        frames=shown,
        rejected=rejected,
        n_substituted_markers=n_sub,
        plane=plane,
        points_ply=points_ply,
        lines_ply=lines_ply,
        plane_ply=plane_ply if plane is not None else None,
        png=png,
        summary=summary,
        window=window,
        thinned_from=len(selected),
        ghosts=ghosts,
    )


def _select(
    order: list[str], frames: slice | Sequence[str | int] | None, most: int
) -> tuple[list[str], list[str]]:
    """The selected frames and the ones drawn (thinned evenly to ``most``, said on stderr)."""
    selected = select_frames(order, frames)
    shown = _thin(selected, most)
    if len(shown) < len(selected):
        print(
            f"gtkit inspect: {len(selected)} frames selected, drawing {len(shown)} evenly spaced "
            f"(max_frames = {most})",
            file=sys.stderr,
        )
    return selected, shown


def _write_summary(
    summary: Path,
    markers_path: Path,
    selected: list[str],
    shown: list[str],
    good: list[str],
    rejected: list[tuple[str, str]],
    ghosts: dict[str, str],
    shapes: dict[str, FrameShape],
    plane: BendingPlane | None,
    worth: dict[str, list[str]] | None,
    files: dict[str, Path],
) -> Path:
    """``summary.json``: what was drawn, what was rejected and why, the plane, the files."""
    names = {k: p.name for k, p in files.items()}
    if plane is None:
        names["plane"] = None
    write_json_atomic(
        summary,
        {
            "markers": str(markers_path),
            "frames_selected": len(selected),
            "frames": shown,
            "frame_index": {f: k for k, f in enumerate(good)},
            "rejected": [
                {"frame": f, "reason": r, "last_good": ghosts.get(f)} for f, r in rejected
            ],
            "substituted": {
                s.frame: s.markers[s.substituted].tolist()
                for s in (shapes[f] for f in good)
                if s.substituted.any()
            },
            "plane": _plane_summary(plane),
            "worth_inspecting": worth,
            "files": names,
        },
    )
    return summary


def _open3d_or_none(show: bool | None, params: InspectParams) -> Any:
    """open3d, or None on a lean install when nothing needs it (gtkit's PLY writer and the
    matplotlib PNG stand in)."""
    from ..extras import MissingExtraError

    try:
        return require_open3d()
    except MissingExtraError:
        if show or params.png_renderer == "open3d":
            raise
        return None


def _frame_order(
    shapes: dict[str, FrameShape], info: list[FrameInfo] | None
) -> tuple[list[str], dict[str, FrameInfo]]:
    """The recording's frame order (the frame table's, which lists rejected frames too, then
    any frame only the markers have) and the frame table by name."""
    if info is None:
        return list(shapes), {}
    order = [i.frame for i in info]
    listed = set(order)
    return order + [f for f in shapes if f not in listed], {i.frame: i for i in info}


def _ghosts(order: list[str], wanted: set[str], is_rejected: Any) -> dict[str, str]:
    """Rejected frame -> the last good frame before it, looked up over the whole recording."""
    ghosts: dict[str, str] = {}
    last_good: str | None = None
    for f in order:
        if is_rejected(f):
            if f in wanted and last_good is not None:
                ghosts[f] = last_good
        else:
            last_good = f
    return ghosts


@dataclass
class _Geometry:
    """The scene's points (marker order within frame order) and line segments."""

    points: np.ndarray  # (P, 3) mm
    colours_pts: np.ndarray  # (P, 3) RGB in [0, 1]
    mk_l: list[np.ndarray]
    fi_l: list[np.ndarray]
    sub_l: list[np.ndarray]
    lines: _LineBuilder
    colours: np.ndarray  # (F, 3) one colour per good frame


def _collect(
    good: list[str],
    shapes: dict[str, FrameShape],
    ghosts: dict[str, str],
    calib: Any,
    params: InspectParams,
) -> _Geometry:
    from ..progress import tqdm

    colours = _frame_colours(len(good))
    pts_l: list[np.ndarray] = []
    col_l: list[np.ndarray] = []
    mk_l: list[np.ndarray] = []
    fi_l: list[np.ndarray] = []
    sub_l: list[np.ndarray] = []
    lines = _LineBuilder()
    for k, f in enumerate(
        tqdm(good, desc="inspect", unit="frame", file=sys.stderr, disable=len(good) < 50)
    ):
        s = shapes[f]
        c = np.tile(colours[k], (len(s.points), 1))
        c[s.substituted] = COLOUR_SUBSTITUTED
        pts_l.append(s.points)
        col_l.append(c)
        mk_l.append(s.markers)
        fi_l.append(np.full(len(s.points), k))
        sub_l.append(s.substituted)
        lines.polyline(s.points, colours[k])
    for g in ghosts.values():
        lines.polyline(shapes[g].points, COLOUR_GHOST)
    if calib is not None:
        for which, colour in (("left", COLOUR_LEFT_CAMERA), ("right", COLOUR_RIGHT_CAMERA)):
            v, e = camera_frustum(calib, which, params.frustum_depth_mm)
            lines.edges(v, e, colour)
    return _Geometry(
        points=np.vstack(pts_l) if pts_l else np.zeros((0, 3)),
        colours_pts=np.vstack(col_l) if col_l else np.zeros((0, 3)),
        mk_l=mk_l,
        fi_l=fi_l,
        sub_l=sub_l,
        lines=lines,
        colours=colours,
    )


def _write_plys(
    o3d: Any,
    points_ply: Path,
    lines_ply: Path,
    plane_ply: Path,
    geo: _Geometry,
    plane: BendingPlane | None,
) -> tuple[Any, Any]:
    """Write the three PLY files (open3d's writers, or gtkit's own on a lean install); returns
    open3d's point cloud and line set for the window (None, None without open3d)."""
    pc = line_set = None
    if o3d is None:
        _write_plys_numpy(
            points_ply,
            lines_ply,
            plane_ply,
            geo.points,
            geo.colours_pts,
            geo.mk_l,
            geo.fi_l,
            geo.sub_l,
            geo.lines,
            plane,
        )
    else:
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(geo.points)))
        # uchar colours: what MeshLab, CloudCompare and open3d's legacy reader all expect.
        pc.point.colors = o3d.core.Tensor(_to_u8(geo.colours_pts))
        pc.point.marker = o3d.core.Tensor(_col(geo.mk_l))
        pc.point.frame_index = o3d.core.Tensor(_col(geo.fi_l))
        pc.point.substituted = o3d.core.Tensor(_col(geo.sub_l))
        _write_o3d(points_ply, lambda tmp: o3d.t.io.write_point_cloud(str(tmp), pc))
        line_set = geo.lines.build(o3d)
        _write_o3d(lines_ply, lambda tmp: o3d.io.write_line_set(str(tmp), line_set))
        if plane is not None:
            mesh = _plane_mesh(o3d, plane)
            _write_o3d(plane_ply, lambda tmp: o3d.io.write_triangle_mesh(str(tmp), mesh))
    if plane is None and plane_ply.exists():
        plane_ply.unlink()  # a stale plane from an earlier run would be misleading
    return pc, line_set


def _plane_summary(plane: BendingPlane | None) -> dict[str, Any] | None:
    if plane is None:
        return None
    return {
        "centroid_mm": plane.origin.tolist(),
        "normal": plane.normal.tolist(),
        "rms_mm": plane.rms_mm,
        "max_mm": plane.max_mm,
    }


def _title(
    markers_path: Path,
    frames: Any,
    selected: list[str],
    shown: list[str],
    good: list[str],
    rejected: list[tuple[str, str]],
    n_sub: int,
) -> str:
    sel = "all frames" if frames is None else f"frames {_describe_selection(frames)}"
    thinned = f", {len(shown)} drawn" if len(shown) < len(selected) else ""
    return (
        f"{markers_path.name}: {sel} ({len(selected)} selected{thinned}; {len(good)} with "
        f"markers, {len(rejected)} rejected, {n_sub} substituted markers)"
    )


def _describe_selection(frames: Any) -> str:
    if isinstance(frames, slice):
        a = "" if frames.start is None else frames.start
        b = "" if frames.stop is None else frames.stop
        return f"{a}:{b}" + (f":{frames.step}" if frames.step else "")
    items = [str(f) for f in frames]
    return ",".join(items[:4]) + (f",... ({len(items)})" if len(items) > 4 else "")
