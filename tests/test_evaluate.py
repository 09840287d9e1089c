"""Specifications of the evaluation (tables, uncertainty metrics), the report and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gtkit.cli import main
from gtkit.errors import InputError
from gtkit.evaluation.metrics import (
    FIXED_THRESHOLD,
    THRESHOLD_OF,
    EvalConfig,
    auroc,
    error_stats,
    evaluate,
    spearman,
)
from gtkit.shape.network import TrainConfig, make_synthetic_table, train

FAST = TrainConfig(
    hidden=(64, 32),
    max_epochs=15,
    patience=50,
    batch_size=128,
    block_s=6.0,
    k=20,
    num_threads=1,
    search=(),
)
EVAL = EvalConfig(k=20, seed=0, stages=4)


@pytest.fixture(scope="module")
def table():
    return make_synthetic_table(runs_per_experiment=2, bends_per_run=2, bend_s=8.0, seed=2)


@pytest.fixture(scope="module")
def result(table, tmp_path_factory):
    est = train(table, FAST, progress=False)
    out = tmp_path_factory.mktemp("report")
    return evaluate(est, table, out, config=EVAL)


def test_auroc_of_known_separations():
    assert auroc(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == 1.0
    assert auroc(np.array([1.0, 2.0]), np.array([3.0, 4.0])) == 0.0
    assert auroc(np.ones(5), np.ones(7)) == 0.5  # ties count half
    # one of four pairs inverted
    assert auroc(np.array([2.0, 4.0]), np.array([1.0, 3.0])) == 0.75


def test_spearman_and_error_stats():
    x = np.arange(10.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    assert np.isnan(spearman(x, np.ones(10)))
    st = error_stats(np.array([[0.1, 0.2], [0.3, 5.0]]))
    assert st["max"] == 5.0 and st["median"] == pytest.approx(0.25) and st["n"] == 4


def test_tables_have_every_group_with_ood_marked(result, table):
    m = result.metrics
    groups = [
        "freespace",
        "obstacles",
        "base_left",
        "base_right",
        "centre_left",
        "centre_right",
        "tip_left",
        "tip_right",
    ]
    for key in ("table_I_tip", "table_II_shape"):
        assert list(m[key]) == groups
        ood = {g for g, row in m[key].items() if row["ood"]}
        assert ood == {"base_left", "centre_left"}
        for g, row in m[key].items():
            for method in ("Lin", "Poly", "DNN"):
                st = row[method]
                assert 0 <= st["median"] <= st["max"]
                per = 30 if key == "table_II_shape" else 1
                assert st["n"] == row["n_samples"] * per, (g, method)
    # the obstacle group pools the six placements
    obst = m["table_II_shape"]["obstacles"]["n_samples"]
    assert obst == sum(m["table_II_shape"][g]["n_samples"] for g in groups[2:])


def test_tip_error_is_the_last_marker_of_the_shape_error(result):
    data, dnn = result.data, result.predictions["DNN"]
    tip_err = np.linalg.norm(dnn.shape[:, -1] - data.shapes[:, -1], axis=-1)
    free = data.experiment == "freespace"
    got = result.metrics["table_I_tip"]["freespace"]["DNN"]
    assert got["median"] == pytest.approx(float(np.median(tip_err[free])))
    assert got["max"] == pytest.approx(float(np.max(tip_err[free])))


def test_uncertainty_metrics_are_consistent(result):
    u = result.metrics["uncertainty"]
    assert 0.0 <= u["auroc_ood_vs_test"] <= 1.0
    for split in ("test", "ood"):
        s = u[split]
        assert 0.0 <= s["coverage_markers"] <= 1.0
        assert s["coverage_samples_all_markers"] <= s["coverage_markers"]
        assert 0.0 <= s["rate_confident_and_wrong"] <= s["n_large_error"] / s["n_samples"] + 1e-12
    # recompute the test coverage from the arrays: inside the omega-scale ellipse, the scale
    # being the model's learned interval scale (gtkit.shape.scores)
    from gtkit.shape.scores import interval_scale

    data, dnn = result.data, result.predictions["DNN"]
    m = data.split == "test"
    scale = interval_scale(result.dnn, dnn.sigma[m], data.features[m])
    z = (dnn.shape[m] - data.shapes[m]) / np.maximum(scale, 1e-12)
    inside = np.sqrt((z**2).sum(-1)) <= result.dnn.omega_markers[None, :]
    assert u["test"]["coverage_markers"] == pytest.approx(inside.mean())


def test_report_files_and_strict_json(result):
    out = result.out
    metrics = json.loads((out / "metrics.json").read_text(), parse_constant=lambda c: 1 / 0)
    assert metrics["figures"]["fig5"] == "fig5_shapes.png"
    index = (out / "index.md").read_text()
    for name in ("fig5_shapes.png", "fig6_tracking.png", "fig7_error_sigma.png", "training.png"):
        png = out / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({name})" in index
    assert "Table I" in index and "Table II" in index and "(OOD)" in index


def test_evaluation_is_deterministic(result, table, tmp_path):
    again = evaluate(result.dnn, table, tmp_path, config=EVAL)
    assert json.dumps(again.metrics, sort_keys=True) == json.dumps(result.metrics, sort_keys=True)
    assert (tmp_path / "fig7_error_sigma.png").read_bytes() == (
        result.out / "fig7_error_sigma.png"
    ).read_bytes()


def test_contact_is_read_from_the_truth_folder(result, table, tmp_path):
    run = "base_left_01"
    frames = result.data.frame[result.data.run == run]
    contact = np.zeros(len(frames), bool)
    contact[10:40] = True
    (tmp_path / "truth" / run).mkdir(parents=True)
    pq.write_table(
        pa.table({"frame": pa.array(frames.tolist()), "in_contact": pa.array(contact)}),
        tmp_path / "truth" / run / "frames.parquet",
    )
    from gtkit.evaluation.metrics import _read_contact

    got = _read_contact(tmp_path / "truth", result.data)
    assert list(got) == [run]
    np.testing.assert_array_equal(got[run], contact)


def test_mismatched_features_are_rejected(result, table):
    bad = table.drop(["dl_ch2_p4"])
    with pytest.raises(InputError, match="feature columns"):
        evaluate(result.dnn, bad, None, config=EVAL)


def test_cli_train_then_evaluate(table, tmp_path):
    data = tmp_path / "table.parquet"
    pq.write_table(table, data)
    cfg = tmp_path / "train.toml"
    cfg.write_text("[train]\nhidden = [32, 16]\nblock_s = 6.0\nmc_samples = 10\nnum_threads = 1\n")
    model = tmp_path / "model.pt"
    assert (
        main(["train", str(data), "--out", str(model), "--config", str(cfg), "--epochs", "3"]) == 0
    )
    assert (tmp_path / "model.baselines.json").is_file()
    assert (
        main(["evaluate", str(model), str(data), "--out", str(tmp_path / "rep"), "--k", "5"]) == 0
    )
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert m["models"]["k"] == 5
    assert (
        main(["evaluate", str(tmp_path / "none.pt"), str(data), "--out", str(tmp_path / "r2")]) == 1
    )


def test_uncertainty_methods_side_by_side_match_their_definitions(result):
    um = result.metrics["uncertainty_methods"]
    assert um["default"] == result.dnn.config.warn_method
    assert {"mc", "sigma", "distance", "combined"} <= set(um["methods"])
    data, dnn = result.data, result.predictions["DNN"]
    err = dnn.errors(data.shapes).max(axis=1)
    ind, ood = data.split == "test", data.split == "ood"
    for name, row in um["methods"].items():
        sc = result.scores[name]
        # candidate scores warn with another score's threshold, or have none (never warn);
        # the held distance is relative to its threshold (it warns above 0)
        thr = FIXED_THRESHOLD.get(
            name, result.dnn.warn_thresholds.get(THRESHOLD_OF.get(name, name), float("nan"))
        )
        warn = sc > thr
        large = err > um["error_threshold_mm"]
        assert row["auroc_ood_vs_test"] == pytest.approx(auroc(sc[ood], sc[ind]))
        ok = ind & ~large
        assert row["fpr_test"] == pytest.approx(warn[ok].mean())
        if large.any():
            assert row["recall_large_all"] == pytest.approx(warn[large].mean())
    # the recent-window candidate is a running maximum of the distance: never below it
    assert (result.scores["distance_recent"] >= result.scores["distance"]).all()
    # the held warning is on wherever the per-frame distance warns, and more often after it
    held_on = result.scores["distance_held"] > 0
    frame_on = result.scores["distance"] > result.dnn.warn_thresholds["distance"]
    assert (held_on >= frame_on).all()
    assert result.metrics["warning"]["method"] == result.dnn.config.warn_method
    # the default warning's headline numbers are its knn_warning row, which flags exactly the
    # samples the estimator's own warning (gtkit live's) flags
    assert um["default_score"] == "knn_warning"
    flags = result.dnn.warning(data.features, dnn.sigma, dnn.shape)
    np.testing.assert_array_equal(flags, result.scores["knn_warning"] > 1.0)
    w = result.metrics["warning"]
    assert w["false_positive_rate_test"] == um["methods"]["knn_warning"]["fpr_test"]
    # the k-NN distance sees the held-out placements far from the training inputs
    assert um["methods"]["distance"]["auroc_ood_vs_test"] > 0.7
    # the named OOD score is the held distance (fixed in advance), its AUROC its row's
    od = um["ood_detection"]
    assert od["score"] == "distance_held"
    assert od["auroc_ood_vs_test"] == um["methods"]["distance_held"]["auroc_ood_vs_test"]
    cov = result.metrics["coverage"]
    assert set(cov["per_experiment"]) == set(data.experiment.tolist())
    assert len(cov["per_marker"]["test"]) == 30


def test_report_sentences_come_from_the_numbers(result):
    index = (result.out / "index.md").read_text()
    om = np.asarray(result.metrics["uncertainty"]["omega_markers"])
    lo, hi = int(np.argmin(om)), int(np.argmax(om))
    assert f"from {om[lo]:.2f} (marker {lo + 1}) to {om[hi]:.2f} (marker {hi + 1})" in index
    assert "Uncertainty methods side by side" in index
    od = result.metrics["uncertainty_methods"]["ood_detection"]
    assert f"OOD detection: gtkit's score for it is `{od['score']}`" in index
    assert f"AUROC OOD vs test {od['auroc_ood_vs_test']:.3f} here" in index
    assert "DNN-DSE" in index


class _ShiftedPoly:
    """A stand-in for a further baseline (beyond Lin, Poly and the model-based one) with its own
    label."""

    label = "Shifted"

    def __init__(self, base):
        self.base, self.markers = base, base.markers

    def predict(self, features, *_, **__):
        s, g = self.base.predict(features)
        return s + 0.01, g


def test_a_further_baseline_gets_its_own_column(result, table, tmp_path):
    from gtkit.shape.baselines import fit_table_baselines

    base = fit_table_baselines(table)
    assert "model" in base  # the model-based reconstruction is fitted with the baselines
    base["shifted"] = _ShiftedPoly(base["poly2"])
    res = evaluate(result.dnn, table, tmp_path, baselines=base, config=EVAL)
    row = res.metrics["table_II_shape"]["freespace"]
    assert {"Lin", "Poly", "Model", "Shifted", "DNN"} <= set(row)
    index = (tmp_path / "index.md").read_text()
    assert "Model median" in index and "Shifted median" in index
