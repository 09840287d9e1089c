"""Specifications of the FBG sensing model (gtkit.sim.fbg_model)."""

from __future__ import annotations

import numpy as np
import pytest

from gtkit.errors import ConfigError
from gtkit.sim.fbg_model import FbgParams, ideal_peaks, measure
from gtkit.sim.mechanics import Cdm, ShapeTable, effective_cable, place_obstacle

P = FbgParams()
CDM = Cdm()


def _local_common_mode(peaks: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per grating, subtract the mean shift of the fibres (the paper's mode correction)."""
    delta = peaks - reference
    return delta - delta.mean(axis=1, keepdims=True)


def _curvature_over_a_bend(obstacle: bool) -> tuple[np.ndarray, np.ndarray]:
    ob = place_obstacle(CDM, "left", 17.5, 0.12) if obstacle else None
    table = ShapeTable.build(CDM, "left", ob)
    motor = np.linspace(0, 5, 300)
    theta, tension, _ = table.at(effective_cable(motor, CDM.params))
    a = CDM.mean_curvature_matrix(P.centres_mm, P.grating_length_mm)
    return theta @ a.T, tension


def test_mode_correction_makes_fibres_antisymmetric_and_cancels_temperature():
    kappa, tension = _curvature_over_a_bend(obstacle=True)
    ref = ideal_peaks(np.zeros((1, 4)), np.zeros(1), np.full(1, P.room_temperature_k), P)
    warm = ideal_peaks(kappa, tension, np.full(len(kappa), P.room_temperature_k + 1.5), P)
    cold = ideal_peaks(kappa, tension, np.full(len(kappa), P.room_temperature_k), P)
    corr_warm = _local_common_mode(warm, ref)
    corr_cold = _local_common_mode(cold, ref)
    np.testing.assert_allclose(corr_warm[:, 1], -corr_warm[:, 0], atol=1e-12)
    # A uniform 1.5 K change moves raw peaks by ~15 pm but the corrected values by < 0.01 pm:
    # only the tiny lambda_B-proportional cross term of Eq. 1 remains.
    assert np.abs(warm - cold).min() > 0.014
    np.testing.assert_allclose(corr_warm, corr_cold, atol=1e-5)


def test_strain_sign_follows_the_fibre_side():
    kappa = np.array([[0.02, 0.03, 0.04, 0.05]])  # left (counter-clockwise) bend
    peaks = ideal_peaks(kappa, np.zeros(1), np.full(1, P.room_temperature_k), P)
    shift = peaks[0] - np.asarray(P.bragg_nm)
    assert np.all(shift[0] > 0) and np.all(shift[1] < 0)  # fibre 1 in tension, fibre 2 compressed
    # Eq. 1: d_lambda = lambda_B (1 - p_e) delta kappa
    expected = np.asarray(P.bragg_nm)[0] * (1 - P.photoelastic) * P.delta_mm * kappa[0]
    np.testing.assert_allclose(shift[0], expected, rtol=1e-12)


@pytest.mark.parametrize(
    ("preset", "low", "high"), [("standard", 4.0, 10.0), ("low_transfer", 0.2, 0.5)]
)
def test_full_bend_shift_magnitude_of_each_offset_preset(preset, low, high):
    kappa, tension = _curvature_over_a_bend(obstacle=False)
    p = FbgParams(offset_preset=preset)
    peaks = ideal_peaks(kappa, np.zeros_like(tension), np.full(len(kappa), p.room_temperature_k), p)
    largest = np.abs(peaks - np.asarray(p.bragg_nm)).max()
    assert low <= largest <= high  # rig-model: 5-8 nm at 0.1 mm, about 0.25 nm at 0.005 mm


def test_measured_peaks_never_cross_and_are_quantised():
    kappa, tension = _curvature_over_a_bend(obstacle=True)
    t = np.arange(len(kappa)) * 0.01
    peaks, temperature = measure(kappa, tension, t, np.random.default_rng(0), P)
    assert peaks.shape == (len(kappa), 2, 4) and temperature.shape == (len(kappa),)
    assert np.diff(peaks, axis=2).min() > P.min_separation_nm
    counts = peaks / (P.quantum_pm * 1e-3)
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)


def test_interrogator_noise_and_drift_levels():
    n = 60_000  # 10 min at 100 Hz, straight CDM
    t = np.arange(n) * 0.01
    p = FbgParams(temp_drift_k=0.0, temp_trend_k_per_h=0.0, gradient_max_k=0.0)
    peaks, _ = measure(np.zeros((n, 4)), np.zeros(n), t, np.random.default_rng(1), p)
    pm = (peaks - np.asarray(p.bragg_nm)) * 1e3
    white = np.diff(pm, axis=0).std() / np.sqrt(2)
    assert white == pytest.approx(p.white_noise_pm, rel=0.1)
    slow = np.array([np.convolve(pm[:, 0, g], np.ones(500) / 500, "valid") for g in range(4)])
    assert 0.2 < slow.std(axis=1).mean() < 3.0  # rig-model: 1-2 pm drift over 10 min


def test_same_stream_seed_gives_identical_peaks():
    kappa, tension = _curvature_over_a_bend(obstacle=False)
    t = np.arange(len(kappa)) * 0.01
    a, _ = measure(kappa, tension, t, np.random.default_rng(5), P)
    b, _ = measure(kappa, tension, t, np.random.default_rng(5), P)
    c, _ = measure(kappa, tension, t, np.random.default_rng(6), P)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_bad_fbg_parameters_raise_config_errors():
    with pytest.raises(ConfigError, match="bragg_nm must be 2 x 4"):
        FbgParams(bragg_nm=((1530.0, 1545.0),))
    with pytest.raises(ConfigError, match="increase"):
        FbgParams(bragg_nm=((1545.0, 1530.0, 1560.0, 1575.0), (1530.0, 1545.0, 1560.0, 1575.0)))
    with pytest.raises(ConfigError, match="offset_preset"):
        FbgParams(offset_preset="huge")
    close = ((1530.0, 1545.0, 1560.0, 1575.0), (1530.4, 1545.3, 1559.6, 1560.3))
    kappa, tension = _curvature_over_a_bend(obstacle=False)
    with pytest.raises(ConfigError, match="closer than"):
        measure(
            kappa,
            tension,
            np.arange(len(kappa)) * 0.01,
            np.random.default_rng(0),
            FbgParams(bragg_nm=close),
        )
