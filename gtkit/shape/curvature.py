"""Curvature along the CDM for the model-based method: the cardinal basis B_g(s), its integral
(marker positions from curvature), and what the markers show (their curvature).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# rows per block: small products stay below OpenBLAS's threading threshold (multithreaded
# small GEMMs stall on a shared machine: measured 5x slower at 1024 rows, load 13 on 2 cores)
_CHUNK = 64


# --------------------------------------------------------------------------------------------
# curvature along the length: the cardinal basis B_g(s) and its integral


def basis_ppoly(
    positions: np.ndarray, lo: float, hi: float, interpolation: str, extrapolation: str
) -> Any:
    """The cardinal functions ``B_g(s)`` as one vector-valued :class:`scipy.interpolate.PPoly`.

    ``kappa(s) = B(s) @ kappa_g`` reproduces the G grating values ``kappa_g`` at ``positions``
    ``(G,)`` mm (``constant``: their mean everywhere) and is defined on ``[lo, hi]`` mm; the
    pieces below the first and beyond the last grating follow ``extrapolation`` (``hold``: the
    end value; ``linear``: the end value plus the end slope times the distance). Output
    ``(G,)`` per s.
    """
    from scipy.interpolate import CubicSpline, PPoly

    p = np.asarray(positions, dtype=np.float64)
    g = p.size
    x = np.array([lo, *[float(v) for v in p if lo < v < hi], hi])
    c = np.zeros((4, x.size - 1, g))  # cubic pieces, highest power first (PPoly's convention)
    if interpolation == "constant" or g == 1:
        c[3] = 1.0 / g
        return PPoly(c, x)
    eye = np.eye(g)
    if interpolation == "spline" and g >= 3:
        spl = CubicSpline(p, eye, bc_type="natural")
        pieces = spl.c  # (4, G-1, G), piece i on [p_i, p_i+1]
        end_slope = (spl(p[0], 1), spl(p[-1], 1))
    else:  # linear; a two-grating natural spline is the same line
        pieces = np.zeros((4, g - 1, g))
        pieces[3] = eye[:-1]
        pieces[2] = (eye[1:] - eye[:-1]) / np.diff(p)[:, None]
        end_slope = (pieces[2, 0], pieces[2, -1])
    linear_ext = extrapolation == "linear"
    for k in range(x.size - 1):
        a, mid = x[k], 0.5 * (x[k] + x[k + 1])
        if mid < p[0] or mid > p[-1]:
            j = 0 if mid < p[0] else 1
            end = p[0] if j == 0 else p[-1]
            slope = end_slope[j] if linear_ext else np.zeros(g)
            c[3, k] = eye[0 if j == 0 else -1] + slope * (a - end)
            c[2, k] = slope
        else:
            i = int(np.clip(np.searchsorted(p, mid) - 1, 0, g - 2))
            # the spline's piece i is a polynomial in (s - p_i); re-expand about a
            h = a - p[i]
            d3, d2, d1, d0 = pieces[:, i]
            c[0, k] = d3
            c[1, k] = d2 + 3 * d3 * h
            c[2, k] = d1 + 2 * d2 * h + 3 * d3 * h * h
            c[3, k] = d0 + d1 * h + d2 * h * h + d3 * h**3
    return PPoly(c, x)


def quadrature(breaks: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights, ``n`` per interval of the sorted ``breaks`` (mm):
    ``(nodes (I*n,), weights (I*n,))``."""
    t, w = np.polynomial.legendre.leggauss(n)
    a, b = breaks[:-1, None], breaks[1:, None]
    nodes = 0.5 * (b - a) * t[None, :] + 0.5 * (a + b)
    weights = 0.5 * (b - a) * w[None, :]
    return nodes.ravel(), weights.ravel()


