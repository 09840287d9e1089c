"""Specifications of the model-based FBG shape reconstruction (gtkit.shape.model_based)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gtkit.errors import ConfigError, InputError
from gtkit.fbg.processing import mode_correct
from gtkit.shape.baselines import baselines_path, load_baselines, save_baselines
from gtkit.shape.model_based import ModelBasedConfig, ModelBasedEstimator, basis_ppoly

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
NAMES = [f"dl_ch{c}_p{g}" for c in (1, 2) for g in (1, 2, 3, 4)]
GRATINGS = np.array([5.0, 13.0, 21.0, 29.0])
BRAGG = np.array([[1530.0, 1545.0, 1560.0, 1575.0], [1530.4, 1545.3, 1559.6, 1574.7]])
P_E, DELTA = 0.215, 0.1
S_MARK = 1.2 * np.arange(30)  # marker 1 at the base, 34.8 mm to the tip
PHI0 = np.pi / 2  # the straight CDM points along +y


def curve(breaks, kappas, s, phi0=PHI0):
    """Exact planar centreline of a piecewise-constant curvature: ``kappas[j]`` on
    ``[breaks[j], breaks[j+1])`` (the last piece runs on), at arc lengths ``s`` -> (len(s), 2)."""
    breaks = np.asarray(breaks, float)
    theta0, r0 = [phi0], [0j]
    for j in range(len(kappas) - 1):  # angle and position at each break
        h, k = breaks[j + 1] - breaks[j], kappas[j]
        th = theta0[-1]
        r0.append(
            r0[-1] + (np.exp(1j * (th + k * h)) - np.exp(1j * th)) / (1j * k)
            if k
            else r0[-1] + np.exp(1j * th) * h
        )
        theta0.append(th + k * h)
    out = []
    for v in s:
        j = int(np.clip(np.searchsorted(breaks, v, side="right") - 1, 0, len(kappas) - 1))
        th, k, u = theta0[j], kappas[j], v - breaks[j]
        z = r0[j] + (
            (np.exp(1j * (th + k * u)) - np.exp(1j * th)) / (1j * k) if k else np.exp(1j * th) * u
        )
        out.append([z.real, z.imag])
    return np.array(out)


def strain_features(kappa_g, bragg=BRAGG, delta=DELTA, offset_nm=0.0):
    """Mode-corrected shifts (N, 8) nm from exact strains (Eq. 1, fibre 2 opposite fibre 1)."""
    k = np.atleast_2d(kappa_g)
    sides = np.array([1.0, -1.0])[None, :, None]
    dl = bragg[None] * (1 - P_E) * sides * delta * k[:, None, :] + offset_nm
    return mode_correct(dl).reshape(len(k), -1)


def arc_rows(kappas):
    shapes = np.stack([curve([0.0], [k], S_MARK) for k in kappas])
    return strain_features(np.repeat(np.asarray(kappas)[:, None], 4, axis=1)), shapes


TRAIN_K = np.linspace(-0.045, 0.045, 61)  # up to about 90 degrees of tip angle


def physical(**kw):
    cfg = dict(
        calibration="physical",
        positions_mm=tuple(GRATINGS),
        bragg_nm=tuple(BRAGG.ravel()),
        photoelastic=P_E,
        fibre_offset_mm=DELTA,
    )
    cfg.update(kw)
    return ModelBasedConfig(**cfg)


@pytest.mark.parametrize("interpolation", ["constant", "linear", "spline"])
@pytest.mark.parametrize("calibration", ["physical", "fitted"])
def test_constant_curvature_arc_is_recovered_to_1e6_mm_from_exact_strains(
    calibration, interpolation
):
    x, y = arc_rows(TRAIN_K)
    cfg = (
        physical(interpolation=interpolation)
        if calibration == "physical"
        else ModelBasedConfig(positions_mm=tuple(GRATINGS), interpolation=interpolation)
    )
    est = ModelBasedEstimator.fit_arrays(x, y, feature_names=NAMES, config=cfg)
    test_k = np.array([-0.04, -0.013, 0.0, 0.021, 0.0449])
    xt, yt = arc_rows(test_k)
    shape, _ = est.predict(xt)
    assert np.abs(shape - yt).max() < 1e-6
    assert est.phi0 == pytest.approx(PHI0, abs=1e-9)
    np.testing.assert_allclose(est.marker_s, S_MARK, atol=1e-9)  # chords corrected to arcs


def test_fitted_calibration_adapts_to_an_unknown_fibre_offset_where_the_physical_one_fails():
    # the sensing unit transfers 37 % of the nominal strain and grating 3 reads a zero shift
    k = np.repeat(TRAIN_K[:, None], 4, axis=1)
    x = strain_features(k, delta=0.037) + np.array([0, 0, 0.02, 0, 0, 0, -0.02, 0])
    y = np.stack([curve([0.0], [v], S_MARK) for v in TRAIN_K])
    fitted = ModelBasedEstimator.fit_arrays(
        x, y, feature_names=NAMES, config=ModelBasedConfig(positions_mm=tuple(GRATINGS))
    )
    nominal = ModelBasedEstimator.fit_arrays(x, y, feature_names=NAMES, config=physical())
    assert np.abs(fitted.predict(x)[0] - y).max() < 1e-6
    assert np.abs(nominal.predict(x)[0] - y).max() > 1.0  # mm: 2.7x too much curvature


def test_basis_reproduces_grating_values_and_documented_extrapolation():
    for interp in ("linear", "spline"):
        for extrap in ("hold", "linear"):
            b = basis_ppoly(GRATINGS, 0.0, 35.0, interp, extrap)
            np.testing.assert_allclose(b(GRATINGS), np.eye(4), atol=1e-12)
            # a linear profile is reproduced by both interpolants; hold flattens it at the ends
            k = 0.01 + 0.001 * GRATINGS
            s = np.array([0.0, 2.0, 9.0, 33.0, 35.0])
            got = b(s) @ k
            if extrap == "linear":
                np.testing.assert_allclose(got, 0.01 + 0.001 * s, atol=1e-12)
            else:
                want = 0.01 + 0.001 * np.clip(s, GRATINGS[0], GRATINGS[-1])
                np.testing.assert_allclose(got, want, atol=1e-12)
    const = basis_ppoly(GRATINGS, 0.0, 35.0, "constant", "hold")
    np.testing.assert_allclose(const(np.array([0.0, 17.0])), np.full((2, 4), 0.25))


def _step_bound(s, step, k1, k2, h0, h1):
    """``integral_0^s |theta_hat - theta|`` for a curvature step k1 -> k2 at ``step`` between
    gratings at h0 < step < h1, reconstructed by linear interpolation (held at the ends): the
    position error bound, since ``|e^{ia} - e^{ib}| <= |a - b|``."""
    u = np.linspace(0.0, s, 200001)
    dk = k2 - k1
    h, a = h1 - h0, step - h0
    t = np.clip(u - h0, 0.0, h)
    # delta theta on the interval: dk t^2 / (2h) - dk (t - a)^+ ; constant dk (a - h/2) after
    dtheta = dk * t**2 / (2 * h) - dk * np.clip(t - a, 0.0, None)
    return float(np.trapezoid(np.abs(dtheta), u))


@pytest.mark.parametrize("step", [17.0, 15.0])
def test_piecewise_constant_curvature_is_recovered_within_the_interpolation_bound(step):
    # Training rows (arcs) fix the marker arc lengths and the base; the test shape has a
    # curvature step between gratings 2 and 3, which no grating sees: linear interpolation
    # ramps over the 8 mm interval instead. Derivation (docs/model_based.md): with the step at
    # a = step - 13 mm into the interval of h = 8 mm, the tangent error is
    # dk t^2/(2h) - dk (t - a)^+ on it and dk (a - h/2) after it; the position error at s is at
    # most the integral of its magnitude up to s; for a midpoint step that is dk h^2 / 24 from
    # grating 3 on (0.0533 mm here), off the midpoint it grows linearly to the tip.
    est = ModelBasedEstimator.fit_arrays(
        *arc_rows(TRAIN_K),
        feature_names=NAMES,
        config=physical(interpolation="linear", extrapolation="hold"),
    )
    k1, k2 = 0.02, 0.04
    truth = curve([0.0, step], [k1, k2], S_MARK)
    x = strain_features(np.where(GRATINGS < step, k1, k2))[0]
    shape, _ = est.predict(x)
    err = np.linalg.norm(shape - truth, axis=-1)
    bounds = np.array([_step_bound(s, step, k1, k2, 13.0, 21.0) for s in S_MARK])
    assert np.all(err <= bounds + 1e-7)
    assert err[-1] >= 0.9 * bounds[-1]  # the bound is tight: the error is the interpolation's
    if step == 17.0:
        assert bounds[-1] == pytest.approx((k2 - k1) * 8.0**2 / 24, rel=1e-4)
        assert err[S_MARK <= 13.0].max() < 1e-9  # exact up to the last grating before the step


def test_sigma_is_the_fbg_noise_propagated_through_the_model():
    # raw peak noise 5 pm, independent per peak; the mode-corrected features inherit
    # Sigma_d = P Sigma_raw P^T (P: subtract the mean over the fibres)
    sd = 0.005
    p = np.kron(np.eye(2) - 0.5, np.eye(4))
    cov = p @ (sd**2 * np.eye(8)) @ p.T
    x, y = arc_rows(TRAIN_K)
    est = ModelBasedEstimator.fit_arrays(
        x, y, feature_names=NAMES, config=physical(interpolation="linear"), feature_cov=cov
    )
    assert est.noise_source.startswith("reference-state")
    x0, _ = arc_rows(np.array([0.03]))
    _, sigma = est.predict(x0)
    rng = np.random.default_rng(0)
    raw = rng.normal(0.0, sd, (20000, 2, 4))
    draws, _ = est.predict(x0 + mode_correct(raw).reshape(-1, 8))
    emp = draws.std(axis=0)
    tip = sigma[0, -1]
    assert tip.max() > 0.005  # mm: a visible effect, so the comparison means something
    # 20 k draws: 0.5 % sd of an sd; the Jacobian takes the curve as straight between markers,
    # which matters only for the sub-micrometre sigma components next to the base
    np.testing.assert_allclose(emp[1:], sigma[0, 1:], rtol=0.03, atol=1e-3 * tip.max())
    assert np.all(sigma[0, 0] == 0)  # marker 1 is the origin


def test_without_reference_noise_the_row_scatter_is_used():
    rng = np.random.default_rng(1)
    t = np.arange(3000) / 15.0
    k = 0.04 * 0.5 * (1 - np.cos(2 * np.pi * t / 40.0))  # a slow bend, 40 s period
    y = np.stack([curve([0.0], [v], S_MARK) for v in k])
    noise_nm = 0.002
    x = strain_features(np.repeat(k[:, None], 4, axis=1))
    raw = rng.normal(0.0, noise_nm, (len(t), 2, 4))
    x = x + mode_correct(raw).reshape(-1, 8)
    est = ModelBasedEstimator.fit_arrays(
        x,
        y,
        feature_names=NAMES,
        config=physical(interpolation="linear"),
        runs=np.full(len(t), "r1"),
        t=t,
    )
    assert est.noise_source.startswith("scatter of the training rows")
    # kappa_g = d1 / (lambda (1 - p_e) delta), var(d1) = noise^2 / 2
    want = noise_nm / np.sqrt(2) / (BRAGG.mean(axis=0) * (1 - P_E) * DELTA)
    np.testing.assert_allclose(np.sqrt(np.diag(est.kappa_cov)), want, rtol=0.1)


def rising_rows():
    """Rows whose curvature rises linearly along the length (as a tapering tube's does)."""
    s_fine = np.linspace(0.0, 34.8, 3481)
    rows_x, rows_y = [], []
    for amp in np.linspace(-1.0, 1.0, 41):
        kf = amp * (0.01 + 0.001 * s_fine)
        th = PHI0 + np.concatenate([[0.0], np.cumsum(0.5 * (kf[1:] + kf[:-1]) * np.diff(s_fine))])
        z = np.concatenate(
            [[0j], np.cumsum(0.5 * (np.exp(1j * th[1:]) + np.exp(1j * th[:-1])) * np.diff(s_fine))]
        )
        zm = np.interp(S_MARK, s_fine, z.real) + 1j * np.interp(S_MARK, s_fine, z.imag)
        rows_y.append(np.stack([zm.real, zm.imag], -1))
        rows_x.append(strain_features(amp * (0.01 + 0.001 * GRATINGS))[0])
    return np.array(rows_x), np.array(rows_y)


def test_auto_choice_prefers_the_profile_that_matches_the_data():
    # curvature rising linearly along the length: linear extrapolation is right, hold is not
    est = ModelBasedEstimator.fit_arrays(*rising_rows(), feature_names=NAMES, config=physical())
    assert (est.interpolation, est.extrapolation) in {("linear", "linear"), ("spline", "linear")}
    assert est.info["auto_rms_mm"]["linear/hold"] > 10 * est.info["train_rms_mm"]


def test_shape_refinement_lowers_the_error_of_a_mismatched_profile():
    # held ends cannot follow the rising curvature; refining each grating's gain and offset on
    # the marker positions compensates part of it, which the curvature-only fit cannot
    x, y = rising_rows()
    cfg = ModelBasedConfig(
        positions_mm=tuple(GRATINGS), interpolation="linear", extrapolation="hold"
    )
    classic = ModelBasedEstimator.fit_arrays(
        x,
        y,
        feature_names=NAMES,
        config=ModelBasedConfig(**{**cfg.to_dict(), "refine_iterations": 0}),
    )
    refined = ModelBasedEstimator.fit_arrays(x, y, feature_names=NAMES, config=cfg)
    assert refined.info["train_rms_mm"] < 0.7 * classic.info["train_rms_mm"]
    assert np.isclose(refined.info["auto_rms_mm"]["refined"], refined.info["train_rms_mm"])


def test_save_load_round_trip_is_exact_and_kinds_are_dispatched(tmp_path):
    from gtkit.shape.baselines import fit_baselines

    x, y = arc_rows(TRAIN_K)
    models = dict(fit_baselines(x, y, feature_names=NAMES))
    models["model"] = ModelBasedEstimator.fit_arrays(
        x, y, feature_names=NAMES, config=ModelBasedConfig(positions_mm=tuple(GRATINGS))
    )
    path = save_baselines(baselines_path(tmp_path / "model.pt"), models)
    back = load_baselines(path)
    assert type(back["model"]) is ModelBasedEstimator and back["linear"].kind == "linear"
    a, sa = models["model"].predict(x)
    b, sb = back["model"].predict(x)
    assert np.array_equal(a, b) and np.array_equal(sa, sb)
    assert back["model"].interval_omega().shape == (30,)
    one, _ = back["model"].predict(x[3])  # a single sample
    assert one.shape == (30, 2)
    np.testing.assert_allclose(one, a[3], atol=1e-12)  # BLAS kernels differ by size


def test_bad_inputs_give_one_line_errors():
    x, y = arc_rows(TRAIN_K)
    with pytest.raises(ConfigError, match="interpolation"):
        ModelBasedConfig(interpolation="cubic")
    with pytest.raises(InputError, match="feature columns must be dl_ch"):
        ModelBasedEstimator.fit_arrays(x, y, feature_names=[f"f{i}" for i in range(8)])
    with pytest.raises(InputError, match="4 increasing grating positions"):
        ModelBasedEstimator.fit_arrays(
            x, y, feature_names=NAMES, config=ModelBasedConfig(positions_mm=(5.0, 4.0, 6.0, 7.0))
        )
    est = ModelBasedEstimator.fit_arrays(x, y, feature_names=NAMES)
    with pytest.raises(InputError, match=r"features must be \(N, 8\)"):
        est.predict(np.zeros((2, 7)))


def test_pairing_stores_the_reference_noise_and_the_layout_for_the_model(tmp_path):
    from gtkit.dataset.builder import build_dataset, dataset_metadata

    res = build_dataset(SAMPLE, tmp_path / "ds.parquet", progress=False)
    meta = dataset_metadata(res.table)
    noise = meta["fbg_reference_noise"]
    assert {v["split"] for v in noise.values()} == {"train", "test", "ood"}
    cov = np.array(noise["freespace_01"]["cov"])
    # the simulator's 0.7 pm white noise per peak; the mode-corrected value is half the
    # difference of two peaks (0.49 pm), plus the 0.1 pm quantisation (+0.03 pm in quadrature)
    sd_pm = 1e3 * np.sqrt(np.diag(cov))
    assert np.all((sd_pm > 0.35) & (sd_pm < 0.65))
    np.testing.assert_allclose(cov[:4, 4:], -cov[:4, :4], atol=1e-12)  # fibre 2 = -fibre 1
    assert meta["fbg_processor"]["layout"]["first_grating_mm"] == 5.0
    est = ModelBasedEstimator.fit(res.table)
    assert est.noise_source.startswith("reference-state")
    np.testing.assert_array_equal(est.positions, GRATINGS)
    test = res.table.filter(
        __import__("pyarrow.compute", fromlist=["equal"]).equal(res.table["split"], "test")
    )
    from gtkit.shape.network import load_table

    d = load_table(test)
    err = np.linalg.norm(est.predict(d.features)[0] - d.shapes, axis=-1)
    assert np.median(err) < 0.2  # mm, the sample's held-out runs (three placements)


def test_evaluate_reports_the_model_column_and_its_uncertainty_row(tmp_path):
    from gtkit.evaluation.metrics import EvalConfig, evaluate
    from gtkit.shape.network import TrainConfig, make_synthetic_table, train

    table = make_synthetic_table(runs_per_experiment=2, bends_per_run=2, bend_s=8.0, seed=3)
    fast = TrainConfig(
        hidden=(32, 16), max_epochs=3, batch_size=128, block_s=6.0, k=5, num_threads=1
    )
    est = train(table, fast, progress=False)
    res = evaluate(est, table, tmp_path, config=EvalConfig(k=5), progress=False)
    shape = res.metrics["table_II_shape"]
    assert all("Model" in row for row in shape.values())
    assert "Model" in res.metrics["table_I_tip"]["freespace"]
    um = res.metrics["uncertainty_model"]
    assert um["test"]["n_samples"] > 0 and um["test"]["mean_sigma_mm"] > 0
    index = (tmp_path / "index.md").read_text()
    assert "Model median | Model max" in index and "| Model: test |" in index
    json.loads((tmp_path / "metrics.json").read_text())
