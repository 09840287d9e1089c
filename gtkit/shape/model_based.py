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
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import as_dict, from_mapping
from ..errors import ConfigError, InputError
from ..formats.table import FEATURE_RE, META_PROCESSOR, feature_rows
from .curvature import (
    _CHUNK,
    _Integrator,
    basis_ppoly,
    interp_rows,
    marker_curvature,
    marker_geometry,
    quadrature,
)
from .model_fitting import (
    _physical_sensitivity,
    _positions,
    _reference_noise,
    _refine_on_shapes,
    _row_scatter,
    _select_calibration,
)
from .uncertainty import SigmaSummary

KIND = "model"
INTERPOLATIONS = ("linear", "spline", "constant")
EXTRAPOLATIONS = ("hold", "linear")
# window_mm = 0: the calibration target's window is chosen among these fractions of the
# grating spacing (by the shape RMS on the training rows, with the profile)
WINDOW_FRACTIONS = (0.25, 0.5, 0.75, 1.0)
_SINGLE_WINDOW_MM = 3.0

# The curvature basis moved to .curvature; its public functions stay importable from here.
__all__ = [
    "EXTRAPOLATIONS",
    "INTERPOLATIONS",
    "KIND",
    "WINDOW_FRACTIONS",
    "ModelBasedConfig",
    "ModelBasedEstimator",
    "basis_ppoly",
    "interp_rows",
    "marker_curvature",
    "marker_geometry",
    "quadrature",
]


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
# the estimator


def _feature_grid(names: list[str]) -> tuple[int, int, np.ndarray]:
    """``(F, G, index (F, G))``: where fibre c, grating g sits among the feature columns."""
    parsed = [FEATURE_RE.match(n) for n in names]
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
    raw = metadata.get(META_PROCESSOR)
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
        :class:`gtkit.formats.table.TableData`; rows with a missing value are left out)."""
        from ..formats.table import read_table

        data = read_table(table)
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
        a = None
        if config.calibration == "physical":
            a = _physical_sensitivity(config, layout or {}, reference_nm, unit, nf, ng, source)
            windows = windows[-1:]  # the window only decides the sign here

        sel = np.arange(0, len(x), max(1, math.ceil(len(x) / config.select_rows)))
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
        best, scores = _select_calibration(
            x, y, config, index, theta, mid_s, positions, windows, a, sel, integs
        )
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
        shape = _calibrate_sigma(est, x[sel], y[sel], config)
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
        f, single = feature_rows(features, self.feature_names)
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


def _calibrate_sigma(
    est: ModelBasedEstimator, x: np.ndarray, y: np.ndarray, config: ModelBasedConfig
) -> np.ndarray:
    """Set omega (pooled and per marker) and the sigma threshold of ``est`` from rows ``x``
    ``(n, F*G)`` with shapes ``y`` ``(n, M, 2)`` mm; returns the estimate there ``(n, M, 2)``."""
    from .uncertainty import conformal_quantile, conformal_scores

    shape, sigma = est.predict(x)
    sc = conformal_scores(shape - y, sigma)
    est.omega = conformal_quantile(sc, config.coverage)
    est.omega_markers = np.array(
        [conformal_quantile(sc[:, m], config.coverage) for m in range(sc.shape[1])]
    )
    est.sigma_threshold_mm = float(np.quantile(est.sample_sigma(sigma), config.sigma_quantile))
    return shape
