"""Pairing camera frames with FBG samples, and estimating the clock offset between the two logs.

Conventions: ``clock_offset_s`` is *FBG clock − camera clock* for the same instant, so a frame
logged at camera time ``t`` corresponds to FBG time ``t + clock_offset_s``. ``dt`` of a pair is
``t_fbg(sample) − (t + clock_offset_s)``, the residual timing error of the pair (s).

Pairing is vectorised with :func:`numpy.searchsorted` over the valid FBG timestamps (which
:func:`gtkit.fbg.processing.read_fbg_csv` guarantees are strictly increasing): O((N + M) log M), no loop per
frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import from_mapping
from ..errors import ConfigError, InputError

__all__ = [
    "PairingParams",
    "PairResult",
    "pair_times",
    "OffsetParams",
    "OffsetEstimate",
    "estimate_clock_offset",
    "pool_offsets",
]

DROP_NO_TIME = "camera_time_missing"
DROP_NO_SAMPLE = "no_fbg_within_tolerance"
DROP_GAP = "fbg_gap"
#: drop reason per code of ``PairResult.reason_code`` (0 = kept)
DROP_REASONS = ("", DROP_NO_TIME, DROP_NO_SAMPLE, DROP_GAP)


@dataclass(frozen=True)
class PairingParams:
    """How frames get FBG features.

    Attributes:
        method: ``nearest`` (the paper: the sample nearest in time) or ``interpolate`` (linear
            between the two valid samples around the frame's time).
        tolerance_s: nearest: the sample must lie within this of the frame (s; 10 ms = one
            period at 100 Hz).
        clock_offset_s: FBG clock − camera clock (s); see the module docstring.
        max_span_s: interpolate: the two neighbours may be at most this far apart (s);
            0 = ``2.5 * tolerance_s`` (one lost sample at 100 Hz, 20 ms plus jitter, is bridged;
            a real gap is not).
    """

    method: str = "nearest"
    tolerance_s: float = 0.010
    clock_offset_s: float = 0.0
    max_span_s: float = 0.0

    def __post_init__(self) -> None:
        if self.method not in ("nearest", "interpolate"):
            raise ConfigError(
                f"PairingParams: method must be 'nearest' or 'interpolate', got {self.method!r}"
            )
        if not self.tolerance_s > 0:
            raise ConfigError(f"PairingParams: tolerance_s must be > 0, got {self.tolerance_s}")
        if self.max_span_s < 0:
            raise ConfigError(f"PairingParams: max_span_s must be >= 0, got {self.max_span_s}")

    @property
    def span_s(self) -> float:
        """The effective interpolation span limit (s)."""
        return self.max_span_s if self.max_span_s > 0 else 2.5 * self.tolerance_s

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "pairing") -> PairingParams:
        """Build from a dict (TOML table); unknown keys raise :class:`ConfigError`."""
        return from_mapping(cls, data, where)


@dataclass(frozen=True, eq=False)
class PairResult:
    """The pairing of N frames with M FBG samples.

    Attributes:
        keep: ``(N,)`` bool, frame paired.
        index: ``(N,)`` int64, the nearest valid FBG sample (index into the full log), -1 if dropped.
        lo, hi: ``(N,)`` int64, interpolation neighbours (``lo == hi == index`` for nearest).
        weight: ``(N,)`` float64, value = ``(1 - w) * v[lo] + w * v[hi]``.
        dt: ``(N,)`` float64 s, nearest sample's time − (frame time + offset); NaN if dropped.
        reason_code: ``(N,)`` int8 index into :data:`DROP_REASONS` (0 = kept).
        method: ``nearest`` or ``interpolate``.
    """

    keep: np.ndarray
    index: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    weight: np.ndarray
    dt: np.ndarray
    reason_code: np.ndarray
    method: str

    @property
    def reason(self) -> np.ndarray:
        """``(N,)`` str, why each frame was dropped ("" if kept)."""
        return np.asarray(DROP_REASONS)[self.reason_code]

    @property
    def n_frames(self) -> int:
        """N."""
        return int(self.keep.size)

    @property
    def n_paired(self) -> int:
        """Frames that got features."""
        return int(self.keep.sum())

    @property
    def n_dropped(self) -> int:
        """Frames without an FBG sample in tolerance (or without a time)."""
        return self.n_frames - self.n_paired

    @property
    def drop_counts(self) -> dict[str, int]:
        """Reason -> number of dropped frames (only reasons that occurred, sorted)."""
        n = np.bincount(self.reason_code, minlength=len(DROP_REASONS))
        return {
            DROP_REASONS[i]: int(n[i])
            for i in sorted(range(1, len(DROP_REASONS)), key=DROP_REASONS.__getitem__)
            if n[i]
        }

    @property
    def mean_abs_dt_s(self) -> float:
        """Mean |dt| over paired frames (s); NaN if none."""
        d = np.abs(self.dt[self.keep])
        return float(d.mean()) if d.size else float("nan")

    @property
    def max_abs_dt_s(self) -> float:
        """Max |dt| over paired frames (s); NaN if none."""
        d = np.abs(self.dt[self.keep])
        return float(d.max()) if d.size else float("nan")

    def apply(self, values: np.ndarray) -> np.ndarray:
        """Values at the paired frames: ``values (M, ...)`` per FBG sample -> ``(n_paired, ...)``."""
        v = np.asarray(values)
        lo, hi = self.lo[self.keep], self.hi[self.keep]
        if self.method == "nearest":
            return v[lo]
        w = self.weight[self.keep].reshape((-1,) + (1,) * (v.ndim - 1))
        return (1.0 - w) * v[lo] + w * v[hi]

    def summary(self) -> dict[str, Any]:
        """JSON-friendly counts and timing (s)."""
        return {
            "method": self.method,
            "n_frames": self.n_frames,
            "n_paired": self.n_paired,
            "n_dropped": self.n_dropped,
            "drop_counts": self.drop_counts,
            "mean_abs_dt_s": self.mean_abs_dt_s,
            "max_abs_dt_s": self.max_abs_dt_s,
        }


# Long (92 lines) on purpose: one vectorised pass over both clocks; splitting it would pass eight arrays between the parts.
def pair_times(
    t_cam: np.ndarray,
    t_fbg: np.ndarray,
    params: PairingParams = PairingParams(),
    *,
    valid: np.ndarray | None = None,
    gap_before: np.ndarray | None = None,
) -> PairResult:
    """Pair camera frames with FBG samples.

    Args:
        t_cam: ``(N,)`` frame times (s, camera clock); NaN frames are dropped.
        t_fbg: ``(M,)`` FBG sample times (s, FBG clock).
        params: method, tolerance, clock offset.
        valid: ``(M,)`` bool, usable samples (``FbgLog.valid``); default all.
        gap_before: ``(M,)`` bool, sample follows a logged gap (``FbgFlag.GAP``); interpolation
            never bridges it.

    Returns:
        :class:`PairResult`; use :meth:`PairResult.apply` to gather the features.

    Raises:
        InputError: the valid FBG times are not strictly increasing.
    """
    tq = np.asarray(t_cam, dtype=np.float64).reshape(-1) + params.clock_offset_s
    tf_all = np.asarray(t_fbg, dtype=np.float64).reshape(-1)
    ok = (
        np.isfinite(tf_all)
        if valid is None
        else (np.asarray(valid, dtype=bool) & np.isfinite(tf_all))
    )
    vidx = np.flatnonzero(ok)
    tf = tf_all[vidx]
    if tf.size > 1 and not np.all(np.diff(tf) > 0):
        raise InputError(
            "FBG timestamps are not strictly increasing among valid samples; read the log with "
            "gtkit.fbg.processing.read_fbg_csv so out-of-order samples are flagged"
        )
    n = tq.size
    keep = np.zeros(n, dtype=bool)
    index = np.full(n, -1, dtype=np.int64)
    lo_out = np.full(n, -1, dtype=np.int64)
    hi_out = np.full(n, -1, dtype=np.int64)
    weight = np.zeros(n)
    dt = np.full(n, np.nan)
    reason = np.zeros(n, dtype=np.int8)
    has_t = np.isfinite(tq)
    reason[~has_t] = DROP_REASONS.index(DROP_NO_TIME)
    if tf.size == 0:
        reason[has_t] = DROP_REASONS.index(DROP_NO_SAMPLE)
        return PairResult(keep, index, lo_out, hi_out, weight, dt, reason, params.method)

    # i = first valid sample at or after the frame; candidates i - 1 and i.
    i = np.searchsorted(tf, tq, side="left")
    left = np.clip(i - 1, 0, tf.size - 1)
    right = np.clip(i, 0, tf.size - 1)
    with np.errstate(invalid="ignore"):
        d_left = np.abs(tq - tf[left])
        d_right = np.abs(tf[right] - tq)
    near = np.where(d_right < d_left, right, left)  # ties go to the earlier sample
    dnear = tf[near] - tq

    if params.method == "nearest":
        with np.errstate(invalid="ignore"):
            ok_f = has_t & (np.abs(dnear) <= params.tolerance_s)
        reason[has_t & ~ok_f] = DROP_REASONS.index(DROP_NO_SAMPLE)
        lo_v = hi_v = near
        w = np.zeros(n)
    else:
        exact = has_t & (i < tf.size) & (tf[right] == tq)
        inside = has_t & (i > 0) & (i < tf.size)
        lo_v = np.where(exact, right, left)
        hi_v = right
        span = tf[hi_v] - tf[lo_v]
        gap_mask = (
            np.zeros(tf_all.size, dtype=bool)
            if gap_before is None
            else np.asarray(gap_before, bool)
        )
        bridged_gap = gap_mask[vidx[hi_v]] & ~exact
        with np.errstate(invalid="ignore"):
            ok_f = exact | (inside & (span <= params.span_s) & ~bridged_gap)
            w = np.where(exact | (span <= 0), 0.0, (tq - tf[lo_v]) / np.where(span > 0, span, 1.0))
        reason[has_t & ~ok_f & inside] = DROP_REASONS.index(DROP_GAP)
        reason[has_t & ~ok_f & ~inside] = DROP_REASONS.index(DROP_NO_SAMPLE)
    keep[:] = ok_f
    index[ok_f] = vidx[near[ok_f]]
    lo_out[ok_f] = vidx[lo_v[ok_f]]
    hi_out[ok_f] = vidx[hi_v[ok_f]]
    weight[ok_f] = w[ok_f]
    dt[ok_f] = dnear[ok_f]
    return PairResult(keep, index, lo_out, hi_out, weight, dt, reason, params.method)


# ---------------------------------------------------------------------------------------------
# clock offset


@dataclass(frozen=True)
class OffsetParams:
    """Clock-offset estimation by cross-correlation.

    Attributes:
        estimate: estimate the offset per run instead of using ``PairingParams.clock_offset_s``.
        max_offset_s: search the lag in ``[-max_offset_s, +max_offset_s]`` around the configured
            offset (s).
        step_s: lag grid step (s); 0 = the median FBG period.
        signal: the FBG bending signal: ``fit`` (the least-squares linear combination of the
            features that best explains the tip angle; the tip angle is the integral of curvature,
            which the gratings sample, so it is close to linear in the features) or ``pc1`` (first
            principal component of the features).
        min_correlation: below this peak correlation the estimate is not trusted.
        max_stderr_s: above this standard error (s) a run's estimate is not trusted.
        scope: ``recording``: one offset for all runs (the clocks of one session keep their
            offset), the inverse-variance weighted mean of the trusted per-run estimates, which
            beats any single run's marker-noise limit; ``run``: each run its own estimate.
        fit_markers: markers in the line fit of the tip direction for the tip angle (the dataset
            builder's; more markers, less noise, see :func:`gtkit.dataset.builder.tip_angle_deg`).
    """

    estimate: bool = False
    max_offset_s: float = 1.0
    step_s: float = 0.0
    signal: str = "fit"
    min_correlation: float = 0.9
    max_stderr_s: float = 0.005
    scope: str = "recording"
    fit_markers: int = 8

    def __post_init__(self) -> None:
        if self.scope not in ("recording", "run"):
            raise ConfigError(
                f"OffsetParams: scope must be 'recording' or 'run', got {self.scope!r}"
            )
        if self.fit_markers < 2:
            raise ConfigError(f"OffsetParams: fit_markers must be >= 2, got {self.fit_markers}")
        if self.signal not in ("fit", "pc1"):
            raise ConfigError(f"OffsetParams: signal must be 'fit' or 'pc1', got {self.signal!r}")
        if not self.max_offset_s > 0:
            raise ConfigError(f"OffsetParams: max_offset_s must be > 0, got {self.max_offset_s}")


@dataclass(frozen=True)
class OffsetEstimate:
    """Result of :func:`estimate_clock_offset`.

    Attributes:
        offset_s: FBG clock − camera clock (s), to use as ``PairingParams.clock_offset_s``.
        correlation: Pearson correlation of tip angle and bending signal at the peak.
        at_edge: the peak lies on the edge of the searched range (estimate unreliable).
        stderr_s: standard error of ``offset_s`` (s) under white residuals: the time-delay
            estimation bound ``sigma_r / sqrt(sum (d theta / dt)^2)``, with ``sigma_r`` the RMS of
            the tip angle around the fitted signal. Model errors that correlate with the angle
            rate (hysteresis of the shape under contact) add bias it does not include.
        n_frames: frames used.
        step_s: lag grid step (s).
    """

    offset_s: float
    correlation: float
    at_edge: bool
    stderr_s: float
    n_frames: int
    step_s: float

    def trusted(self, min_correlation: float, max_stderr_s: float = float("inf")) -> bool:
        """Peak inside the range, correlation >= ``min_correlation``, stderr <= ``max_stderr_s``."""
        return bool(
            (not self.at_edge)
            and np.isfinite(self.correlation)
            and self.correlation >= min_correlation
            and np.isfinite(self.stderr_s)
            and self.stderr_s <= max_stderr_s
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return dataclasses.asdict(self)


def estimate_clock_offset(
    t_cam: np.ndarray,
    tip_angle: np.ndarray,
    t_fbg: np.ndarray,
    features: np.ndarray,
    params: OffsetParams = OffsetParams(),
    *,
    valid: np.ndarray | None = None,
    initial_offset_s: float = 0.0,
) -> OffsetEstimate:
    """Estimate the clock offset from a bending signal and the tip angle seen by the cameras.

    For every lag τ on a grid of step h, the bending signal is linearly interpolated at the frame
    times ``t + τ`` and its Pearson correlation with the tip angle taken over the overlapping
    frames. The integer-lag maximum is refined to sub-sample precision with a parabola through it
    and its two neighbours (the standard three-point peak interpolation of a cross-correlation).
    With ``signal="fit"`` the projection of the features is fitted once at the initial offset
    and re-fitted at the first estimate, then the search is repeated.

    Args:
        t_cam: ``(N,)`` frame times, camera clock (s).
        tip_angle: ``(N,)`` tip angle from the markers (any unit; only its shape in time matters).
        t_fbg: ``(M,)`` FBG times (s).
        features: ``(M, D)`` mode-corrected features.
        params: search range, grid, bending signal.
        valid: ``(M,)`` bool, usable FBG samples.
        initial_offset_s: centre of the search (s).

    Returns:
        :class:`OffsetEstimate` (FBG clock − camera clock).

    Raises:
        InputError: too few usable frames or samples, or no bending (constant signals).
    """
    tc = np.asarray(t_cam, dtype=np.float64).reshape(-1)
    th = np.asarray(tip_angle, dtype=np.float64).reshape(-1)
    tf = np.asarray(t_fbg, dtype=np.float64).reshape(-1)
    X = np.asarray(features, dtype=np.float64).reshape(tf.size, -1)
    ok = np.isfinite(tf) & np.isfinite(X).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    tf, X = tf[ok], X[ok]
    fr = np.isfinite(tc) & np.isfinite(th)
    tc, th = tc[fr], th[fr]
    if tf.size < 10 or tc.size < 10:
        raise InputError("clock offset: too few valid frames or FBG samples (need 10 of each)")
    if np.ptp(th) <= 0:
        raise InputError("clock offset: the tip angle does not change; nothing to correlate")
    h = params.step_s if params.step_s > 0 else float(np.median(np.diff(tf)))
    L = max(1, int(np.ceil(params.max_offset_s / h)))
    lags = initial_offset_s + h * np.arange(-L, L + 1)

    Xc = X - X.mean(axis=0)
    if params.signal == "pc1":
        _, _, vt = np.linalg.svd(Xc, full_matrices=False)
        b = Xc @ vt[0]
        est = _xcorr_peak(tc, th, tf, b, lags, h, sign_free=True)
    else:
        est_off = initial_offset_s
        for _ in range(2):
            b = _fit_signal(tc, th, tf, Xc, est_off)
            est = _xcorr_peak(tc, th, tf, b, lags, h, sign_free=False)
            est_off = est[0]
    offset, corr, at_edge = est
    se = _delay_stderr(tc, th, tf, b, offset, h)
    return OffsetEstimate(float(offset), float(corr), bool(at_edge), se, int(tc.size), float(h))


def _delay_stderr(
    tc: np.ndarray, th: np.ndarray, tf: np.ndarray, b: np.ndarray, offset: float, h: float
) -> float:
    """Standard error of a time delay (s): RMS residual over the RMS-summed signal slope."""
    q = tc + offset
    inside = (q - h >= tf[0]) & (q + h <= tf[-1])
    if inside.sum() < 4:
        return float("inf")
    bq = np.interp(q[inside], tf, b)
    A = np.column_stack([bq, np.ones(bq.size)])
    coef, *_ = np.linalg.lstsq(A, th[inside], rcond=None)
    r = th[inside] - A @ coef
    slope = coef[0] * (np.interp(q[inside] + h, tf, b) - np.interp(q[inside] - h, tf, b)) / (2 * h)
    den = float(np.sqrt(np.sum(slope**2)))
    if den <= 0:
        return float("inf")
    dof = max(1, r.size - 2)
    return float(np.sqrt(np.sum(r**2) / dof) / den)


def _fit_signal(
    tc: np.ndarray, th: np.ndarray, tf: np.ndarray, Xc: np.ndarray, offset: float
) -> np.ndarray:
    """The linear combination of the features that best explains the tip angle at ``offset``."""
    q = tc + offset
    inside = (q >= tf[0]) & (q <= tf[-1])
    A = np.column_stack([np.interp(q[inside], tf, Xc[:, j]) for j in range(Xc.shape[1])])
    A1 = np.column_stack([A, np.ones(A.shape[0])])
    # lstsq handles the rank deficiency of mode-corrected two-fibre features (fibre 2 = -fibre 1).
    w, *_ = np.linalg.lstsq(A1, th[inside], rcond=None)
    return Xc @ w[:-1]


def _xcorr_peak(
    tc: np.ndarray,
    th: np.ndarray,
    tf: np.ndarray,
    b: np.ndarray,
    lags: np.ndarray,
    h: float,
    *,
    sign_free: bool,
) -> tuple[float, float, bool]:
    """Pearson correlation over the lag grid and its parabola-refined peak: (lag, corr, at_edge)."""
    q = tc[None, :] + lags[:, None]
    inside = (q >= tf[0]) & (q <= tf[-1])
    bq = np.interp(q.ravel(), tf, b).reshape(q.shape)
    w = inside.astype(np.float64)
    n = w.sum(axis=1)
    n_safe = np.maximum(n, 1.0)
    mb = (bq * w).sum(axis=1) / n_safe
    mt = (th[None, :] * w).sum(axis=1) / n_safe
    db = (bq - mb[:, None]) * w
    dth = (th[None, :] - mt[:, None]) * w
    num = (db * dth).sum(axis=1)
    den = np.sqrt((db * db).sum(axis=1) * (dth * dth).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where((den > 0) & (n >= max(10, 0.5 * tc.size)), num / den, np.nan)
    if sign_free:
        # PC1's sign is arbitrary: orient it by the lag of largest |correlation|.
        k0 = int(np.nanargmax(np.abs(c))) if np.isfinite(c).any() else 0
        if np.isfinite(c[k0]) and c[k0] < 0:
            c = -c
    if not np.isfinite(c).any():
        raise InputError("clock offset: the signals do not overlap within the search range")
    k = int(np.nanargmax(c))
    at_edge = k == 0 or k == c.size - 1 or not (np.isfinite(c[k - 1]) and np.isfinite(c[k + 1]))
    delta = 0.0
    if not at_edge:
        c0, c1, c2 = c[k - 1], c[k], c[k + 1]
        den2 = c0 - 2.0 * c1 + c2
        if den2 < 0:
            delta = float(np.clip(0.5 * (c0 - c2) / den2, -0.5, 0.5))
    return float(lags[k] + delta * h), float(c[k]), bool(at_edge)


def pool_offsets(
    estimates: list[OffsetEstimate], *, reject_sigma: float = 4.0
) -> tuple[float, float, list[bool]]:
    """Combine per-run estimates of one clock offset.

    Inverse-variance weighted mean (weights ``1 / stderr^2``) of the estimates within
    ``reject_sigma`` times their standard error, combined with the robust (MAD) spread between
    runs, of the median (so a run whose shape model broke down is left out). The pooled standard
    error is inflated by the Birge ratio ``sqrt(chi^2 / (n - 1))`` when the runs scatter more than
    their standard errors say.

    Returns:
        ``(offset_s, stderr_s, used)``: the pooled offset, its standard error, and which of the
        estimates entered it.

    Raises:
        InputError: no estimate with a finite standard error.
    """
    e = np.array([x.offset_s for x in estimates], dtype=np.float64)
    se = np.array([x.stderr_s for x in estimates], dtype=np.float64)
    used = np.isfinite(e) & np.isfinite(se) & (se > 0)
    if not used.any():
        raise InputError("clock offset: no run gave a usable estimate")

    def mean(mask: np.ndarray) -> float:
        w = 1.0 / se[mask] ** 2
        return float(np.sum(w * e[mask]) / np.sum(w))

    # Reject around the median, not the mean: one broken run must not drag the centre.
    centre = float(np.median(e[used]))
    spread = 1.4826 * float(np.median(np.abs(e[used] - centre)))
    with np.errstate(invalid="ignore"):
        keep = used & (np.abs(e - centre) <= reject_sigma * np.sqrt(se**2 + spread**2))
    if keep.any():
        used = keep
    m = mean(used)
    w = 1.0 / se[used] ** 2
    stderr = float(1.0 / np.sqrt(np.sum(w)))
    n = int(used.sum())
    if n > 1:
        stderr *= max(1.0, float(np.sqrt(np.sum(w * (e[used] - m) ** 2) / (n - 1))))
    return m, stderr, used.tolist()
