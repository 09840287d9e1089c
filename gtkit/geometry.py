"""Geometry shared by the stages: the bending plane, the tip angle, camera frusta, epipolar curves.

Conventions (left camera frame, mm; see :mod:`gtkit.camera`): x right, y down, z forward.

* :class:`BendingPlane` is the one plane type: the training table's ``plane = true`` shapes, its
  tip angle, ``gtkit inspect``'s 3-D view and in-plane panel and the Rerun recording all use
  :func:`fit_bending_plane`, so they agree on the normal and the in-plane axes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError, InputError


@dataclass(frozen=True, eq=False)
class BendingPlane:
    """A total-least-squares plane through 3-D points (mm, left camera frame).

    Attributes:
        origin: ``(3,)`` mm, the centroid of the fitted points.
        normal: ``(3,)`` unit normal, oriented along +z of the camera (away from it), so the sign
            never flips between runs or between the table and the viewer.
        axes: ``(2, 3)`` in-plane unit axes (u, v): u = the camera's x projected into the plane,
            v = normal x u, so for a plane facing the camera (u, v) ~ (x, y).
        rms_mm, max_mm: RMS and largest out-of-plane distance of the fitted points, mm.
        corners: ``(4, 3)`` mm, the quad spanning the points in (u, v) plus the fit's margin
            (for drawing).
    """

    origin: np.ndarray
    normal: np.ndarray
    axes: np.ndarray
    rms_mm: float
    max_mm: float
    corners: np.ndarray

    def coords(self, points: np.ndarray) -> np.ndarray:
        """In-plane coordinates ``(..., 2)`` mm of ``(..., 3)`` points (relative to ``origin``)."""
        return (np.asarray(points, dtype=np.float64) - self.origin) @ self.axes.T


def fit_bending_plane(
    points: np.ndarray, *, min_aspect: float = 1e-9, margin_mm: float = 3.0
) -> BendingPlane:
    """Fit the bending plane to ``(..., 3)`` points (mm; non-finite rows are ignored).

    The plane through the centroid whose normal is the right singular vector of the smallest
    singular value minimises the sum of squared orthogonal distances (total least squares;
    Shakarji 1998, "Least-squares fitting algorithms of the NIST algorithm testing system").

    Args:
        min_aspect: smallest ratio ``s2 / s1`` of the second to the first singular value for
            which the points span a plane (a straight CDM spans a line); the viewer asks 0.01.
        margin_mm: margin of :attr:`BendingPlane.corners` around the points, mm.

    Raises:
        InputError: fewer than 3 finite points, or the points are (nearly) collinear.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = P[np.isfinite(P).all(axis=1)]
    if P.shape[0] < 3:
        raise InputError("bending plane: need at least 3 points")
    origin = P.mean(axis=0)
    _, s, vt = np.linalg.svd(P - origin, full_matrices=False)
    if s[1] <= min_aspect * max(s[0], 1e-300):
        raise InputError("bending plane: points are collinear")
    n = vt[2]
    if n[2] < 0:
        n = -n
    ex = np.array([1.0, 0.0, 0.0])
    u = ex - (ex @ n) * n
    if np.linalg.norm(u) < 1e-6:  # plane seen edge-on along x: fall back to the main direction
        u = vt[0] - (vt[0] @ n) * n
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    axes = np.stack([u, v])
    r = (P - origin) @ n
    uv = (P - origin) @ axes.T
    lo, hi = uv.min(axis=0) - margin_mm, uv.max(axis=0) + margin_mm
    corners = np.array(
        [
            origin + a * u + b * v
            for a, b in ((lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1]))
        ]
    )
    return BendingPlane(
        origin, n, axes, float(np.sqrt(np.mean(r**2))), float(np.abs(r).max()), corners
    )


