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
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import from_file, from_mapping, section_of
from ..errors import ConfigError, GtkitError, InputError
from ..formats.markers import (
    FrameInfo,
    MarkerTable,
    frames_path,
    read_frames_table,
    read_markers,
)
from ..geometry import BendingPlane, camera_frustum, epipolar_curves, fit_bending_plane
from ..io import atomic_path, write_json_atomic

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

# RGB in [0, 1]; one colour per meaning, shared by the PLY files, the PNG and the window.
COLOUR_SUBSTITUTED = (0.85, 0.0, 0.85)
COLOUR_GHOST = (0.62, 0.62, 0.62)
COLOUR_LEFT_CAMERA = (0.12, 0.40, 0.80)
COLOUR_RIGHT_CAMERA = (0.95, 0.50, 0.05)
COLOUR_PLANE = (0.20, 0.70, 0.35)
COLOUR_OUTLIER = (0.90, 0.10, 0.10)


# --------------------------------------------------------------------------------------------
# parameters


@dataclass(frozen=True)
class InspectParams:
    """Drawing parameters of ``gtkit inspect`` (TOML: top-level keys or an ``[inspect]`` table).

    Attributes:
        frustum_depth_mm: depth of each camera frustum drawn, mm (default 30).
        max_frames: most frames drawn in the 3-D view; a larger selection is thinned evenly
            (first and last kept) and the summary says so (default 200).
        plane_margin_mm: margin of the bending-plane quad around the shown markers, mm (3).
        plane_min_aspect: smallest ratio of the second to the first singular value for which
            the markers span a plane; below it (a straight CDM) no plane is fitted (0.01).
        dpi: resolution of the PNGs, dots per inch (default 130).
        png_renderer: ``"matplotlib"`` (default: legend, axes in mm, byte-stable, needs no GPU)
            or ``"open3d"`` (Filament offscreen renderer; needs a Vulkan driver when headless).
        open3d_timeout_s: the open3d renderer runs in a child process, killed after this many
            seconds, s (default 60): Filament on a software Vulkan driver can hang.
        roi_margin_px: margin of the zoomed overlay panels around the markers, px (40).
        epipolar_samples: points per epipolar curve; the curve is bent by lens distortion
            (default 120).
        label_fontsize: font size of the order numbers in the overlay, pt (6).
    """

    frustum_depth_mm: float = 30.0
    max_frames: int = 200
    plane_margin_mm: float = 3.0
    plane_min_aspect: float = 0.01
    dpi: int = 130
    png_renderer: str = "matplotlib"
    open3d_timeout_s: float = 60.0
    roi_margin_px: float = 40.0
    epipolar_samples: int = 120
    label_fontsize: float = 6.0

    def __post_init__(self) -> None:
        if self.png_renderer not in ("matplotlib", "open3d"):
            raise ConfigError(
                f"png_renderer must be 'matplotlib' or 'open3d', got {self.png_renderer!r}"
            )
        for name in (
            "frustum_depth_mm",
            "max_frames",
            "dpi",
            "epipolar_samples",
            "open3d_timeout_s",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.epipolar_samples < 2:
            raise ConfigError(f"epipolar_samples must be >= 2, got {self.epipolar_samples}")

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, source: str = "config") -> InspectParams:
        """Defaults overridden by ``values`` (top-level keys or an ``inspect`` table); unknown
        keys, wrong types (``dpi = 130.9`` is refused, not truncated) and out-of-range values
        raise :class:`ConfigError` naming ``source`` and the key."""
        mapping, where = section_of(dict(values), "inspect", source)
        return from_mapping(cls, mapping, where)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> InspectParams:
        """Read parameters from a TOML file (top level or ``[inspect]``)."""
        return from_file(cls, path, "inspect")


# --------------------------------------------------------------------------------------------
# open3d availability


def require_open3d() -> Any:
    """Import and return open3d, or raise a one-line :class:`GtkitError` saying what is missing.

    open3d's wheel links ``libusb-1.0.so.0`` (and ``libgomp``) at import; on a bare Debian/Ubuntu
    the import fails with an ``OSError`` naming that library, which is turned into a message
    with the package to install.
    """
    try:
        import open3d
    except ModuleNotFoundError as exc:
        if exc.name != "open3d":
            raise
        from ..extras import MissingExtraError, missing_extra_message

        raise MissingExtraError(
            missing_extra_message("open3d", "open3d's PLY writer and window")
        ) from None
    except ImportError as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        lib = re.search(r"(lib[\w.+-]+\.so[\w.]*)", msg)
        if lib:
            hint = {
                "libusb": "apt-get install libusb-1.0-0",
                "libgomp": "apt-get install libgomp1",
            }
            pkg = next((v for k, v in hint.items() if lib.group(1).startswith(k)), None)
            fix = f"; install it ({pkg})" if pkg else "; install that system library"
            raise GtkitError(
                f"open3d cannot be imported: missing system library {lib.group(1)}{fix}"
            ) from None
        raise GtkitError(
            f"open3d cannot be imported ({msg}); install it with `pip install 'gtkit[3d]'`"
        ) from None
    except OSError as exc:  # a broken shared object rather than a missing module
        raise GtkitError(f"open3d cannot be imported: {str(exc).splitlines()[0]}") from None
    return open3d


