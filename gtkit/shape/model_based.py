"""The classical model-based FBG shape reconstruction (the "Model" column beside Lin/Poly/DNN).

Wavelength shift -> curvature at each grating -> curvature along the whole length -> planar
integration from the clamped base (equations, assumptions and failure modes in
``docs/model_based.md``):

1. **Curvature per grating.** ``calibration = "fitted"`` (default): per grating g an affine map
   ``kappa_g = b_g0 + sum_c b_cg dl_cg`` of that grating's F mode-corrected shifts, fitted by
   least squares on the training rows against the mean curvature the markers show over a
   ``window_mm`` window centred at the grating's arc length, then (``refine_iterations``)
   each grating's gain and offset refined by Gauss-Newton on the marker positions. ``"physical"``: Eq. 1 inverted,
   ``kappa_g = dl_g / (lambda_B,g (1 - p_e) delta)`` (least squares over the fibres, fibre
   ``c`` on side ``s_c``), with the rig parameters p_e and delta. The fitted map is the
   default because the effective fibre offset of a real sensing unit is unknown (0.005-0.1 mm
   in ``shared/rig-model.md``, a factor 20) and the gratings' gain can differ; the fitted
   calibration adapts to the user's table, the physical one needs no markers.
2. **Curvature along the length.** ``kappa(s) = sum_g B_g(s) kappa_g`` with ``B_g`` the hat
   functions (``linear``), the natural-cubic-spline cardinal functions (``spline``) or ``1/G``
   (``constant``: one curvature, the least-squares fit of the G values). Below the first and
   beyond the last grating the profile is held at the end value (``hold``) or continued with the
   end slope (``linear``). ``"auto"`` (default) picks the combination (and the calibration
   window) with the lowest shape RMS on the training rows (2G + 1 numbers are fitted per
   candidate, so training rows are as good as held-out rows for this choice).
3. **Integration.** ``theta(s) = phi0 + integral_0^s kappa``, ``r(s) = integral e^{i theta}``:
   ``theta`` is integrated exactly (piecewise polynomials), ``r`` by Gauss-Legendre quadrature on
   the intervals between markers and gratings (so the integrand is smooth on each), sampled at
   the markers' arc lengths (medians over the training rows of the arc lengths between markers),
   relative to marker 1. The base tangent ``phi0`` is the least-squares rotation about the base
   (Procrustes) over the training rows and markers.
4. **Uncertainty.** The FBG noise covariance (the reference-state scatter of the training runs,
   stored by ``gtkit pair`` as ``gtkit.fbg_reference_noise``; without it, the scatter of the
   table's own rows about a locally quadratic signal) propagated through the linearised model:
   ``Sigma_r = J Sigma_kappa J^T`` with ``J = d r / d kappa`` per sample (a curvature change
   at u rotates the curve beyond u about r(u)). Per-marker sigma
   ``(N, M, 2)`` mm, calibrated like the network's by split-conformal multipliers on training
   rows.

Everything after step 1 is linear in the G grating curvatures, so fitting precomputes
``theta = phi0 + C kappa`` at the quadrature nodes once and prediction is a few array passes.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import as_dict, from_mapping
from ..errors import ConfigError, InputError
from .network import SigmaSummary

KIND = "model"
# rows per block: small products stay below OpenBLAS's threading threshold (multithreaded
# small GEMMs stall on a shared machine: measured 5x slower at 1024 rows, load 13 on 2 cores)
_CHUNK = 64
INTERPOLATIONS = ("linear", "spline", "constant")
EXTRAPOLATIONS = ("hold", "linear")
# window_mm = 0: the calibration target's window is chosen among these fractions of the
# grating spacing (by the shape RMS on the training rows, with the profile)
WINDOW_FRACTIONS = (0.25, 0.5, 0.75, 1.0)
_SINGLE_WINDOW_MM = 3.0
_FEATURE = re.compile(r"^dl_ch(\d+)_p(\d+)$")


@dataclass(frozen=True)
class ModelBasedConfig:
    """Parameters of the model-based reconstruction (defaults documented in ``docs/model_based.md``).

    Attributes:
        calibration: ``"fitted"`` (per-grating gain and offset against the markers' curvature)
            or ``"physical"`` (Eq. 1 with ``photoelastic`` and ``fibre_offset_mm``).
        interpolation: ``"auto"``, ``"linear"``, ``"spline"`` (natural cubic) or ``"constant"``.
        extrapolation: ``"auto"``, ``"hold"`` or ``"linear"`` (base and tip side of the gratings).
        window_mm: length over which the markers' mean curvature is the fitted calibration's
            target (mm); 0 (default) = chosen with the profile, among ``WINDOW_FRACTIONS`` of
            the grating spacing, by the shape RMS on the training rows.
        photoelastic: p_e (0.21-0.22 for silica fibre: Micron Optics os1100 data, SMF-28
            coefficients; ``shared/rig-model.md`` [S]).
        fibre_offset_mm: effective offset delta of the fibres from the neutral axis (mm); 0.1 is
            an engineering estimate ([E]) that gives the 5-8 nm shifts of a full bend.
        fibre_sides: ``(F,)`` side of each fibre (+1 in tension in a positive bend); empty =
            +1, -1, +1, ... (fibre 1 opposite fibre 2, the paper's layout).
        positions_mm: ``(G,)`` grating centres, mm from the base; empty = the table's layout
            (``FbgLayout.grating_positions``), else the layout defaults.
        bragg_nm: λ_B per grating (G or F*G values, nm) for the physical calibration; empty =
            the layout's ``bragg_nm``, else the table's mean reference wavelengths.
        base_offset_mm: arc length of marker 1 from the clamped base (mm); 0 = marker 1 at the
            base (the paper's frame).
        ridge: Tikhonov weight (relative) of the per-grating calibration fit.
        gauss_points: Gauss-Legendre nodes per integration interval.
        coverage, interval_mode, sigma_quantile: split-conformal calibration of sigma on the
            training rows, as :class:`gtkit.shape.network.TrainConfig`.
        select_rows: at most this many training rows (evenly strided) for the ``auto`` choice.
        refine_iterations: Gauss-Newton steps that refine each grating's gain and offset (and
            the base angle) on the marker positions of those rows instead of the curvature at
            the grating (0 = off: the classical curvature-only calibration). Fitted only.
    """

    calibration: str = "fitted"
    interpolation: str = "auto"
    extrapolation: str = "auto"
    window_mm: float = 0.0
    photoelastic: float = 0.215
    fibre_offset_mm: float = 0.1
    fibre_sides: tuple[float, ...] = ()
    positions_mm: tuple[float, ...] = ()
    bragg_nm: tuple[float, ...] = ()
    base_offset_mm: float = 0.0
    ridge: float = 1e-8
    gauss_points: int = 2
    coverage: float = 0.95
    interval_mode: str = "per_marker"
    sigma_quantile: float = 0.99
    select_rows: int = 5000
    refine_iterations: int = 3

    def __post_init__(self) -> None:
        if self.calibration not in ("fitted", "physical"):
            raise ConfigError(
                f"model_based.calibration must be fitted or physical, got {self.calibration!r}"
            )
        if self.interpolation not in ("auto", *INTERPOLATIONS):
            raise ConfigError(
                f"model_based.interpolation must be auto or one of {INTERPOLATIONS}, got {self.interpolation!r}"
            )
        if self.extrapolation not in ("auto", *EXTRAPOLATIONS):
            raise ConfigError(
                f"model_based.extrapolation must be auto or one of {EXTRAPOLATIONS}, got {self.extrapolation!r}"
            )
        if self.window_mm < 0 or self.fibre_offset_mm <= 0 or not 0 <= self.photoelastic < 1:
            raise ConfigError(
                "model_based: window_mm, fibre_offset_mm > 0 and 0 <= photoelastic < 1"
            )
        if (
            self.gauss_points < 1
            or self.select_rows < 1
            or self.ridge < 0
            or self.base_offset_mm < 0
        ):
            raise ConfigError(
                "model_based: gauss_points, select_rows >= 1; ridge, base_offset_mm >= 0"
            )
        if not 0 < self.coverage < 1 or self.interval_mode not in ("per_marker", "pooled"):
            raise ConfigError("model_based: 0 < coverage < 1, interval_mode per_marker or pooled")

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "model_based") -> ModelBasedConfig:
        """Build from a dict (e.g. a TOML table); unknown keys raise :class:`ConfigError`."""
        return from_mapping(cls, data, where)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (round-trips through :meth:`from_dict`)."""
        return as_dict(self)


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


# --------------------------------------------------------------------------------------------
# the estimator


def _feature_grid(names: list[str]) -> tuple[int, int, np.ndarray]:
    """``(F, G, index (F, G))``: where fibre c, grating g sits among the feature columns."""
    parsed = [_FEATURE.match(n) for n in names]
    if not all(parsed):
        bad = [n for n, m in zip(names, parsed, strict=True) if not m]
        raise InputError(f"model-based: feature columns must be dl_ch<c>_p<g>, got {bad}")
    cg = [(int(m.group(1)), int(m.group(2))) for m in parsed if m]
    f, g = max(c for c, _ in cg), max(k for _, k in cg)
    if len(set(cg)) != f * g or len(cg) != f * g:
        raise InputError(f"model-based: features {names} are not a full {f} x {g} fibre grid")
    index = np.zeros((f, g), dtype=np.int64)
    for j, (c, k) in enumerate(cg):
        index[c - 1, k - 1] = j
    return f, g, index


def _layout_from_metadata(
    metadata: dict[str, str],
) -> tuple[dict[str, Any], np.ndarray | None, str]:
    """The table's FbgLayout dict, its mean reference ``(F, G)`` nm (or None) and feature unit."""
    raw = metadata.get("gtkit.fbg_processor")
    if not raw:
        return {}, None, "nm"
    try:
        proc = json.loads(raw)
    except json.JSONDecodeError:
        return {}, None, "nm"
    layout = proc.get("layout") if isinstance(proc.get("layout"), dict) else {}
    ref = proc.get("reference_nm")
    unit = str(proc.get("unit", "nm"))
    return layout, (np.asarray(ref, dtype=np.float64) if ref is not None else None), unit


class ModelBasedEstimator(SigmaSummary):
    """The fitted model-based reconstruction; interface as the baselines and the network.

    Attributes:
        kind: ``"model"``.
        feature_names: the F*G input columns, in order.
        markers: ``(M,)`` 1-based marker indices of the outputs (all markers).
        config: the :class:`ModelBasedConfig` it was fitted with.
        positions: ``(G,)`` mm, grating centres from the base.
        marker_s: ``(M,)`` mm, marker arc lengths from marker 1.
        gain: ``(G, F*G)`` and ``offset (G,)``: ``kappa = features @ gain.T + offset`` (1/mm).
        phi0: base tangent angle in the table's frame (rad).
        interpolation, extrapolation: the profile used (after ``auto``).
        kappa_cov: ``(G, G)`` (1/mm)^2, the FBG noise in curvature; ``noise_source`` says whence.
        omega, omega_markers, sigma_threshold_mm: conformal calibration of sigma (training rows).
        info: fit diagnostics (the ``auto`` scores, RMS, counts).
    """

    kind = KIND

    def __init__(
        self,
        *,
        feature_names: list[str],
        markers: list[int],
        config: ModelBasedConfig,
        positions: np.ndarray,
        marker_s: np.ndarray,
        gain: np.ndarray,
        offset: np.ndarray,
        phi0: float,
        interpolation: str,
        extrapolation: str,
        kappa_cov: np.ndarray,
        noise_source: str,
        omega: float = float("nan"),
        omega_markers: Any = None,
        sigma_threshold_mm: float = float("nan"),
        info: dict[str, Any] | None = None,
    ) -> None:
        self.feature_names = list(feature_names)
        self.markers = np.asarray(markers, dtype=np.int64)
        self.config = config
        self.positions = np.asarray(positions, dtype=np.float64)
        self.marker_s = np.asarray(marker_s, dtype=np.float64)
        self.gain = np.asarray(gain, dtype=np.float64)
        self.offset = np.asarray(offset, dtype=np.float64)
        self.phi0 = float(phi0)
        self.interpolation = interpolation
        self.extrapolation = extrapolation
        self.kappa_cov = np.asarray(kappa_cov, dtype=np.float64)
        self.noise_source = noise_source
        self.omega = float(omega)
        self.omega_markers = (
            np.full(len(self.markers), self.omega)
            if omega_markers is None
            else np.asarray(omega_markers, dtype=np.float64)
        )
        self.sigma_threshold_mm = float(sigma_threshold_mm)
        self.info = info or {}
        self._integ = _Integrator.build(
            self.positions,
            self.marker_s,
            config.base_offset_mm,
            interpolation,
            extrapolation,
            config.gauss_points,
        )
        # sigma_r^2 = sum_j (J L_j)^2 with Sigma_kappa = L L^T (L: principal axes x sd)
        w, v = np.linalg.eigh(0.5 * (self.kappa_cov + self.kappa_cov.T))
        keep = w > 1e-30 * max(float(w.max()), 1e-300)
        axes = v[:, keep] * np.sqrt(w[keep])
        a, v = self._integ.jacobian_maps(axes)
        m, nj = a.shape
        # D = r * A - r @ V as one product: fold the diagonal term into V. float32: sigma is
        # needed to a few digits, and it halves the memory traffic of the largest product
        diag = np.zeros((m, nj, m))
        diag[np.arange(m), :, np.arange(m)] = a
        self._jac = np.ascontiguousarray((diag.reshape(m, -1) - v).astype(np.float32))
        self._nj = nj

    @property
    def n_markers(self) -> int:
        """Number of output markers M."""
        return int(len(self.markers))

    # ---- fitting

    @classmethod
    def fit(cls, table: Any, config: ModelBasedConfig = ModelBasedConfig()) -> ModelBasedEstimator:
        """Fit on the ``train`` rows of a training table (path, ``pyarrow.Table`` or
        :class:`gtkit.shape.network.TableData`; rows with a missing value are left out)."""
        from .network import load_table

        data = load_table(table)
        tr = data.subset(data.split == "train")
        ok = np.isfinite(tr.features).all(axis=1) & np.isfinite(tr.shapes).all(axis=(1, 2))
        tr = tr.subset(ok)
        if len(tr.t) < 2:
            raise InputError(f"{data.source}: model-based fit needs training rows, got {len(tr.t)}")
        if tr.n_markers < 3:
            raise InputError(
                f"{data.source}: model-based fit needs >= 3 markers, got {tr.n_markers}"
            )
        layout, reference, unit = _layout_from_metadata(data.metadata)
        noise = _reference_noise(data.metadata, len(tr.feature_names))
        return cls.fit_arrays(
            tr.features,
            tr.shapes,
            feature_names=tr.feature_names,
            config=config,
            layout=layout,
            reference_nm=reference,
            unit=unit,
            feature_cov=noise,
            runs=tr.run,
            t=tr.t,
            source=data.source,
        )

    @classmethod
    def fit_arrays(
        cls,
        features: np.ndarray,
        shapes: np.ndarray,
        *,
        feature_names: list[str],
        config: ModelBasedConfig = ModelBasedConfig(),
        layout: dict[str, Any] | None = None,
        reference_nm: np.ndarray | None = None,
        unit: str = "nm",
        feature_cov: np.ndarray | None = None,
        runs: np.ndarray | None = None,
        t: np.ndarray | None = None,
        source: str = "<table>",
    ) -> ModelBasedEstimator:
        """Fit on arrays: ``features (N, F*G)`` (nm, or the table's unit), ``shapes (N, M, 2)`` mm.

        ``layout``: an FbgLayout dict (grating positions, λ_B); ``reference_nm (F, G)``: λ_ref
        for the physical calibration; ``feature_cov (F*G, F*G)``: the FBG noise at rest (else
        estimated from the rows, which then need ``runs`` and ``t`` in time order per run).
        """
        from .network import conformal_quantile, conformal_scores

        x = np.asarray(features, dtype=np.float64)
        y = np.asarray(shapes, dtype=np.float64)
        nf, ng, index = _feature_grid(list(feature_names))
        positions = _positions(config, layout or {}, ng, source)
        marker_s, mid_s, theta = marker_geometry(y, config.base_offset_mm)
        if config.window_mm > 0:
            windows = [float(config.window_mm)]
        else:
            spacing = float(np.median(np.diff(positions))) if ng > 1 else _SINGLE_WINDOW_MM
            windows = [f * spacing for f in WINDOW_FRACTIONS]
        if config.calibration == "physical":
            a = _physical_sensitivity(config, layout or {}, reference_nm, unit, nf, ng, source)
            windows = windows[-1:]  # the window only decides the sign here

        sel = np.arange(0, len(x), max(1, math.ceil(len(x) / config.select_rows)))
        z_sel = y[sel, :, 0] + 1j * y[sel, :, 1]
        # auto: linear and spline only; a constant profile is what linear/hold gives for equal
        # grating values, so "constant" is only ever an explicit choice
        interps = (
            ("linear", "spline") if config.interpolation == "auto" else (config.interpolation,)
        )
        extraps = EXTRAPOLATIONS if config.extrapolation == "auto" else (config.extrapolation,)
        integs = {
            (ip, ex): _Integrator.build(
                positions, marker_s, config.base_offset_mm, ip, ex, config.gauss_points
            )
            for ip in interps
            for ex in (extraps if ip != "constant" else ("hold",))
        }
        scores: dict[str, float] = {}
        best: tuple[float, float, str, str, float, np.ndarray, np.ndarray] | None = None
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
        _, window, interp, extrap, phi0, gain, offset = best
        if config.refine_iterations > 0 and config.calibration == "fitted":
            integ = integs[(interp, extrap)]
            # 2G + 1 numbers: 2000 rows x M markers determine them amply
            sub = sel[:: max(1, math.ceil(len(sel) / 2000))]
            gain, offset, phi0, hist = _refine_on_shapes(
                integ, x[sub], y[sub], gain, offset, phi0, config.refine_iterations
            )
            scores["refined"] = hist[-1]
        kappa = x @ gain.T + offset
        target = marker_curvature(theta, mid_s, positions, window)

        if feature_cov is not None:
            kappa_cov = gain @ feature_cov @ gain.T
            source_noise = "reference-state scatter of the training runs"
        else:
            kappa_cov = np.diag(_row_scatter(kappa, runs, t) ** 2)
            source_noise = "scatter of the training rows about a locally quadratic signal"

        est = cls(
            feature_names=list(feature_names),
            markers=list(range(1, y.shape[1] + 1)),
            config=config,
            positions=positions,
            marker_s=marker_s,
            gain=gain,
            offset=offset,
            phi0=phi0,
            interpolation=interp,
            extrapolation=extrap,
            kappa_cov=kappa_cov,
            noise_source=source_noise,
        )
        # the calibration of sigma and the diagnostics on the same strided rows
        shape, sigma = est.predict(x[sel])
        sc = conformal_scores(shape - y[sel], sigma)
        est.omega = conformal_quantile(sc, config.coverage)
        est.omega_markers = np.array(
            [conformal_quantile(sc[:, m], config.coverage) for m in range(sc.shape[1])]
        )
        est.sigma_threshold_mm = float(np.quantile(est.sample_sigma(sigma), config.sigma_quantile))
        resid = target - kappa
        est.info = {
            "n_train": int(len(x)),
            "auto_rms_mm": scores,
            "n_select": int(len(sel)),
            "window_mm": window,
            "train_rms_mm": float(np.sqrt(np.mean(np.sum((shape - y[sel]) ** 2, axis=-1)))),
            "kappa_resid_rms_per_mm": [float(v) for v in np.sqrt(np.mean(resid**2, axis=0))],
            "kappa_noise_sd_per_mm": [float(v) for v in np.sqrt(np.diag(kappa_cov))],
        }
        return est

    # ---- prediction

    def curvature(self, features: np.ndarray) -> np.ndarray:
        """Grating curvatures ``(N, G)`` 1/mm of features ``(N, F*G)``."""
        return np.asarray(features, dtype=np.float64) @ self.gain.T + self.offset

    def predict(self, features: Any, *_: Any, **__: Any) -> tuple[np.ndarray, np.ndarray]:
        """``features (N, F*G) or (F*G,)`` -> ``(shape, sigma)``, each ``(N, M, 2)`` (or
        ``(M, 2)``) mm, relative to marker 1; sigma is the per-axis 1-sigma of the FBG noise
        propagated through the linearised model. Extra arguments (k, seed, backend) are
        accepted and ignored so the call matches :meth:`gtkit.shape.network.ShapeEstimator.predict`."""
        f = np.asarray(features, dtype=np.float64)
        single = f.ndim == 1
        if single:
            f = f[None, :]
        if f.ndim != 2 or f.shape[1] != len(self.feature_names):
            raise InputError(
                f"features must be (N, {len(self.feature_names)}) nm, got shape {np.shape(features)}"
            )
        integ, m, nj = self._integ, self.n_markers, self._nj
        n = f.shape[0]
        x, y = np.empty((n, m)), np.empty((n, m))
        var_x, var_y = np.zeros_like(x), np.zeros_like(y)
        for i0 in range(0, n, _CHUNK):  # bounds the temporaries (cache-sized)
            sl = slice(i0, min(i0 + _CHUNK, n))
            theta = self.phi0 + self.curvature(f[sl]) @ integ.C.T  # (n, Q)
            xs, ys = np.cos(theta) @ integ.W, np.sin(theta) @ integ.W
            x[sl], y[sl] = xs, ys
            if nj:
                # d r / d a_j = i D_j with D_j = r @ jac_j (see __init__): J_x = -Im D, J_y = Re D
                dx = (xs.astype(np.float32) @ self._jac).reshape(-1, nj, m)
                dy = (ys.astype(np.float32) @ self._jac).reshape(-1, nj, m)
                var_x[sl] = np.einsum("njm,njm->nm", dy, dy)
                var_y[sl] = np.einsum("njm,njm->nm", dx, dx)
        shape = np.stack([x, y], axis=-1)
        sigma = np.stack([np.sqrt(var_x), np.sqrt(var_y)], axis=-1)
        if single:
            return shape[0], sigma[0]
        return shape, sigma

    def interval_omega(self) -> np.ndarray:
        """The conformal multiplier applied to each marker's sigma, ``(M,)``."""
        if self.config.interval_mode == "pooled":
            return np.full(self.n_markers, self.omega)
        return self.omega_markers

    # ---- persistence

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (floats round-trip exactly)."""
        return {
            "kind": KIND,
            "feature_names": self.feature_names,
            "markers": [int(v) for v in self.markers],
            "config": self.config.to_dict(),
            "positions_mm": self.positions.tolist(),
            "marker_s_mm": self.marker_s.tolist(),
            "gain": self.gain.tolist(),
            "offset": self.offset.tolist(),
            "phi0": self.phi0,
            "interpolation": self.interpolation,
            "extrapolation": self.extrapolation,
            "kappa_cov": self.kappa_cov.tolist(),
            "noise_source": self.noise_source,
            "omega": self.omega,
            "omega_markers": self.omega_markers.tolist(),
            "sigma_threshold_mm": self.sigma_threshold_mm,
            "info": self.info,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelBasedEstimator:
        """Inverse of :meth:`to_dict`."""
        return cls(
            feature_names=d["feature_names"],
            markers=d["markers"],
            config=ModelBasedConfig.from_dict(d["config"]),
            positions=np.array(d["positions_mm"]),
            marker_s=np.array(d["marker_s_mm"]),
            gain=np.array(d["gain"]),
            offset=np.array(d["offset"]),
            phi0=d["phi0"],
            interpolation=d["interpolation"],
            extrapolation=d["extrapolation"],
            kappa_cov=np.array(d["kappa_cov"]),
            noise_source=d["noise_source"],
            omega=d["omega"],
            omega_markers=d["omega_markers"],
            sigma_threshold_mm=d["sigma_threshold_mm"],
            info=d.get("info", {}),
        )


# --------------------------------------------------------------------------------------------
# helpers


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
    raw = metadata.get("gtkit.fbg_reference_noise")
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
