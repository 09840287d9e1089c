"""FBG sensing model: raw Bragg peaks of 2 fibres x 4 gratings from curvature and temperature.

Eq. 1 of the paper (Othonos & Kalli, *Fiber Bragg Gratings*, 1999):

    delta_lambda = lambda_B * ((1 - p_e) * eps + (alpha_Lambda + alpha_n) * delta_T)

with the strain of fibre ``c`` at grating ``g``

    eps_cg = s_c * delta * kappa_g + eps_axial

``kappa_g`` the mean curvature over the grating (1/mm, positive for a left, counter-clockwise
bend), ``delta`` the effective fibre offset from the sensing unit's neutral axis, ``s_1 = +1``
(fibre 1 on the CDM's right, in tension in a left bend) and ``s_2 = -1``. ``eps_axial`` is the
common compression from the tendon tension (``-T / EA``). Both fibres share the room
temperature drift; fibre 2 sees an extra tiny gradient. The interrogator adds white noise, a
slow per-peak drift (an AR(1) process) and quantises to 0.1 pm.

Two presets for ``delta`` (the transfer from CDM bending to fibre strain is not known):
``standard`` (0.1 mm: 5-8 nm at full bend) and ``low_transfer`` (0.005 mm: about 0.25 nm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

FIBRE_OFFSET_PRESETS_MM = {"standard": 0.1, "low_transfer": 0.005}


@dataclass(frozen=True)
class FbgParams:
    """FBG and interrogator parameters (tags as in ``shared/rig-model.md``).

    Attributes:
        n_fibres: fibres (channels) [P] (2); fibre ``c`` lies on side ``(-1)^(c+1)``.
        n_gratings: gratings per fibre [P] (4).
        first_grating_mm: arc length of grating 1's centre from the base, mm [E].
        spacing_mm: centre-to-centre spacing, mm [P] (8).
        grating_length_mm: length over which curvature is averaged, mm [E] (3).
        bragg_nm: ``(F, G)`` nominal Bragg wavelengths at ``room_temperature_k``, nm [E];
            distinct, and far enough apart that peaks never cross.
        photoelastic: effective photo-elastic coefficient ``p_e`` [S] (0.215).
        thermal_pm_per_k: temperature sensitivity at 1550 nm, pm/K [S] (10); scaled with
            ``lambda_B`` per grating.
        offset_preset: ``standard`` or ``low_transfer`` (see module doc) [E].
        fibre_offset_mm: explicit ``delta`` in mm; overrides the preset when > 0.
        axial_stiffness_n: ``EA`` of the notched section, N [E]; the tendon tension's
            common-mode compression is ``T / EA``.
        white_noise_pm: interrogator white noise per peak, pm (1 sigma) [E].
        drift_pm: stationary sigma of the slow per-peak drift, pm [E].
        drift_tau_s: its correlation time, s [E].
        quantum_pm: peak quantisation, pm [E] (0.1).
        room_temperature_k: temperature at which ``bragg_nm`` hold, K.
        temp_drift_k: sigma of the slow room-temperature wander, K [E].
        temp_tau_s: its correlation time, s [E].
        temp_trend_k_per_h: largest linear room trend, K/h (drawn per run) [E].
        gradient_max_k: largest inter-fibre temperature difference, K [E] (0.05).
        min_separation_nm: smallest allowed gap between neighbouring peaks of one fibre, nm.
        strain_gain: ``(F, G)`` multiplicative strain-transfer factor per grating (bonding and
            offset differences between gratings of a real sensor) [E]; empty = all 1.
    """

    n_fibres: int = 2
    n_gratings: int = 4
    first_grating_mm: float = 5.0
    spacing_mm: float = 8.0
    grating_length_mm: float = 3.0
    bragg_nm: tuple = ((1530.0, 1545.0, 1560.0, 1575.0), (1530.4, 1545.3, 1559.6, 1574.7))
    photoelastic: float = 0.215
    thermal_pm_per_k: float = 10.0
    offset_preset: str = "standard"
    fibre_offset_mm: float = 0.0
    axial_stiffness_n: float = 5.0e4
    white_noise_pm: float = 0.7
    drift_pm: float = 1.0
    drift_tau_s: float = 300.0
    quantum_pm: float = 0.1
    room_temperature_k: float = 295.15
    temp_drift_k: float = 0.3
    temp_tau_s: float = 900.0
    temp_trend_k_per_h: float = 1.0
    gradient_max_k: float = 0.05
    min_separation_nm: float = 1.0
    strain_gain: tuple = ()

    def __post_init__(self) -> None:
        bragg = np.asarray(self.bragg_nm, dtype=np.float64)
        if len(self.strain_gain):
            gain = np.asarray(self.strain_gain, dtype=np.float64)
            if gain.shape != (self.n_fibres, self.n_gratings) or np.any(gain <= 0):
                raise ConfigError(
                    f"fbg.strain_gain must be {self.n_fibres} x {self.n_gratings} positive "
                    f"factors, got shape {gain.shape}"
                )
            object.__setattr__(self, "strain_gain", tuple(tuple(float(v) for v in r) for r in gain))
        if bragg.shape != (self.n_fibres, self.n_gratings):
            raise ConfigError(
                f"fbg.bragg_nm must be {self.n_fibres} x {self.n_gratings}, got {bragg.shape}"
            )
        if np.any(np.diff(bragg, axis=1) <= 0):
            raise ConfigError("fbg.bragg_nm must increase along each fibre (grating 1 lowest)")
        if self.offset_preset not in FIBRE_OFFSET_PRESETS_MM:
            raise ConfigError(
                f"fbg.offset_preset must be one of {sorted(FIBRE_OFFSET_PRESETS_MM)}, "
                f"got {self.offset_preset!r}"
            )
        if self.first_grating_mm - self.grating_length_mm / 2 < 0 or self.quantum_pm <= 0:
            raise ConfigError("fbg: gratings must lie on the CDM and quantum_pm must be > 0")
        object.__setattr__(self, "bragg_nm", tuple(tuple(float(v) for v in r) for r in bragg))

    @property
    def delta_mm(self) -> float:
        """Effective fibre offset from the neutral axis, mm."""
        if self.fibre_offset_mm > 0:
            return float(self.fibre_offset_mm)
        return FIBRE_OFFSET_PRESETS_MM[self.offset_preset]

    @property
    def centres_mm(self) -> np.ndarray:
        """``(G,)`` grating centres, mm of arc length from the base."""
        return self.first_grating_mm + self.spacing_mm * np.arange(self.n_gratings)

    @property
    def fibre_sides(self) -> np.ndarray:
        """``(F,)`` sign of each fibre's offset: +1 (right of the neutral axis), -1, +1, ..."""
        return np.where(np.arange(self.n_fibres) % 2 == 0, 1.0, -1.0)

    def columns(self) -> list[str]:
        """Raw peak column names in fbg.csv order: ``ch1_p1 .. ch1_pG, ch2_p1, ...``."""
        return [f"ch{c + 1}_p{g + 1}" for c in range(self.n_fibres) for g in range(self.n_gratings)]


