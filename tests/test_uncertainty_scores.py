"""The learned conformal scale (gtkit.shape.scores) and the recipe race (gtkit.shape.race)."""

from __future__ import annotations

import numpy as np
import pytest

from gtkit.errors import ConfigError
from gtkit.shape.network import (
    ShapeEstimator,
    TrainConfig,
    conformal_quantile,
    conformal_scores,
    make_synthetic_table,
    train,
)
from gtkit.shape.race import rung_sizes, successive_halving
from gtkit.shape.scores import SpreadModel


def _draw(rng, n, m, group_scale, sigma_informative):
    """Errors ``(n, m, 2)`` whose size is ``group_scale[g] * marker_scale``; the sigma tracks
    it only when ``sigma_informative``; the distance tracks the group."""
    g = rng.integers(0, len(group_scale), n)
    size = np.asarray(group_scale)[g][:, None] * np.linspace(0.5, 2.0, m)[None, :]
    err = rng.normal(size=(n, m, 2)) * size[..., None]
    base = size if sigma_informative else np.linspace(0.5, 2.0, m)[None, :].repeat(n, 0)
    sigma = base[..., None] * np.exp(rng.normal(0, 0.1, (n, m, 2)))
    distance = np.asarray(group_scale)[g] * np.exp(rng.normal(0, 0.05, n))
    return err, sigma, distance, g


def test_spread_model_recovers_a_known_log_linear_spread():
    rng = np.random.default_rng(0)
    err, sigma, dist, _ = _draw(rng, 4000, 4, [1.0], sigma_informative=True)
    sigma = sigma * np.exp(rng.normal(0, 0.7, (4000, 1, 1)))  # a sigma that varies per row
    err = err * (np.linalg.norm(sigma, axis=-1) / np.linalg.norm(sigma, axis=-1).mean())[..., None]
    sm = SpreadModel.fit(err, sigma, dist)
    assert sm.b_sigma == pytest.approx(1.0, abs=0.1)
    assert sm.c_distance < 0.2


def test_slopes_are_never_negative():
    rng = np.random.default_rng(1)
    err, sigma, dist, _ = _draw(rng, 3000, 3, [1.0], sigma_informative=True)
    # an anti-correlated sigma: errors shrink where sigma grows
    sigma = 1.0 / (sigma + 1e-3)
    sm = SpreadModel.fit(err, sigma, dist)
    assert sm.b_sigma >= 0.0 and sm.c_distance >= 0.0


@pytest.mark.parametrize("informative", [True, False])
def test_split_conformal_covers_exchangeable_data_within_sampling_error(informative):
    """Spread fitted on one split, omegas on another: a third exchangeable split is covered at
    the target within binomial sampling error, per marker, whatever the sigma is worth."""
    rng = np.random.default_rng(2)
    m, target = 3, 0.9
    fit = _draw(rng, 2000, m, [1.0, 4.0], informative)
    cal = _draw(rng, 3000, m, [1.0, 4.0], informative)
    test = _draw(rng, 20000, m, [1.0, 4.0], informative)
    sm = SpreadModel.fit(*fit[:3])
    sc_cal = conformal_scores(cal[0], sm.scale(cal[1], cal[2]))
    om = np.array([conformal_quantile(sc_cal[:, j], target) for j in range(m)])
    inside = conformal_scores(test[0], sm.scale(test[1], test[2])) <= om[None, :]
    # the guarantee: >= target; at most target + 1/(n+1) in expectation; plus sampling error
    se = np.sqrt(target * (1 - target) / 3000) + np.sqrt(target * (1 - target) / 20000)
    for j in range(m):
        assert target - 3 * se <= inside[:, j].mean() <= target + 1 / 3001 + 3 * se


def test_learned_spread_evens_the_coverage_of_groups_the_sigma_cannot_tell_apart():
    rng = np.random.default_rng(3)
    m, target = 3, 0.9
    fit, cal, test = (_draw(rng, n, m, [1.0, 5.0], False) for n in (2000, 3000, 20000))
    per_group = {}
    sm = SpreadModel.fit(*fit[:3])
    for name, scale in (
        ("sigma", lambda d: d[1]),
        ("spread", lambda d: sm.scale(d[1], d[2])),
    ):
        om = conformal_quantile(conformal_scores(cal[0], scale(cal)), target)
        inside = conformal_scores(test[0], scale(test)) <= om
        per_group[name] = [inside[test[3] == g].mean() for g in (0, 1)]
    assert max(abs(c - target) for c in per_group["spread"]) < 0.02
    assert max(abs(c - target) for c in per_group["sigma"]) > 0.05