def display_available() -> bool:
    """True when ``$DISPLAY`` or ``$WAYLAND_DISPLAY`` names a display a window could open on."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


# --------------------------------------------------------------------------------------------
# reading the extraction output


@dataclass(frozen=True)
class FrameShape:
    """One frame of ``markers.parquet``.

    Attributes:
        frame: the frame name (file stem).
        points: ``(N, 3)`` mm, left camera frame, marker 1 first.
        markers: ``(N,)`` int, 1-based marker indices.
        substituted: ``(N,)`` bool, True where the marker was substituted.
        reproj_err: ``(N,)`` px (NaN where substituted or not recorded).
    """

    frame: str
    points: np.ndarray
    markers: np.ndarray
    substituted: np.ndarray
    reproj_err: np.ndarray


def read_shapes(markers_path: str | os.PathLike[str]) -> dict[str, FrameShape]:
    """Every frame of ``markers.parquet`` as a :class:`FrameShape` (:func:`shapes_of`).

    Raises:
        InputError: what :func:`gtkit.formats.markers.read_markers` raises.
    """
    return shapes_of(read_markers(markers_path, incomplete="keep"))


def shapes_of(table: MarkerTable) -> dict[str, FrameShape]:
    """The frames of a marker table as :class:`FrameShape` s, in time order (file order where a
    time is missing); a frame lacking markers keeps the ones it has."""
    marker_ids = np.arange(1, table.n_markers + 1)
    shapes: dict[str, FrameShape] = {}
    for k in table.time_order():
        have = table.present[k]
        if not have.any():
            continue
        f = str(table.frames[k])
        shapes[f] = FrameShape(
            frame=f,
            points=table.points[k][have],
            markers=marker_ids[have],
            substituted=table.substituted[k][have],
            reproj_err=table.reproj_err[k][have],
        )
    return shapes


def worth_inspecting(
    frames_path: str | os.PathLike[str],
    *,
    top: int = 5,
    frames: slice | Sequence[str | int] | None = None,
) -> dict[str, list[str]]:
    """The frames a person should look at first, from ``markers.frames.parquet``.

    Args:
        frames: only among these (a ``--frames`` selection, see :func:`select_frames`).

    Returns:
        ``{"rejected": [...], "substituted": [...], "highest_reproj_err": [...]}``: every
        rejected and substituted frame (file order) and the ``top`` non-rejected frames with
        the largest ``max_reproj_err`` (px), largest first.
    """
    info = read_frames_table(frames_path)
    if frames is not None:
        chosen = set(select_frames([i.frame for i in info], frames))
        info = [i for i in info if i.frame in chosen]
    scored = [(i.max_reproj_err, k) for k, i in enumerate(info) if i.status != "rejected"]
    scored = [(e, k) for e, k in scored if np.isfinite(e)]
    scored.sort(key=lambda ek: (-ek[0], ek[1]))
    return {
        "rejected": [i.frame for i in info if i.status == "rejected"],
        "substituted": [i.frame for i in info if i.status == "substituted"],
        "highest_reproj_err": [info[k].frame for _, k in scored[:top]],
    }


# --------------------------------------------------------------------------------------------
# frame selection


def parse_frame_selection(text: str) -> slice | list[str]:
    """Parse a ``--frames`` value: ``100:200``, ``100:``, ``:50``, ``0:300:10`` -> slice;
    ``000123,000150`` or ``150`` -> list of frame names.

    Raises:
        ConfigError: a slice bound is not an integer.
    """
    text = text.strip()
    if ":" in text:
        parts = text.split(":")
        if len(parts) > 3:
            raise ConfigError(f"--frames {text!r}: expected START:STOP[:STEP]")
        try:
            bounds = [int(v) if v.strip() else None for v in parts]
        except ValueError:
            raise ConfigError(f"--frames {text!r}: slice bounds must be integers") from None
        return slice(*bounds)
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise ConfigError("--frames: empty selection")
    return names


def select_frames(order: Sequence[str], frames: slice | Sequence[str | int] | None) -> list[str]:
    """Apply a selection to the recording's frame order.

    A slice selects by **frame number** when every frame name is an integer (``000150`` is
    frame 150; ``100:200`` is frames 100 to 199), otherwise by position in the frame order.
    A list names frames; an entry matches a name exactly or, for integer names, by value.

    Raises:
        InputError: a listed frame does not exist, or the selection is empty.
    """
    order = list(order)
    if frames is None:
        chosen = order
    elif isinstance(frames, slice):
        if frames.step is not None and frames.step <= 0:
            raise InputError(f"frame selection {frames}: step must be positive")
        if order and all(f.isdigit() for f in order):
            start = -np.inf if frames.start is None else frames.start
            stop = np.inf if frames.stop is None else frames.stop
            step = frames.step or 1
            base = 0 if frames.start is None else frames.start
            chosen = [f for f in order if start <= int(f) < stop and (int(f) - base) % step == 0]
        else:
            chosen = order[frames]
    else:
        by_value: dict[int, str] = {}
        for f in order:
            if f.isdigit():
                by_value.setdefault(int(f), f)
        known = set(order)
        chosen = []
        for want in frames:
            w = str(want)
            if w in known:
                chosen.append(w)
            elif w.isdigit() and int(w) in by_value:
                chosen.append(by_value[int(w)])
            else:
                raise InputError(f"frame {w!r} is not in the recording")
    if not chosen:
        raise InputError(f"frame selection {frames!r} matches no frame")
    return chosen


def _thin(frames: list[str], most: int) -> list[str]:
    """Evenly spaced subset of at most ``most`` frames, first and last kept."""
    if len(frames) <= most:
        return frames
    idx = np.unique(np.round(np.linspace(0, len(frames) - 1, most)).astype(int))
    return [frames[i] for i in idx]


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


def _frame_colours(n: int) -> np.ndarray:
    """``(n, 3)`` colours along the frame order (viridis, the yellow end cut for white paper)."""
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    t = np.linspace(0.0, 0.85, n) if n > 1 else np.zeros(1)
    return np.asarray(cmap(t))[:, :3]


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
    from ..extras import MissingExtraError

    try:
        o3d = require_open3d()
    except MissingExtraError:
        # a lean install: the PLY files come from gtkit's own writer, the PNG from matplotlib
        if show or params.png_renderer == "open3d":
            raise
        o3d = None
    markers_path = Path(markers_path)
    out = Path(out_dir)
    shapes = read_shapes(markers_path)
    ftable = frames_path(markers_path)
    info = read_frames_table(ftable) if ftable.is_file() else None
    if info is not None:
        order = [i.frame for i in info]
        order += [f for f in shapes if f not in set(order)]
        status = {i.frame: i for i in info}
    else:
        order = list(shapes)
        status = {}
    if calib is not None and not hasattr(calib, "project"):
        from ..camera import load_stereo

        calib = load_stereo(calib)

    selected = select_frames(order, frames)
    shown = _thin(selected, params.max_frames)
    if len(shown) < len(selected):
        print(
            f"gtkit inspect: {len(selected)} frames selected, drawing {len(shown)} evenly spaced "
            f"(max_frames = {params.max_frames})",
            file=sys.stderr,
        )

    def is_rejected(f: str) -> bool:
        return (f in status and status[f].status == "rejected") or f not in shapes

    good = [f for f in shown if not is_rejected(f)]
    rejected = [
        (f, status[f].reason if f in status else "no markers") for f in shown if is_rejected(f)
    ]
    # Last good shape of each rejected frame, looked up over the whole recording.
    ghosts: dict[str, str] = {}
    last_good: str | None = None
    wanted = {f for f, _ in rejected}
    for f in order:
        if is_rejected(f):
            if f in wanted and last_good is not None:
                ghosts[f] = last_good
        else:
            last_good = f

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

    points = np.vstack(pts_l) if pts_l else np.zeros((0, 3))
    colours_pts = np.vstack(col_l) if col_l else np.zeros((0, 3))
    try:
        plane: BendingPlane | None = fit_bending_plane(
            points, margin_mm=params.plane_margin_mm, min_aspect=params.plane_min_aspect
        )
    except InputError:  # fewer than 3 markers, or a straight CDM: nothing to draw
        plane = None

    out.mkdir(parents=True, exist_ok=True)
    points_ply = out / "points.ply"
    lines_ply = out / "lines.ply"
    plane_ply = out / "plane.ply"
    if o3d is None:
        _write_plys_numpy(
            points_ply, lines_ply, plane_ply, points, colours_pts, mk_l, fi_l, sub_l, lines, plane
        )
    else:
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points)))
        # uchar colours: what MeshLab, CloudCompare and open3d's legacy reader all expect.
        pc.point.colors = o3d.core.Tensor(_to_u8(colours_pts))
        pc.point.marker = o3d.core.Tensor(_col(mk_l))
        pc.point.frame_index = o3d.core.Tensor(_col(fi_l))
        pc.point.substituted = o3d.core.Tensor(_col(sub_l))
        _write_o3d(points_ply, lambda tmp: o3d.t.io.write_point_cloud(str(tmp), pc))
        line_set = lines.build(o3d)
        _write_o3d(lines_ply, lambda tmp: o3d.io.write_line_set(str(tmp), line_set))
        if plane is not None:
            mesh = _plane_mesh(o3d, plane)
            _write_o3d(plane_ply, lambda tmp: o3d.io.write_triangle_mesh(str(tmp), mesh))
    if plane is None and plane_ply.exists():
        plane_ply.unlink()  # a stale plane from an earlier run would be misleading

    n_sub = int(sum(int(s.sum()) for s in sub_l))
    title = _title(markers_path, frames, selected, shown, good, rejected, n_sub)
    png = out / "view.png"
    scene = _Scene(
        shapes=[shapes[f] for f in good],
        colours=colours,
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

    summary = out / "summary.json"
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
            "plane": None
            if plane is None
            else {
                "centroid_mm": plane.origin.tolist(),
                "normal": plane.normal.tolist(),
                "rms_mm": plane.rms_mm,
                "max_mm": plane.max_mm,
            },
            "worth_inspecting": worth_inspecting(ftable) if info is not None else None,
            "files": {
                "points": points_ply.name,
                "lines": lines_ply.name,
                "plane": plane_ply.name if plane is not None else None,
                "png": png.name,
            },
        },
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


class _LineBuilder:
    """Accumulates coloured line segments into one open3d LineSet."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.edges_l: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.n = 0

    def edges(self, verts: np.ndarray, edges: np.ndarray, colour: Sequence[float]) -> None:
        self.verts.append(np.asarray(verts, dtype=np.float64))
        self.edges_l.append(np.asarray(edges, dtype=np.int32) + self.n)
        self.cols.append(np.tile(np.asarray(colour, dtype=np.float64), (len(edges), 1)))
        self.n += len(verts)

    def polyline(self, verts: np.ndarray, colour: Sequence[float]) -> None:
        m = len(verts)
        if m >= 2:
            self.edges(verts, np.c_[np.arange(m - 1), np.arange(1, m)], colour)

    def build(self, o3d: Any) -> Any:
        ls = o3d.geometry.LineSet()
        if self.verts:
            ls.points = o3d.utility.Vector3dVector(np.vstack(self.verts))
            ls.lines = o3d.utility.Vector2iVector(np.vstack(self.edges_l))
            ls.colors = o3d.utility.Vector3dVector(np.vstack(self.cols))
        return ls