@dataclass
class _Integrator:
    """Precomputed linear maps: grating curvatures -> tangent angle at the quadrature nodes ->
    marker positions.

    ``theta (N, Q) = phi0 + kappa (N, G) @ C.T`` (exact: C holds the integrals of the cardinal
    functions), then ``x = cos(theta) @ W`` and ``y = sin(theta) @ W`` with ``W[q, k]`` the
    weight of node q when it lies between marker 1 and marker k (else 0): ``(N, M)`` mm
    relative to marker 1. Only the nodes from marker 1 to the tip are kept.
    """

    C: np.ndarray  # (Q, G) rad per (1/mm)
    W: np.ndarray  # (Q, M) mm
    basis: Any  # the cardinal functions B_g (PPoly), for the Jacobian
    s_m: np.ndarray  # (M,) marker arc lengths from the base, mm
    breaks: np.ndarray  # integration intervals, mm

    @classmethod
    def build(
        cls,
        positions: np.ndarray,
        marker_s: np.ndarray,
        base_offset: float,
        interpolation: str,
        extrapolation: str,
        n_gauss: int,
    ) -> _Integrator:
        s_m = base_offset + np.asarray(marker_s, dtype=np.float64)
        lo, hi = float(s_m[0]), float(s_m[-1])
        cuts = np.concatenate([s_m, [v for v in positions if lo < v < hi]])
        breaks = np.unique(np.round(cuts, 12))
        nodes, weights = quadrature(breaks, n_gauss)
        basis = basis_ppoly(
            positions, 0.0, max(hi, float(positions[-1])), interpolation, extrapolation
        )
        big_c = basis.antiderivative()(nodes)  # (Q, G): integral_0^s B_g
        w = np.where(nodes[:, None] < s_m[None, :], weights[:, None], 0.0)
        return cls(np.ascontiguousarray(big_c), w, basis, s_m, breaks)

    def jacobian_maps(self, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The linearisation along curvature directions ``axes (G, J)`` (the noise's principal
        axes). A curvature change at u rotates the curve beyond u about r(u), so

            d r_k / d a_j = i (r_k A[k, j] - integral_{marker 1}^{s_k} b_j(u) r(u) du),

        ``b_j = B @ axes[:, j]``, ``A[k, j] = integral_0^{s_k} b_j``; with r(u) linear between
        the markers the integral is ``sum_l r_l V[l, (j, k)]``. Returns ``A (M, J)`` and
        ``V (M, J*M)``, so the Jacobian of all markers costs one ``(N, M) @ (M, J*M)`` product.
        """
        s_m, m = self.s_m, self.s_m.size
        a = self.basis.antiderivative()(s_m) @ axes  # (M, J)
        u, wu = quadrature(self.breaks, 5)  # exact for the degree-4 integrands b_j * hat_l
        b = self.basis(u) @ axes  # (U, J)
        hat = np.stack([np.interp(u, s_m, row) for row in np.eye(m)], axis=1)  # (U, M)
        below = u[:, None] < s_m[None, :]  # (U, M): u before marker k
        v = np.einsum("u,uj,ul,uk->ljk", wu, b, hat, below.astype(np.float64))
        return a, v.reshape(m, -1)

    def positions_xy(self, kappa: np.ndarray, phi0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Marker x, y ``(N, M)`` mm relative to marker 1 from grating curvatures ``(N, G)``."""
        n, m = kappa.shape[0], self.W.shape[1]
        x, y = np.empty((n, m)), np.empty((n, m))
        for i0 in range(0, n, _CHUNK):
            theta = phi0 + kappa[i0 : i0 + _CHUNK] @ self.C.T
            x[i0 : i0 + _CHUNK] = np.cos(theta) @ self.W
            y[i0 : i0 + _CHUNK] = np.sin(theta) @ self.W
        return x, y


# --------------------------------------------------------------------------------------------
# what the markers show


def marker_geometry(
    shapes: np.ndarray, base_offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc lengths and tangent angles from marker positions.

    Args:
        shapes: ``(N, M, 2)`` mm, markers of each row (relative to marker 1).
        base_offset: arc length of marker 1 from the base, mm.

    Returns:
        ``marker_s (M,)`` mm from marker 1 (median chord arc lengths over the rows, each chord
        corrected to its arc, ``l / sinc``, with the turning angle from the neighbouring
        chords); ``mid_s (M-1,)`` mm from the base, the chords' mid arc lengths (a chord of a
        circular arc is parallel to the tangent at its middle); ``theta (N, M-1)`` rad, the
        chord angles, unwrapped along each row.
    """
    d = np.diff(shapes, axis=1)
    length = np.hypot(d[..., 0], d[..., 1])
    theta = np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=1)
    if theta.shape[1] >= 3:
        turn = np.empty_like(theta)
        turn[:, 1:-1] = 0.5 * (theta[:, 2:] - theta[:, :-2])
        turn[:, 0], turn[:, -1] = turn[:, 1], turn[:, -2]
    else:
        turn = np.zeros_like(theta)
    arc = length / np.sinc(turn / (2 * np.pi))  # sin(x)/x with x = turn/2
    seg = np.median(arc, axis=0)
    marker_s = np.concatenate([[0.0], np.cumsum(seg)])
    mid_s = base_offset + marker_s[:-1] + 0.5 * seg
    return marker_s, mid_s, theta


def interp_rows(x: np.ndarray, y: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Piecewise-linear ``y (N, K)`` at sorted knots ``x (K,)``, evaluated at ``q (Q,)`` with
    linear extrapolation at both ends: ``(N, Q)``."""
    i = np.clip(np.searchsorted(x, q, side="right") - 1, 0, x.size - 2)
    t = (q - x[i]) / (x[i + 1] - x[i])
    return y[:, i] * (1.0 - t) + y[:, i + 1] * t


def marker_curvature(
    theta: np.ndarray, mid_s: np.ndarray, positions: np.ndarray, window: float
) -> np.ndarray:
    """Mean curvature the markers show over ``[s_g - w/2, s_g + w/2]`` at each grating:
    ``(theta(s+) - theta(s-)) / w``, ``(N, G)`` 1/mm (theta linear between chord middles)."""
    q = np.concatenate([positions - window / 2, positions + window / 2])
    th = interp_rows(mid_s, theta, q)
    g = positions.size
    return (th[:, g:] - th[:, :g]) / window