def test_successive_halving_keeps_the_better_half_and_breaks_ties_by_order():
    calls = []

    def fit(name, rows):
        calls.append((name, rows))
        return {"score": {"a": 3.0, "b": 1.0, "c": 2.0, "d": 1.0}[name] * 1000 / rows}

    winner, records = successive_halving("abcd", [500, 1000], fit)
    assert calls[:4] == [("a", 500), ("b", 500), ("c", 500), ("d", 500)]
    assert calls[4:] == [("b", 1000), ("d", 1000)]
    assert winner == "b" and [r["rung"] for r in records] == [0, 0, 0, 0, 1, 1]
    assert rung_sizes(30000, 8000, 2) == [4000, 8000]
    assert rung_sizes(300, 8000, 1) == [300]


FAST = TrainConfig(
    hidden=(64, 32),
    max_epochs=8,
    batch_size=128,
    block_s=6.0,
    k=30,
    num_threads=1,
    search=(),
)


@pytest.fixture(scope="module")
def table():
    return make_synthetic_table(runs_per_experiment=2, bends_per_run=2, bend_s=8.0, seed=1)


def test_trained_model_keeps_its_learned_spread_through_save_and_is_seeded(table, tmp_path):
    a = train(table, FAST, progress=False)
    b = train(table, FAST, progress=False)
    sp = a.history["interval_spread"]
    assert sp == b.history["interval_spread"] and sp["b_sigma"] >= 0 and sp["c_distance"] >= 0
    a.save(tmp_path / "m.pt")
    c = ShapeEstimator.load(tmp_path / "m.pt")
    x = np.asarray(
        [table.column(f"dl_ch{ch}_p{g}").to_numpy()[:5] for ch in (1, 2) for g in range(1, 5)]
    ).T
    _, sig = a.predict(x, k=30, seed=4)
    np.testing.assert_array_equal(a.interval(sig, x), c.interval(sig, x))
    # without features (or with interval_scale = "sigma") the interval is omega * sigma
    np.testing.assert_allclose(a.interval(sig), a.interval_omega()[:, None] * sig)
    assert not np.allclose(a.interval(sig, x), a.interval(sig))
    s = train(table, FAST.replace(interval_scale="sigma"), progress=False)
    assert "interval_spread" not in s.history


def test_recent_max_is_the_causal_window_maximum_within_each_run():
    from gtkit.shape.scores import recent_max

    rng = np.random.default_rng(5)
    n = 400
    s = rng.random(n)
    run = np.array(["a"] * 200 + ["b"] * 200)
    t = np.concatenate([np.cumsum(rng.random(200) * 0.2)] * 2)
    perm = rng.permutation(n)  # row order must not matter, only (run, t)
    got = recent_max(s[perm], run[perm], t[perm], 1.0)
    ref = np.array([s[(run == run[i]) & (t <= t[i]) & (t >= t[i] - 1.0)].max() for i in range(n)])
    np.testing.assert_array_equal(got, ref[perm])
    # a spike raises later rows of its own run only, and only within the window
    s2 = np.zeros(n)
    s2[50] = 9.0
    r2 = recent_max(s2, run, t, 1.0)
    assert (r2[:50] == 0).all() and (r2[200:] == 0).all() and r2[50] == 9.0
    assert (r2[t > t[50] + 1.0][:150] == 0).all()


