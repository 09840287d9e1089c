"""Specifications of gtkit.dataset.pairing: nearest / interpolated pairing and the clock-offset estimator."""

from __future__ import annotations

import numpy as np
import pytest

from gtkit.dataset.builder import tip_angle_deg
from gtkit.dataset.pairing import (
    OffsetEstimate,
    OffsetParams,
    PairingParams,
    estimate_clock_offset,
    pair_times,
    pool_offsets,
)
from gtkit.errors import ConfigError, InputError

RATE = 100.0


def fbg_grid(n=2000, t0=0.0):
    return t0 + np.arange(n) / RATE


def test_nearest_pairing_reproduces_known_offsets():
    rng = np.random.default_rng(0)
    tf = fbg_grid()
    k = rng.choice(np.arange(5, 1990), 150, replace=False)
    d = rng.uniform(-0.0049, 0.0049, k.size)  # frame sits d after sample k
    tc = tf[k] + d
    res = pair_times(tc, tf)
    assert res.keep.all() and res.n_dropped == 0
    np.testing.assert_array_equal(res.index, k)
    np.testing.assert_allclose(res.dt, -d, atol=1e-12)
    assert res.mean_abs_dt_s == pytest.approx(np.abs(d).mean(), abs=1e-12)
    assert res.max_abs_dt_s == pytest.approx(np.abs(d).max(), abs=1e-12)


def test_clock_offset_parameter_shifts_the_camera_times():
    rng = np.random.default_rng(1)
    tf = fbg_grid()
    k = np.arange(20, 1900, 7)
    d = rng.uniform(-0.004, 0.004, k.size)
    offset = 0.2537  # FBG clock ahead of the camera clock
    tc = tf[k] + d - offset
    plain = pair_times(tc, tf)
    assert not np.array_equal(plain.index[plain.keep], k[plain.keep])
    res = pair_times(tc, tf, PairingParams(clock_offset_s=offset))
    np.testing.assert_array_equal(res.index, k)
    np.testing.assert_allclose(res.dt, -d, atol=1e-9)


def test_interpolated_pairing_is_exact_on_a_linear_signal():
    rng = np.random.default_rng(2)
    tf = fbg_grid() + rng.uniform(-0.001, 0.001, 2000)  # jittered, still increasing
    values = np.column_stack([3.0 + 0.5 * tf, -2.0 * tf])
    tc = rng.uniform(tf[1], tf[-2], 300)
    offset = -0.031
    res = pair_times(tc - offset, tf, PairingParams(method="interpolate", clock_offset_s=offset))
    assert res.keep.all()
    got = res.apply(values)
    np.testing.assert_allclose(got, np.column_stack([3.0 + 0.5 * tc, -2.0 * tc]), atol=1e-9)
    # dt still reports the nearest sample's distance
    near = np.abs(tf[None, :] - tc[:, None]).min(axis=1)
    np.testing.assert_allclose(np.abs(res.dt), near, atol=1e-12)
    # a frame exactly on a sample gets that sample
    exact = pair_times(tf[[10, 11]], tf, PairingParams(method="interpolate"))
    np.testing.assert_allclose(exact.apply(values), values[[10, 11]], atol=1e-12)


def test_frames_without_a_sample_in_tolerance_are_dropped_and_counted():
    tf = fbg_grid(1000)
    hole = (tf > 4.0) & (tf < 4.2)  # 200 ms with no samples
    tf = tf[~hole]
    tc = np.array([-0.5, 0.002, 4.1, 4.0051, 5.0, 9.99, 10.5, np.nan])
    res = pair_times(tc, tf)
    assert res.keep.tolist() == [False, True, False, True, True, True, False, False]
    assert res.drop_counts == {"camera_time_missing": 1, "no_fbg_within_tolerance": 3}
    tight = pair_times(tc, tf, PairingParams(tolerance_s=0.001))
    assert tight.keep.tolist() == [False, False, False, False, True, True, False, False]
    interp = pair_times(tc, tf, PairingParams(method="interpolate"))
    # the hole is never bridged, the end of the log is not extrapolated
    assert interp.keep.tolist() == [False, True, False, False, True, True, False, False]
    assert interp.drop_counts == {
        "camera_time_missing": 1,
        "fbg_gap": 2,
        "no_fbg_within_tolerance": 2,
    }


def test_invalid_samples_are_never_paired():
    tf = fbg_grid(100)
    valid = np.ones(100, bool)
    valid[50] = False
    res = pair_times(np.array([0.5001]), tf, valid=valid)
    assert res.index[0] == 51 and res.dt[0] == pytest.approx(0.0099)
    gap = np.zeros(100, bool)
    gap[51] = True  # a logged gap between 50 and 51 blocks interpolation across it
    res = pair_times(np.array([0.505]), tf, PairingParams(method="interpolate"), gap_before=gap)
    assert res.keep.tolist() == [False]


def test_unflagged_disorder_is_refused():
    tf = fbg_grid(10)
    tf[5] = tf[3]
    with pytest.raises(InputError, match="not strictly increasing"):
        pair_times(np.array([0.01]), tf)


def test_bad_params_are_config_errors():
    with pytest.raises(ConfigError, match="method"):
        PairingParams(method="closest")
    with pytest.raises(ConfigError, match="tolerance_s"):
        PairingParams(tolerance_s=0.0)


