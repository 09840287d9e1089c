"""The calibration report a person looks at: a table and three PNGs beside ``stereo.yaml``.

For ``OUT/stereo.yaml`` it writes ``OUT/stereo_report.md`` (per-view errors, rejected and
skipped views with the reason), ``stereo_errors.png`` (bar chart of per-view errors, left and
right), ``stereo_poses.png`` (3-D board poses relative to the camera frusta) and
``stereo_rectified.png`` (a rectified pair with horizontal lines: in a good calibration each
corner lies on the same row in both images).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..camera import imread
from ..io import atomic_path, write_text_atomic

if TYPE_CHECKING:
    from .results import CalibrationResult

_PNG_META = {"Software": None}  # no matplotlib version in the file: same inputs, same bytes


def report_paths(out_yaml: Path) -> dict[str, Path]:
    """Where the report files go for a given YAML path."""
    stem = out_yaml.with_suffix("")
    return {
        "table": Path(f"{stem}_report.md"),
        "errors": Path(f"{stem}_errors.png"),
        "poses": Path(f"{stem}_poses.png"),
        "rectified": Path(f"{stem}_rectified.png"),
    }


def write_report(result: CalibrationResult, out_yaml: Path) -> list[Path]:
    """Write the table and the PNGs next to ``out_yaml``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    paths = report_paths(Path(out_yaml))
    rect = _plot_rectified(result, paths["rectified"])
    write_text_atomic(paths["table"], _table(result, Path(out_yaml), paths, rect))
    _plot_errors(result, paths["errors"])
    _plot_poses(result, paths["poses"])
    return [paths[k] for k in ("table", "errors", "poses", "rectified")]


def rectified_row_error(result: CalibrationResult) -> tuple[float, float]:
    """Vertical disparity of the used corners after rectification, px: ``(rms, max)``.

    Zero for a perfect calibration (epipolar lines are image rows); a direct check of R, T and
    the distortion models together.
    """
    import cv2

    c = result.calib
    R1, R2, P1, P2 = (c.extras[k] for k in ("R1", "R2", "P1", "P2"))
    dv = []
    for v in result.used:
        _, left, right = result.corners[v.name]
        ul = cv2.undistortPoints(left.reshape(-1, 1, 2), c.K1, c.D1, R=R1, P=P1).reshape(-1, 2)
        ur = cv2.undistortPoints(right.reshape(-1, 1, 2), c.K2, c.D2, R=R2, P=P2).reshape(-1, 2)
        dv.append(ul[:, 1] - ur[:, 1])
    d = np.concatenate(dv) if dv else np.zeros(1)
    return float(np.sqrt(np.mean(d**2))), float(np.max(np.abs(d)))


def _fmt(x: float) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.3f}"


