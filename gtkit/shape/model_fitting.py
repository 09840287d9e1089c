"""The fitting steps of the model-based estimator: positions, physical sensitivity, affine least
squares, Procrustes, refinement on the training shapes, and the reference noise.
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ConfigError, InputError
from ..formats.table import META_NOISE
from .curvature import _Integrator, marker_curvature

if TYPE_CHECKING:
    from .model_based import ModelBasedConfig


def _positions(
    config: ModelBasedConfig, layout: dict[str, Any], ng: int, source: str
) -> np.ndarray:
    from ..fbg.processing import FbgLayout

    if config.positions_mm:
        p = np.asarray(config.positions_mm, dtype=np.float64)
    else:
        known = {k: v for k, v in layout.items() if k in FbgLayout.__dataclass_fields__}
        try:
            lay = FbgLayout.from_dict(known) if known else FbgLayout()
        except ConfigError as exc:
            raise InputError(f"{source}: unreadable FBG layout in the metadata ({exc})") from None
        p = lay.grating_positions()
        if p.size != ng:  # a layout without this table's grating count: its spacing, G gratings
            p = lay.first_grating_mm + lay.spacing_mm * np.arange(ng)
    if p.size != ng or np.any(np.diff(p) <= 0) or p[0] < 0:
        raise InputError(
            f"{source}: model-based needs {ng} increasing grating positions >= 0, got {p}"
        )
    return p


def _physical_sensitivity(
    config: ModelBasedConfig,
    layout: dict[str, Any],
    reference_nm: np.ndarray | None,
    unit: str,
    nf: int,
    ng: int,
    source: str,
) -> np.ndarray:
    """``a (F, G)``: the mode-corrected feature of fibre c, grating g per unit curvature (1/mm)."""
    sides = (
        np.asarray(config.fibre_sides, dtype=np.float64)
        if config.fibre_sides
        else np.where(np.arange(nf) % 2 == 0, 1.0, -1.0)
    )
    if sides.size != nf:
        raise InputError(f"{source}: fibre_sides needs {nf} values, got {sides.size}")
    bragg = np.asarray(config.bragg_nm or layout.get("bragg_nm") or (), dtype=np.float64)
    if bragg.size == ng:
        lam = np.tile(bragg, (nf, 1))
    elif bragg.size == nf * ng:
        lam = bragg.reshape(nf, ng)
    elif reference_nm is not None and reference_nm.shape == (nf, ng):
        lam = reference_nm
    elif unit == "nm":
        raise InputError(
            f"{source}: the physical calibration needs λ_B (bragg_nm) or the table's reference"
        )
    else:
        lam = np.ones((nf, ng))
    d = config.fibre_offset_mm
    if unit == "nm":
        raw = (1.0 - config.photoelastic) * d * lam * sides[:, None]
    elif unit == "ustrain":  # features are strain already: (1 - p_e) and λ_B divided out
        raw = 1e6 * d * np.ones((nf, ng)) * sides[:, None]
    else:  # relative shifts Δλ/λ_B
        raw = (1.0 - config.photoelastic) * d * np.ones((nf, ng)) * sides[:, None]
    return raw - raw.mean(axis=0, keepdims=True)  # the mode correction removes the fibre mean


def _lstsq_affine(x: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    """Minimum-norm ridge least squares of ``y ~ b0 + x @ b``; returns ``[b0, b...]``. The
    antisymmetric fibres make ``x`` rank-deficient, which the pseudo-inverse resolves."""
    mid = 0.5 * (x.min(axis=0) + x.max(axis=0))
    half = 0.5 * (x.max(axis=0) - x.min(axis=0))
    half = np.where(half > 1e-15, half, 1.0)
    phi = np.concatenate([np.ones((len(x), 1)), (x - mid) / half], axis=1)
    rhs = y
    if ridge > 0:
        lam = ridge * float(np.mean(np.sum(phi**2, axis=0)))
        p = phi.shape[1]
        phi = np.vstack([phi, np.sqrt(lam) * np.eye(p)[1:]])
        rhs = np.concatenate([y, np.zeros(p - 1)])
    coef, *_ = np.linalg.lstsq(phi, rhs, rcond=1e-10)
    b = coef[1:] / half
    return np.concatenate([[coef[0] - float(mid @ b)], b])


def _procrustes(
    integ: _Integrator, kappa: np.ndarray, shapes: np.ndarray
) -> tuple[float, np.ndarray]:
    """Least-squares base angle: the rotation about the base that best maps the model's shapes
    (with phi0 = 0) onto the rows' shapes, ``arg sum conj(z_model) z_rows``; a rotation about
    the base rotates ``r(s) - r(marker 1)`` too, so this holds with marker 1 off the base.
    Returns ``(phi0, the rotated model shapes as complex (N, M))``."""
    xs, ys = integ.positions_xy(kappa)
    zm = xs + 1j * ys
    zt = shapes[..., 0] + 1j * shapes[..., 1]
    phi = float(np.angle(np.sum(np.conj(zm) * zt)))
    return phi, zm * np.exp(1j * phi)


def _refine_on_shapes(
    integ: _Integrator,
    x: np.ndarray,
    shapes: np.ndarray,
    gain: np.ndarray,
    offset: np.ndarray,
    phi0: float,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, float, list[float]]:
    """Gauss-Newton on ``kappa_g = alpha_g + beta_g kappa0_g`` (kappa0: the curvature-target
    calibration) and phi0, minimising the marker position error; returns the refined gain,
    offset, phi0 and the RMS (mm) after each step."""
    ng = gain.shape[0]
    k0 = x @ gain.T + offset  # (N, G)
    a, v = integ.jacobian_maps(np.eye(ng))
    m = a.shape[0]
    diag = np.zeros((m, ng, m))
    diag[np.arange(m), :, np.arange(m)] = a
    jac = diag.reshape(m, -1) - v
    zt = shapes[..., 0] + 1j * shapes[..., 1]
    alpha, beta, phi = np.zeros(ng), np.ones(ng), float(phi0)
    hist = []
    for _ in range(iterations):
        kap = alpha + beta * k0
        xs, ys = integ.positions_xy(kap, phi)
        z = xs + 1j * ys
        res = (z - zt).ravel()
        hist.append(float(np.sqrt(np.mean(np.abs(res) ** 2))))
        d = 1j * (z @ jac).reshape(-1, ng, m).transpose(0, 2, 1)  # (N, M, G): d r / d kappa_g
        cols = [d[..., g].ravel() for g in range(ng)]
        cols += [(d[..., g] * k0[:, g : g + 1]).ravel() for g in range(ng)]
        cols.append((1j * z).ravel())
        jm = np.stack(cols, axis=1)
        # normal equations: 2G + 1 unknowns of comparable scale (mm per unit), so squaring the
        # condition number is harmless, and a 9 x 9 solve avoids a threaded QR of 2NM rows
        jtj = (jm.conj().T @ jm).real
        jtr = (jm.conj().T @ res).real
        step = np.linalg.solve(jtj + 1e-12 * np.trace(jtj) * np.eye(len(jtj)), -jtr)
        alpha, beta, phi = alpha + step[:ng], beta + step[ng : 2 * ng], phi + float(step[-1])
    xs, ys = integ.positions_xy(alpha + beta * k0, phi)
    hist.append(float(np.sqrt(np.mean(np.abs(xs + 1j * ys - zt) ** 2))))
    return gain * beta[:, None], alpha + beta * offset, phi, hist


def _row_scatter(kappa: np.ndarray, runs: np.ndarray | None, t: np.ndarray | None) -> np.ndarray:
    """Per-grating noise sd ``(G,)`` of the rows about a locally quadratic signal: the robust
    (MAD) spread of second differences of consecutive rows of a run, ``/ sqrt(6)`` (white
    noise: ``var(e[i+1] - 2 e[i] + e[i-1]) = 6 var(e)``)."""
    if runs is None or t is None or len(kappa) < 3:
        return np.zeros(kappa.shape[1])
    pieces = []
    for r in np.unique(runs):
        idx = np.flatnonzero(runs == r)
        idx = idx[np.argsort(t[idx], kind="stable")]
        if idx.size >= 3:
            k = kappa[idx]
            pieces.append(k[2:] - 2 * k[1:-1] + k[:-2])
    if not pieces:
        return np.zeros(kappa.shape[1])
    e = np.concatenate(pieces)
    mad = np.median(np.abs(e - np.median(e, axis=0)), axis=0)
    return 1.4826 * mad / math.sqrt(6.0)


def _reference_noise(metadata: dict[str, str], n_features: int) -> np.ndarray | None:
    """Pooled feature covariance at rest ``(F*G, F*G)`` of the training runs, from the table's
    ``gtkit.fbg_reference_noise`` metadata (sample-count weighted), or None."""
    raw = metadata.get(META_NOISE)
    if not raw:
        return None
    try:
        runs = json.loads(raw)
    except json.JSONDecodeError:
        return None
    covs, weights = [], []
    for v in runs.values():
        if not isinstance(v, dict) or v.get("split") != "train":
            continue
        c = np.asarray(v.get("cov", []), dtype=np.float64)
        if c.shape == (n_features, n_features) and int(v.get("n", 0)) > 1:
            covs.append(c)
            weights.append(int(v["n"]) - 1)
    if not covs:
        return None
    w = np.asarray(weights, dtype=np.float64)
    return np.tensordot(w / w.sum(), np.stack(covs), axes=1)


# best candidate: (shape rms mm, window mm, interpolation, extrapolation, phi0 rad,
# gain (G, F*G), offset (G,))
_Candidate = tuple[float, float, str, str, float, np.ndarray, np.ndarray]


def _select_calibration(
    x: np.ndarray,
    y: np.ndarray,
    config: ModelBasedConfig,
    index: np.ndarray,
    theta: np.ndarray,
    mid_s: np.ndarray,
    positions: np.ndarray,
    windows: list[float],
    a: np.ndarray | None,
    sel: np.ndarray,
    integs: dict[tuple[str, str], Any],
) -> tuple[_Candidate, dict[str, float]]:
    """The curvature calibration per window and the integrator with the least shape RMS.

    ``x (N, F*G)`` features, ``y (N, M, 2)`` mm; ``index (F, G)`` feature columns per grating;
    ``theta``, ``mid_s``: the markers' tangent angles and segment midpoints
    (:func:`~gtkit.shape.curvature.marker_geometry`); ``a (F, G)`` the physical sensitivities (``calibration == "physical"``); candidates are
    scored on the strided rows ``sel``. Returns the best candidate and the RMS (mm) of each.
    """
    nf, ng = index.shape
    z_sel = y[sel, :, 0] + 1j * y[sel, :, 1]
    scores: dict[str, float] = {}
    best: _Candidate | None = None
    for w in windows:
        target = marker_curvature(theta, mid_s, positions, w)  # (N, G)
        gain = np.zeros((ng, nf * ng))
        offset = np.zeros(ng)
        if config.calibration == "fitted":
            for g in range(ng):
                cols = index[:, g]
                coef = _lstsq_affine(x[:, cols], target[:, g], config.ridge)
                offset[g] = coef[0]
                gain[g, cols] = coef[1:]
        else:
            for g in range(ng):
                gain[g, index[:, g]] = a[:, g] / np.sum(a[:, g] ** 2)
            # the table's frame may be mirrored against the fibres' sense of bending
            if float(np.sum((x @ gain.T) * target)) < 0:
                gain = -gain
        kappa_sel = x[sel] @ gain.T + offset
        for (ip, ex), integ in integs.items():
            phi, zm = _procrustes(integ, kappa_sel, y[sel])
            rms = float(np.sqrt(np.mean(np.abs(zm - z_sel) ** 2)))
            name = f"{ip}/{ex}" + (f"/w{w:g}" if config.calibration == "fitted" else "")
            scores[name] = rms
            if best is None or rms < best[0]:
                best = (rms, w, ip, ex, phi, gain, offset)
    assert best is not None
    return best, scores