def test_point_estimate_is_chosen_on_the_validation_bends_and_used_by_predict(table):
    e = train(table, FAST, progress=False)
    errs = e.history["point_estimate_val_median_mm"]
    chosen = e.history["point_estimate"]
    assert chosen == min(("mc_mean", "deterministic"), key=lambda k: (errs[k], k != "mc_mean"))
    x = np.asarray(
        [table.column(f"dl_ch{ch}_p{g}").to_numpy()[:7] for ch in (1, 2) for g in range(1, 5)]
    ).T
    det, _ = e.predict(x, mc=False)
    e.history["point_estimate"] = "deterministic"
    s1, g1 = e.predict(x, k=30, seed=9)
    np.testing.assert_allclose(s1, det, atol=1e-6)  # the shape is the dropout-off net's
    assert (g1 > 0).all()  # the sigma is still the MC one
    e.history["point_estimate"] = "mc_mean"
    s2, g2 = e.predict(x, k=30, seed=9)
    np.testing.assert_array_equal(g1, g2)
    assert not np.allclose(s2, det)
    fixed = train(table, FAST.replace(point_estimate="mc_mean"), progress=False)
    assert fixed.history["point_estimate"] == "mc_mean"


def test_onnx_export_keeps_the_point_estimate_and_the_learned_interval(table, tmp_path):
    pytest.importorskip("onnxruntime")
    from gtkit.shape.onnx_model import OnnxEstimator, export_onnx

    e = train(table, FAST, progress=False)
    e.history["point_estimate"] = "deterministic"
    path = export_onnx(e, tmp_path / "m.onnx")
    o = OnnxEstimator(path)
    x = np.asarray(
        [table.column(f"dl_ch{ch}_p{g}").to_numpy()[:6] for ch in (1, 2) for g in range(1, 5)]
    ).T
    det, _ = e.predict(x, mc=False)
    s, sig = o.predict(x, k=30, seed=3)
    np.testing.assert_allclose(s, det, atol=1e-4)
    np.testing.assert_allclose(o.interval(sig, x), e.interval(sig, x), rtol=1e-5)
    # the ONNX model warns as the torch one does (gtkit live reads either): per frame by
    # default (no hold), and held, with the same windows, for a model trained to hold
    from gtkit.shape.uncertainty import warning_hold

    assert o.warn_method == e.config.warn_method == "knn_disagreement"
    assert warning_hold(o) is None and warning_hold(e) is None
    np.testing.assert_array_equal(o.warning(x, sig, s), e.warning(x, sig, s))
    for name, v in e.knn_scores(x, s).items():
        np.testing.assert_allclose(o.knn_scores(x, s)[name], v, rtol=1e-6, err_msg=name)
    with pytest.raises(ConfigError, match="needs the estimate's shape"):
        o.warning(x, sig)
    e.config = e.config.replace(warn_method="distance_held")
    o = OnnxEstimator(export_onnx(e, tmp_path / "held.onnx"))
    h_o, h_e = warning_hold(o), warning_hold(e)
    assert (h_o.open_s, h_o.hold_s) == (h_e.open_s, h_e.hold_s) == (0.6, 20.0)
    assert h_o.open_threshold == h_e.open_threshold == e.warn_thresholds["distance_open"]


def test_local_interval_goes_through_the_model_file_and_onnx(table, tmp_path):
    pytest.importorskip("onnxruntime")
    from gtkit.formats.table import read_table
    from gtkit.shape.onnx_model import OnnxEstimator, export_onnx
    from gtkit.shape.scores import fit_local_error
    from gtkit.shape.splits import split_roles
    from gtkit.shape.training import conformal_calibrate

    e = train(table, FAST, progress=False)
    # the synthetic table has a few hundred validation rows: too few for 100 neighbours
    assert e.config.interval_scale == "local" and e.history["interval_local"] is None
    data = read_table(table)
    role, _ = split_roles(data, e.config)
    val, cal = role == "val", role == "calib"
    x = data.features[data.split == "test"][:40]
    _, sig = e.predict(x, k=30, seed=3)
    spread_only = e.interval(sig, x)
    assert fit_local_error(e, data.features[val], data.shapes[val], k=10) is not None
    conformal_calibrate(e, data.features[cal], data.shapes[cal])
    u = e.interval(sig, x)
    assert not np.allclose(u, spread_only)
    e.save(tmp_path / "m.pt")
    np.testing.assert_allclose(ShapeEstimator.load(tmp_path / "m.pt").interval(sig, x), u)
    o = OnnxEstimator(export_onnx(e, tmp_path / "m.onnx"))
    np.testing.assert_allclose(o.interval(sig, x), u, rtol=1e-5)