def tip_angle_deg(points: np.ndarray, n_fit: int = 3, *, base: str = "frame") -> np.ndarray:
    """Tip angle of each shape: signed angle from the base direction to the tip direction (deg).

    Args:
        points: ``(N, K, 2)`` in-plane marker coordinates (mm), base first.
        n_fit: markers in each line fit (the first ``n_fit`` and the last ``n_fit``); a fit over
            more markers averages their localisation noise (the slope error of a line fit falls
            as n^-1.5) but measures the direction further from the tip.
        base: ``frame`` = the base direction of each frame; ``run`` = the median over all frames
            (the base is clamped, so this removes the base fit's noise at the cost of the small
            rotation of the first segments).

    Returns:
        ``(N,)`` deg; the sign follows the in-plane axes (counter-clockwise from u to v positive).
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 2 or P.shape[1] < 2:
        raise InputError(f"tip_angle_deg: need (N, K, 2) points, got {P.shape}")
    if base not in ("frame", "run"):
        raise ConfigError(f"tip_angle_deg: base must be 'frame' or 'run', got {base!r}")
    n_fit = int(min(max(n_fit, 2), P.shape[1]))
    d0 = _direction(P[:, :n_fit])
    if base == "run":
        m = np.median(d0, axis=0)
        d0 = np.broadcast_to(m / np.linalg.norm(m), d0.shape)
    d1 = _direction(P[:, -n_fit:])
    cross = d0[:, 0] * d1[:, 1] - d0[:, 1] * d1[:, 0]
    dot = (d0 * d1).sum(axis=1)
    return np.degrees(np.arctan2(cross, dot))


def _direction(seg: np.ndarray) -> np.ndarray:
    """Principal direction of ``(N, n, 2)`` point runs, oriented first -> last point."""
    c = seg - seg.mean(axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    d = vt[:, 0, :]
    flip = ((seg[:, -1] - seg[:, 0]) * d).sum(axis=1) < 0
    d[flip] *= -1.0
    return d


def camera_frustum(calib: Any, which: str, depth_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Frustum of one camera in the left camera frame.

    The four image corners are undistorted (so a barrel lens gets its true, wider field) and
    cast to the plane ``z_cam = depth_mm``; the right camera sits at ``C = -R^T T`` with axes
    ``R^T``.

    Returns:
        ``(vertices (6, 3) mm, edges (9, 2) int)``: vertex 0 is the optical centre, 1-4 the
        corners (top-left, top-right, bottom-right, bottom-left), 5 marks the image top (a
        tick above the top edge) so the view shows which way is up.
    """
    import cv2

    K, D, R, T = calib.camera(which)
    w, h = calib.image_size
    px = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    norm = cv2.undistortPoints(px.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    corners_cam = np.c_[norm, np.ones(4)] * depth_mm
    top_mid = 0.5 * (corners_cam[0] + corners_cam[1])
    tick = top_mid + np.array([0.0, -0.15 * np.linalg.norm(corners_cam[0] - corners_cam[3]), 0.0])
    verts_cam = np.vstack([np.zeros(3), corners_cam, tick])
    # X_cam = R X_left + T  =>  X_left = R^T (X_cam - T)
    verts = (verts_cam - T) @ R
    edges = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1], [1, 5]])
    edges = np.vstack([edges, [[5, 2]]])
    return verts, edges


