"""Specifications of the shape network, its MC-dropout uncertainty, export and the baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gtkit.errors import ConfigError, InputError
from gtkit.shape.baselines import (
    RegressionBaseline,
    baselines_path,
    fit_baselines,
    load_baselines,
    save_baselines,
)
from gtkit.shape.network import (
    ShapeEstimator,
    TrainConfig,
    bend_labels,
    conformal_quantile,
    conformal_scores,
    feature_columns,
    load_table,
    load_torchscript,
    make_synthetic_table,
    split_roles,
    target_columns,
    train,
)

# small and fast: a narrow net, few epochs; the behaviours under test do not need the paper size
FAST = TrainConfig(
    hidden=(64, 32),
    max_epochs=12,
    patience=50,
    batch_size=128,
    block_s=6.0,
    k=30,
    num_threads=1,
    search=(),
)


@pytest.fixture(scope="module")
def table():
    return make_synthetic_table(runs_per_experiment=2, bends_per_run=2, bend_s=8.0, seed=1)


@pytest.fixture(scope="module")
def est(table):
    return train(table, FAST, progress=False)


def test_table_columns_follow_the_contract(table):
    assert feature_columns(table) == [f"dl_ch{c}_p{g}" for c in (1, 2) for g in range(1, 5)]
    assert target_columns(table) == [f"x_{k}" for k in range(1, 31)] + [
        f"y_{k}" for k in range(1, 31)
    ]
    d = load_table(table)
    assert d.shapes.shape == (table.num_rows, 30, 2)
    np.testing.assert_array_equal(d.shapes[:, 0, :], 0.0)  # marker 1 is the origin
    try:  # the dataset builder's helpers, where present, must agree with ours
        from gtkit.dataset import builder as dataset
    except ImportError:
        return
    assert dataset.feature_columns(table) == feature_columns(table)
    assert dataset.target_columns(table) == target_columns(table)


def test_training_reduces_the_loss(est):
    h = est.history
    assert h["epochs_run"] == FAST.max_epochs
    # the first epoch starts from random weights; a working optimiser cuts the loss many-fold
    assert h["train_loss"][-1] < 0.2 * h["train_loss"][0]
    assert min(h["val_loss"]) < 0.2 * h["val_loss"][0]
    assert h["val_loss"][h["best_epoch"]] == min(h["val_loss"])


def test_holdout_takes_whole_bends_of_train_rows_only(table):
    d = load_table(table)
    role, info = split_roles(d, FAST)
    assert info["unit"] == "bend"
    assert set(role[d.split != "train"]) == {""}
    assert set(role[d.split == "train"]) == {"fit", "val", "calib"}
    tr = d.subset(d.split == "train")
    bends = bend_labels(tr)
    # the synthetic table has 2 bends per run: every one is found, and a bend is never shared
    # between roles (no near-duplicate frames of one sweep leak from fit into val or calib)
    assert bends.max() + 1 == 2 * len(np.unique(tr.run))
    for b in np.unique(bends):
        assert len(set(role[d.split == "train"][bends == b])) == 1
    # stratified: the calibration bends come from more than one experiment
    assert len(set(d.experiment[role == "calib"])) >= 2


def test_bends_split_into_sweeps_when_there_are_few():
    t = load_table(make_synthetic_table(runs_per_experiment=1, bends_per_run=1, test_runs=0))
    tr = t.subset(t.split == "train")
    whole, halves = bend_labels(tr), bend_labels(tr, halves=True)
    assert halves.max() + 1 == 2 * (whole.max() + 1)
    # the loading sweep ends where the chord is shortest (the largest bend)
    chord = np.linalg.norm(tr.shapes[:, -1, :], axis=1)
    first = tr.run == tr.run[0]
    peak = int(np.argmin(chord[first]))
    assert halves[first][max(peak - 3, 0)] != halves[first][min(peak + 3, first.sum() - 1)]


def test_too_few_groups_is_a_config_error(table):
    import pyarrow.compute as pc

    one_run = table.filter(pc.equal(table["experiment"], "freespace"))  # one train run
    with pytest.raises(ConfigError, match=r"only 1 hold-out group\(s\) \(run\)"):
        train(one_run, FAST.replace(holdout_unit="run"), progress=False)


def test_save_load_round_trip_gives_identical_predictions(est, tmp_path, table):
    path = est.save(tmp_path / "m.pt")
    back = ShapeEstimator.load(path)
    x = load_table(table).features[:50]
    for mc in (False, True):
        a = est.predict(x, k=20, mc=mc, seed=3, backend="torch")
        b = back.predict(x, k=20, mc=mc, seed=3, backend="torch")
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    assert back.omega == est.omega and back.sigma_threshold_mm == est.sigma_threshold_mm
    assert back.history == est.history and back.config == est.config
    np.testing.assert_array_equal(back.knn_ref_shapes, est.knn_ref_shapes.astype(np.float32))
    assert back.knn_ref_shapes.shape == (len(back.knn_ref), 30, 2)
    assert back.fbg_processor == {"synthetic": True, "fibres": 2, "gratings": 4}


def test_same_seed_gives_byte_identical_model_files(table, tmp_path):
    cfg = FAST.replace(max_epochs=2)
    a = train(table, cfg, out=tmp_path / "a.pt", progress=False)
    train(table, cfg, out=tmp_path / "b.pt", progress=False)
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()
    assert a.history["epochs_run"] == 2


def test_single_sample_and_batch_shapes(est, table):
    x = load_table(table).features[:4]
    s, g = est.predict(x[0], k=10, seed=0)
    assert s.shape == (30, 2) and g.shape == (30, 2)
    s, g = est.predict(x, k=10, seed=0)
    assert s.shape == (4, 30, 2) and g.shape == (4, 30, 2)
    with pytest.raises(InputError, match=r"features must be \(N, 8\)"):
        est.predict(np.zeros((2, 7)))


def test_sigma_is_zero_without_dropout_and_grows_far_outside_training(est, table):
    d = load_table(table)
    x = d.features[d.split == "train"][::7]
    _, g_off = est.predict(x, mc=False)
    np.testing.assert_array_equal(g_off, 0.0)
    _, g_in = est.predict(x, k=50, seed=1)
    far = x * 6.0  # shifts six times the largest trained bend
    _, g_far = est.predict(far, k=50, seed=1)
    assert np.median(est.sample_sigma(g_far)) > 3 * np.median(est.sample_sigma(g_in))


def test_conformal_omega_covers_the_stated_fraction_of_calibration_markers(est):
    cal = est.history["calibration"]
    assert cal["coverage_target"] == 0.95
    # the conformal quantile is the ceil((n + 1) 0.95)-th of n scores, so without ties exactly
    # that many of them are inside; per marker n is the number of calibration samples,
    # pooled it is n * M
    n = cal["n_samples"]
    assert cal["coverage_calib"] == pytest.approx(math.ceil((n + 1) * 0.95) / n)
    assert cal["coverage_calib_pooled"] == pytest.approx(math.ceil((30 * n + 1) * 0.95) / (30 * n))
    assert est.omega > 0 and est.sigma_threshold_mm > 0
    assert est.omega_markers.shape == (30,) and (est.omega_markers > 0).all()
    assert est.interval(np.ones((2, 30, 2))).shape == (2, 30, 2)


def test_conformal_quantile_is_the_finite_sample_rank():
    s = np.arange(1, 20, dtype=float)  # n = 19: rank ceil(20 * 0.9) = 18
    assert conformal_quantile(s, 0.9) == 18.0
    assert conformal_quantile(s, 0.99) == 19.0


# No skip: the kernel is part of every build (a binding edit once dropped it silently), and
# backend="rust" raises when it is missing.
def test_rust_kernel_matches_torch_statistically(est, table):
    d = load_table(table)
    x = d.features[d.split == "test"][::40]
    k = 400
    m_r, s_r = est.predict(x, k=k, seed=5, backend="rust")
    m_t, s_t = est.predict(x, k=k, seed=5, backend="torch")
    # mean: difference of two independent K-sample means has sd sigma * sqrt(2 / K)
    se = np.maximum(s_t, 1e-6) * np.sqrt(2.0 / k)
    assert np.mean(np.abs(m_r - m_t) / se) < 1.2  # E|z| = 0.8 for a standard normal
    # sigma: relative standard error of a sample sd is about 1 / sqrt(2K); pooled over outputs
    rel = s_r[..., :][s_t > 1e-3] / s_t[s_t > 1e-3]
    assert abs(np.mean(rel) - 1.0) < 0.02
    m0, _ = est.predict(x, mc=False)
    m_r0, s_r0 = est.predict(x, k=1, seed=0, backend="rust")  # noqa: F841 - one pass runs
    m1, s1 = est.predict(x, k=k, seed=5, backend="rust", num_threads=2)
    np.testing.assert_array_equal(m1, m_r)  # threading does not change the draws
    np.testing.assert_array_equal(s1, s_r)
    assert m0.shape == m_r.shape


def test_torchscript_export_without_torchscript_is_a_one_line_error(est, tmp_path, monkeypatch):
    import torch

    monkeypatch.delattr(torch.jit, "script")
    with pytest.raises(ConfigError, match=r"no TorchScript .*gtkit export model.pt model.onnx"):
        est.export_torchscript(tmp_path / "m.ts")
    assert not (tmp_path / "m.ts").exists()


def test_torchscript_export_matches_torch(est, table, tmp_path):
    import torch

    mod = load_torchscript(est.export_torchscript(tmp_path / "m.ts"))
    d = load_table(table)
    x = d.features[d.split == "test"][::30]
    s_ts, g_ts = mod(torch.from_numpy(x.astype(np.float32)), 1, False)
    s_py, _ = est.predict(x, mc=False)
    np.testing.assert_allclose(s_ts.numpy(), s_py, atol=1e-5)  # mm
    np.testing.assert_array_equal(g_ts.numpy(), 0.0)
    k = 400
    torch.manual_seed(0)
    s_ts, g_ts = mod(torch.from_numpy(x.astype(np.float32)), k, True)
    s_py, g_py = est.predict(x, k=k, seed=0, backend="torch")
    se = np.maximum(g_py, 1e-6) * np.sqrt(2.0 / k)
    assert np.mean(np.abs(s_ts.numpy() - s_py) / se) < 1.2
    ok = g_py > 1e-3
    assert abs(np.mean(g_ts.numpy()[ok] / g_py[ok]) - 1.0) < 0.02
    assert mod.omega == pytest.approx(est.omega)


def test_tpe_variant_predicts_the_tip_only(table):
    tpe = train(table, FAST.replace(variant="tpe", max_epochs=3), progress=False)
    s, g = tpe.predict(load_table(table).features[:3], k=5, seed=0)
    assert s.shape == (3, 1, 2) and g.shape == (3, 1, 2)
    assert list(tpe.markers) == [30]


def test_config_from_toml_overrides_and_rejects_unknown_keys(tmp_path):
    p = tmp_path / "train.toml"
    p.write_text("[train]\nvariant = 'tpe'\nhidden = [128, 64]\nlr = 1\n")
    cfg = TrainConfig.from_file(p)
    assert cfg.variant == "tpe" and cfg.hidden == (128, 64) and cfg.lr == 1.0
    p.write_text("learning_rate = 0.1\n")
    with pytest.raises(ConfigError, match=r"train.toml: unknown key 'learning_rate'"):
        TrainConfig.from_file(p)


def test_loading_a_non_model_file_names_it(tmp_path):
    p = tmp_path / "junk.pt"
    p.write_bytes(b"not a model")
    with pytest.raises(InputError, match="junk.pt: not a gtkit model file"):
        ShapeEstimator.load(p)


# ---- baselines


def _antisymmetric_features(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f1 = rng.uniform(-1.0, 2.0, (n, 4))
    return np.concatenate([f1, -f1], axis=1)  # fibre 2 = -fibre 1: rank 4 of 8


def test_linear_baseline_recovers_an_exact_linear_relation_despite_rank_deficiency():
    x = _antisymmetric_features(300, 0)
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(8, 6)), rng.normal(size=6)
    y = (x @ a + b).reshape(-1, 3, 2)
    model = RegressionBaseline.fit("linear", x, y)
    xt = _antisymmetric_features(50, 2)
    s, g = model.predict(xt)
    np.testing.assert_allclose(s, (xt @ a + b).reshape(-1, 3, 2), atol=1e-5)
    np.testing.assert_array_equal(g, 0.0)


def test_poly_baseline_recovers_an_exact_quadratic_relation():
    x = _antisymmetric_features(500, 3)
    y = np.stack(
        [3 * x[:, 0] ** 2 - x[:, 1] * x[:, 2] + 0.5, x[:, 3] - 2 * x[:, 0] * x[:, 3]], axis=1
    )
    model = RegressionBaseline.fit("poly2", x, y[:, None, :])
    xt = _antisymmetric_features(40, 4)
    yt = np.stack(
        [3 * xt[:, 0] ** 2 - xt[:, 1] * xt[:, 2] + 0.5, xt[:, 3] - 2 * xt[:, 0] * xt[:, 3]], axis=1
    )
    np.testing.assert_allclose(model.predict(xt)[0][:, 0, :], yt, atol=1e-5)
    # a linear model cannot represent it: the check above is not trivially satisfied
    lin = RegressionBaseline.fit("linear", x, y[:, None, :])
    assert np.abs(lin.predict(xt)[0][:, 0, :] - yt).max() > 0.5


def test_baselines_save_load_round_trip_is_exact(tmp_path):
    x = _antisymmetric_features(200, 5)
    y = np.stack([x[:, 0] * x[:, 1], x[:, 2]], axis=1)[:, None, :]
    models = fit_baselines(x, y)
    path = save_baselines(baselines_path(tmp_path / "model.pt"), models)
    assert path.name == "model.baselines.json"
    back = load_baselines(path)
    for kind in ("linear", "poly2"):
        np.testing.assert_array_equal(back[kind].predict(x)[0], models[kind].predict(x)[0])
    with pytest.raises(InputError, match="nothere.json: baselines file not found"):
        load_baselines(tmp_path / "nothere.json")


def test_ensemble_and_distance_scores_are_deterministic_under_a_seed(table):
    cfg = FAST.replace(max_epochs=3, ensemble=2)
    a = train(table, cfg, progress=False)
    b = train(table, cfg, progress=False)
    x = load_table(table).features[::11]
    ua = a.uncertainty(x, k=20, seed=5, backend="torch")
    ub = b.uncertainty(x, k=20, seed=5, backend="torch")
    assert a.n_members == 2
    for name in ("ensemble", "distance", "sigma", "combined"):
        np.testing.assert_array_equal(ua["scores"][name], ub["scores"][name])
    np.testing.assert_array_equal(ua["shape"], ub["shape"])
    # the members really differ (else the ensemble spread would be zero)
    assert np.median(ua["scores"]["ensemble"]) > 0
    c = train(table, cfg.replace(seed=1), progress=False)
    assert not np.array_equal(
        c.uncertainty(x, k=20, seed=5)["scores"]["ensemble"], ua["scores"]["ensemble"]
    )


def test_split_conformal_covers_exchangeable_data_within_sampling_error():
    # heteroscedastic Gaussian errors with a known sigma per sample: the normalised score is
    # exchangeable between a calibration and a test draw, so the conformal omega covers a
    # fresh test set at the target up to binomial noise (Lei et al. 2018)
    rng = np.random.default_rng(0)
    target, n_cal, n_test, trials = 0.9, 400, 4000, 40
    cover = []
    for _ in range(trials):
        sig = rng.uniform(0.05, 2.0, (n_cal + n_test, 1, 2))
        err = rng.standard_normal(sig.shape) * sig * rng.uniform(0.5, 1.5, (n_cal + n_test, 1, 1))
        sc = conformal_scores(err, sig)[:, 0]
        omega = conformal_quantile(sc[:n_cal], target)
        cover.append(np.mean(sc[n_cal:] <= omega))
    cover = np.asarray(cover)
    # marginal guarantee: E[coverage] in [target, target + 1 / (n_cal + 1)]; the mean over
    # trials has a standard error of about sqrt(t (1 - t) / n_cal / trials) = 0.0024
    assert target - 0.008 < cover.mean() < target + 1 / (n_cal + 1) + 0.008
    # each trial's coverage scatters by the calibration set's own beta spread (~0.015)
    assert cover.min() > target - 0.06


def test_an_input_far_from_the_training_set_gets_the_warning(est, table):
    d = load_table(table)
    x_in = d.features[d.split == "test"]
    s_in, g_in = est.predict(x_in, k=30, seed=2)
    # about 1 - warn_quantile of in-distribution samples warn; a far input always does
    assert est.config.warn_method == "knn_disagreement"
    assert est.warning(x_in, g_in, s_in).mean() < 0.2
    far = np.tile(d.features[d.split == "train"].max(axis=0) * 4.0, (5, 1))
    s_far, g_far = est.predict(far, k=30, seed=2)
    assert est.warning(far, g_far, s_far).all()
    sc = est.knn_scores(far, s_far)
    assert (sc["distance"] > est.warn_thresholds["distance"]).all()
    assert (sc["knn_disagreement"] > est.warn_thresholds["knn_disagreement"]).all()


def test_recipe_search_keeps_the_best_validation_recipe_and_records_all(table):
    cfg = FAST.replace(max_epochs=4, search=("paper", "low_dropout"), search_budget_s=60.0)
    e = train(table, cfg, progress=False)
    runs = e.history["search"]
    assert [r["recipe"] for r in runs] == ["paper", "low_dropout"]
    assert all(r["fit_rows"] == runs[0]["fit_rows"] for r in runs)  # two candidates: one rung
    best = min(runs, key=lambda r: r["score_last_epochs_mm"])
    assert e.history["recipe"] == best["recipe"]
    assert e.config.dropout == (0.1 if best["recipe"] == "low_dropout" else FAST.dropout)


def test_rig_family_draws_are_seeded_in_range_and_keep_validation_apart_from_test():
    from gtkit.sim.family import TEST_SEEDS, VALIDATION_SEEDS, draw_rig
    from gtkit.sim.recording import SimConfig

    assert not set(VALIDATION_SEEDS) & set(TEST_SEEDS)
    a, b = draw_rig(101), draw_rig(101)
    assert a == b and draw_rig(102).config != a.config
    for seed in (*VALIDATION_SEEDS, *TEST_SEEDS):
        d = draw_rig(seed)
        cfg = SimConfig.from_source(d.config)  # every drawn value is a valid simulator setting
        assert 0.5 <= cfg.mechanics.thickness_base_mm <= 0.7
        assert 0.05 <= cfg.fbg.delta_mm <= 0.15
        assert cfg.fbg.centres_mm[-1] + cfg.fbg.grating_length_mm / 2 < cfg.mechanics.length_mm
        assert len(d.ood) == 2 and 1e4 <= d.train_rows <= 6e4


def test_three_recipes_race_by_successive_halving_and_the_last_rung_decides(table):
    cfg = FAST.replace(max_epochs=3, search=("paper", "low_dropout", "plain"), search_rows=400)
    e = train(table, cfg, progress=False)
    runs = e.history["search"]
    first = [r for r in runs if r["rung"] == 0]
    last = [r for r in runs if r["rung"] == 1]
    assert [r["recipe"] for r in first] == ["paper", "low_dropout", "plain"]
    assert len(last) == 2 and all(r["fit_rows"] == 400 for r in last)
    assert all(r["fit_rows"] == 200 for r in first)
    # the two best of the first rung go on, the best of the last rung wins
    ranked = sorted(first, key=lambda r: r["score_last_epochs_mm"])
    assert {r["recipe"] for r in last} == {r["recipe"] for r in ranked[:2]}
    assert e.history["recipe"] == min(last, key=lambda r: r["score_last_epochs_mm"])["recipe"]


def test_cosine_schedule_plans_epochs_from_the_sample_budget_and_anneals(table):
    from gtkit.shape.race import lr_factor, planned_epochs

    assert planned_epochs(1000, 20_000, 300) == 20
    assert planned_epochs(100_000, 20_000, 300) == 5  # never below 5 epochs
    assert planned_epochs(10, 1e9, 300) == 300
    assert lr_factor("cosine", 0.0, 1e-3, 1e-5) == pytest.approx(1.0)
    assert lr_factor("cosine", 1.0, 1e-3, 1e-5) == pytest.approx(0.01)
    assert lr_factor("constant", 0.7, 1e-3, 1e-5) == 1.0
    cfg = FAST.replace(lr_schedule="cosine", train_samples=6 * 1000.0, max_epochs=50)
    e = train(table, cfg, progress=False)
    n_fit = e.history["split"]["rows"]["fit"]
    assert e.history["epochs_planned"] == planned_epochs(n_fit, 6000.0, 50)
    lrs = e.history["lr"]
    assert lrs[0] == pytest.approx(cfg.lr) and all(
        a >= b for a, b in zip(lrs, lrs[1:], strict=False)
    )