def _held_reference(v, t, open_s, hold_s):
    """The definition of gtkit.shape.uncertainty.NoveltyHold, by brute force."""
    o = np.array([v[(t >= t[i] - open_s) & (t <= t[i])].min() for i in range(len(v))])
    return np.array([max(v[i], o[(t >= t[i] - hold_s) & (t <= t[i])].max()) for i in range(len(v))])


def test_novelty_hold_is_its_definition_per_run_whatever_the_row_order():
    from gtkit.shape.uncertainty import NoveltyHold, held_novelty

    rng = np.random.default_rng(7)
    n = 300
    v = rng.random(2 * n)
    run = np.array(["a"] * n + ["b"] * n)
    t = np.concatenate([np.cumsum(rng.random(n) * 0.1)] * 2)
    ref = np.concatenate(
        [_held_reference(v[:n], t[:n], 0.3, 2.0), _held_reference(v[n:], t[n:], 0.3, 2.0)]
    )
    hold = NoveltyHold(0.3, 2.0)
    np.testing.assert_array_equal([hold.update(t[i], v[i]) for i in range(n)], ref[:n])
    perm = rng.permutation(2 * n)
    got = held_novelty(v[perm], run[perm], t[perm], 0.3, 2.0)
    np.testing.assert_array_equal(got, ref[perm])


def test_a_lasting_novelty_is_held_a_transient_is_not():
    from gtkit.shape.uncertainty import held_novelty

    t = np.arange(0, 30, 0.05)  # 20 Hz
    run = np.zeros(len(t), dtype=int)
    v = np.zeros(len(t))
    v[(t >= 2.0) & (t < 4.0)] = 1.0  # novel for 2 s
    v[(t >= 25.0) & (t < 25.15)] = 1.0  # 3 frames
    h = held_novelty(v, run, t, open_s=0.6, hold_s=10.0)
    assert (h[t < 2.0] == 0).all()
    # on from the first novel frame, held 10 s after the last frame that ended 0.6 s of novelty
    assert (h[(t >= 2.0) & (t <= 13.9)] == 1).all()
    assert (h[(t > 14.0) & (t < 25.0)] == 0).all()
    # the transient warns while it lasts, and is not held
    assert (h[(t >= 25.0) & (t < 25.15)] == 1).all() and (h[t >= 25.15] == 0).all()


def test_held_warning_score_is_zero_without_novelty_and_positive_exactly_when_it_warns():
    from gtkit.evaluation.metrics import held_distance_score
    from gtkit.formats.table import read_table

    rng = np.random.default_rng(8)
    n = 200
    data = read_table(make_synthetic_table(runs_per_experiment=1, bends_per_run=1, seed=3))
    dnn = type("D", (), {})()
    dnn.warn_thresholds = {"distance": 1.0}
    dnn.config = TrainConfig(warn_open_s=0.5, warn_hold_s=2.0)
    d = rng.random(len(data.t)) * 0.9
    d[n : n + 40] = 3.0
    s = held_distance_score(dnn, d, data)
    assert (s >= 0).all() and s[n] == pytest.approx(2.0)
    from gtkit.shape.uncertainty import held_novelty

    on = held_novelty(d, data.run, data.t, 0.5, 2.0) > 1.0
    np.testing.assert_array_equal(s > 0, on)


def test_local_error_is_the_rms_of_the_nearest_validation_errors_and_survives_its_file():
    from gtkit.shape.scores import LocalError

    rng = np.random.default_rng(9)
    x = rng.normal(size=(500, 3))
    # errors twice as large on one side of the input space
    err = np.abs(rng.normal(size=(500, 2))) * np.where(x[:, :1] > 0, 2.0, 1.0)
    loc = LocalError(x, err, x.mean(0), x.std(0), k=25)
    q = rng.normal(size=(40, 3))
    z = (x - x.mean(0)) / x.std(0)
    zq = (q - x.mean(0)) / x.std(0)
    nb = np.argsort(((zq[:, None, :] - z[None]) ** 2).sum(-1), axis=1)[:, :25]
    ref = np.sqrt(np.mean(err.astype(np.float32).astype(np.float64)[nb] ** 2, axis=1))
    np.testing.assert_allclose(loc.size(q), ref, rtol=1e-6)
    back = LocalError.from_dict(loc.to_dict())
    np.testing.assert_array_equal(back.size(q), loc.size(q))
    far = loc.size(np.array([[3.0, 0, 0], [-3.0, 0, 0]]))
    assert (far[0] > 1.5 * far[1]).all()  # it follows the errors' size


