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

from collections.abc import Iterator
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


class LocalError:
    """The local size of the held-out error: the RMS radial error, per marker, of the ``k``
    validation rows nearest in standardised input space (the k-NN residual scale of
    Papadopoulos et al. 2011 for normalised conformal regression).

    The :class:`SpreadModel` follows the error through the MC sigma and the k-NN distance,
    which both see the inputs only through the network or the fit rows; a placement whose
    held-out errors are larger than its sigma says (a contact state the network fits less
    well) stays under-covered. The validation bends' own errors carry that. Stored in the
    model file as base64 float32 (at most ``max_rows`` seeded rows). Torch-free.

    Args:
        features: ``(N, F)`` nm, the validation inputs.
        err: ``(N, M)`` mm, their radial marker errors.
        mu, sd: ``(F,)`` the standardisation (the fit rows' mean and std).
        k: neighbours.
    """

    def __init__(
        self, features: np.ndarray, err: np.ndarray, mu: np.ndarray, sd: np.ndarray, k: int
    ) -> None:
        self.features = np.asarray(features, dtype=np.float32)
        self.err = np.asarray(err, dtype=np.float32)
        self.mu, self.sd = np.asarray(mu, dtype=np.float64), np.asarray(sd, dtype=np.float64)
        self.k = int(min(k, len(self.features)))
        self._tree: Any = None

    def size(self, features: np.ndarray) -> np.ndarray:
        """``(N, M)`` mm: the local RMS error at ``(N, F)`` nm inputs."""
        from scipy.spatial import cKDTree

        if self._tree is None:
            self._tree = cKDTree((self.features - self.mu) / self.sd)
        z = (np.asarray(features, dtype=np.float64) - self.mu) / self.sd
        _, nb = self._tree.query(z, k=self.k)
        nb = np.asarray(nb).reshape(len(z), self.k)
        e2 = np.square(self.err.astype(np.float64))
        return np.sqrt(np.mean(e2[nb], axis=1))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON, arrays as base64 little-endian float32) for the model file."""
        import base64

        def b64(a: np.ndarray) -> str:
            return base64.b64encode(np.ascontiguousarray(a, dtype="<f4").tobytes()).decode()

        n, f = self.features.shape
        return {
            "k": self.k,
            "n_rows": int(n),
            "n_features": int(f),
            "mu": [float(v) for v in self.mu],
            "sd": [float(v) for v in self.sd],
            "features_b64": b64(self.features),
            "err_b64": b64(self.err),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LocalError:
        """Inverse of :meth:`to_dict`."""
        import base64

        n, f = int(d["n_rows"]), int(d["n_features"])

        def arr(key: str) -> np.ndarray:
            return np.frombuffer(base64.b64decode(d[key]), dtype="<f4").reshape(n, -1)

        return cls(arr("features_b64").reshape(n, f), arr("err_b64"), d["mu"], d["sd"], d["k"])


def interval_scale(est: Any, sigma: np.ndarray, features: np.ndarray | None) -> np.ndarray:
    """The scale ``(N, M, 2)`` mm that ``est``'s conformal omegas multiply: its learned
    :class:`SpreadModel` when it has one (and ``features (N, F)`` nm are given), with
    ``interval_scale = "local"`` its size the geometric mean with the :class:`LocalError`;
    else sigma."""
    hist = getattr(est, "history", {}) if est is not None else {}
    spread = hist.get("interval_spread")
    sig = np.asarray(sigma, dtype=np.float64)
    if not spread or features is None or getattr(est, "knn_ref", None) is None:
        return sig
    mode = getattr(getattr(est, "config", None), "interval_scale", None)
    mode = mode or getattr(est, "interval_scale_mode", "spread")
    if mode not in ("spread", "local"):
        return sig
    f = np.asarray(features, dtype=np.float64).reshape(len(sig), -1)
    d = np.atleast_1d(est.distance(f))
    out = SpreadModel.from_dict(spread).scale(sig.reshape(len(d), -1, 2), d)
    local = hist.get("interval_local")
    if mode == "local" and local:
        cache = getattr(est, "_local_error", None)
        if cache is None:
            cache = LocalError.from_dict(local)
            est._local_error = cache
        rad = np.linalg.norm(out, axis=-1)
        size = np.sqrt(rad * np.maximum(cache.size(f), 1e-9))
        out = out / np.maximum(rad, 1e-12)[..., None] * size[..., None]
    return out.reshape(sig.shape)


def fit_local_error(
    est: Any,
    features: np.ndarray,
    shapes: np.ndarray,
    k: int = 100,
    max_rows: int = 4000,
    pred: np.ndarray | None = None,
) -> dict[str, Any] | None:
    """Store ``est``'s :class:`LocalError` from held-out validation rows in
    ``est.history["interval_local"]``; ``features (N, F)`` nm, ``shapes (N, M, 2)`` mm;
    ``pred``: ``est``'s estimate of those rows ``(N, M, 2)`` mm when already computed.

    With fewer than ``10 k`` validation rows the ``k`` neighbours are no longer local (on the
    sample, 391 rows from two half-bends: per-experiment coverage 0.974 / 0.972 / 0.941 against
    0.958 / 0.971 / 0.945 with the spread alone): nothing is stored and the interval keeps the
    spread (``history["interval_local"] = None``)."""
    cfg = est.config
    est._local_error = None
    if len(features) < 10 * k:
        est.history["interval_local"] = None
        return None
    if pred is None:
        pred, _ = est.predict(features, k=cfg.k, seed=cfg.seed + 2)
    err = np.linalg.norm(pred - shapes, axis=-1)
    keep = np.arange(len(features))
    if len(keep) > max_rows:
        keep = np.sort(
            np.random.default_rng([cfg.seed, 0x10CA1]).choice(len(keep), max_rows, False)
        )
    ref = est.knn_ref
    sd = ref.std(axis=0)
    local = LocalError(features[keep], err[keep], ref.mean(axis=0), np.where(sd > 1e-9, sd, 1.0), k)
    est.history["interval_local"] = local.to_dict()
    return est.history["interval_local"]


def fit_interval_spread(
    est: Any, features: np.ndarray, shapes: np.ndarray, res: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Fit ``est``'s :class:`SpreadModel` on held-out rows and store it in
    ``est.history["interval_spread"]`` (saved with the model); returns that dict.

    ``features``: ``(N, F)`` nm; ``shapes``: ``(N, M, 2)`` mm, the estimator's markers;
    ``res``: their :meth:`ShapeEstimator.uncertainty` output when already computed."""
    cfg = est.config
    if res is None:
        res = est.uncertainty(features, k=cfg.k, seed=cfg.seed + 2)
    if "distance" not in res["scores"]:
        raise ValueError("fit_interval_spread needs a model with a k-NN reference")
    model = SpreadModel.fit(res["shape"] - shapes, res["sigma"], res["scores"]["distance"])
    est.history["interval_spread"] = {**model.to_dict(), "n_rows": int(len(features))}
    return est.history["interval_spread"]


def runs_in_time_order(run: np.ndarray, t: np.ndarray) -> Iterator[np.ndarray]:
    """Row indices of each run of a table in time order: ``run``, ``t`` (s) ``(N,)``; yields one
    ``(n_run,)`` int array per run (runs sorted by name, ties in time kept in row order)."""
    runs = np.asarray(run)
    tt = np.asarray(t, dtype=np.float64)
    for r in np.unique(runs):
        idx = np.flatnonzero(runs == r)
        yield idx[np.argsort(tt[idx], kind="stable")]


def recent_max(score: np.ndarray, run: np.ndarray, t: np.ndarray, window_s: float) -> np.ndarray:
    """Causal trailing maximum of a per-row score over the last ``window_s`` seconds of its run.

    A state seen a moment ago in an unseen environment (the obstacle just released) is
    physically a training state, so no per-frame score can flag it; the recent maximum of
    the distance score carries the novelty of the contact over to it, using only past rows,
    as a live loop could. ``score``, ``t`` (s), ``run``: ``(N,)``; returns ``(N,)``.
    """
    s = np.asarray(score, dtype=np.float64)
    tt = np.asarray(t, dtype=np.float64)
    out = np.empty_like(s)
    for idx in runs_in_time_order(run, tt):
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