def _write_ply(path: Path, elements: list[tuple[str, np.ndarray]], comment: str) -> None:
    """Binary little-endian PLY of structured arrays, one per element (atomically); a face
    element is given as ``(count, packed bytes)`` and must come last."""
    names = {"f8": "double", "f4": "float", "u1": "uchar", "i4": "int"}
    head = ["ply", "format binary_little_endian 1.0", f"comment {comment}"]
    body = b""
    for name, arr in elements:
        if arr.dtype.names is None:  # pre-packed bytes for list properties
            continue
        head.append(f"element {name} {len(arr)}")
        for prop in arr.dtype.names:
            head.append(f"property {names[arr.dtype[prop].str[1:]]} {prop}")
    for name, arr in elements:
        if arr.dtype.names is None:
            n_faces, packed = arr[0], arr[1]
            head += [f"element {name} {n_faces}", "property list uchar int vertex_indices"]
            body += packed
        else:
            body += arr.tobytes()
    head.append("end_header")
    with atomic_path(path) as tmp:
        tmp.write_bytes(("\n".join(head) + "\n").encode("ascii") + body)


def _write_plys_numpy(
    points_ply: Path,
    lines_ply: Path,
    plane_ply: Path,
    points: np.ndarray,
    colours: np.ndarray,
    mk_l: list[np.ndarray],
    fi_l: list[np.ndarray],
    sub_l: list[np.ndarray],
    lines: _LineBuilder,
    plane: BendingPlane | None,
) -> None:
    """The three PLY files with the same elements and properties as open3d's writer, for an
    install without open3d (``gtkit[3d]``)."""
    comment = "gtkit inspect (numpy writer)"
    rgb = [("red", "<u1"), ("green", "<u1"), ("blue", "<u1")]
    xyz = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    v = np.zeros(
        len(points),
        dtype=xyz + rgb + [(k, "<i4") for k in ("marker", "frame_index", "substituted")],
    )
    for i, k in enumerate("xyz"):
        v[k] = points[:, i]
    c = _to_u8(colours) if len(colours) else np.zeros((0, 3), np.uint8)
    for i, k in enumerate(("red", "green", "blue")):
        v[k] = c[:, i]
    for k, parts in (("marker", mk_l), ("frame_index", fi_l), ("substituted", sub_l)):
        v[k] = _col(parts).reshape(-1)
    _write_ply(points_ply, [("vertex", v)], comment)
    verts = np.vstack(lines.verts) if lines.verts else np.zeros((0, 3))
    edges = np.vstack(lines.edges_l) if lines.edges_l else np.zeros((0, 2), np.int32)
    ecol = _to_u8(np.vstack(lines.cols)) if lines.cols else np.zeros((0, 3), np.uint8)
    lv = np.zeros(len(verts), dtype=xyz)
    for i, k in enumerate("xyz"):
        lv[k] = verts[:, i]
    le = np.zeros(len(edges), dtype=[("vertex1", "<i4"), ("vertex2", "<i4"), *rgb])
    le["vertex1"], le["vertex2"] = edges[:, 0], edges[:, 1]
    for i, k in enumerate(("red", "green", "blue")):
        le[k] = ecol[:, i]
    _write_ply(lines_ply, [("vertex", lv), ("edge", le)], comment)
    if plane is not None:
        pv = np.zeros(4, dtype=xyz + rgb)
        for i, k in enumerate("xyz"):
            pv[k] = plane.corners[:, i]
        for i, k in enumerate(("red", "green", "blue")):
            pv[k] = _to_u8(np.asarray([COLOUR_PLANE]))[0, i]
        tris = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], dtype="<i4")
        faces = b"".join(b"\x03" + t.tobytes() for t in tris)
        _write_ply(
            plane_ply,
            [("vertex", pv), ("face", np.array([len(tris), faces], dtype=object))],
            comment,
        )