def test_local_interval_keeps_the_split_conformal_guarantee_on_exchangeable_data():
    """Scale learned on one split (spread and local error), omegas on a second: a third
    exchangeable split is covered at the target within binomial sampling error, per marker."""
    from gtkit.shape.scores import LocalError

    rng = np.random.default_rng(10)
    m, target = 3, 0.9

    def draw(n):
        x = rng.normal(size=(n, 2))
        size = np.exp(0.8 * x[:, :1]) * np.linspace(0.5, 2.0, m)[None, :]
        err = rng.normal(size=(n, m, 2)) * size[..., None]
        return x, err, np.ones((n, m, 2))

    xf, ef, sf = draw(3000)
    loc = LocalError(xf, np.linalg.norm(ef, axis=-1), xf.mean(0), xf.std(0), k=100)
    xc, ec, sc = draw(3000)
    xt, et, st = draw(20000)

    def scale(x, s):
        size = np.sqrt(np.linalg.norm(s, axis=-1) * loc.size(x))
        return s / np.linalg.norm(s, axis=-1)[..., None] * size[..., None]

    cal = conformal_scores(ec, scale(xc, sc))
    om = np.array([conformal_quantile(cal[:, j], target) for j in range(m)])
    cov = (conformal_scores(et, scale(xt, st)) <= om[None, :]).mean(axis=0)
    tol = 4 * np.sqrt(target * (1 - target) / 3000)
    assert np.all(np.abs(cov - target) < tol)


def _episodes(rng, n_runs=4, dur_s=120.0, hz=15.0):
    """Streams of a k-NN-like distance: noise at about 1, with three novel episodes of 0.8-1.2 s
    per run at 2-8x that: few frames over a per-frame threshold, far more once held 15 s."""
    run, t, d = [], [], []
    for r in range(n_runs):
        tt = np.arange(0.0, dur_s, 1.0 / hz)
        v = rng.gamma(16.0, 1 / 16.0, len(tt))
        for start in rng.uniform(0, dur_s - 5, 3):
            m = (tt >= start) & (tt < start + rng.uniform(0.8, 1.2))
            v[m] += rng.uniform(1.0, 7.0)
        run += [f"r{r}"] * len(tt)
        t.append(tt)
        d.append(v)
    return np.array(run), np.concatenate(t), np.concatenate(d)


