"""Uncertainty scores: MC-dropout sigma summaries, the k-NN input distance, the combined score,
warning flags, and split-conformal calibration of the interval multiplier omega.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .recipes import _RANGE_FLOOR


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

    ``ref``: ``(R, F)`` nm, the fit rows kept as reference; ``k``: neighbours. Calling it on
    ``(N, F)`` nm features returns ``(N,)``, unitless (in reference standard deviations).
    Torch-free, so the ONNX path (:mod:`gtkit.shape.onnx_model`) scores exactly as the torch one.
    """

    def __init__(self, ref: np.ndarray, k: int) -> None:
        self.ref = np.asarray(ref, dtype=np.float64)
        self.k = int(k)
        self._tree: Any = None

    def __call__(self, features: np.ndarray, k: int | None = None) -> np.ndarray:
        from scipy.spatial import cKDTree

        f = np.asarray(features, dtype=np.float64).reshape(-1, self.ref.shape[1])
        if self._tree is None:
            mu, sd = self.ref.mean(axis=0), self.ref.std(axis=0)
            self._norm = (mu, np.where(sd > _RANGE_FLOOR, sd, 1.0))
            self._tree = cKDTree((self.ref - mu) / self._norm[1])
        kk = int(min(k or self.k, len(self.ref)))
        d, _ = self._tree.query((f - self._norm[0]) / self._norm[1], k=kk)
        return np.asarray(d, dtype=np.float64).reshape(len(f), kk).mean(axis=1)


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


def warning_flags(
    sample_sigma: np.ndarray,
    distance: np.ndarray | None,
    method: str,
    thresholds: dict[str, float],
    sigma_threshold_mm: float,
) -> np.ndarray:
    """``(N,)`` bool warnings from the per-sample sigma ``(N,)`` mm and distance ``(N,)`` (or
    None) by ``method`` (``sigma``, ``distance``, ``combined``); without calibrated
    ``thresholds`` the sigma is compared with ``sigma_threshold_mm``."""
    if not thresholds:
        return sample_sigma > sigma_threshold_mm
    if method == "sigma":
        return sample_sigma > thresholds["sigma"]
    u: dict[str, Any] = {"sigma": sample_sigma}
    if distance is not None:
        u["distance"] = np.atleast_1d(distance)
    if method == "distance" and "distance" in u:
        return u["distance"] > thresholds["distance"]
    return combined_score(u, thresholds) > thresholds.get("combined", 1.0)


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
