"""The solver: per-camera and stereo fits, robust reject-and-refit, pose consistency."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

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


# The stopping rule of every OpenCV fit here: 100 iterations or a 1e-12 change.
def _criteria() -> tuple[int, int, float]:
    import cv2

    return (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass
class _MonoFit:
    """Both cameras calibrated alone (Zhang) on the pairs in use; index i = ``pairs[i]``."""

    pairs: list[_Pair]
    rms_left: float  # px
    K1: np.ndarray
    D1: np.ndarray
    rvecs_left: list[np.ndarray]  # board rotation per pair in the left camera
    errors_left: np.ndarray  # (n,) px, per-view RMS
    rms_right: float
    K2: np.ndarray
    D2: np.ndarray
    rvecs_right: list[np.ndarray]
    errors_right: np.ndarray


@dataclass
class _StereoFit:
    """The stereo solution on ``mono.pairs`` (intrinsics from ``mono``, or refined jointly)."""

    mono: _MonoFit
    rms: float  # px
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray  # mm
    E: np.ndarray
    F: np.ndarray
    rvecs: list[np.ndarray]  # board pose per pair in the left camera
    tvecs: list[np.ndarray]
    per_view: np.ndarray  # (n, 2) px, RMS error left and right per pair
    rms_left: float  # px, per-camera RMS going into the YAML
    rms_right: float
    obj: list[np.ndarray]  # the fit's inputs, float32 (the joint refinement reuses them)
    left: list[np.ndarray]
    right: list[np.ndarray]

    @property
    def pairs(self) -> list[_Pair]:
        return self.mono.pairs


def _fit_mono(work: list[_Pair], size: tuple[int, int], flags: int) -> _MonoFit:
    """Calibrate each camera on the pairs still in use; stores the per-view errors."""
    cur = [w for w in work if w.view.used]
    obj = [w.obj for w in cur]
    rl, K1, D1, rvl, _, el = _mono(obj, [w.left for w in cur], size, flags)
    rr, K2, D2, rvr, _, er = _mono(obj, [w.right for w in cur], size, flags)
    for w, a, b in zip(cur, el, er, strict=True):
        w.view.error_left, w.view.error_right = float(a), float(b)
    return _MonoFit(cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er)


def _fit_stereo(mono: _MonoFit, size: tuple[int, int], flags: int) -> _StereoFit:
    """Stereo calibration with the intrinsics of ``mono`` fixed; stores the per-view errors."""
    import cv2

    cur = mono.pairs
    obj = [w.obj.astype(np.float32) for w in cur]
    L = [w.left.astype(np.float32).reshape(-1, 1, 2) for w in cur]
    Rt = [w.right.astype(np.float32).reshape(-1, 1, 2) for w in cur]
    rs, _, _, _, _, R, T, E, F, rvs, tvs, pv = cv2.stereoCalibrateExtended(
        obj,
        L,
        Rt,
        mono.K1,
        mono.D1,
        mono.K2,
        mono.D2,
        size,
        None,
        None,
        # The model flags too: without CALIB_RATIONAL_MODEL, OpenCV ignores k4..k6 here.
        flags=flags | cv2.CALIB_FIX_INTRINSIC,
        criteria=_criteria(),
    )
    pv = pv.reshape(-1, 2)
    for w, e in zip(cur, pv, strict=True):
        w.view.error_stereo = e.astype(np.float64).copy()
    return _StereoFit(
        mono, rs, mono.K1, mono.D1, mono.K2, mono.D2, R, T, E, F, rvs, tvs, pv,
        mono.rms_left, mono.rms_right, obj, L, Rt,
    )  # fmt: skip


def _refine_jointly(fit: _StereoFit, size: tuple[int, int], flags: int) -> _StereoFit:
    """All parameters refined together, started from the staged solution ``fit``.

    The per-camera errors are then recomputed with the refined intrinsics (each camera's own
    best board pose, by PnP), so ``rms_left``/``rms_right`` describe the refined cameras.
    """
    import cv2

    rs, K1, D1, K2, D2, R, T, E, F, rvs, tvs, pv = cv2.stereoCalibrateExtended(
        fit.obj,
        fit.left,
        fit.right,
        fit.K1.copy(),
        fit.D1.copy(),
        fit.K2.copy(),
        fit.D2.copy(),
        size,
        fit.R.copy(),
        fit.T.copy(),
        flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS,
        criteria=_criteria(),
    )
    pv = pv.reshape(-1, 2)
    cur = fit.pairs
    for w, e in zip(cur, pv, strict=True):
        w.view.error_stereo = e.astype(np.float64).copy()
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
    return _StereoFit(
        fit.mono, rs, K1, D1, K2, D2, R, T, E, F, rvs, tvs, pv, rl, rr,
        fit.obj, fit.left, fit.right,
    )  # fmt: skip


# What a round of rejection looks at: (view index, error, threshold) per view, and the reason
# written on view i when it is rejected.
_Scores = tuple[list[tuple[int, float, float]], Callable[[int], str]]
_Fit = TypeVar("_Fit", _MonoFit, _StereoFit)


@dataclass
class _Rejection:
    """The reject-and-refit rounds, shared by the per-camera and the stereo stage.

    ``budget`` (the most views still allowed to be rejected) is common to both stages, so
    ``reject_max_fraction`` bounds the total.
    """

    work: list[_Pair]
    opts: CalibrateOptions
    root: Path
    skipped: list[SkippedView]
    budget: int

    def check(self, stage: str) -> None:
        _check_min(self.work, self.opts, self.root, self.skipped, stage)

    def run(self, fit: _Fit, score: Callable[[_Fit], _Scores], refit: Callable[[], _Fit]) -> _Fit:
        """Up to ``reject_rounds`` times: reject the views over threshold, then refit."""
        for _ in range(self.opts.reject_rounds):
            scores, reason = score(fit)
            idx = _select_rejections(scores, self.budget)
            if not idx:
                break
            for i in idx:
                view = fit.pairs[i].view
                view.used = False
                view.reason = reason(i)
            self.budget -= len(idx)
            self.check("after rejecting outlier views")
            fit = refit()
        return fit


def _mono_scores(fit: _MonoFit, opts: CalibrateOptions) -> _Scores:
    el, er = fit.errors_left, fit.errors_right
    thr_l = robust_threshold(el, opts.reject_k, opts.reject_floor_ratio)
    thr_r = robust_threshold(er, opts.reject_k, opts.reject_floor_ratio)
    # A pair is as bad as its worse camera, measured against that camera's threshold.
    scores = [
        (i, max(a / thr_l, b / thr_r), 1.0) for i, (a, b) in enumerate(zip(el, er, strict=True))
    ]

    def reason(i: int) -> str:
        side, e, t = (
            ("left", el[i], thr_l) if el[i] / thr_l >= er[i] / thr_r else ("right", er[i], thr_r)
        )
        return f"{side} error {e:.3f} px > {t:.3f} px (median + {opts.reject_k:g} MAD)"

    return scores, reason


def _stereo_scores(fit: _StereoFit, opts: CalibrateOptions) -> _Scores:
    es = np.sqrt((fit.per_view**2).mean(axis=1))
    thr = robust_threshold(es, opts.reject_k, opts.reject_floor_ratio)

    def reason(i: int) -> str:
        return f"stereo error {es[i]:.3f} px > {thr:.3f} px (median + {opts.reject_k:g} MAD)"

    return [(i, float(e), thr) for i, e in enumerate(es)], reason


def _solve(
    work: list[_Pair],
    size: tuple[int, int],
    spec: BoardLike,
    opts: CalibrateOptions,
    root: Path,
    skipped: list[SkippedView],
) -> CalibrationResult:
    """Per-camera fits, pose consistency, rejection, stereo fit, rejection, refinement."""
    flags = opts.calib_flags()
    rejection = _Rejection(
        work, opts, root, skipped, int(math.floor(opts.reject_max_fraction * len(work)))
    )
    rejection.check("with a detected board")

    def refit_mono() -> _MonoFit:
        return _fit_mono(work, size, flags)

    def refit_stereo() -> _StereoFit:
        return _fit_stereo(refit_mono(), size, flags)

    # Stage 1: per-camera calibration; pose consistency (flip fix) until every pair agrees.
    mono = refit_mono()
    for _ in range(3):
        if not _fix_orientation(
            mono.pairs, spec, opts, mono.K2, mono.D2, mono.rvecs_left, mono.rvecs_right
        ):
            break
        rejection.check("after the pose-consistency check")
        mono = refit_mono()
    mono = rejection.run(mono, lambda f: _mono_scores(f, opts), refit_mono)

    # Stage 2: stereo calibration with intrinsics fixed, the same rejection on its errors
    # (each refit re-calibrates both cameras first, on the views left).
    fit = rejection.run(
        _fit_stereo(mono, size, flags), lambda f: _stereo_scores(f, opts), refit_stereo
    )

    # Stage 3: optional joint refinement of everything, started from the staged solution.
    if opts.refine:
        fit = _refine_jointly(fit, size, flags)
    return _result(fit, work, size, spec, opts, skipped, flags)


def _result(
    fit: _StereoFit,
    work: list[_Pair],
    size: tuple[int, int],
    spec: BoardLike,
    opts: CalibrateOptions,
    skipped: list[SkippedView],
    flags: int,
) -> CalibrationResult:
    """Rectification (Bouguet) and the result with every documented YAML extra."""
    import cv2

    n_coef = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
    D1, D2 = fit.D1.reshape(-1)[:n_coef].copy(), fit.D2.reshape(-1)[:n_coef].copy()
    K1, K2, R, T = fit.K1, fit.K2, fit.R, fit.T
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
    poses = np.zeros((len(fit.pairs), 4, 4))
    for i, (rv, tv) in enumerate(zip(fit.rvecs, fit.tvecs, strict=True)):
        poses[i, :3, :3] = _rodrigues(rv)
        poses[i, :3, 3] = np.asarray(tv).reshape(3)
        poses[i, 3, 3] = 1.0
    used = [w.view for w in fit.pairs]
    rejected = [w.view for w in work if not w.view.used]
    rl, rr, rs = fit.rms_left, fit.rms_right, fit.rms
    extras: dict[str, Any] = {
        "E": fit.E,
        "F": fit.F,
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
