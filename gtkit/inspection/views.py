"""Rendering the 3-D scene: the matplotlib PNG (byte-stable, no GPU), open3d's offscreen
renderer in a child process (killed after a timeout) and the interactive window."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import GtkitError
from ..geometry import BendingPlane, camera_frustum
from ..io import atomic_path
from .frames import FrameShape
from .params import (
    COLOUR_GHOST,
    COLOUR_LEFT_CAMERA,
    COLOUR_PLANE,
    COLOUR_RIGHT_CAMERA,
    COLOUR_SUBSTITUTED,
    InspectParams,
)
from .plyfiles import _plane_mesh


def _frame_colours(n: int) -> np.ndarray:
    """``(n, 3)`` colours along the frame order (viridis, the yellow end cut for white paper)."""
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    t = np.linspace(0.0, 0.85, n) if n > 1 else np.zeros(1)
    return np.asarray(cmap(t))[:, :3]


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


# Long (182 lines) on purpose: one figure of three panels (rig, close-up, in-plane); to split next (issue 12).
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
        "import sys; from gtkit.inspection.views import _render_open3d_child as r; "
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