# --------------------------------------------------------------------------- clock offset

L_MM = 35.0


def _bending_run(offset_s, *, seed, dur=60.0, marker_noise_mm=0.01, fbg_noise_nm=0.001):
    """A constant-curvature bend seen by both logs: camera markers and FBG features.

    Returns camera times, in-plane markers (N, 30, 2), FBG times (FBG clock), features (M, 8).
    """
    rng = np.random.default_rng(seed)
    kmax = np.radians(80.0) / L_MM

    def kappa(t):
        ph = np.clip((t - 3.0) / (dur - 6.0), 0, 1)
        # an up-and-down bend with an asymmetric (faster) release, as with cable slack
        return kmax * np.sin(np.pi * ph**0.7) ** 2 + 1e-9

    tf_true = np.arange(0.0, dur, 0.01) + rng.uniform(0, 0.01)
    gain = np.array([1.0, 0.95, 0.9, 0.85])
    shift = kappa(tf_true)[:, None] * 0.1 * 1545 * 0.78 * gain  # λ_B (1 - p_e) δ κ, nm
    X = np.column_stack([shift, -shift]) + rng.normal(0, fbg_noise_nm, (tf_true.size, 8))
    tc = np.arange(0.0, dur, 1 / 15) + rng.uniform(0, 1 / 15)
    s = 0.6 + 1.2 * np.arange(30)
    k = kappa(tc)[:, None]
    xy = np.stack([(1 - np.cos(k * s)) / k, np.sin(k * s) / k], axis=-1)
    xy += rng.normal(0, marker_noise_mm, xy.shape)
    return tc, xy, tf_true + offset_s, X


@pytest.mark.parametrize(
    ("offset_s", "seed"), [(0.0, 0), (0.0037, 1), (0.137, 2), (-0.25, 3), (0.61, 4)]
)
def test_clock_offset_estimator_recovers_an_injected_offset_within_2_ms(offset_s, seed):
    tc, xy, tf, X = _bending_run(offset_s, seed=seed)
    tip = tip_angle_deg(xy, 8, base="run")
    est = estimate_clock_offset(tc, tip, tf, X)
    assert abs(est.offset_s - offset_s) < 0.002
    assert est.correlation > 0.99 and not est.at_edge and est.trusted(0.9)


def test_pc1_bending_signal_also_recovers_the_offset():
    tc, xy, tf, X = _bending_run(-0.083, seed=7, marker_noise_mm=0.005)
    est = estimate_clock_offset(
        tc, tip_angle_deg(xy, 8, base="run"), tf, -X, OffsetParams(signal="pc1")
    )
    assert abs(est.offset_s + 0.083) < 0.002


def test_an_offset_outside_the_search_range_is_not_trusted():
    tc, xy, tf, X = _bending_run(1.5, seed=5)
    est = estimate_clock_offset(tc, tip_angle_deg(xy, 8), tf, X, OffsetParams(max_offset_s=0.5))
    assert est.at_edge and not est.trusted(0.5)
    # ...but found when the search is centred near it
    est2 = estimate_clock_offset(tc, tip_angle_deg(xy, 8, base="run"), tf, X, initial_offset_s=1.3)
    assert abs(est2.offset_s - 1.5) < 0.002


def test_a_static_run_has_no_offset_to_find():
    tc = np.arange(0, 10, 1 / 15)
    with pytest.raises(InputError, match="does not change"):
        estimate_clock_offset(tc, np.zeros(tc.size), np.arange(0, 10, 0.01), np.zeros((1000, 8)))


def test_estimates_carry_a_standard_error_that_matches_their_scatter():
    errs, ses = [], []
    for seed in range(8):
        tc, xy, tf, X = _bending_run(0.05, seed=100 + seed, marker_noise_mm=0.03, dur=40.0)
        est = estimate_clock_offset(tc, tip_angle_deg(xy, 8, base="run"), tf, X)
        errs.append(est.offset_s - 0.05)
        ses.append(est.stderr_s)
    rms = float(np.sqrt(np.mean(np.square(errs))))
    # white-residual bound: right to within a factor of 2 over 8 runs
    assert 0.5 < rms / float(np.mean(ses)) < 2.0


def _est(off, se):
    return OffsetEstimate(off, 0.999, False, se, 500, 0.01)


def test_pooling_weights_by_variance_and_rejects_a_broken_run():
    ests = [_est(-0.003, 0.001), _est(-0.002, 0.001), _est(-0.0035, 0.002), _est(0.030, 0.001)]
    off, se, used = pool_offsets(ests)
    assert used == [True, True, True, False]
    w = np.array([1e6, 1e6, 0.25e6])
    assert off == pytest.approx(np.sum(w * [-0.003, -0.002, -0.0035]) / w.sum())
    assert se >= 1 / np.sqrt(w.sum())
    with pytest.raises(InputError, match="no run"):
        pool_offsets([_est(0.0, float("inf"))])


def test_interpolation_bridges_one_lost_sample_despite_jitter():
    tf = np.delete(fbg_grid(100), 50)
    tf[50] += 0.0003  # the sample after the loss is 20.3 ms after its predecessor
    res = pair_times(np.array([0.503]), tf, PairingParams(method="interpolate"))
    assert res.keep.tolist() == [True]
    assert res.weight[0] == pytest.approx((0.503 - 0.49) / 0.0203)
