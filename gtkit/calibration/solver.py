"""The solver: per-camera and stereo fits, robust reject-and-refit, pose consistency."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import StereoCalib
from ..errors import CalibrationError
from .detection import _grid_candidates
from .options import BoardLike, CalibrateOptions
from .results import CalibrationResult, SkippedView, ViewResult

# --------------------------------------------------------------------------------------------
# Robust rejection
# --------------------------------------------------------------------------------------------


def robust_threshold(errors: np.ndarray, k: float = 3.0, floor_ratio: float = 2.0) -> float:
    """Error above which a view is an outlier: ``max(median + k*1.4826*MAD, floor_ratio*median)``.

    The median and the MAD (scaled by 1.4826 to estimate a Gaussian sigma) are not moved by the
    outliers themselves, unlike mean + k*std, which one bad view inflates enough to hide itself.

    Args:
        errors: ``(n,)`` per-view RMS errors, px (NaN ignored).
    Returns:
        The threshold, px.
    """
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return math.inf
    med = float(np.median(e))
    mad = float(np.median(np.abs(e - med))) * 1.4826
    return max(med + k * mad, floor_ratio * med)


def _select_rejections(scores: Sequence[tuple[int, float, float]], budget: int) -> list[int]:
    # scores: (view index, error, threshold). Worst relative excess first, within the budget.
    over = [(e / thr, i) for i, e, thr in scores if e > thr]
    over.sort(key=lambda t: (-t[0], t[1]))
    return [i for _, i in over[: max(budget, 0)]]


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _mono(
    obj: list[np.ndarray],
    img: list[np.ndarray],
    size: tuple[int, int],
    flags: int,
    K0: np.ndarray | None = None,
    D0: np.ndarray | None = None,
) -> tuple[float, np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray], np.ndarray]:
    import cv2

    if K0 is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, D, rv, tv, _, _, per = cv2.calibrateCameraExtended(
        [o.astype(np.float32) for o in obj],
        [p.astype(np.float32).reshape(-1, 1, 2) for p in img],
        size,
        None if K0 is None else K0.copy(),
        None if D0 is None else D0.copy(),
        flags=flags,
        criteria=crit,
    )
    # OpenCV 5 may return up to 14 coefficients; keep the model's own (5, or 8 for rational)
    # so that every later call and the YAML agree on one model.
    n_coef = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
    D = D.reshape(-1)[:n_coef].copy()
    return float(rms), K, D, list(rv), list(tv), per.reshape(-1)


def _view_rms(
    obj: np.ndarray,
    img: np.ndarray,
    K: np.ndarray,
    D: np.ndarray,
    rvec: np.ndarray,
    tvec: np.ndarray,
) -> float:
    import cv2

    proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, D)
    d = proj.reshape(-1, 2) - img.reshape(-1, 2)
    return float(np.sqrt((d**2).sum(axis=1).mean()))


def _solve_pose(
    obj: np.ndarray, img: np.ndarray, K: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    ok, rvec, tvec = cv2.solvePnP(
        obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, D, flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok:  # pragma: no cover - iterative PnP on a full board does not fail in practice
        raise CalibrationError("solvePnP failed on a board view")
    return rvec, tvec


@dataclass
class _Pair:
    view: ViewResult
    obj: np.ndarray  # (n, 3) mm, corners seen in both views
    left: np.ndarray  # (n, 2) px
    right: np.ndarray  # (n, 2) px
    grid_right: np.ndarray | None  # (rows, cols, 2) full right grid for flip fixes (chessboard)


def _check_min(
    work: list[_Pair], opts: CalibrateOptions, root: Path, skipped: list[SkippedView], stage: str
) -> None:
    n = sum(1 for w in work if w.view.used)
    if n < opts.min_pairs:
        rejected = [w.view for w in work if not w.view.used]
        detail = []
        if skipped:
            detail.append(
                f"{len(skipped)} skipped: "
                + ", ".join(f"{s.name} ({s.reason})" for s in skipped[:6])
                + (" ..." if len(skipped) > 6 else "")
            )
        if rejected:
            detail.append(
                f"{len(rejected)} rejected: "
                + ", ".join(f"{v.name} ({v.reason})" for v in rejected[:6])
            )
        raise CalibrationError(
            f"{root}: only {n} usable pairs {stage}, need at least {opts.min_pairs}"
            + (f" ({'; '.join(detail)})" if detail else "")
        )


def _solve(
    work: list[_Pair],
    size: tuple[int, int],
    spec: BoardLike,
    opts: CalibrateOptions,
    root: Path,
    skipped: list[SkippedView],
) -> CalibrationResult:
    import cv2

    flags = opts.calib_flags()
    budget = int(math.floor(opts.reject_max_fraction * len(work)))
    _check_min(work, opts, root, skipped, "with a detected board")

    def active() -> list[_Pair]:
        return [w for w in work if w.view.used]

    def fit_mono() -> tuple[Any, ...]:
        cur = active()
        obj = [w.obj for w in cur]
        rl, K1, D1, rvl, _, el = _mono(obj, [w.left for w in cur], size, flags)
        rr, K2, D2, rvr, _, er = _mono(obj, [w.right for w in cur], size, flags)
        for w, a, b in zip(cur, el, er, strict=True):
            w.view.error_left, w.view.error_right = float(a), float(b)
        return cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er

    # Stage 1: per-camera calibration; pose consistency (flip fix) until every pair agrees.
    cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er = fit_mono()
    for _ in range(3):
        if not _fix_orientation(cur, spec, opts, K2, D2, rvl, rvr):
            break
        _check_min(work, opts, root, skipped, "after the pose-consistency check")
        cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er = fit_mono()

    # Robust rejection on the per-camera errors, with a refit after each round.
    for _ in range(opts.reject_rounds):
        thr_l = robust_threshold(el, opts.reject_k, opts.reject_floor_ratio)
        thr_r = robust_threshold(er, opts.reject_k, opts.reject_floor_ratio)
        # A pair is as bad as its worse camera, measured against that camera's threshold.
        scores = [
            (i, max(a / thr_l, b / thr_r), 1.0) for i, (a, b) in enumerate(zip(el, er, strict=True))
        ]
        idx = _select_rejections(scores, budget)
        if not idx:
            break
        for i in idx:
            side, e, t = (
                ("left", el[i], thr_l)
                if el[i] / thr_l >= er[i] / thr_r
                else ("right", er[i], thr_r)
            )
            cur[i].view.used = False
            cur[
                i
            ].view.reason = f"{side} error {e:.3f} px > {t:.3f} px (median + {opts.reject_k:g} MAD)"
        budget -= len(idx)
        _check_min(work, opts, root, skipped, "after rejecting outlier views")
        cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er = fit_mono()

    # Stage 2: stereo calibration with intrinsics fixed, the same rejection on its errors.
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for round_ in range(opts.reject_rounds + 1):
        obj = [w.obj.astype(np.float32) for w in cur]
        L = [w.left.astype(np.float32).reshape(-1, 1, 2) for w in cur]
        Rt = [w.right.astype(np.float32).reshape(-1, 1, 2) for w in cur]
        rs, _, _, _, _, R, T, E, F, rvs, tvs, pv = cv2.stereoCalibrateExtended(
            obj,
            L,
            Rt,
            K1,
            D1,
            K2,
            D2,
            size,
            None,
            None,
            # The model flags too: without CALIB_RATIONAL_MODEL, OpenCV ignores k4..k6 here.
            flags=flags | cv2.CALIB_FIX_INTRINSIC,
            criteria=crit,
        )
        pv = pv.reshape(-1, 2)
        for w, e in zip(cur, pv, strict=True):
            w.view.error_stereo = e.astype(np.float64).copy()
        es = np.sqrt((pv**2).mean(axis=1))
        thr = robust_threshold(es, opts.reject_k, opts.reject_floor_ratio)
        idx = _select_rejections([(i, float(e), thr) for i, e in enumerate(es)], budget)
        if not idx or round_ == opts.reject_rounds:
            break
        for i in idx:
            cur[i].view.used = False
            cur[
                i
            ].view.reason = (
                f"stereo error {es[i]:.3f} px > {thr:.3f} px (median + {opts.reject_k:g} MAD)"
            )
        budget -= len(idx)
        _check_min(work, opts, root, skipped, "after rejecting outlier views")
        cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er = fit_mono()

    # Stage 3: optional joint refinement of everything, started from the staged solution.
    if opts.refine:
        rs, K1, D1, K2, D2, R, T, E, F, rvs, tvs, pv = cv2.stereoCalibrateExtended(
            obj,
            L,
            Rt,
            K1.copy(),
            D1.copy(),
            K2.copy(),
            D2.copy(),
            size,
            R.copy(),
            T.copy(),
            flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS,
            criteria=crit,
        )
        pv = pv.reshape(-1, 2)
        for w, e in zip(cur, pv, strict=True):
            w.view.error_stereo = e.astype(np.float64).copy()
        # Per-camera errors with the refined intrinsics (each camera's own best board pose).
        sq_l, sq_r, n_pts = 0.0, 0.0, 0
        for w in cur:
            pl = _solve_pose(w.obj, w.left, K1, D1)
            pr = _solve_pose(w.obj, w.right, K2, D2)
            w.view.error_left = _view_rms(w.obj, w.left, K1, D1, *pl)
            w.view.error_right = _view_rms(w.obj, w.right, K2, D2, *pr)
            sq_l += w.view.error_left**2 * len(w.obj)
            sq_r += w.view.error_right**2 * len(w.obj)
            n_pts += len(w.obj)
        rl, rr = math.sqrt(sq_l / n_pts), math.sqrt(sq_r / n_pts)

    n_coef = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
    D1, D2 = D1.reshape(-1)[:n_coef].copy(), D2.reshape(-1)[:n_coef].copy()
    R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(
        # No CALIB_ZERO_DISPARITY: a close-range, toed-in rig (the bench: 300 mm, f ~ 2400 px)
        # has ~750 px of disparity at the working distance, and forcing equal principal points
        # would push the scene out of one rectified image. Free principal points keep it in view.
        K1,
        D1,
        K2,
        D2,
        size,
        R,
        T,
        flags=0,
        alpha=0,
    )
    poses = np.zeros((len(cur), 4, 4))
    for i, (rv, tv) in enumerate(zip(rvs, tvs, strict=True)):
        poses[i, :3, :3] = _rodrigues(rv)
        poses[i, :3, 3] = np.asarray(tv).reshape(3)
        poses[i, 3, 3] = 1.0
    used = [w.view for w in cur]
    rejected = [w.view for w in work if not w.view.used]
    extras: dict[str, Any] = {
        "E": E,
        "F": F,
        "R1": R1,
        "R2": R2,
        "P1": P1,
        "P2": P2,
        "Q": Q,
        "roi_left": np.asarray(roi1, dtype=np.float64),
        "roi_right": np.asarray(roi2, dtype=np.float64),
        "rms_left": float(rl),
        "rms_right": float(rr),
        "rms_stereo": float(rs),
        "dist_model": opts.dist + ("+tangential" if opts.tangential else ""),
        "refined": int(opts.refine),
        "board": spec.to_dict(),
        "view_names": [v.name for v in used],
        "view_error_left": np.array([v.error_left for v in used]),
        "view_error_right": np.array([v.error_right for v in used]),
        "view_error_stereo": np.array([v.error_stereo for v in used]).reshape(-1, 2),
        "rejected_views": [v.name for v in rejected],
        "rejected_reasons": [v.reason for v in rejected],
        "skipped_views": [s.name for s in skipped],
        "skipped_reasons": [s.reason for s in skipped],
    }
    calib = StereoCalib(
        image_size=size, K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=np.asarray(T).reshape(3), extras=extras
    )
    corners = {w.view.name: (w.obj, w.left, w.right) for w in work}
    return CalibrationResult(
        calib=calib,
        rms_left=float(rl),
        rms_right=float(rr),
        rms_stereo=float(rs),
        views=[w.view for w in work],
        skipped=skipped,
        board=spec,
        options=opts,
        board_poses=poses,
        corners=corners,
    )


def _fix_orientation(
    cur: list[_Pair],
    spec: BoardLike,
    opts: CalibrateOptions,
    K2: np.ndarray,
    D2: np.ndarray,
    rvl: list[np.ndarray],
    rvr: list[np.ndarray],
) -> bool:
    """Make every pair's left and right corner orders agree; True if anything changed.

    With a rigid rig, ``R_rel = R_right_board @ R_left_board^T`` is the same for every pair. A
    pair whose right corners are in a rotated order shows up as a ``R_rel`` off by 180° (or 90°)
    from the consensus; its right grid is re-ordered to the symmetry that agrees, or the pair is
    rejected when none does. ChArUco ids make the order unique, so only chessboards are fixed.
    """
    n = len(cur)
    if n < 3:
        return False
    rel = [_rodrigues(r) @ _rodrigues(lv).T for lv, r in zip(rvl, rvr, strict=True)]
    tol = opts.pose_tolerance_deg
    agree = np.array(
        [[_rotation_angle_deg(rel[i], rel[j]) < tol for j in range(n)] for i in range(n)]
    )
    counts = agree.sum(axis=1)
    ref = int(np.argmax(counts))  # first of the largest agreeing group: deterministic
    if counts[ref] == n:
        return False
    changed = False
    Rl_ref = rel[ref]
    for i in np.flatnonzero(~agree[ref]):
        w = cur[i]
        fixed = False
        if w.grid_right is not None:
            for note, g in _grid_candidates(w.grid_right)[1:]:
                pts = g.reshape(-1, 2)
                rv, _ = _solve_pose(w.obj, pts, K2, D2)
                if _rotation_angle_deg(_rodrigues(rv) @ _rodrigues(rvl[i]).T, Rl_ref) < tol:
                    w.right = pts
                    w.grid_right = g
                    w.view.reordered = f"right {note} to match the left view"
                    fixed = True
                    break
        if not fixed:
            w.view.used = False
            w.view.reason = f"left->right rotation disagrees with the other pairs by > {tol:g}°"
        changed = True
    return changed
