"""The overlay of one stereo pair: detected blobs, the chain's order numbers, epipolar curves
of the other view's markers and the reprojected 3-D points (``gtkit inspect --frame``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import GtkitError, InputError
from ..formats.markers import (
    FrameInfo,
    frames_path,
    read_frames_table,
)
from ..geometry import epipolar_curves
from .frames import read_shapes
from .params import COLOUR_OUTLIER, COLOUR_SUBSTITUTED, IMAGE_SUFFIXES, InspectParams
from .views import _save_fig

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
        params: :class:`gtkit.extraction.params.ExtractParams` for the analysis (None: defaults).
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
                "source": np.where(s.one_view, "one_view", "").astype(object),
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


# Long (251 lines) on purpose: one figure: the two views and their zoomed panels, drawn in order; to split next (issue 12).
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
    # seen whole in one view only, placed on its ray: not triangulated either
    one_view: np.ndarray | None = None
    if markers is not None and len(np.asarray(markers["x"])):
        xyz = np.c_[
            np.asarray(markers["x"], float),
            np.asarray(markers["y"], float),
            np.asarray(markers["z"], float),
        ]
        reproj_sub = np.asarray(markers["status"]).astype(str) == "substituted"
        if "source" in markers:
            one_view = np.asarray(markers["source"]).astype(str) == "one_view"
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
                    f"{view['which']}: zoom"
                    + _residual_note(
                        view,
                        reproj_sub
                        if one_view is None or reproj_sub is None
                        else reproj_sub | one_view,
                    ),
                    fontsize=9,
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
    if one_view is not None and one_view.any():
        head += (
            f"; seen in one view only: {', '.join(str(k) for k in view['reproj_marker'][one_view])}"
        )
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
    """``, reprojection RMS x px`` over markers seen in this view and triangulated (not
    substituted, not placed from one view: ``reproj_sub`` marks those)."""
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