def test_held_opening_threshold_is_the_smallest_that_meets_the_false_alarm_target():
    from gtkit.shape.uncertainty import held_novelty, held_open_threshold, held_warning_flags

    rng = np.random.default_rng(11)
    run, t, d = _episodes(rng)
    # calibration rows: every other 10 s block (the bends between belong to training)
    keep = (t // 10) % 2 == 0
    run, t, d = run[keep], t[keep], d[keep]
    c, rate, gap = 2.0, 0.08, 0.5
    c_open, info = held_open_threshold(d, run, t, c, 0.6, 15.0, rate, gap_s=gap)
    flags = held_warning_flags(d, run, t, {"distance": c, "distance_open": c_open}, 0.6, 15.0, gap)
    assert info["held_at_threshold"] > 2 * rate  # the uncalibrated hold would miss the target
    assert c_open > c and flags.mean() <= rate and info["held"] == pytest.approx(flags.mean())
    # any smaller opening threshold misses the target (c_open is an order statistic of the
    # held distance over the frames the per-frame part leaves quiet)
    h = held_novelty(d, run, t, 0.6, 15.0, gap)
    below = np.max(h[(h < c_open) & (d <= c)])
    lower = held_warning_flags(d, run, t, {"distance": c, "distance_open": below}, 0.6, 15.0, gap)
    assert lower.mean() > rate


def test_streamed_held_warning_is_the_table_one():
    """HeldWarning, fed one frame at a time as gtkit live does, gives held_warning_flags."""
    from gtkit.shape.uncertainty import HeldWarning, held_warning_flags

    run, t, d = _episodes(np.random.default_rng(12))
    thr = {"distance": 2.0, "distance_open": 4.0}
    table = held_warning_flags(d, run, t, thr, 0.6, 15.0)
    for r in np.unique(run):
        m = run == r
        hw = HeldWarning(0.6, 15.0, 2.0, 4.0)
        np.testing.assert_array_equal(
            [hw.update(a, b) for a, b in zip(t[m], d[m], strict=True)], table[m]
        )
    assert table.mean() > (d > 2.0).mean()  # the hold adds warnings beyond the per-frame ones


def test_held_novelty_takes_the_frames_between_calibration_bends_as_not_novel():
    from gtkit.shape.uncertainty import held_novelty

    t = np.concatenate([np.arange(0, 5, 0.1), np.arange(20, 25, 0.1), np.arange(45, 50, 0.1)])
    run = np.zeros(len(t), dtype=int)
    v = np.zeros(len(t))
    v[(t >= 4.0) & (t < 5.0)] = 1.0  # lasts 1 s up to the end of the first bend: opened
    v[(t >= 45.0) & (t < 45.3)] = 1.0  # 0.3 s at the start of a bend: not opened
    h = held_novelty(v, run, t, open_s=0.6, hold_s=18.0, gap_s=0.5)
    assert (h[(t >= 20.0) & (t < 22.5)] == 1).all()  # held over the gap, in the run's time
    assert (h[(t >= 23.0) & (t < 25.0)] == 0).all()  # released 18 s after it
    assert (h[(t >= 45.3)] == 0).all()
    # without gap_s the rows are one stream: the short novelty at the bend start opens
    assert (held_novelty(v, run, t, 0.6, 18.0)[t >= 45.3] == 1).all()


def test_training_calibrates_the_held_warning_on_its_calibration_bends(table, tmp_path):
    import torch

    from gtkit.evaluation.metrics import held_distance_score
    from gtkit.formats.table import read_table
    from gtkit.shape.splits import split_roles
    from gtkit.shape.uncertainty import HeldWarning, held_warning_flags, warning_hold

    e = train(table, FAST.replace(warn_method="distance_held"), progress=False)
    thr, cal_info = e.warn_thresholds, e.history["calibration"]
    assert thr["distance_open"] >= thr["distance"]
    data = read_table(table)
    role, _ = split_roles(data, e.config)
    cal = role == "calib"
    d = e.distance(data.features[cal])
    gap = 5.0 * float(np.median(np.diff(np.sort(data.t[cal][data.run[cal] == data.run[cal][0]]))))
    open_s, hold_s = e.config.warn_open_s, e.config.warn_hold_s
    flags = held_warning_flags(d, data.run[cal], data.t[cal], thr, open_s, hold_s, gap)
    fa = cal_info["false_alarm_calib"]["distance_held"]
    assert fa == pytest.approx(flags.mean()) and fa <= 1.0 - e.config.warn_quantile + 1e-12
    hw = warning_hold(e)
    assert isinstance(hw, HeldWarning) and hw.open_threshold == thr["distance_open"]
    # a model file written before the opening threshold holds at the per-frame threshold
    e.save(tmp_path / "m.pt")
    raw = torch.load(tmp_path / "m.pt", weights_only=True)
    raw["warn_thresholds"].pop("distance_open")
    torch.save(raw, tmp_path / "old.pt")
    old = ShapeEstimator.load(tmp_path / "old.pt")
    assert "distance_open" not in old.warn_thresholds
    assert warning_hold(old).open_threshold == thr["distance"]
    ts = data.split == "test"
    sub = data.subset(ts)
    d_test = old.distance(sub.features)
    s_old = held_distance_score(old, d_test, sub)
    from gtkit.shape.uncertainty import held_novelty

    h = held_novelty(d_test, sub.run, sub.t, open_s, hold_s)
    np.testing.assert_allclose(s_old, np.maximum(h / thr["distance"] - 1.0, 0.0))


def test_knn_disagreement_is_the_largest_marker_distance_to_the_neighbours_mean_shape():
    from gtkit.shape.uncertainty import DistanceScore

    rng = np.random.default_rng(3)
    ref = rng.normal(size=(50, 4))
    shapes = rng.normal(size=(50, 3, 2))
    score = DistanceScore(ref, k=1, ref_shapes=shapes)
    d, idx = score.neighbours(ref[[7, 11]])
    assert idx[:, 0].tolist() == [7, 11] and np.allclose(d, 0.0)
    est = shapes[[7, 11]].copy()
    est[0, 2] += [0.3, 0.4]  # one marker 0.5 mm off; the other sample exact
    np.testing.assert_allclose(score.disagreement(est, idx), [0.5, 0.0], atol=1e-12)
    # with k neighbours the reference is their mean shape
    two = DistanceScore(ref, k=2, ref_shapes=shapes)
    _, idx2 = two.neighbours(ref[[7]])
    mean = shapes[idx2[0]].mean(axis=0)
    np.testing.assert_allclose(two.disagreement(mean[None], idx2), [0.0], atol=1e-12)
    assert two.disagreement(mean[None] + [1.0, 0.0], idx2)[0] == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="carries no shapes"):
        DistanceScore(ref, k=1).disagreement(est, idx)