def ideal_peaks(
    kappa: np.ndarray,
    tension_n: np.ndarray,
    temperature_k: np.ndarray,
    params: FbgParams,
    gradient_k: float = 0.0,
) -> np.ndarray:
    """Noise-free Bragg peaks by Eq. 1.

    Args:
        kappa: ``(M, G)`` mean curvature over each grating, 1/mm.
        tension_n: ``(M,)`` tendon tension, N.
        temperature_k: ``(M,)`` temperature of fibre 1, K.
        params: the :class:`FbgParams`.
        gradient_k: fibre ``c`` is ``c - 1`` times this much warmer than fibre 1, K.
    Returns:
        ``(M, F, G)`` peak wavelengths, nm.
    """
    kappa = np.atleast_2d(np.asarray(kappa, dtype=np.float64))
    bragg = np.asarray(params.bragg_nm)  # (F, G)
    eps_axial = -np.asarray(tension_n, dtype=np.float64) / params.axial_stiffness_n  # (M,)
    eps = params.fibre_sides[None, :, None] * params.delta_mm * kappa[:, None, :]
    if len(params.strain_gain):
        eps = eps * np.asarray(params.strain_gain)[None]
    eps = eps + eps_axial[:, None, None]
    d_temp = (np.asarray(temperature_k, dtype=np.float64) - params.room_temperature_k)[
        :, None, None
    ]
    d_temp = d_temp + gradient_k * np.arange(params.n_fibres)[None, :, None]
    # thermal_pm_per_k is quoted at 1550 nm; (alpha_Lambda + alpha_n) is wavelength-free.
    alpha = params.thermal_pm_per_k * 1e-3 / 1550.0
    return bragg[None] * (1.0 + (1.0 - params.photoelastic) * eps + alpha * d_temp)