def _to_u8(colours: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.clip(np.round(colours * 255.0), 0, 255).astype(np.uint8))


def _col(parts: list[np.ndarray]) -> np.ndarray:
    if not parts:
        return np.zeros((0, 1), dtype=np.int32)
    return np.ascontiguousarray(np.concatenate(parts).astype(np.int32).reshape(-1, 1))


def _write_o3d(path: Path, writer: Any) -> None:
    """Write through an open3d writer atomically; open3d reports failure as False."""
    with atomic_path(path) as tmp:
        if not writer(tmp):
            raise GtkitError(f"{path}: open3d could not write the file")


def _plane_mesh(o3d: Any, plane: BendingPlane) -> Any:
    # Both windings, so viewers that cull back faces still show the quad from either side.
    tris = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], dtype=np.int32)
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(plane.corners), o3d.utility.Vector3iVector(tris)
    )
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.tile(COLOUR_PLANE, (4, 1)))
    return mesh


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


@dataclass
class _Scene:
    shapes: list[FrameShape]
    colours: np.ndarray
    ghosts: dict[str, str]
    shapes_by_name: dict[str, FrameShape]
    rejected: list[tuple[str, str]]
    plane: BendingPlane | None
    calib: Any
    title: str


def _set_equal_3d(ax: Any, pts: np.ndarray) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2.0, max(float((hi - lo).max()) / 2.0, 1.0) * 1.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))