def _table(
    result: CalibrationResult, out_yaml: Path, paths: dict[str, Path], rect: dict[str, Any]
) -> str:
    c = result.calib
    b = result.board.to_dict()
    board = ", ".join(f"{k}={v}" for k, v in b.items())
    lines = [
        f"# Stereo calibration report: {out_yaml.name}",
        "",
        f"- board: {board}",
        f"- image size: {c.image_size[0]} x {c.image_size[1]} px; distortion model: "
        f"{c.extras.get('dist_model', '')}; joint refinement: {'yes' if result.options.refine else 'no'}",
        f"- pairs: {len(result.used)} used, {len(result.rejected)} rejected, {len(result.skipped)} skipped",
        f"- RMS reprojection error: left {result.rms_left:.3f} px, right {result.rms_right:.3f} px, "
        f"stereo {result.rms_stereo:.3f} px",
        f"- baseline {c.baseline_mm:.3f} mm; left->right rotation "
        f"{math.degrees(np.arccos(np.clip((np.trace(c.R) - 1) / 2, -1, 1))):.3f}°",
        f"- rectified row error over used corners: RMS {rect['rms']:.3f} px, max {rect['max']:.3f} px",
        f"- K1: fx {c.K1[0, 0]:.2f}, fy {c.K1[1, 1]:.2f}, cx {c.K1[0, 2]:.2f}, cy {c.K1[1, 2]:.2f} px; "
        f"D1: {', '.join(f'{d:.5f}' for d in c.D1)}",
        f"- K2: fx {c.K2[0, 0]:.2f}, fy {c.K2[1, 1]:.2f}, cx {c.K2[0, 2]:.2f}, cy {c.K2[1, 2]:.2f} px; "
        f"D2: {', '.join(f'{d:.5f}' for d in c.D2)}",
        "",
        f"Plots: [{paths['errors'].name}]({paths['errors'].name}), "
        f"[{paths['poses'].name}]({paths['poses'].name}), "
        f"[{paths['rectified'].name}]({paths['rectified'].name}) (pair {rect['name']})",
        "",
        "## Per-view errors (px)",
        "",
        "| view | left | right | stereo L | stereo R | corners | subpix half-window L/R (px) | status | note |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for v in result.views:
        status = "used" if v.used else "rejected"
        note = "; ".join(x for x in (v.reason, v.reordered) if x)
        lines.append(
            f"| {v.name} | {_fmt(v.error_left)} | {_fmt(v.error_right)} | {_fmt(v.error_stereo[0])} | "
            f"{_fmt(v.error_stereo[1])} | {v.n_corners} | {v.window_px[0]:.0f} / {v.window_px[1]:.0f} | "
            f"{status} | {note} |"
        )
    if result.skipped:
        lines += ["", "## Skipped inputs", "", "| name | reason | files |", "|---|---|---|"]
        for s in result.skipped:
            lines.append(f"| {s.name} | {s.reason} | {', '.join(s.files)} |")
    lines += [
        "",
        "Rejection rule: a view is rejected when its error exceeds max(median + "
        f"{result.options.reject_k:g} x 1.4826 x MAD, {result.options.reject_floor_ratio:g} x median) "
        "of all views, per camera and then on the stereo fit; the calibration is refitted after "
        "each round (docs/calibrate.md).",
        "",
    ]
    return "\n".join(lines)


def _save(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, metadata=_PNG_META)
    plt.close(fig)


def _plot_errors(result: CalibrationResult, path: Path) -> None:
    import matplotlib.pyplot as plt

    views = result.views
    n = len(views)
    x = np.arange(n)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * n + 2), 4.0))
    el = np.array([v.error_left for v in views])
    er = np.array([v.error_right for v in views])
    used = np.array([v.used for v in views])
    wbar = 0.38
    ax.bar(x[used] - wbar / 2, el[used], wbar, color="tab:blue", label="left")
    ax.bar(x[used] + wbar / 2, er[used], wbar, color="tab:orange", label="right")
    if (~used).any():
        ax.bar(
            x[~used] - wbar / 2,
            np.nan_to_num(el[~used]),
            wbar,
            color="tab:blue",
            alpha=0.35,
            hatch="//",
            edgecolor="k",
        )
        ax.bar(
            x[~used] + wbar / 2,
            np.nan_to_num(er[~used]),
            wbar,
            color="tab:orange",
            alpha=0.35,
            hatch="//",
            edgecolor="k",
            label="rejected",
        )
    ax.axhline(
        result.rms_left, color="tab:blue", ls="--", lw=1, label=f"RMS left {result.rms_left:.3f} px"
    )
    ax.axhline(
        result.rms_right,
        color="tab:orange",
        ls="--",
        lw=1,
        label=f"RMS right {result.rms_right:.3f} px",
    )
    ax.set_xticks(x, [v.name for v in views], rotation=60 if n > 12 else 0, fontsize=8)
    ax.set_xlabel("view")
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_title(f"Per-view errors ({len(result.used)} used, {len(result.rejected)} rejected)")
    top = np.nanmax(np.r_[el, er, result.rms_left, result.rms_right])
    ax.set_ylim(0, 1.3 * top)  # headroom so the legend never hides a bar
    ax.legend(fontsize=8, loc="upper center", ncol=5, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def _frustum(K: np.ndarray, size: tuple[int, int], depth: float) -> np.ndarray:
    w, h = size
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    rays = np.c_[
        (corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)
    ]
    return rays * depth  # (4, 3) in the camera frame


def _plot_poses(result: CalibrationResult, path: Path) -> None:
    import matplotlib.pyplot as plt

    c = result.calib
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    b = result.board
    s = b.square_mm
    # Board outline: the outer squares' border, one square beyond the inner corners.
    outline = np.array(
        [
            [-s, -s, 0],
            [b.cols * s, -s, 0],
            [b.cols * s, b.rows * s, 0],
            [-s, b.rows * s, 0],
            [-s, -s, 0],
        ]
    )
    depths = result.board_poses[:, 2, 3] if len(result.board_poses) else np.array([100.0])
    fdepth = 0.25 * float(np.median(depths))

    # Plot in a frame with z (depth) drawn upward-away: (x, z, -y) so the cameras look "into" the plot.
    def to_plot(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return p[..., 0], p[..., 2], -p[..., 1]

    cmap = plt.get_cmap("viridis")
    used = result.used
    for i, (pose, v) in enumerate(zip(result.board_poses, used, strict=True)):
        pts = outline @ pose[:3, :3].T + pose[:3, 3]
        col = cmap(i / max(len(used) - 1, 1))
        ax.plot(*to_plot(pts), color=col, lw=1.2)
        centre = pts[:4].mean(axis=0)
        ax.text(*to_plot(centre), v.name, fontsize=6, color=col)
    for name, K, Rc, Tc, colr in (
        ("left", c.K1, np.eye(3), np.zeros(3), "tab:blue"),
        ("right", c.K2, c.R, c.T, "tab:orange"),
    ):
        centre = -Rc.T @ Tc
        fr = (_frustum(K, c.image_size, fdepth) - Tc) @ Rc  # camera -> left frame: R^T (x - T)
        for k in range(4):
            seg = np.vstack([centre, fr[k]])
            ax.plot(*to_plot(seg), color=colr, lw=1)
        ax.plot(*to_plot(np.vstack([fr, fr[:1]])), color=colr, lw=1.5, label=f"{name} camera")
    allpts = np.vstack(
        [outline @ p[:3, :3].T + p[:3, 3] for p in result.board_poses]
        + [np.zeros((1, 3)), (-c.R.T @ c.T)[None]]
    )
    X, Z, Y = to_plot(allpts)
    mid = np.array([X.mean(), Z.mean(), Y.mean()])
    half = 0.5 * max(np.ptp(X), np.ptp(Z), np.ptp(Y))
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z, depth (mm)")
    ax.set_zlabel("-y (mm)")
    ax.set_title(f"Board poses in the left camera frame ({len(used)} views)")
    ax.view_init(elev=20, azim=-60)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    _save(fig, path)


def _plot_rectified(result: CalibrationResult, path: Path) -> dict[str, Any]:
    import cv2
    import matplotlib.pyplot as plt

    c = result.calib
    rms, mx = rectified_row_error(result)
    used = result.used
    # The pair with the most typical stereo error shows what a user should expect.
    errs = np.array([np.sqrt(np.mean(v.error_stereo**2)) for v in used])
    v = used[int(np.argsort(errs)[len(errs) // 2])]
    R1, R2, P1, P2 = (c.extras[k] for k in ("R1", "R2", "P1", "P2"))
    imgs = []
    for img_path, K, D, Rr, P in ((v.left, c.K1, c.D1, R1, P1), (v.right, c.K2, c.D2, R2, P2)):
        gray = imread(img_path, cv2.IMREAD_GRAYSCALE)
        m1, m2 = cv2.initUndistortRectifyMap(K, D, Rr, P, c.image_size, cv2.CV_32FC1)
        imgs.append(cv2.remap(gray, m1, m2, cv2.INTER_LINEAR))
    _, left, right = result.corners[v.name]
    ul = cv2.undistortPoints(left.reshape(-1, 1, 2), c.K1, c.D1, R=R1, P=P1).reshape(-1, 2)
    ur = cv2.undistortPoints(right.reshape(-1, 1, 2), c.K2, c.D2, R=R2, P=P2).reshape(-1, 2)
    w, h = c.image_size
    fig, axes = plt.subplots(1, 2, figsize=(12, 12 * h / (2 * w) + 0.8))
    for ax, im, pts, title in (
        (axes[0], imgs[0], ul, "left, rectified"),
        (axes[1], imgs[1], ur, "right, rectified"),
    ):
        ax.imshow(im, cmap="gray", vmin=0, vmax=255)
        for y in np.linspace(0, h, 17)[1:-1]:
            ax.axhline(y, color="lime", lw=0.6, alpha=0.8)
        ax.plot(pts[:, 0], pts[:, 1], "r+", ms=4, mew=0.8)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    fig.suptitle(
        f"pair {v.name}: rectified row error over all used corners RMS {rms:.3f} px, max {mx:.3f} px",
        fontsize=10,
    )
    fig.tight_layout()
    _save(fig, path)
    return {"rms": rms, "max": mx, "name": v.name}
