"""Specifications of the simulated recording (gtkit.sim.recording, `gtkit simulate`)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gtkit.cli import main
from gtkit.errors import ConfigError, InputError
from gtkit.sim.protocol import ProtocolParams
from gtkit.sim.recording import simulate
from gtkit.sim.rig import make_rig

# A reduced sample: three bend runs plus the rendered clip, one calibration pair.
CONFIG = {
    "calib_pairs_sample": 1,
    "protocol": {
        "train_bends_sample": [["freespace", 1], ["centre_right", 1]],
        "test_bends_sample": [["centre_left", 1]],
    },
}
N_RENDER = 2


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "a"
    simulate(out, "sample", seed=0, render=N_RENDER, config=CONFIG, progress=False)
    return out


def _runs(rec: Path) -> list[dict]:
    return json.loads((rec / "truth" / "recording.json").read_text())["runs"]


def test_layout_follows_docs_formats(rec):
    assert (rec / "truth" / "stereo.yaml").is_file() and (rec / "truth" / "bench.json").is_file()
    board = json.loads((rec / "calib" / "board.json").read_text())
    assert set(board) == {"cols", "rows", "square_mm"}
    names = [r["run"] for r in _runs(rec)]
    assert names == ["freespace_01", "centre_right_01", "centre_left_01", "base_left_01"]
    for name in names:
        meta = json.loads((rec / name / "run.json").read_text())
        assert {
            "run",
            "experiment",
            "split",
            "tendon",
            "seed",
            "frames_rendered",
            "n_frames",
            "n_fbg",
            "obstacle",
            "bends",
        } <= set(meta)
        header = (rec / name / "fbg.csv").read_text().splitlines()[0]
        assert header == "t,ch1_p1,ch1_p2,ch1_p3,ch1_p4,ch2_p1,ch2_p2,ch2_p3,ch2_p4"
        for f in ("fbg.parquet", "frames.parquet", "markers.parquet", "shapes.parquet"):
            assert (rec / "truth" / name / f).is_file()
    left = json.loads((rec / "centre_left_01" / "run.json").read_text())
    assert left["split"] == "test" and left["ood"] and left["obstacle"]["radius_mm"] == 10.0
    assert left["obstacle"]["centre_bench_mm"][0] < 0  # left placement: obstacle at -x


def test_markers_parquet_has_the_extract_schema(rec):
    schema = pq.read_schema(rec / "freespace_01" / "markers.parquet")
    assert [(f.name, str(f.type)) for f in schema] == [
        ("frame", "string"),
        ("t", "double"),
        ("marker", "int32"),
        ("x", "double"),
        ("y", "double"),
        ("z", "double"),
        ("u_left", "double"),
        ("v_left", "double"),
        ("u_right", "double"),
        ("v_right", "double"),
        ("reproj_err", "double"),
        ("status", "string"),
    ]
    fschema = pq.read_schema(rec / "freespace_01" / "markers.frames.parquet")
    assert [(f.name, str(f.type)) for f in fschema] == [
        ("frame", "string"),
        ("t", "double"),
        ("status", "string"),
        ("reason", "string"),
        ("n_left", "int32"),
        ("n_right", "int32"),
        ("n_outliers", "int32"),
        ("max_reproj_err", "double"),
    ]


def test_simulated_extraction_noise_statistics(rec):
    est = pq.read_table(rec / "freespace_01" / "markers.parquet").to_pydict()
    truth = pq.read_table(rec / "truth" / "freespace_01" / "markers.parquet").to_pydict()
    frames = pq.read_table(rec / "freespace_01" / "markers.frames.parquet").to_pydict()
    key_t = {
        (f, m): i for i, (f, m) in enumerate(zip(truth["frame"], truth["marker"], strict=True))
    }
    idx = np.array([key_t[(f, m)] for f, m in zip(est["frame"], est["marker"], strict=True)])
    ok = np.array(est["status"]) == "ok"
    err = np.stack([np.array(est[c])[ok] - np.array(truth[c])[idx[ok]] for c in "xyz"], axis=1)
    # Error along the mean viewing ray (depth) vs across it.
    rig = make_rig(0)
    ray = rig.bench_to_left(np.array([0.0, 17.5, 0.0]))
    ray /= np.linalg.norm(ray)
    depth = err @ ray
    lateral = err - depth[:, None] * ray
    sd_depth, sd_lat = depth.std(), lateral.std(axis=0).max()
    assert 0.03 < sd_depth < 0.1 and 0.005 < sd_lat < 0.025 and sd_depth > 3 * sd_lat
    status = np.array(frames["status"])
    assert 0 < np.mean(status == "rejected") < 0.04
    assert set(np.array(frames["reason"])[status == "rejected"]) == {"too_many_outliers"}
    assert 0.005 < np.mean(status == "substituted") < 0.08
    sub = np.array(est["status"]) == "substituted"
    sub_err = np.linalg.norm(
        np.stack([np.array(est[c])[sub] - np.array(truth[c])[idx[sub]] for c in "xyz"], axis=1),
        axis=1,
    )
    assert sub_err.max() <= 0.3 + 1e-9 and np.isnan(np.array(est["u_left"])[sub]).all()
    rejected = set(np.array(frames["frame"])[status == "rejected"])
    assert not rejected & set(est["frame"])  # a rejected frame has no marker rows


def test_truth_markers_are_the_bench_shape_in_the_left_camera(rec):
    truth = pq.read_table(rec / "truth" / "centre_right_01" / "markers.parquet").to_pydict()
    rig = make_rig(0)
    bench = np.stack([truth["x_bench"], truth["y_bench"], np.full(len(truth["x"]), 3.0)], axis=1)
    left = np.stack([truth["x"], truth["y"], truth["z"]], axis=1)
    np.testing.assert_allclose(rig.bench_to_left(bench), left, atol=1e-4)
    s = np.array(truth["s_mm"][:30])
    assert s[0] == pytest.approx(35 / 60) and np.diff(s) == pytest.approx(np.full(29, 35 / 30))
    frames = pq.read_table(rec / "truth" / "centre_right_01" / "frames.parquet").to_pydict()
    # No hold at the peak in the sample preset: 15 Hz samples it within 0.4 mm/s / 30 Hz.
    assert max(frames["cable_mm"]) == pytest.approx(5.0, abs=0.02)
    assert any(frames["in_contact"]) and not frames["in_contact"][0]
    assert min(frames["tip_angle_deg"]) < -45  # right bend: clockwise, negative


def test_fbg_log_matches_truth_and_timing_model(rec):
    csv = np.loadtxt(rec / "freespace_01" / "fbg.csv", delimiter=",", skiprows=1)
    truth = pq.read_table(rec / "truth" / "freespace_01" / "fbg.parquet").to_pydict()
    np.testing.assert_allclose(csv[:, 0], truth["t"], atol=5e-7)
    dt = np.diff(csv[:, 0])
    assert np.median(dt) == pytest.approx(0.01, abs=2e-4) and dt.min() > 0
    timing = json.loads((rec / "truth" / "timing.json").read_text())
    assert timing["expected_mean_abs_dt_s"] == pytest.approx(
        timing["observed_mean_abs_dt_s"], abs=3e-4
    )
    assert 0.002 < timing["expected_mean_abs_dt_s"] < 0.004
    assert "camera_rate_hz" in timing["params"]


def test_clip_frames_are_rendered_and_the_rest_is_simulated_extraction(rec):
    clip = rec / "base_left_01"
    meta = json.loads((clip / "run.json").read_text())
    assert meta["frames_rendered"] == N_RENDER and meta["n_frames"] == ProtocolParams().clip_frames
    rows = (clip / "frames" / "timestamps.csv").read_text().splitlines()
    assert rows[0] == "frame,t" and len(rows) == N_RENDER + 1
    for name in [r.split(",")[0] for r in rows[1:]]:
        for which in ("left", "right"):
            assert next((clip / "frames" / which).glob(f"{name}.*")).stat().st_size > 10_000
    assert (clip / "markers.parquet").is_file()  # not all frames rendered
    hard = pq.read_table(rec / "truth" / "base_left_01" / "frames.parquet").to_pydict()["hard_case"]
    assert {"glare", "hidden", "distractor", "noise"} <= set(hard)


def test_same_seed_gives_byte_identical_outputs(rec, tmp_path):
    again = tmp_path / "b"
    simulate(again, "sample", seed=0, render=N_RENDER, config=CONFIG, progress=False)
    assert _hashes(rec) == _hashes(again)


def test_bad_arguments_are_reported(tmp_path):
    with pytest.raises(ConfigError, match="render"):
        simulate(tmp_path / "x", "sample", render="some")
    with pytest.raises(ConfigError, match="preset"):
        simulate(tmp_path / "x", "huge", render="none")
    with pytest.raises(ConfigError, match="unknown key"):
        simulate(tmp_path / "x", "sample", render="none", config={"mechanics": {"bogus": 1}})
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a simulated recording"):
        simulate(foreign, "sample", render="none")
    assert main(["simulate", str(foreign), "--render", "none", "--no-progress"]) == 1
