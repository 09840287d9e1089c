"""Uncertainty scores: MC-dropout sigma summaries, the k-NN input distance, the combined score,
the held novelty of a stream (:class:`NoveltyHold`), warning flags, and split-conformal
calibration of the interval multiplier omega.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from ..errors import ConfigError
from .recipes import _RANGE_FLOOR
from .scores import runs_in_time_order


class SigmaSummary:
    """Per-marker and per-sample summaries of a predicted sigma, shared by every estimator
    (:class:`ShapeEstimator`, the model-based and the ONNX one)."""

    @staticmethod
    def marker_sigma(sigma: np.ndarray) -> np.ndarray:
        """Radial sigma per marker ``sqrt(sx^2 + sy^2)``: ``(..., M, 2)`` -> ``(..., M)`` mm."""
        return np.sqrt(np.sum(np.square(sigma), axis=-1))

    def sample_sigma(self, sigma: np.ndarray) -> np.ndarray:
        """One uncertainty per sample, the largest radial marker sigma: ``(N, M, 2)`` -> ``(N,)`` mm."""
        return self.marker_sigma(np.asarray(sigma)).max(axis=-1)

    def interval_omega(self) -> np.ndarray:
        """The conformal multiplier applied to each marker's interval scale, ``(M,)``: one
        pooled omega for every marker when ``config.interval_mode == "pooled"``, else the
        per-marker ones (an estimator with ``config``, ``n_markers``, ``omega`` and
        ``omega_markers``)."""
        cfg: Any = self.config
        if cfg.interval_mode == "pooled":
            return np.full(self.n_markers, self.omega)
        return np.asarray(self.omega_markers)


class DistanceScore:
    """k-NN distance score: mean Euclidean distance of standardised inputs to their ``k``
    nearest reference rows (z-scored with the reference's own mean and std).

    ``ref``: ``(R, F)`` nm, the fit rows kept as reference; ``k``: neighbours;
    ``ref_shapes``: ``(R, M, 2)`` mm, the reference rows' true marker positions (optional; they
    give :meth:`disagreement`). Calling it on ``(N, F)`` nm features returns ``(N,)``, unitless
    (in reference standard deviations). Torch-free, so the ONNX path
    (:mod:`gtkit.shape.onnx_model`) scores exactly as the torch one.
    """

    def __init__(self, ref: np.ndarray, k: int, ref_shapes: np.ndarray | None = None) -> None:
        self.ref = np.asarray(ref, dtype=np.float64)
        self.k = int(k)
        self.ref_shapes = (
            None
            if ref_shapes is None
            else np.asarray(ref_shapes, dtype=np.float64).reshape(len(self.ref), -1, 2)
        )
        self._tree: Any = None

    def neighbours(
        self, features: np.ndarray, k: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(distance (N,), indices (N, k) into the reference)`` of ``(N, F)`` nm features."""
        from scipy.spatial import cKDTree

        f = np.asarray(features, dtype=np.float64).reshape(-1, self.ref.shape[1])
        if self._tree is None:
            mu, sd = self.ref.mean(axis=0), self.ref.std(axis=0)
            self._norm = (mu, np.where(sd > _RANGE_FLOOR, sd, 1.0))
            self._tree = cKDTree((self.ref - mu) / self._norm[1])
        kk = int(min(k or self.k, len(self.ref)))
        d, idx = self._tree.query((f - self._norm[0]) / self._norm[1], k=kk)
        d = np.asarray(d, dtype=np.float64).reshape(len(f), kk)
        return d.mean(axis=1), np.asarray(idx, dtype=np.int64).reshape(len(f), kk)

    def __call__(self, features: np.ndarray, k: int | None = None) -> np.ndarray:
        return self.neighbours(features, k)[0]

    def scores(self, features: np.ndarray, shape: np.ndarray) -> dict[str, np.ndarray]:
        """``{"distance": (N,), "knn_disagreement": (N,) mm}`` from one neighbour query of
        ``(N, F)`` nm features and their ``(N, M, 2)`` mm estimate (the disagreement only
        where the reference carries shapes)."""
        d, idx = self.neighbours(features)
        out = {"distance": d}
        if self.ref_shapes is not None:
            out["knn_disagreement"] = self.disagreement(shape, idx)
        return out

    def disagreement(self, shape: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """k-NN disagreement ``(N,)`` mm: the largest marker distance between an estimate
        ``shape (N, M, 2)`` mm and the mean true shape of its reference neighbours ``idx (N, k)``
        (from :meth:`neighbours`), i.e. how far the estimate departs from a k-NN regression on
        the training rows. Where the two agree the estimate is an interpolation of shapes
        seen in training; where they part by about the error the user cares about, its
        correctness rests on the network's extrapolation alone. Input novelty that does not
        move the shape (a re-placed obstacle the network handles) does not raise it."""
        if self.ref_shapes is None:
            raise ConfigError("this k-NN reference carries no shapes (trained by an older gtkit)")
        s = np.asarray(shape, dtype=np.float64).reshape(len(idx), -1, 2)
        knn = self.ref_shapes[np.asarray(idx)].mean(axis=1)
        return np.linalg.norm(s - knn, axis=-1).max(axis=1)


def combined_score(scores: dict[str, Any], thresholds: dict[str, float]) -> np.ndarray:
    """Largest of the sample sigma and distance scores, each over its threshold ``(N,)``."""
    parts = [
        np.asarray(scores[name], dtype=np.float64) / max(thresholds[name], 1e-12)
        for name in ("sigma", "distance")
        if name in scores and name in thresholds
    ]
    if not parts:
        return np.asarray(scores["sigma"], dtype=np.float64)
    return np.max(parts, axis=0)


def knn_warning_score(
    knn_disagreement: np.ndarray, distance: np.ndarray | None, thresholds: dict[str, float]
) -> np.ndarray:
    """The ``knn_disagreement`` warning's score ``(N,)``, > 1 warns: the larger of the k-NN
    disagreement ``(N,)`` mm over its threshold and the k-NN distance ``(N,)`` over its far
    threshold (``thresholds["distance_far"]``, where calibrated). The far part catches an
    input so far outside the training rows that its nearest ones are no guide either: the
    network then copies them, and both are wrong together (validation rig 101: errors over
    1 mm at 60-120x the calibration bends' distance, k-NN disagreement 0.5-0.8 mm)."""
    k = np.atleast_1d(np.asarray(knn_disagreement, dtype=np.float64))
    score = k / max(float(thresholds["knn_disagreement"]), 1e-12)
    if distance is not None and "distance_far" in thresholds:
        d = np.atleast_1d(np.asarray(distance, dtype=np.float64))
        score = np.maximum(score, d / max(float(thresholds["distance_far"]), 1e-12))
    return score


def warning_flags(
    sample_sigma: np.ndarray,
    distance: np.ndarray | None,
    method: str,
    thresholds: dict[str, float],
    sigma_threshold_mm: float,
    knn_disagreement: np.ndarray | None = None,
) -> np.ndarray:
    """``(N,)`` bool warnings from the per-sample sigma ``(N,)`` mm, the distance ``(N,)`` and
    the k-NN disagreement ``(N,)`` mm (either may be None) by ``method`` (``sigma``,
    ``distance``, ``combined``, ``knn_disagreement``); without calibrated ``thresholds`` the
    sigma is compared with ``sigma_threshold_mm``. A ``knn_disagreement`` model whose
    thresholds lack the score (no reference shapes) warns by the distance."""
    if not thresholds:
        return sample_sigma > sigma_threshold_mm
    if method == "sigma":
        return sample_sigma > thresholds["sigma"]
    if method == "knn_disagreement" and knn_disagreement is not None:
        if "knn_disagreement" in thresholds:
            return knn_warning_score(knn_disagreement, distance, thresholds) > 1.0
    u: dict[str, Any] = {"sigma": sample_sigma}
    if distance is not None:
        u["distance"] = np.atleast_1d(distance)
    if method in ("distance", "distance_held", "knn_disagreement") and "distance" in u:
        # distance_held: the per-frame part; NoveltyHold opens and holds it over time
        return u["distance"] > thresholds["distance"]
    return combined_score(u, thresholds) > thresholds.get("combined", 1.0)


def estimator_warning(
    est: Any, method: str, features: Any, sigma: np.ndarray, shape: Any = None
) -> np.ndarray:
    """``(N,)`` bool warnings of an estimator (torch or ONNX: ``sample_sigma``,
    ``warn_thresholds``, ``sigma_threshold_mm``, ``knn_ref``, ``distance``, ``knn_scores``)
    by ``method``, for ``(N, F)`` nm features and their ``(N, M, 2)`` mm sigma and shape."""
    sig = est.sample_sigma(np.asarray(sigma).reshape(-1, est.n_markers, 2))
    dist = knn = None
    if est.warn_thresholds and method != "sigma" and est.knn_ref is not None:
        if method == "knn_disagreement" and "knn_disagreement" in est.warn_thresholds:
            if shape is None:
                raise ConfigError(
                    "the knn_disagreement warning needs the estimate's shape (N, M, 2) mm"
                )
            sc = est.knn_scores(features, np.asarray(shape).reshape(-1, est.n_markers, 2))
            dist, knn = sc["distance"], sc.get("knn_disagreement")
        else:
            dist = est.distance(features)
    return warning_flags(sig, dist, method, est.warn_thresholds, est.sigma_threshold_mm, knn)


def conformal_quantile(scores: np.ndarray, coverage: float) -> float:
    """Split-conformal quantile: the ``ceil((n + 1) coverage) / n`` empirical quantile.

    With n exchangeable calibration scores this bounds the miss rate of a new score at
    ``1 - coverage`` (Lei et al. 2018, Lemma 1). ``scores``: any shape, finite values used.
    """
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    s = s[np.isfinite(s)]
    n = len(s)
    if n == 0:
        return float("nan")
    rank = math.ceil((n + 1) * coverage)
    return float(s[min(rank, n) - 1])


def conformal_scores(err: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Nonconformity per marker: the elliptical radius ``sqrt((ex/sx)^2 + (ey/sy)^2)``.

    ``err``, ``sigma``: ``(N, M, 2)`` mm (error = estimate - truth). Returns ``(N, M)``; a marker
    is inside the interval ``u = omega * sigma`` exactly when its score is <= omega.
    """
    s = np.maximum(np.asarray(sigma, dtype=np.float64), 1e-12)
    return np.sqrt(np.sum(np.square(np.asarray(err) / s), axis=-1))


class NoveltyHold:
    """Causal *held* novelty of one stream (one run, or one live session).

    A per-frame score ``v`` (the k-NN distance, or a 0/1 warning flag) is *opened*,
    ``o(t) = min{v_i : t - open_s <= t_i <= t}`` (novelty that lasted ``open_s``), and the
    opened score is *held*: ``h(t) = max(v(t), max{o_j : t - hold_s <= t_j <= t})``. A frame
    that is novel now counts at once; a novelty that lasted carries over for ``hold_s`` to
    the frames after it: once an unseen obstacle lets go the CDM is back on states the
    training bends took, and no per-frame score can flag them; a transient of a few frames
    is not held. Thresholding commutes with min and max, so holding the 0/1 flags of
    ``v > c`` gives the flags of ``h > c``. Two monotone deques: O(1) amortised per
    :meth:`update`.

    Args:
        open_s: opening window (s), 0 = none.
        hold_s: hold window (s), 0 = none.
    """

    def __init__(self, open_s: float, hold_s: float) -> None:
        if open_s < 0 or hold_s < 0:
            raise ValueError(f"open_s and hold_s must be >= 0, got {open_s}, {hold_s}")
        self.open_s, self.hold_s = float(open_s), float(hold_s)
        self._mins: deque[tuple[float, float]] = deque()  # increasing values
        self._maxs: deque[tuple[float, float]] = deque()  # decreasing values

    def update(self, t: float, value: float) -> float:
        """Feed the score ``value`` of the frame at ``t`` (s, non-decreasing); returns ``h(t)``."""
        t, v = float(t), float(value)
        mins, maxs = self._mins, self._maxs
        while mins and mins[-1][1] >= v:
            mins.pop()
        mins.append((t, v))
        while mins[0][0] < t - self.open_s:
            mins.popleft()
        o = mins[0][1]
        while maxs and maxs[-1][1] <= o:
            maxs.pop()
        maxs.append((t, o))
        while maxs[0][0] < t - self.hold_s:
            maxs.popleft()
        return max(v, maxs[0][1])


def held_novelty(
    score: np.ndarray,
    run: np.ndarray,
    t: np.ndarray,
    open_s: float,
    hold_s: float,
    gap_s: float | None = None,
) -> np.ndarray:
    """:class:`NoveltyHold` over every run of a table: ``score``, ``run``, ``t`` (s) ``(N,)``;
    returns ``(N,)``, each run's rows in time order through their own hold.

    ``gap_s``: rows of a run more than this apart (s) have frames between them that are not
    in the table (the calibration bends of a run lie between its training bends); those
    frames count as not novel (a non-novel frame is fed one frame period before the later
    row), so a novelty must last ``open_s`` after the gap to open, and what was held before
    it expires ``hold_s`` after, in the run's own time, as in a live stream. ``None``: the
    rows are one stream (a test run, a live session)."""
    s = np.asarray(score, dtype=np.float64)
    tt = np.asarray(t, dtype=np.float64)
    out = np.empty_like(s)
    for idx in runs_in_time_order(run, tt):
        hold = NoveltyHold(open_s, hold_s)
        ts = tt[idx]
        dt = np.diff(ts)
        period = float(np.median(dt[dt > 0])) if (dt > 0).any() else 0.0
        res = np.empty(len(idx))
        for j, i in enumerate(idx):
            if gap_s is not None and j > 0 and ts[j] - ts[j - 1] > gap_s:
                hold.update(max(ts[j] - period, ts[j - 1]), -np.inf)
            res[j] = hold.update(ts[j], s[i])
        out[idx] = res
    return out


class HeldWarning:
    """The causal ``distance_held`` warning of one stream (a run, a live session): on while the
    per-frame k-NN distance is over its threshold ``c``, and while the distance held by a
    :class:`NoveltyHold` (opened over ``open_s``, held ``hold_s``) is over the opening
    threshold ``c_open >= c``. ``c_open`` is calibrated so that the held stream's false alarms
    on the calibration bends stay at ``1 - warn_quantile``
    (:func:`held_open_threshold`); a model without one holds at ``c``. O(1) amortised per
    :meth:`update`.

    Args:
        open_s, hold_s: the windows (s) of :class:`NoveltyHold`.
        threshold: ``c``, the per-frame distance threshold (unitless).
        open_threshold: ``c_open`` (None: ``c``).
    """

    def __init__(
        self, open_s: float, hold_s: float, threshold: float, open_threshold: float | None = None
    ) -> None:
        self.open_s, self.hold_s = float(open_s), float(hold_s)
        self.threshold = float(threshold)
        self.open_threshold = max(
            self.threshold, float(threshold if open_threshold is None else open_threshold)
        )
        self._hold = NoveltyHold(open_s, hold_s)

    def update(self, t: float, distance: float) -> bool:
        """Feed the k-NN distance of the frame at ``t`` (s, non-decreasing); True = warn."""
        d = float(distance)
        # every frame goes through the hold (no short-circuit: a novel frame must be held)
        h = self._hold.update(t, d)
        return d > self.threshold or h > self.open_threshold


def held_warning_flags(
    distance: np.ndarray,
    run: np.ndarray,
    t: np.ndarray,
    thresholds: dict[str, float],
    open_s: float,
    hold_s: float,
    gap_s: float | None = None,
) -> np.ndarray:
    """``(N,)`` bool: :class:`HeldWarning` over every run of a table (``distance``, ``run``,
    ``t`` (s) ``(N,)``; ``thresholds`` with ``distance`` and, when calibrated,
    ``distance_open``; ``gap_s`` as in :func:`held_novelty`)."""
    d = np.asarray(distance, dtype=np.float64)
    c = float(thresholds["distance"])
    c_open = max(c, float(thresholds.get("distance_open", c)))
    h = held_novelty(d, run, t, open_s, hold_s, gap_s)
    return (d > c) | (h > c_open)


def held_open_threshold(
    distance: np.ndarray,
    run: np.ndarray,
    t: np.ndarray,
    threshold: float,
    open_s: float,
    hold_s: float,
    rate: float,
    gap_s: float | None = None,
) -> tuple[float, dict[str, float]]:
    """The smallest opening threshold ``c_open >= threshold`` whose :class:`HeldWarning` warns on
    at most ``rate`` of the given rows (the calibration bends, held in time order per run as a
    live stream would, the frames between bends counted as not novel: ``gap_s``).

    The per-frame part (distance over ``threshold``) warns whatever ``c_open``; the held part
    warns where the held distance ``h`` exceeds ``c_open`` (strictly), so the answer is an
    order statistic of ``h`` over the frames the per-frame part leaves quiet. When the
    per-frame part alone exceeds ``rate``, nothing is held beyond it (``c_open`` = the largest
    ``h``). ``distance``, ``run``, ``t`` (s): ``(N,)``.

    Returns ``(c_open, info)``, ``info`` the false-alarm rates on these rows: ``frame`` (per
    frame), ``held_at_threshold`` (held at ``c_open = threshold``, the uncalibrated hold) and
    ``held`` (at ``c_open``).
    """
    d = np.asarray(distance, dtype=np.float64)
    n = len(d)
    if n == 0:
        nan = float("nan")
        return float(threshold), {"frame": nan, "held_at_threshold": nan, "held": nan}
    h = held_novelty(d, run, t, open_s, hold_s, gap_s)
    frame = d > threshold
    quiet = np.sort(h[~frame])[::-1]  # descending
    allowed = math.floor(rate * n + 1e-9) - int(frame.sum())
    if allowed < 0:
        c_open = float(max(threshold, h.max()))
    elif allowed >= len(quiet):
        c_open = float(threshold)
    else:
        c_open = float(max(threshold, quiet[allowed]))
    info = {
        "frame": float(frame.mean()),
        "held_at_threshold": float(np.mean(frame | (h > threshold))),
        "held": float(np.mean(frame | (h > c_open))),
    }
    return c_open, info


def warning_hold(est: Any) -> HeldWarning | None:
    """A fresh :class:`HeldWarning` for the warning stream of ``est`` (a
    :class:`gtkit.shape.estimator.ShapeEstimator` or the ONNX estimator) when its warning
    method is ``"distance_held"``, else None (the warning is per frame). Feed it the k-NN
    distance of each frame; a model file without a calibrated ``distance_open`` threshold
    (gtkit before it) holds at the per-frame threshold, as it did."""
    cfg = getattr(est, "config", None)
    method = getattr(cfg, "warn_method", None) or getattr(est, "warn_method", "sigma")
    thr = getattr(est, "warn_thresholds", None)
    if method != "distance_held" or not thr or "distance" not in thr:
        return None
    src = cfg if cfg is not None else est
    return HeldWarning(
        float(src.warn_open_s),
        float(src.warn_hold_s),
        float(thr["distance"]),
        thr.get("distance_open"),
    )