def ar1(
    n: int,
    sigma: float,
    tau_s: float,
    dt_s: float,
    rng: np.random.Generator,
    shape: tuple[int, ...] = (),
) -> np.ndarray:
    """Stationary AR(1) (discretised Ornstein-Uhlenbeck) series, ``(n, *shape)``.

    ``x_{i+1} = a x_i + sqrt(1 - a^2) sigma e_i`` with ``a = exp(-dt / tau)``, started in the
    stationary distribution.
    """
    from scipy.signal import lfilter

    a = float(np.exp(-dt_s / tau_s)) if tau_s > 0 else 0.0
    e = rng.standard_normal((n, *shape))
    e[0] *= sigma
    e[1:] *= sigma * np.sqrt(1.0 - a * a)
    zi_shape = (1, *shape)
    return lfilter([1.0], [1.0, -a], e, axis=0, zi=np.zeros(zi_shape))[0]


def room_temperature(t_s: np.ndarray, rng: np.random.Generator, params: FbgParams) -> np.ndarray:
    """Room temperature at times ``t_s`` ``(M,)`` (sorted, s): a drawn linear trend plus slow
    AR(1) wander around ``room_temperature_k``; ``(M,)`` K."""
    t = np.asarray(t_s, dtype=np.float64)
    if t.size == 0:
        return t.copy()
    trend = rng.uniform(-1.0, 1.0) * params.temp_trend_k_per_h / 3600.0
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    wander = ar1(t.size, params.temp_drift_k, params.temp_tau_s, dt, rng)
    return params.room_temperature_k + trend * (t - t[0]) + wander


def measure(
    kappa: np.ndarray,
    tension_n: np.ndarray,
    t_s: np.ndarray,
    rng: np.random.Generator,
    params: FbgParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the interrogator's raw peaks for one run.

    Args:
        kappa: ``(M, G)`` mean curvature over each grating at the samples' true times, 1/mm.
        tension_n: ``(M,)`` tendon tension, N.
        t_s: ``(M,)`` true sample times, s (sorted).
        rng: the run's FBG random stream.
        params: the :class:`FbgParams`.
    Returns:
        ``(peaks (M, F, G) nm, quantised to quantum_pm; temperature (M,) K of fibre 1)``.

    Raises:
        ConfigError: two peaks of one fibre came closer than ``min_separation_nm`` (choose
            Bragg wavelengths further apart).
    """
    m = np.asarray(t_s).size
    temperature = room_temperature(t_s, rng, params)
    gradient = rng.uniform(-1.0, 1.0) * params.gradient_max_k / max(params.n_fibres - 1, 1)
    peaks = ideal_peaks(kappa, tension_n, temperature, params, gradient)
    dt = float(np.median(np.diff(t_s))) if m > 1 else 0.01
    shape = (params.n_fibres, params.n_gratings)
    peaks = peaks + 1e-3 * ar1(m, params.drift_pm, params.drift_tau_s, dt, rng, shape)
    peaks = peaks + 1e-3 * params.white_noise_pm * rng.standard_normal((m, *shape))
    q = params.quantum_pm * 1e-3
    peaks = np.round(peaks / q) * q
    if m and np.min(np.diff(peaks, axis=2)) < params.min_separation_nm:
        raise ConfigError(
            "fbg: neighbouring Bragg peaks came closer than "
            f"{params.min_separation_nm} nm; choose bragg_nm further apart"
        )
    return peaks, temperature
