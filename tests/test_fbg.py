"""Specifications of gtkit.fbg.processing: log validation, reference state, mode correction, features."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from gtkit.errors import ConfigError, InputError
from gtkit.fbg.processing import (
    FbgCheckParams,
    FbgFlag,
    FbgLayout,
    FbgOptions,
    FbgProcessor,
    ReferenceParams,
    detect_quiet_start,
    fbg_log_from_arrays,
    load_reference,
    mode_correct,
    read_fbg_csv,
    reference_state,
)

BRAGG = np.array([1530.0, 1545.0, 1560.0, 1575.0])
P_E = 0.22
NOISE_NM = 0.001  # 1 pm white noise per peak, the interrogator's upper figure


def bend_profile(t: np.ndarray, t_start: float = 2.0, t_end: float = 18.0) -> np.ndarray:
    """Smooth 0 -> 1 -> 0 bend between t_start and t_end (dimensionless)."""
    ph = np.clip((t - t_start) / (t_end - t_start), 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(2.0 * np.pi * ph))


def synth_peaks(
    t, *, fibres=2, strain_max=1.0e-3, temp_K=None, noise=NOISE_NM, seed=0, t_start=2.0
):
    """Raw peaks (M, F, G) nm of Eq. 1: λ_B((1 - p_e) ε + 6.5e-6 ΔT) + λ_B + noise.

    Fibres sit at angles 2π f / F around the axis, so strain = ε_max cos(angle) (tension on fibre 1).
    Returns (peaks, strain (M, F, G)).
    """
    rng = np.random.default_rng(seed)
    ang = 2 * np.pi * np.arange(fibres) / fibres
    grating_gain = np.array([1.0, 0.9, 0.8, 0.7])  # curvature varies along the CDM
    eps = (
        strain_max
        * bend_profile(t, t_start)[:, None, None]
        * np.cos(ang)[None, :, None]
        * grating_gain
    )
    dT = np.zeros_like(t) if temp_K is None else temp_K
    peaks = BRAGG * (1.0 + (1 - P_E) * eps + 6.5e-6 * dT[:, None, None])
    return peaks + rng.normal(0.0, noise, peaks.shape), eps


def write_csv(path: Path, t, peaks, names=None, time_name="t", blanks=()):
    M, F, G = peaks.shape
    names = names or [f"ch{c}_p{g}" for c in range(1, F + 1) for g in range(1, G + 1)]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([time_name, *names])
        flat = peaks.reshape(M, -1)
        for i in range(M):
            row = [f"{t[i]:.6f}"] + [f"{v:.6f}" for v in flat[i]]
            for bi, bj in blanks:
                if bi == i:
                    row[1 + bj] = ""
            w.writerow(row)
    return path


def test_uniform_temperature_ramp_vanishes_after_mode_correction():
    t = np.arange(0.0, 20.0, 0.01)
    ramp = np.linspace(0.0, 3.0, t.size)  # 3 K over 20 s: ~30 pm, 30x the noise
    clean, eps = synth_peaks(t, temp_K=None, noise=0.0)
    hot, _ = synth_peaks(t, temp_K=ramp, noise=NOISE_NM, seed=1)
    log = fbg_log_from_arrays(t, hot)
    proc = FbgProcessor(reference_state(log), options=FbgOptions())
    truth = FbgProcessor(BRAGG[None].repeat(2, 0)).features(clean)
    residual = proc.features(hot) - truth
    # The mode-corrected noise of two fibres is (n1 - n2) / 2, i.e. sigma / sqrt(2), plus the
    # reference mean's error; the 30 pm ramp must leave nothing above that.
    assert np.sqrt(np.mean(residual**2)) < NOISE_NM
    assert np.abs(residual).max() < 5 * NOISE_NM
    # Without mode correction the ramp is plainly there: the test is not vacuous.
    raw = FbgProcessor(proc.reference, options=FbgOptions(mode_correction=False)).features(hot)
    assert np.abs(raw - (clean - BRAGG).reshape(t.size, -1)).max() > 0.015


def test_two_fibre_corrected_features_are_antisymmetric():
    rng = np.random.default_rng(3)
    delta = rng.normal(0, 1, (50, 2, 4))
    c = mode_correct(delta)
    np.testing.assert_allclose(c[:, 1], -c[:, 0], atol=1e-12)
    np.testing.assert_allclose(c[:, 0], (delta[:, 0] - delta[:, 1]) / 2, atol=1e-12)


def test_three_fibres_mode_correction_removes_common_shift_and_keeps_bending():
    t = np.arange(0.0, 20.0, 0.01)
    layout = FbgLayout(fibres=3, gratings=4)
    hot, eps = synth_peaks(t, fibres=3, temp_K=np.linspace(0, 2, t.size), noise=0.0)
    proc = FbgProcessor(BRAGG[None].repeat(3, 0), layout, FbgOptions(strain=True, p_e=P_E))
    feats = proc.features(hot).reshape(-1, 3, 4)
    np.testing.assert_allclose(feats.sum(axis=1), 0.0, atol=1e-6)
    # cos strain pattern over 3 fibres has zero mean, so mode-corrected strain equals the strain.
    np.testing.assert_allclose(feats, eps * 1e6, atol=0.05)  # µε; temperature left no trace


def test_strain_conversion_follows_eq2():
    eps = 400e-6
    ref = np.tile(BRAGG, (2, 1))
    peaks = ref * (1 + (1 - P_E) * np.array([[eps], [-eps]]))
    f = FbgProcessor(ref, options=FbgOptions(strain=True, p_e=P_E)).features(peaks)
    np.testing.assert_allclose(f[0, :4], 400.0, rtol=1e-9)
    np.testing.assert_allclose(f[0, 4:], -400.0, rtol=1e-9)
    n = FbgProcessor(ref, options=FbgOptions(normalise=True)).features(peaks)
    np.testing.assert_allclose(n[0, :4], (1 - P_E) * eps, rtol=1e-9)
    nm = FbgProcessor(ref).features(peaks)
    np.testing.assert_allclose(nm[0, :4], BRAGG * (1 - P_E) * eps, rtol=1e-9)


def test_processor_round_trips_and_live_sample_matches_batch(tmp_path):
    t = np.arange(0.0, 5.0, 0.01)
    peaks, _ = synth_peaks(t, t_start=1.0)
    proc = FbgProcessor(peaks[:50].mean(0), options=FbgOptions(normalise=True))
    proc.save(tmp_path / "proc.json")
    back = FbgProcessor.load(tmp_path / "proc.json")
    np.testing.assert_array_equal(back.reference, proc.reference)
    assert back.options == proc.options and back.layout == proc.layout
    batch = proc.features(peaks)
    assert batch.shape == (t.size, 8)
    np.testing.assert_array_equal(back.features(peaks[123]), batch[123:124])
    assert proc.feature_columns == [f"dl_ch{c}_p{g}" for c in (1, 2) for g in (1, 2, 3, 4)]
    assert load_reference(tmp_path / "proc.json").tolist() == proc.reference.tolist()


def test_processor_check_flags_live_outliers():
    proc = FbgProcessor(np.tile(BRAGG, (2, 1)))
    good = np.tile(BRAGG, (2, 1)) + 2.0
    swapped = good.copy()
    swapped[0, [0, 1]] = swapped[0, [1, 0]]
    lost = good.copy()
    lost[1, 2] = np.nan
    flags = proc.check(np.stack([good, swapped, lost]))
    assert flags.tolist() == [0, int(FbgFlag.OUT_OF_BAND), int(FbgFlag.NAN_PEAK)]


def test_one_fibre_mode_correction_is_refused():
    with pytest.raises(ConfigError, match="at least 2 fibres"):
        FbgProcessor(BRAGG[None], FbgLayout(fibres=1))


def test_bad_log_is_flagged_with_counts(tmp_path):
    t = np.round(np.arange(0.0, 10.0, 0.01), 6)
    peaks, _ = synth_peaks(t)
    t = t.copy()
    t[300] = t[299] - 0.004  # one backward step
    t[501] = t[500]  # duplicates
    t[801] = t[800]
    keep = np.ones(t.size, bool)
    keep[700:710] = False  # a 100 ms hole in the log
    peaks[400, 0, 1] = np.nan  # NaN peak
    peaks[[600, 601], 0, :2] = peaks[[600, 601], 0, 1::-1]  # swapped peaks p1 <-> p2
    peaks[650, 1, 1:3] = peaks[650, 1, 2:4]  # peak 2 lost: p3 and p4 move down an index
    path = write_csv(tmp_path / "fbg.csv", t[keep], peaks[keep], blanks=[(405, 3)])  # empty cell
    log = read_fbg_csv(path)
    c = log.report.counts
    assert c["NOT_INCREASING"] == 1
    assert c["DUPLICATE"] == 2
    assert c["GAP"] == 1 and log.report.n_gaps == 1
    assert log.report.longest_gap_s == pytest.approx(0.11, abs=1e-6)
    assert c["NAN_PEAK"] == 2
    assert c["OUT_OF_BAND"] == 3
    assert c["BAD_TIME"] == 0
    assert log.report.n_valid == log.report.n_samples - 8
    assert log.report.rate_hz == pytest.approx(100.0, rel=1e-3)
    # Never used silently: the valid samples are strictly increasing and all peaks in band.
    v = log.valid
    assert np.all(np.diff(log.t[v]) > 0)
    assert not v[np.flatnonzero(np.isclose(log.t, 6.0))].any()  # first swapped sample
    assert any("not_increasing: 1" in p for p in log.report.problems())


def test_a_single_forward_time_glitch_costs_one_sample():
    t = np.arange(0.0, 3.0, 0.01)
    t[100] = 1e6
    peaks, _ = synth_peaks(t, t_start=10.0)
    log = fbg_log_from_arrays(t, peaks)
    assert log.report.counts["NOT_INCREASING"] == 1
    assert not log.valid[100] and log.valid.sum() == t.size - 1


def test_missing_time_is_flagged():
    t = np.arange(0.0, 3.0, 0.01)
    t[5] = np.nan
    log = fbg_log_from_arrays(t, synth_peaks(t, t_start=10.0)[0])
    assert log.report.counts["BAD_TIME"] == 1 and not log.valid[5]


def test_layout_with_three_fibres_and_custom_column_names(tmp_path):
    t = np.arange(0.0, 6.0, 0.01)
    peaks, _ = synth_peaks(t, fibres=3, t_start=3.0)
    names = [f"F{c}G{g}" for c in (1, 2, 3) for g in (1, 2, 3, 4)]
    path = write_csv(tmp_path / "log.csv", t, peaks, names=names, time_name="time")
    layout = FbgLayout.from_dict({"fibres": 3, "time_column": "time", "peak_pattern": "F{c}G{g}"})
    log = read_fbg_csv(path, layout)
    assert log.peaks.shape == (t.size, 3, 4) and log.report.n_valid == t.size
    np.testing.assert_allclose(log.peaks, peaks, atol=1e-6)
    assert layout.feature_columns()[-1] == "dl_ch3_p4"


def test_configured_bragg_bands_catch_a_drifted_start():
    t = np.arange(0.0, 3.0, 0.01)
    peaks, _ = synth_peaks(t, t_start=10.0)
    peaks[:, 0, 0] += 16.0  # past grating 2 (15 nm up): a peak taken by the wrong grating
    assert (
        fbg_log_from_arrays(t, peaks).report.counts["OUT_OF_BAND"] == 0
    )  # bands from the log itself
    layout = FbgLayout(bragg_nm=tuple(BRAGG))
    assert fbg_log_from_arrays(t, peaks, layout).report.counts["OUT_OF_BAND"] == t.size


def test_missing_column_error_names_the_file(tmp_path):
    t = np.arange(0.0, 1.0, 0.01)
    path = write_csv(tmp_path / "fbg.csv", t, synth_peaks(t)[0][:, :, :3])
    with pytest.raises(InputError, match=r"fbg\.csv: missing column\(s\) ch1_p4"):
        read_fbg_csv(path)


def test_non_numeric_log_is_a_clear_error(tmp_path):
    path = tmp_path / "fbg.csv"
    path.write_text(
        "t,ch1_p1,ch1_p2,ch1_p3,ch1_p4,ch2_p1,ch2_p2,ch2_p3,ch2_p4\n0.0,abc,1,1,1,1,1,1,1\n"
    )
    with pytest.raises(InputError, match="not a numeric FBG log"):
        read_fbg_csv(path)
    with pytest.raises(InputError, match="not found"):
        read_fbg_csv(tmp_path / "nope.csv")


def test_quiet_start_is_detected_before_the_bend():
    t = np.arange(0.0, 20.0, 0.01)
    peaks, _ = synth_peaks(t, t_start=2.0, temp_K=np.linspace(0, 1, t.size))
    log = fbg_log_from_arrays(t, peaks)
    t0, t1 = detect_quiet_start(log)
    assert t0 == 0.0
    assert 1.0 <= t1 <= 2.0  # 1.5 s cap, and never into the bend that starts at 2 s
    ref = reference_state(log)
    # mean of >= 100 samples of 1 pm noise (0.1 pm) plus the drift over the window (< 0.5 pm)
    np.testing.assert_allclose(ref, np.tile(BRAGG, (2, 1)), atol=1e-3)


def test_no_quiet_start_is_an_error_unless_a_window_is_given():
    t = np.arange(0.0, 20.0, 0.01)
    peaks, _ = synth_peaks(t, t_start=0.2)
    log = fbg_log_from_arrays(t, peaks, path="run/fbg.csv")
    with pytest.raises(InputError, match=r"run/fbg\.csv: no quiet start"):
        reference_state(log)
    ref = reference_state(log, ReferenceParams(window_s=(0.0, 0.1)))
    np.testing.assert_allclose(ref, np.tile(BRAGG, (2, 1)), atol=1e-3)


def test_reference_from_a_rest_recording(tmp_path):
    t = np.arange(0.0, 2.0, 0.01)
    rest, _ = synth_peaks(t, t_start=100.0, seed=4)
    path = write_csv(tmp_path / "rest.csv", t, rest)
    log = fbg_log_from_arrays(t, synth_peaks(t, t_start=0.0)[0])
    ref = reference_state(log, ReferenceParams(file=str(path)))
    np.testing.assert_allclose(ref, rest.mean(0), atol=1e-6)


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="unknown key"):
        FbgLayout.from_dict({"fibers": 2})
    with pytest.raises(ConfigError, match=r"layout\.fibres: expected an integer"):
        FbgLayout.from_dict({"fibres": "two"})
    with pytest.raises(ConfigError, match="band_fraction"):
        FbgCheckParams(band_fraction=0.0)


def test_a_swap_inside_wide_bands_is_caught_by_the_peak_order():
    t = np.arange(0.0, 3.0, 0.01)
    peaks, _ = synth_peaks(t, t_start=10.0)
    peaks[100, 1, 2] = 1553.0  # between gratings 2 and 3, below grating 2's value: a crossing
    peaks[100, 1, 1] = 1554.0
    wide = FbgCheckParams(band_fraction=1.0)
    log = fbg_log_from_arrays(t, peaks, checks=wide)
    assert log.report.counts["OUT_OF_BAND"] == 1 and not log.valid[100]


def test_a_full_bend_of_8_nm_on_15_nm_gaps_stays_valid():
    # Shifts of a standard fibre offset at full bend reach half the grating gap; a bend moves
    # all gratings of a fibre the same way, so it must not look like a lost peak.
    t = np.arange(0.0, 20.0, 0.01)
    peaks, _ = synth_peaks(t, strain_max=8.0 / (1575 * 0.78) / 0.7)  # grating 4 reaches 8 nm
    d = peaks - BRAGG
    assert np.abs(d).max() > 7.9
    log = fbg_log_from_arrays(t, peaks, layout=FbgLayout(bragg_nm=tuple(BRAGG)))
    assert log.report.counts["OUT_OF_BAND"] == 0
    # ...while the same log with one peak taken by its neighbour's slot is caught
    peaks[1000, 0, 1] = peaks[1000, 0, 2]
    peaks[1000, 0, 2] = peaks[1000, 0, 3]
    peaks[1000, 0, 3] = np.nan
    log = fbg_log_from_arrays(t, peaks, layout=FbgLayout(bragg_nm=tuple(BRAGG)))
    assert log.report.counts["OUT_OF_BAND"] == 1 and log.report.counts["NAN_PEAK"] == 1