def _render_matplotlib(png: Path, scene: _Scene, params: InspectParams) -> None:
    """Three panels: the rig (cameras and CDM), the CDM close-up, the shapes in the plane."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(16.5, 6.2), dpi=params.dpi)
    ax_rig = fig.add_subplot(1, 3, 1, projection="3d")
    ax_cdm = fig.add_subplot(1, 3, 2, projection="3d")
    ax_2d = fig.add_subplot(1, 3, 3)
    shape_pts = [s.points for s in scene.shapes] + [
        scene.shapes_by_name[g].points for g in scene.ghosts.values()
    ]
    all_pts = np.vstack(shape_pts) if shape_pts else np.zeros((1, 3))
    lw = 1.2 if len(scene.shapes) <= 20 else 0.6

    # The cameras look down +z onto the bench. Plotting (x, -y, -z), a rotation by pi about x
    # (not a mirror), puts them above the CDM as on the bench; the tick labels undo the sign.
    flip = np.array([1.0, -1.0, -1.0])

    def v(p: np.ndarray) -> tuple[np.ndarray, ...]:
        q = np.atleast_2d(p) * flip
        return q[:, 0], q[:, 1], q[:, 2]

    for ax in (ax_rig, ax_cdm):
        for g in scene.ghosts.values():
            ax.plot(*v(scene.shapes_by_name[g].points), color=COLOUR_GHOST, lw=1.0, ls="--")
        for s, c in zip(scene.shapes, scene.colours, strict=True):
            ax.plot(*v(s.points), color=c, lw=lw)
            ax.scatter(
                *v(s.points[~s.substituted]), color=c, s=6 if ax is ax_cdm else 2, depthshade=False
            )
            if s.substituted.any():
                ax.scatter(
                    *v(s.points[s.substituted]),
                    color=COLOUR_SUBSTITUTED,
                    s=40,
                    marker="D",
                    depthshade=False,
                    zorder=5,
                )
        if scene.plane is not None:
            quad = Poly3DCollection(
                [scene.plane.corners * flip],
                alpha=0.18,
                facecolor=COLOUR_PLANE,
                edgecolor=COLOUR_PLANE,
            )
            ax.add_collection3d(quad)
        ax.view_init(elev=22, azim=-120, vertical_axis="z")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        neg = FuncFormatter(lambda val, _pos: f"{-val + 0.0:g}")
        ax.yaxis.set_major_formatter(neg)
        ax.zaxis.set_major_formatter(neg)

    rig_pts = [all_pts]
    if scene.calib is not None:
        for which, colour in (("left", COLOUR_LEFT_CAMERA), ("right", COLOUR_RIGHT_CAMERA)):
            fv, e = camera_frustum(scene.calib, which, params.frustum_depth_mm)
            for a, b in e:
                ax_rig.plot(*v(fv[[a, b]]), color=colour, lw=1.2)
            ax_rig.text(*(fv[0] * flip), f" {which}", color=colour, fontsize=8)
            rig_pts.append(fv)
    _set_equal_3d(ax_rig, np.vstack(rig_pts) * flip)
    _set_equal_3d(ax_cdm, all_pts * flip)
    ax_rig.set_title("rig: cameras and centrelines (left camera frame)", fontsize=9)
    ax_cdm.set_title("centrelines and fitted bending plane", fontsize=9)
    if scene.shapes:
        s0 = scene.shapes[0]
        ax_cdm.text(*(s0.points[0] * flip), f"  marker {s0.markers[0]} (base)", fontsize=7)
        ax_cdm.text(*(s0.points[-1] * flip), f"  marker {s0.markers[-1]}", fontsize=7)

    # In-plane view: the bend as the paper plots it, and the out-of-plane residual as a check
    # that the triangulated markers really lie in one plane.
    if scene.plane is not None:
        pl = scene.plane
        axes = pl.axes.copy()
        base = pl.origin
        if scene.shapes:
            # Axis 1 along the base tangent: the base is clamped, so every frame starts along
            # it and the plot reads like the paper's (straight CDM along +x, bending sideways).
            base = np.mean([s.points[0] for s in scene.shapes], axis=0)
            j = [min(3, len(s.points) - 1) for s in scene.shapes]
            tangent = np.mean(
                [s.points[i] - s.points[0] for s, i in zip(scene.shapes, j, strict=True)], 0
            )
            tangent -= np.dot(tangent, pl.normal) * pl.normal
            if np.linalg.norm(tangent) > 1e-9:
                a0 = tangent / np.linalg.norm(tangent)
                axes = np.stack([a0, np.cross(pl.normal, a0)])

        def to2(p: np.ndarray) -> np.ndarray:
            return (p - base) @ axes.T

        for g in scene.ghosts.values():
            q = to2(scene.shapes_by_name[g].points)
            ax_2d.plot(q[:, 0], q[:, 1], color=COLOUR_GHOST, lw=1.0, ls="--")
        for s, c in zip(scene.shapes, scene.colours, strict=True):
            q = to2(s.points)
            ax_2d.plot(q[:, 0], q[:, 1], color=c, lw=lw, marker=".", ms=3)
            if s.substituted.any():
                ax_2d.plot(*q[s.substituted].T, ls="", marker="D", ms=6, color=COLOUR_SUBSTITUTED)
        ax_2d.set_aspect("equal", adjustable="datalim")
        ax_2d.set_xlabel("along the base tangent (mm)")
        ax_2d.set_ylabel("across, in the plane (mm)")
        ax_2d.set_title(
            f"in the bending plane: out-of-plane RMS {pl.rms_mm:.3f} mm, max {pl.max_mm:.3f} mm",
            fontsize=9,
        )
        ax_2d.grid(True, lw=0.3)
    else:
        ax_2d.text(
            0.5,
            0.5,
            "no bending plane:\nfewer than 3 markers or all collinear",
            ha="center",
            va="center",
            transform=ax_2d.transAxes,
        )
        ax_2d.set_axis_off()

    handles = [
        Line2D(
            [],
            [],
            color=_frame_colours(2)[0],
            lw=1.5,
            marker=".",
            label=f"centreline, first frame ({scene.shapes[0].frame})"
            if scene.shapes
            else "centreline",
        ),
    ]
    if len(scene.shapes) > 1:
        handles.append(
            Line2D(
                [],
                [],
                color=scene.colours[-1],
                lw=1.5,
                marker=".",
                label=f"centreline, last frame ({scene.shapes[-1].frame})",
            )
        )
    handles.append(
        Line2D([], [], color=COLOUR_SUBSTITUTED, ls="", marker="D", label="substituted marker")
    )
    if scene.plane is not None:
        handles.append(
            Line2D([], [], color=COLOUR_PLANE, lw=6, alpha=0.4, label="fitted bending plane (SVD)")
        )
    if scene.calib is not None:
        handles.append(Line2D([], [], color=COLOUR_LEFT_CAMERA, label="left camera"))
        handles.append(Line2D([], [], color=COLOUR_RIGHT_CAMERA, label="right camera"))
    if scene.rejected:
        listed = [
            f"{f} ({r or 'rejected'})" + (f" -> {scene.ghosts[f]}" if f in scene.ghosts else "")
            for f, r in scene.rejected[:6]
        ]
        more = f" +{len(scene.rejected) - 6} more" if len(scene.rejected) > 6 else ""
        handles.append(
            Line2D(
                [],
                [],
                color=COLOUR_GHOST,
                ls="--",
                label="rejected, last good shape: " + "; ".join(listed) + more,
            )
        )
    fig.legend(
        handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=8, frameon=False
    )
    fig.suptitle(scene.title, fontsize=10)
    fig.subplots_adjust(left=0.02, right=0.98, top=0.9, bottom=0.14, wspace=0.12)
    _save_fig(fig, png)
    plt.close(fig)


def _save_fig(fig: Any, png: Path) -> None:
    # No Software/date metadata: the same scene gives the same PNG bytes.
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png", metadata={"Software": None})


_OPEN3D_MISSING = (
    "open3d offscreen rendering is not available here ({}); headless it needs a Vulkan driver "
    "(Debian: apt-get install libvulkan1 mesa-vulkan-drivers), or set png_renderer = 'matplotlib'"
)


def _render_open3d(
    png: Path, points_ply: Path, lines_ply: Path, plane_ply: Path | None, params: InspectParams
) -> None:
    """Render the written ``.ply`` files with open3d's Filament offscreen renderer (no text, no
    legend) in a child process.

    Why a child: on a software Vulkan driver (Mesa's llvmpipe) Filament can hang for good in
    ``BeginFrame`` (seen on this project's machine, once in several runs); a child can be killed
    after ``params.open3d_timeout_s``, a hung call in this process could not.
    """
    import subprocess

    code = (
        "import sys; from gtkit.inspection.inspector import _render_open3d_child as r; "
        "sys.exit(r(*sys.argv[1:]))"
    )
    args = [sys.executable, "-c", code, str(png), str(points_ply), str(lines_ply)]
    args.append(str(plane_ply) if plane_ply is not None else "")
    try:
        res = subprocess.run(args, capture_output=True, text=True, timeout=params.open3d_timeout_s)
    except subprocess.TimeoutExpired:
        raise GtkitError(
            f"{png}: open3d offscreen rendering did not finish within "
            f"{params.open3d_timeout_s:g} s (Filament on a software Vulkan driver can hang); "
            "set png_renderer = 'matplotlib'"
        ) from None
    if res.returncode != 0:
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        raise GtkitError(lines[-1] if lines else f"{png}: open3d rendering failed")


def _render_open3d_child(png: str, points_ply: str, lines_ply: str, plane_ply: str) -> int:
    """Body of the child process of :func:`_render_open3d`; 0 on success, else 2 with a
    one-line message on stderr."""
    import open3d as o3d

    R = o3d.visualization.rendering
    try:
        renderer = R.OffscreenRenderer(1280, 900)
    except RuntimeError as exc:
        print(_OPEN3D_MISSING.format(exc), file=sys.stderr)
        return 2
    pc = o3d.io.read_point_cloud(points_ply)
    line_set = o3d.io.read_line_set(lines_ply)
    renderer.scene.set_background([1.0, 1.0, 1.0, 1.0])
    renderer.scene.view.set_post_processing(False)
    pm = R.MaterialRecord()
    pm.shader = "defaultUnlit"
    pm.point_size = 6.0
    renderer.scene.add_geometry("markers", pc, pm)
    lm = R.MaterialRecord()
    lm.shader = "unlitLine"
    lm.line_width = 2.0
    renderer.scene.add_geometry("lines", line_set, lm)
    if plane_ply:
        tm = R.MaterialRecord()
        tm.shader = "defaultLitTransparency"
        tm.base_color = [*COLOUR_PLANE, 0.25]
        renderer.scene.add_geometry("plane", o3d.io.read_triangle_mesh(plane_ply), tm)
    pts = np.asarray(pc.points) if len(pc.points) else np.zeros((1, 3))
    centre = pts.mean(axis=0)
    extent = max(float(np.ptp(pts, axis=0).max()), 10.0)
    # Look from behind the left camera's side (camera frame: -z toward the cameras, -y up).
    eye = centre + np.array([0.0, -0.8, -1.6]) * extent * 1.6
    renderer.setup_camera(40.0, centre, eye, [0.0, -1.0, 0.0])
    img = renderer.render_to_image()
    with atomic_path(Path(png)) as tmp:
        if not o3d.io.write_image(str(tmp), img):
            print(f"{png}: open3d could not write the image", file=sys.stderr)
            return 2
    return 0


def _show_window(o3d: Any, pc: Any, line_set: Any, plane: BendingPlane | None, title: str) -> None:
    """Open the interactive open3d viewer (blocks until the user closes it)."""
    geoms: list[dict[str, Any]] = [
        {"name": "markers", "geometry": pc},
        {"name": "centrelines and cameras", "geometry": line_set},
    ]
    if plane is not None:
        mat = o3d.visualization.rendering.MaterialRecord()
        mat.shader = "defaultLitTransparency"
        mat.base_color = [*COLOUR_PLANE, 0.25]
        geoms.append(
            {"name": "bending plane", "geometry": _plane_mesh(o3d, plane), "material": mat}
        )
    try:
        o3d.visualization.draw(
            geoms, title=title[:120], point_size=6, show_skybox=False, bg_color=(1.0, 1.0, 1.0, 1.0)
        )
    except Exception as exc:  # GLFW/Filament raise RuntimeError or worse when the display is bad
        raise GtkitError(
            f"cannot open an open3d window ({str(exc).splitlines()[0] if str(exc) else exc}); "
            "the files are written, use --no-show"
        ) from None


# --------------------------------------------------------------------------------------------
# the overlay of one frame pair


def find_pair(frames_dir: str | os.PathLike[str], frame_id: str | int) -> tuple[Path, Path]:
    """Paths of the left and right image of ``frame_id`` in ``frames_dir/left|right``.

    ``frame_id`` matches a file stem exactly or, for integer stems, by value (``150`` finds
    ``000150.png``). The right path is returned even when that file is missing (the analysis
    then reports ``missing_right_image``).

    Raises:
        InputError: no ``left/`` folder, or no left image of that frame.
    """
    root = Path(frames_dir)
    left_dir, right_dir = root / "left", root / "right"
    if not left_dir.is_dir():
        raise InputError(
            f"{root}: no left/ folder of frames (pass the folder holding left/ and right/ "
            "with --frames-dir DIR)"
        )
    want = str(frame_id)
    candidates = sorted(p for p in left_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    match = [p for p in candidates if p.stem == want]
    if not match and want.isdigit():
        match = [p for p in candidates if p.stem.isdigit() and int(p.stem) == int(want)]
    if not match:
        raise InputError(f"{left_dir}: no image of frame {want!r}")
    left = match[0]
    right = right_dir / left.name
    if not right.exists():
        alt = (
            [
                p
                for p in sorted(right_dir.glob(f"{left.stem}.*"))
                if p.suffix.lower() in IMAGE_SUFFIXES
            ]
            if right_dir.is_dir()
            else []
        )
        right = alt[0] if alt else right
    return left, right


def overlay_frame(
    frames_dir: str | os.PathLike[str],
    frame_id: str | int,
    *,
    calib: Any,
    markers_path: str | os.PathLike[str] | None = None,
    out_png: str | os.PathLike[str],
    params: Any = None,
    inspect_params: InspectParams | None = None,
) -> Path:
    """Draw one stereo pair as the extraction saw it (PNG).

    Runs :func:`gtkit.extraction.pipeline.analyze_pair` on the pair and draws, on both images (full view
    above, zoom on the markers below): every detected blob, the chain's blobs with their order
    numbers (1 = base), the other view's markers as epipolar curves (through the lens
    distortion, see :func:`epipolar_curves`), the triangulated 3-D points reprojected with
    :meth:`StereoCalib.project`, outliers boxed, and the frame's status and reason in the title.

    Args:
        frames_dir: folder holding ``left/`` and ``right/`` images.
        frame_id: frame name (file stem) or number.
        calib: :class:`~gtkit.camera.StereoCalib` or path to ``stereo.yaml``.
        markers_path: optional ``markers.parquet``; when given, its 3-D points of this frame
            (what the dataset holds) are reprojected and its recorded status is shown beside
            the fresh analysis'.
        out_png: the PNG to write.
        params: :class:`gtkit.extraction.pipeline.ExtractParams` for the analysis (None: defaults).
        inspect_params: drawing parameters.
    Returns:
        ``out_png`` as a Path.
    """
    from ..camera import load_stereo

    if not hasattr(calib, "project"):
        calib = load_stereo(calib)
    left_path, right_path = find_pair(frames_dir, frame_id)
    try:
        from ..extraction.pipeline import analyze_pair
    except ImportError as exc:
        raise GtkitError(f"the extraction engine is not available ({exc})") from None
    analysis = analyze_pair(left_path, right_path, calib, params)
    frame = str(getattr(analysis, "frame", "") or left_path.stem)
    recorded = None
    markers = getattr(analysis, "markers", None)
    if markers_path is not None:
        shapes = read_shapes(markers_path)
        ft = frames_path(markers_path)
        if ft.is_file():
            recorded = next((i for i in read_frames_table(ft) if i.frame == frame), None)
        if frame in shapes:
            s = shapes[frame]
            markers = {
                "marker": s.markers,
                "x": s.points[:, 0],
                "y": s.points[:, 1],
                "z": s.points[:, 2],
                "status": np.where(s.substituted, "substituted", "ok").astype(object),
            }
        elif recorded is not None and recorded.status == "rejected":
            markers = None
    left_img = _read_image(left_path)
    right_img = _read_image(right_path)
    return draw_overlay(
        left_img,
        right_img,
        analysis,
        calib,
        out_png,
        markers=markers,
        recorded=recorded,
        frame=frame,
        names=(left_path.name, right_path.name),
        params=inspect_params,
    )


def _read_image(path: Path) -> np.ndarray | None:
    """BGR image, or None when the file is missing or does not decode (drawn as a note)."""
    import cv2

    if not path.is_file():
        return None
    from ..camera import imread

    img = imread(path, cv2.IMREAD_COLOR)
    return img


def draw_overlay(
    left_img: np.ndarray | None,
    right_img: np.ndarray | None,
    analysis: Any,
    calib: Any,
    out_png: str | os.PathLike[str],
    *,
    markers: dict[str, np.ndarray] | None = None,
    recorded: FrameInfo | None = None,
    frame: str | None = None,
    names: tuple[str, str] = ("left", "right"),
    params: InspectParams | None = None,
) -> Path:
    """Draw the overlay PNG from images and a :class:`gtkit.extraction.pipeline.PairAnalysis`.

    Args:
        left_img, right_img: ``(H, W, 3)`` uint8 BGR (or ``(H, W)`` gray), None when the file is
            missing or unreadable (that panel then says so).
        analysis: object with ``status``, ``reason``, ``blobs_left`` / ``blobs_right`` ``(B, 2)``
            px, ``chain_left`` / ``chain_right`` ``(N,)`` int (index into the blobs, -1 =
            none), ``outliers`` (1-based markers) and ``markers`` (dict of columns or None).
        calib: :class:`~gtkit.camera.StereoCalib`.
        out_png: PNG path. markers: 3-D points to reproject (columns ``marker, x, y, z, status``
            in mm); defaults to ``analysis.markers``. recorded: the frame-table row, if any.
    Returns:
        ``out_png`` as a Path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    params = params or InspectParams()
    out_png = Path(out_png)
    if markers is None:
        markers = getattr(analysis, "markers", None)
    status = str(getattr(analysis, "status", "?"))
    reason = str(getattr(analysis, "reason", "") or "")
    frame = frame or str(getattr(analysis, "frame", ""))
    outliers = {int(k) for k in (getattr(analysis, "outliers", None) or [])}
    views = []
    for which, img, other in (("left", left_img, "right"), ("right", right_img, "left")):
        blobs = _as_xy(getattr(analysis, f"blobs_{which}", None))
        chain = np.asarray(
            getattr(analysis, f"chain_{which}", None)
            if getattr(analysis, f"chain_{which}", None) is not None
            else [],
            dtype=int,
        )
        chain_xy = np.full((len(chain), 2), np.nan)
        has = (chain >= 0) & (chain < len(blobs))
        chain_xy[has] = blobs[chain[has]]
        views.append(
            {"which": which, "img": img, "blobs": blobs, "chain": chain_xy, "other": other}
        )
    # Epipolar curves of each view's chain drawn in the other view.
    for k, view in enumerate(views):
        src = views[1 - k]
        view["epi"] = (
            epipolar_curves(
                calib, src["chain"], src=src["which"], n_samples=params.epipolar_samples
            )
            if len(src["chain"])
            else []
        )
    reproj_sub: np.ndarray | None = None
    if markers is not None and len(np.asarray(markers["x"])):
        xyz = np.c_[
            np.asarray(markers["x"], float),
            np.asarray(markers["y"], float),
            np.asarray(markers["z"], float),
        ]
        reproj_sub = np.asarray(markers["status"]).astype(str) == "substituted"
        mk = np.asarray(markers.get("marker", np.arange(1, len(xyz) + 1)), dtype=int)
        for view in views:
            view["reproj"] = calib.project(xyz, view["which"])
            view["reproj_marker"] = mk
    palette = np.asarray(plt.get_cmap("tab10")(np.arange(10)))[:, :3]

    fig, axes = plt.subplots(
        2, 2, figsize=(15, 11.2), dpi=params.dpi, gridspec_kw={"height_ratios": [1, 1.25]}
    )
    w, h = calib.image_size
    for col, view in enumerate(views):
        roi = _roi(view, (w, h), params.roi_margin_px)
        for row in (0, 1):
            ax = axes[row, col]
            zoom = row == 1
            img = view["img"]
            if img is None:
                ax.set_facecolor((0.35, 0.35, 0.35))
                ax.text(
                    0.5,
                    0.96,
                    f"{names[col]}: image missing or unreadable",
                    color="white",
                    ha="center",
                    va="top",
                    transform=ax.transAxes,
                    fontsize=11,
                    bbox={"facecolor": (0.6, 0.1, 0.1), "edgecolor": "none", "alpha": 0.85},
                )
            else:
                rgb = img[..., ::-1] if img.ndim == 3 else img
                ax.imshow(
                    rgb,
                    cmap="gray" if img.ndim == 2 else None,
                    interpolation="nearest" if zoom else "antialiased",
                )
            for m, curve in enumerate(view["epi"]):
                if len(curve):
                    ax.plot(curve[:, 0], curve[:, 1], color=palette[m % 10], lw=0.6, alpha=0.7)
            b = view["blobs"]
            if len(b):
                ax.scatter(
                    b[:, 0],
                    b[:, 1],
                    s=60 if zoom else 14,
                    facecolors="none",
                    edgecolors="cyan",
                    linewidths=0.8,
                )
            ch = view["chain"]
            label_at = _label_positions(ch, 0.03 * (roi[2] - roi[0]))
            for m, (u, vv) in enumerate(ch):
                if not np.isfinite(u):
                    continue
                ax.plot(u, vv, "o", ms=2.5 if zoom else 1.2, color=palette[m % 10])
                if zoom:
                    ax.text(
                        *label_at[m],
                        str(m + 1),
                        color=palette[m % 10],
                        fontsize=params.label_fontsize,
                        fontweight="bold",
                        ha="center",
                        va="center",
                        clip_on=True,
                    )
                if (m + 1) in outliers:
                    ax.add_patch(
                        Rectangle(
                            (u - 7, vv - 7), 14, 14, fill=False, edgecolor=COLOUR_OUTLIER, lw=1.2
                        )
                    )
            if "reproj" in view:
                r = view["reproj"]
                ok = ~reproj_sub
                ax.plot(r[ok, 0], r[ok, 1], "x", color="yellow", ms=5 if zoom else 2.5, mew=0.9)
                if reproj_sub.any():
                    ax.plot(
                        r[reproj_sub, 0],
                        r[reproj_sub, 1],
                        "x",
                        color=COLOUR_SUBSTITUTED,
                        ms=8 if zoom else 4,
                        mew=1.6,
                    )
                    if zoom:
                        for (u, vv), m in zip(
                            r[reproj_sub], view["reproj_marker"][reproj_sub], strict=True
                        ):
                            # Opposite side from the chain label of the same marker.
                            j = int(m) - 1
                            near = 0 <= j < len(label_at) and np.all(np.isfinite(label_at[j]))
                            lu, lv = (2 * np.array([u, vv]) - label_at[j]) if near else (u, vv)
                            ax.text(
                                lu,
                                lv,
                                f"{m}*",
                                ha="center",
                                va="center",
                                color=COLOUR_SUBSTITUTED,
                                fontsize=params.label_fontsize + 1,
                                fontweight="bold",
                            )
            if zoom:
                ax.set_xlim(roi[0], roi[2])
                ax.set_ylim(roi[3], roi[1])
                ax.set_title(
                    f"{view['which']}: zoom" + _residual_note(view, reproj_sub), fontsize=9
                )
            else:
                ax.set_xlim(-0.5, w - 0.5)
                ax.set_ylim(h - 0.5, -0.5)
                ax.add_patch(
                    Rectangle(
                        (roi[0], roi[1]),
                        roi[2] - roi[0],
                        roi[3] - roi[1],
                        fill=False,
                        edgecolor="white",
                        lw=0.8,
                        ls="--",
                    )
                )
                n_b = len(view["blobs"])
                n_c = int(np.isfinite(view["chain"][:, 0]).sum()) if len(view["chain"]) else 0
                ax.set_title(
                    f"{view['which']} ({names[col]}): {n_b} blobs, {n_c} in the chain", fontsize=9
                )
            ax.tick_params(labelsize=7)

    head = f"frame {frame}: {status}" + (f" ({reason})" if reason else "")
    if outliers:
        head += f"; outlier marker(s) {', '.join(str(k) for k in sorted(outliers))}"
    if reproj_sub is not None and reproj_sub.any():
        head += f"; substituted marker(s) {', '.join(str(k) for k in view['reproj_marker'][reproj_sub])}"
    if recorded is not None:
        rec = recorded.status + (f" ({recorded.reason})" if recorded.reason else "")
        head += f"  |  markers.frames.parquet: {rec}"
    if reproj_sub is None:
        head += "  |  no 3-D points to reproject"
    fig.suptitle(head, fontsize=11)
    handles = [
        Line2D([], [], ls="", marker="o", mfc="none", mec="cyan", label="detected blob"),
        Line2D(
            [],
            [],
            ls="",
            marker="o",
            color=palette[0],
            ms=4,
            label="chain blob with its order number (1 = base)",
        ),
        Line2D([], [], ls="", marker="x", color="gold", mew=1.5, label="reprojected 3-D point"),
        Line2D(
            [],
            [],
            ls="",
            marker="x",
            color=COLOUR_SUBSTITUTED,
            mew=1.6,
            label="substituted marker (reprojected, k*)",
        ),
        Line2D([], [], ls="", marker="s", mfc="none", mec=COLOUR_OUTLIER, label="outlier"),
        Line2D(
            [],
            [],
            color=palette[0],
            lw=0.8,
            label="epipolar curve of the other view's marker (same colour)",
        ),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.subplots_adjust(left=0.04, right=0.99, top=0.94, bottom=0.07, wspace=0.08, hspace=0.12)
    _save_fig(fig, out_png)
    plt.close(fig)
    return out_png


def _as_xy(a: Any) -> np.ndarray:
    if a is None:
        return np.zeros((0, 2))
    arr = np.asarray(a, dtype=np.float64)
    return arr.reshape(-1, 2) if arr.size else np.zeros((0, 2))


def _roi(view: dict[str, Any], size: tuple[int, int], margin: float) -> tuple[float, ...]:
    """Zoom window around the chain, reprojections (or all blobs), with the panel's aspect."""
    parts = [view["chain"]]
    if "reproj" in view:
        parts.append(view["reproj"])
    pts = (
        np.vstack([p for p in parts if len(p)]) if any(len(p) for p in parts) else np.zeros((0, 2))
    )
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        pts = view["blobs"]
    w, h = size
    if not len(pts):
        return (-0.5, -0.5, w - 0.5, h - 0.5)
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    # Keep the image aspect so the zoom panel is filled without stretching pixels.
    aspect = w / h
    if half[0] < half[1] * aspect:
        half[0] = half[1] * aspect
    else:
        half[1] = half[0] / aspect
    return (centre[0] - half[0], centre[1] - half[1], centre[0] + half[0], centre[1] + half[1])


def _residual_note(view: dict[str, Any], reproj_sub: np.ndarray | None) -> str:
    """``, reprojection RMS x px`` over markers seen in this view and triangulated (not substituted)."""
    if "reproj" not in view or not len(view["chain"]) or reproj_sub is None:
        return ""
    n = min(len(view["chain"]), len(view["reproj"]))
    d = np.linalg.norm(view["chain"][:n] - view["reproj"][:n], axis=1)
    d = d[~reproj_sub[:n] & np.isfinite(d)]
    return (
        f", reprojection RMS {np.sqrt(np.mean(d**2)):.2f} px over {len(d)} markers"
        if len(d)
        else ""
    )


def _label_positions(chain: np.ndarray, offset: float) -> np.ndarray:
    """Where to print each chain blob's order number: ``offset`` px off the chain, on the side
    of its local normal, so that labels of markers 10 px apart do not cover the markers."""
    pos = np.array(chain, dtype=np.float64, copy=True)
    ok = np.all(np.isfinite(pos), axis=1)
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        pos[ok] += [offset, -offset]
        return pos
    pts = pos[idx]
    tangent = np.gradient(pts, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = np.divide(tangent, norm, out=np.zeros_like(tangent), where=norm > 0)
    normal = np.c_[tangent[:, 1], -tangent[:, 0]]
    pos[idx] = pts + offset * normal
    return pos