def epipolar_curves(
    calib: Any, points_px: np.ndarray, *, src: str, n_samples: int = 120
) -> list[np.ndarray]:
    """Epipolar curves, in the other (distorted) image, of points seen in view ``src``.

    With lens distortion an epipolar *line* exists only in undistorted pixels: each point is
    undistorted, its line is ``l = F^T u_r`` in the left image (``l = F u_l`` in the right;
    Hartley & Zisserman, *Multiple View Geometry*, 2nd ed., sec. 9.2), clipped to the part of
    the undistorted plane that the image covers, sampled, and redistorted through the full
    lens model of the other camera, so the curve passes through the true correspondence.

    Args:
        calib: :class:`~gtkit.camera.StereoCalib`.
        points_px: ``(N, 2)`` px in the original (distorted) ``src`` image; NaN rows allowed.
        src: ``"left"`` or ``"right"``: the view the points come from.
        n_samples: points per curve.
    Returns:
        ``N`` arrays of ``(n_samples, 2)`` px in the other image (empty ``(0, 2)`` for a NaN
        point or a line that misses the image).
    """
    import cv2

    if src not in ("left", "right"):
        raise ValueError(f"src must be 'left' or 'right', got {src!r}")
    dst = "right" if src == "left" else "left"
    K_s, D_s, _, _ = calib.camera(src)
    K_d, D_d, _, _ = calib.camera(dst)
    F = calib.fundamental()  # u_r^T F u_l = 0, undistorted px
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    good = np.all(np.isfinite(pts), axis=1)
    und = np.full_like(pts, np.nan)
    if good.any():
        und[good] = cv2.undistortPoints(pts[good].reshape(-1, 1, 2), K_s, D_s, P=K_s).reshape(-1, 2)
    lines = np.c_[und, np.ones(len(und))] @ (F if src == "left" else F.T).T
    box = _undistorted_box(calib, dst)
    w, h = calib.image_size
    out: list[np.ndarray] = []
    for ok, line in zip(good, lines, strict=True):
        seg = _clip_line(line, box) if ok else None
        if seg is None:
            out.append(np.zeros((0, 2)))
            continue
        t = np.linspace(0.0, 1.0, n_samples)[:, None]
        samples = seg[0] + t * (seg[1] - seg[0])
        # Redistort: undistorted px -> normalised rays -> the lens model of the other camera.
        rays = np.c_[(samples - K_d[:2, 2]) / np.diag(K_d)[:2], np.ones(n_samples)]
        rays[:, 0] -= K_d[0, 1] * rays[:, 1] / K_d[0, 0]  # skew, zero for most calibrations
        uv, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K_d, D_d)
        uv = uv.reshape(-1, 2)
        inside = (
            (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
        )
        uv[~inside] = np.nan  # breaks the drawn polyline outside the image
        out.append(uv)
    return out


def _undistorted_box(calib: Any, which: str) -> tuple[float, float, float, float]:
    """Bounding box (u0, v0, u1, v1) of the image border in undistorted px of ``which``."""
    import cv2

    K, D, _, _ = calib.camera(which)
    w, h = calib.image_size
    t = np.linspace(0.0, 1.0, 65)
    border = np.vstack(
        [
            np.c_[t * (w - 1), np.zeros_like(t)],
            np.c_[t * (w - 1), np.full_like(t, h - 1)],
            np.c_[np.zeros_like(t), t * (h - 1)],
            np.c_[np.full_like(t, w - 1), t * (h - 1)],
        ]
    )
    und = cv2.undistortPoints(border.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)
    return (
        float(und[:, 0].min()),
        float(und[:, 1].min()),
        float(und[:, 0].max()),
        float(und[:, 1].max()),
    )


def _clip_line(line: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray | None:
    """The segment of ``a u + b v + c = 0`` inside ``box``, ``(2, 2)`` px, or None."""
    a, b, c = line
    u0, v0, u1, v1 = box
    hits = []
    if abs(b) > 1e-12:
        for u in (u0, u1):
            v = -(a * u + c) / b
            if v0 <= v <= v1:
                hits.append((u, v))
    if abs(a) > 1e-12:
        for v in (v0, v1):
            u = -(b * v + c) / a
            if u0 <= u <= u1:
                hits.append((u, v))
    if len(hits) < 2:
        return None
    hits_arr = np.unique(np.round(np.array(hits), 9), axis=0)
    if len(hits_arr) < 2:
        return None
    # The two hits farthest apart span the segment (a corner can be hit twice).
    d = np.linalg.norm(hits_arr[:, None] - hits_arr[None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return hits_arr[[i, j]]
