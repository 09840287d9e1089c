"""The conformal interval's scale: the MC sigma's direction with a size learned from errors.

Split conformal (Lei et al. 2018) covers ``coverage`` of new markers *on average* whatever the
scale ``s`` in ``|error| / s``; how evenly it covers (per experiment, per marker) depends on how
well ``s`` follows the error. The MC-dropout sigma alone follows it poorly: on the randomised
rigs its spread is set by the network's weights more than by the data, so intervals scaled by
it are too wide in free space and too narrow in contact. :class:`SpreadModel` learns the
locally adaptive scale of Lei et al. (Sec. 5.2) from held-out *validation* bends (never the
calibration ones, so the guarantee stands): a log-linear model of the radial marker error

    log |e_nm| ~ a_m + b log sigma_nm + c log(d_n + d0)

with a per-marker intercept ``a_m``, the radial MC sigma ``sigma_nm`` (mm) and the k-NN input
distance ``d_n`` (:class:`gtkit.shape.uncertainty.DistanceScore`). The interval keeps the sigma's x/y
aspect and takes this size. Torch-free; imports nothing else of gtkit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

POINT_ESTIMATES = ("auto", "mc_mean", "deterministic")
_SIGMA_FLOOR = 1e-6  # mm: a radial sigma below this has no direction (dropout off)


@dataclass(frozen=True)
class SpreadModel:
    """Fitted ``log |e| ~ a_m + b log sigma + c log(d + d0)``.

    Attributes:
        intercepts: ``(M,)`` per-marker ``a_m``.
        b_sigma: slope on the log radial sigma.
        c_distance: slope on the log distance.
        d0: distance offset (the median distance of the fit rows; keeps log finite at 0).
    """

    intercepts: tuple[float, ...]
    b_sigma: float
    c_distance: float
    d0: float

    @classmethod
    def fit(
        cls,
        err: np.ndarray,
        sigma: np.ndarray,
        distance: np.ndarray,
        ridge: float = 1e-3,
    ) -> SpreadModel:
        """Least squares on held-out rows.

        Args:
            err: ``(N, M, 2)`` mm, estimate - truth.
            sigma: ``(N, M, 2)`` mm, the per-coordinate predictive sigma.
            distance: ``(N,)`` k-NN distance score (unitless).
            ridge: L2 penalty on the two slopes (keeps them finite on degenerate inputs).
        """
        e = np.linalg.norm(np.asarray(err, dtype=np.float64), axis=-1)
        n, m = e.shape
        if n < 2:
            raise ValueError("SpreadModel.fit needs at least 2 rows")
        ls, ld, d0 = _log_inputs(sigma, distance, None)
        e0 = 0.01 * max(float(np.median(e)), 1e-12)
        y = np.log(e + e0)
        # centre per marker, so the two slopes come from within-marker variation and the
        # intercepts are the per-marker means (a ridge on slopes only)
        ls_c = ls - ls.mean(axis=0)
        ld_c = ld - ld.mean(axis=0)
        y_c = y - y.mean(axis=0)
        x = np.stack([ls_c.ravel(), ld_c.ravel()], axis=1)
        b, c = _nonneg_ridge(x, y_c.ravel(), ridge)
        inter = y.mean(axis=0) - b * ls.mean(axis=0) - c * ld.mean(axis=0)
        return cls(tuple(float(v) for v in inter), float(b), float(c), d0)

    def scale(self, sigma: np.ndarray, distance: np.ndarray) -> np.ndarray:
        """The interval scale ``(N, M, 2)`` mm for sigma ``(N, M, 2)`` mm and distance ``(N,)``."""
        sig = np.asarray(sigma, dtype=np.float64)
        ls, ld, _ = _log_inputs(sig, distance, self.d0)
        size = np.exp(
            np.asarray(self.intercepts)[None, :] + self.b_sigma * ls + self.c_distance * ld
        )
        rad = np.linalg.norm(sig, axis=-1)
        unit = np.where(
            (rad > _SIGMA_FLOOR)[..., None],
            sig / np.maximum(rad, _SIGMA_FLOOR)[..., None],
            np.sqrt(0.5),
        )
        return unit * size[..., None]

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON) for the model file."""
        return {
            "intercepts": list(self.intercepts),
            "b_sigma": self.b_sigma,
            "c_distance": self.c_distance,
            "d0": self.d0,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SpreadModel:
        """Inverse of :meth:`to_dict`."""
        return cls(
            tuple(float(v) for v in d["intercepts"]),
            float(d["b_sigma"]),
            float(d["c_distance"]),
            float(d["d0"]),
        )


def _nonneg_ridge(x: np.ndarray, y: np.ndarray, ridge: float) -> tuple[float, float]:
    """Ridge least squares of ``y`` on the two columns of ``x`` with both slopes >= 0: a
    larger sigma or distance never narrows the interval (the fit on a few held-out bends can
    otherwise pick a negative slope from noise). Exact for two variables: the best of the
    unconstrained fit (if feasible), each one-variable fit, and zero."""
    lam = ridge * len(x)
    g, r = x.T @ x, x.T @ y
    cands = [np.zeros(2)]
    full = np.linalg.solve(g + lam * np.eye(2), r)
    if (full >= 0).all():
        cands.append(full)
    for j in range(2):
        v = np.zeros(2)
        v[j] = max(0.0, r[j] / (g[j, j] + lam))
        cands.append(v)

    def loss(v: np.ndarray) -> float:
        return float(np.sum((y - x @ v) ** 2) + lam * np.sum(v**2))

    best = min(cands, key=loss)
    return float(best[0]), float(best[1])


def _log_inputs(
    sigma: np.ndarray, distance: np.ndarray, d0: float | None
) -> tuple[np.ndarray, np.ndarray, float]:
    sig = np.asarray(sigma, dtype=np.float64)
    rad = np.linalg.norm(sig, axis=-1)  # (N, M)
    d = np.asarray(distance, dtype=np.float64).reshape(-1)
    if len(d) != rad.shape[0]:
        raise ValueError(f"distance has {len(d)} rows, sigma {rad.shape[0]}")
    if d0 is None:
        d0 = max(float(np.median(d)), 1e-9)
    ls = np.log(np.maximum(rad, _SIGMA_FLOOR))
    ld = np.repeat(np.log(d + d0)[:, None], rad.shape[1], axis=1)
    return ls, ld, float(d0)


def interval_scale(est: Any, sigma: np.ndarray, features: np.ndarray | None) -> np.ndarray:
    """The scale ``(N, M, 2)`` mm that ``est``'s conformal omegas multiply: its learned
    :class:`SpreadModel` when it has one (and ``features (N, F)`` nm are given), else sigma."""
    spread = getattr(est, "history", {}).get("interval_spread") if est is not None else None
    sig = np.asarray(sigma, dtype=np.float64)
    if not spread or features is None or getattr(est, "knn_ref", None) is None:
        return sig
    if getattr(getattr(est, "config", None), "interval_scale", "spread") != "spread":
        return sig
    d = np.atleast_1d(est.distance(np.asarray(features, dtype=np.float64).reshape(len(sig), -1)))
    return SpreadModel.from_dict(spread).scale(sig.reshape(len(d), -1, 2), d).reshape(sig.shape)


def fit_interval_spread(est: Any, features: np.ndarray, shapes: np.ndarray) -> dict[str, Any]:
    """Fit ``est``'s :class:`SpreadModel` on held-out rows and store it in
    ``est.history["interval_spread"]`` (saved with the model); returns that dict.

    ``features``: ``(N, F)`` nm; ``shapes``: ``(N, M, 2)`` mm, the estimator's markers."""
    cfg = est.config
    res = est.uncertainty(features, k=cfg.k, seed=cfg.seed + 2)
    if "distance" not in res["scores"]:
        raise ValueError("fit_interval_spread needs a model with a k-NN reference")
    model = SpreadModel.fit(res["shape"] - shapes, res["sigma"], res["scores"]["distance"])
    est.history["interval_spread"] = {**model.to_dict(), "n_rows": int(len(features))}
    return est.history["interval_spread"]


def recent_max(score: np.ndarray, run: np.ndarray, t: np.ndarray, window_s: float) -> np.ndarray:
    """Causal trailing maximum of a per-row score over the last ``window_s`` seconds of its run.

    A state seen a moment ago in an unseen environment (the obstacle just released) is
    physically a training state, so no per-frame score can flag it; the recent maximum of
    the distance score carries the novelty of the contact over to it, using only past rows,
    as a live loop could. ``score``, ``t`` (s), ``run``: ``(N,)``; returns ``(N,)``.
    """
    s = np.asarray(score, dtype=np.float64)
    tt = np.asarray(t, dtype=np.float64)
    runs = np.asarray(run)
    out = np.empty_like(s)
    for r in np.unique(runs):
        idx = np.flatnonzero(runs == r)
        idx = idx[np.argsort(tt[idx], kind="stable")]
        ts, vs = tt[idx], s[idx]
        lo = np.searchsorted(ts, ts - window_s, side="left")
        res = np.empty(len(idx))
        # a monotone deque keeps the window maximum in O(n)
        dq: list[int] = []
        head = 0
        for i in range(len(idx)):
            while len(dq) > head and vs[dq[-1]] <= vs[i]:
                dq.pop()
            dq.append(i)
            head = min(head, len(dq) - 1)
            while dq[head] < lo[i]:
                head += 1
            res[i] = vs[dq[head]]
        out[idx] = res
    return out


def deterministic_mean(est: Any, xn: np.ndarray) -> np.ndarray:
    """Mean over ensemble members of the dropout-off network outputs, ``(N, 2M)`` normalised
    units, for normalised inputs ``xn (N, F)`` float32."""
    outs = [np.asarray(est._forward_plain(xn, i), dtype=np.float64) for i in range(est.n_members)]
    return np.mean(outs, axis=0)


def choose_point_estimate(est: Any, features: np.ndarray, shapes: np.ndarray, mode: str) -> str:
    """``"mc_mean"`` or ``"deterministic"``: ``mode`` itself unless ``"auto"``, then the one
    with the lower median marker error on held-out rows ``features (N, F)`` nm, ``shapes
    (N, M, 2)`` mm (ties: the paper's MC mean). Early stopping selects the dropout-off net,
    whose output the MC mean only approximates through the ReLUs."""
    if mode not in POINT_ESTIMATES:
        raise ValueError(f"point_estimate must be one of {POINT_ESTIMATES}, got {mode!r}")
    if mode != "auto":
        return mode
    cfg = est.config
    est.history["point_estimate"] = "mc_mean"
    mc, _ = est.predict(features, k=cfg.k, seed=cfg.seed + 3)
    det, _ = est.predict(features, mc=False)
    e_mc = float(np.median(np.linalg.norm(mc - shapes, axis=-1)))
    e_det = float(np.median(np.linalg.norm(det - shapes, axis=-1)))
    est.history["point_estimate_val_median_mm"] = {"mc_mean": e_mc, "deterministic": e_det}
    return "deterministic" if e_det < e_mc else "mc_mean"