def test_knn_disagreement_threshold_is_the_error_fraction_or_the_calibration_quantile(table):
    from gtkit.formats.table import read_table
    from gtkit.shape.splits import split_roles
    from gtkit.shape.training import conformal_calibrate

    e = train(table, FAST, progress=False)
    cfg = e.config
    data = read_table(table)
    role, _ = split_roles(data, cfg)
    cal = role == "calib"
    f, s = data.features[cal], data.shapes[cal]
    shape, _ = e.predict(f, k=cfg.k, seed=cfg.seed + 1)
    knn = e.knn_scores(f, shape)["knn_disagreement"]
    q = float(np.quantile(knn, cfg.warn_quantile)) * cfg.warn_margin
    for error_mm, expect in ((1e-6, q), (1e3, 0.8e3)):
        e.config = cfg.replace(error_threshold_mm=error_mm, warn_knn_fraction=0.8)
        conformal_calibrate(e, f, s)
        assert e.warn_thresholds["knn_disagreement"] == pytest.approx(expect, rel=1e-9)
        fa = e.history["calibration"]["false_alarm_calib"]
        assert fa["knn_disagreement_alone"] == pytest.approx(np.mean(knn > expect))
        d = e.distance(f)
        far = e.warn_thresholds["distance_far"]
        assert far == pytest.approx(np.quantile(d, cfg.warn_quantile) * cfg.warn_far_margin)
        assert fa["knn_disagreement"] == pytest.approx(np.mean((knn > expect) | (d > far)))
    # the scores are a function of the inputs and the estimate: the same call twice agrees
    a = e.uncertainty(f[:40], seed=5)["scores"]["knn_disagreement"]
    np.testing.assert_array_equal(a, e.uncertainty(f[:40], seed=5)["scores"]["knn_disagreement"])


def test_knn_warning_warns_on_a_large_disagreement_or_a_far_input_and_on_nothing_else():
    from gtkit.shape.uncertainty import knn_warning_score, warning_flags

    thr = {"knn_disagreement": 0.8, "distance_far": 3.0, "distance": 0.3}
    knn = np.array([0.1, 0.9, 0.1, 0.79])
    dist = np.array([0.5, 0.5, 3.5, 2.9])  # the 1st and 4th are novel, not far
    np.testing.assert_allclose(knn_warning_score(knn, dist, thr), [0.5 / 3, 1.125, 3.5 / 3, 0.9875])
    flags = warning_flags(np.zeros(4), dist, "knn_disagreement", thr, 1.0, knn)
    assert flags.tolist() == [False, True, True, False]
    # without a far threshold (or a distance) only the disagreement warns
    assert warning_flags(np.zeros(4), None, "knn_disagreement", thr, 1.0, knn).tolist() == [
        False,
        True,
        False,
        False,
    ]
