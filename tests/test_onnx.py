"""ONNX export and torch-free inference: the same numbers as the torch model, no torch needed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from gtkit.cli import main  # noqa: E402
from gtkit.errors import ConfigError, InputError  # noqa: E402
from gtkit.shape.network import TrainConfig, make_synthetic_table, train  # noqa: E402
from gtkit.shape.onnx_model import (  # noqa: E402
    OnnxEstimator,
    export_onnx,
    load_estimator,
    member_weights,
    reference_forward,
)

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "sample_data" / "freespace_02" / "fbg.csv"
FAST = TrainConfig(hidden=(64, 32), max_epochs=6, patience=50, block_s=6.0, num_threads=1)


@pytest.fixture(scope="module")
def est():
    table = make_synthetic_table(runs_per_experiment=2, bends_per_run=2, bend_s=8.0, seed=1)
    return train(table, FAST, progress=False)


@pytest.fixture(scope="module")
def onnx_path(est, tmp_path_factory):
    return export_onnx(est, tmp_path_factory.mktemp("onnx") / "model.onnx")


def _features(est, n, seed):
    rng = np.random.default_rng(seed)
    return est.x_min + est.x_range * rng.uniform(-0.1, 1.1, (n, len(est.x_min)))


def test_dropout_off_matches_torch_to_1e5_mm(est, onnx_path):
    o = OnnxEstimator(onnx_path)
    x = _features(est, 50, 0)
    want, _ = est.predict(x, mc=False)
    got, sigma = o.predict(x, mc=False)
    assert got.shape == (50, 30, 2)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert not sigma.any()


def test_mc_with_the_same_masks_matches_a_float64_reference(est, onnx_path):
    o = OnnxEstimator(onnx_path)
    x = _features(est, 7, 1)
    masks = o.masks(7, 40, seed=3)
    # inverted dropout: kept units scaled by 1/(1-p), about 1-p of them kept (p is the
    # recipe's, which the training race may have chosen)
    p = est.config.dropout
    assert o.dropout == pytest.approx(p) and 0.0 < p < 1.0
    m1 = masks["mask_e0_h1"]
    assert set(np.unique(m1)) == {0.0, np.float32(1 / (1 - p))}
    assert abs((m1 > 0).mean() - (1 - p)) < 0.01
    shape, sigma = o.run(x, masks)
    y = reference_forward(
        member_weights(est)[0], (x - est.x_min) / est.x_range, [masks[k] for k in sorted(masks)]
    )
    mean = y.mean(1) * est.y_scale + est.y_offset
    std = y.std(1) * est.y_scale
    m = est.n_markers
    np.testing.assert_allclose(shape, np.stack([mean[:, :m], mean[:, m:]], -1), atol=1e-5)
    np.testing.assert_allclose(sigma, np.stack([std[:, :m], std[:, m:]], -1), atol=1e-5)


def test_mc_agrees_with_the_torch_path_within_sampling_error(est, onnx_path):
    o = OnnxEstimator(onnx_path)
    x = _features(est, 20, 2)
    k = 400
    a, sa = est.predict(x, k=k, seed=11, backend="torch")
    b, sb = o.predict(x, k=k, seed=11)
    # two independent MC means differ by N(0, sqrt(sa^2 + sb^2) / sqrt(K)) per coordinate
    se = np.sqrt((sa**2 + sb**2) / k)
    z = np.abs(a - b)[se > 1e-6] / se[se > 1e-6]
    assert np.mean(z < 3.0) > 0.98 and z.max() < 6.0
    # and the two sigmas estimate the same spread (relative error of a std over K draws ~ 1/sqrt(2K))
    big = sa > 1e-3
    assert np.median(sb[big] / sa[big]) == pytest.approx(1.0, abs=0.05)


def test_same_seed_same_numbers_and_export_is_byte_stable(est, onnx_path, tmp_path):
    o = OnnxEstimator(onnx_path)
    x = _features(est, 3, 4)
    a = o.predict(x, k=30, seed=5)
    b = o.predict(x, k=30, seed=5)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    again = export_onnx(est, tmp_path / "again.onnx")
    assert again.read_bytes() == onnx_path.read_bytes()


def test_metadata_carries_what_inference_needs(est, onnx_path):
    import onnx

    meta = json.loads({p.key: p.value for p in onnx.load(onnx_path).metadata_props}["gtkit"])
    np.testing.assert_allclose(meta["x_min"], est.x_min)
    np.testing.assert_allclose(meta["x_range"], est.x_range)
    np.testing.assert_allclose(meta["y_scale"], est.y_scale)
    assert meta["n_markers"] == 30 and meta["dropout"] == pytest.approx(est.config.dropout)
    assert meta["warn_method"] == est.config.warn_method
    assert meta["sigma_threshold_mm"] == pytest.approx(est.sigma_threshold_mm)
    assert meta["feature_names"] == est.feature_names
    o = OnnxEstimator(onnx_path)
    assert o.sigma_threshold_mm == pytest.approx(est.sigma_threshold_mm)
    np.testing.assert_allclose(o.interval(np.ones((30, 2))), est.interval(np.ones((30, 2))))
    # the warning (by default the k-NN disagreement with the training rows' shapes, which
    # the metadata carries with the reference) is the torch path's
    x = _features(est, 200, 5)
    shape, sigma = est.predict(x, k=20, seed=0)
    assert meta["knn_ref_shapes_shape"] == [len(est.knn_ref), 30, 2]
    np.testing.assert_allclose(o.distance(x), est.distance(x), rtol=1e-5)
    np.testing.assert_array_equal(o.warning(x, sigma, shape), est.warning(x, sigma, shape))


def test_bad_files_are_one_line_errors(tmp_path, est):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="bad.onnx: not a loadable ONNX model"):
        OnnxEstimator(bad)
    with pytest.raises(InputError, match="not found"):
        OnnxEstimator(tmp_path / "missing.onnx")
    pt = est.save(tmp_path / "m.pt")
    with pytest.raises(ConfigError, match="gtkit export"):
        load_estimator(pt, backend="onnx")


@pytest.fixture(scope="module")
def sample_onnx(sample_results, tmp_path_factory):
    out, _ = sample_results
    dst = tmp_path_factory.mktemp("sample_onnx") / "dse.onnx"
    assert main(["export", str(out / "model" / "dse.pt"), str(dst)]) == 0
    return out / "model" / "dse.pt", dst


def test_live_with_onnx_gives_the_torch_shapes(sample_onnx, capsys):
    pt, onnx_file = sample_onnx
    outs = {}
    for model, backend in ((pt, "torch"), (onnx_file, "onnx")):
        rc = main(
            ["live", str(model), "--source", str(LOG), "--speed", "0", "--k", "200"]
            + ["--backend", backend]
        )
        assert rc == 0
        outs[backend] = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    a, b = outs["torch"], outs["onnx"]
    assert [r["seq"] for r in a] == [r["seq"] for r in b] and len(a) > 100
    sa, sb = np.array([r["shape_mm"] for r in a]), np.array([r["shape_mm"] for r in b])
    sig = np.array([r["sigma_mm"] for r in a])
    # MC means of K = 200 passes: within a few standard errors of each other
    assert np.median(np.abs(sa - sb)) < 2 * np.median(sig) / np.sqrt(200) + 1e-3
    # sigma_max (a max over 60 noisy stds) scatters by ~10 % between two K = 200 draws, so the
    # flag flips near the threshold; its rate and sigma's level are what must agree
    ma, mb = (np.array([r["sigma_max_mm"] for r in x]) for x in (a, b))
    assert np.median(mb / ma) == pytest.approx(1.0, abs=0.03)
    wa, wb = (sum(r["warning"] for r in x) for x in (a, b))
    assert abs(wa - wb) < 0.02 * len(a)


# A live session on an ONNX model with torch and open3d made unimportable, as in a lean install.
_LEAN = """
import sys, importlib.abc
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'open3d'):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Block())
from gtkit.cli import main
rc = main(sys.argv[1:])
assert 'torch' not in sys.modules
print('RC', rc, file=sys.stderr)
"""


def test_live_onnx_runs_without_torch(sample_onnx, tmp_path):
    pt, onnx_file = sample_onnx
    stats = tmp_path / "stats.json"
    cmd = [sys.executable, "-c", _LEAN, "live", str(onnx_file), "--source", str(LOG)]
    cmd += ["--speed", "0", "--k", "20", "--quiet", "--stats", str(stats)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert "RC 0" in r.stderr, r.stderr
    assert json.loads(stats.read_text())["samples"] > 100
    # the torch model on the same lean install: one line naming the extra
    cmd = [sys.executable, "-c", _LEAN, "live", str(pt), "--source", str(LOG), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    err = [line for line in r.stderr.splitlines() if line.startswith("gtkit live")]
    assert err == [
        "gtkit live: error: this needs torch, which is not installed: pip install 'gtkit[train]'"
    ]
