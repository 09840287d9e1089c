"""Specifications of gtkit.dataset.builder and `gtkit pair`: the training table from a recording folder."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gtkit.cli import main
from gtkit.dataset.builder import (
    DatasetConfig,
    build_dataset,
    dataset_metadata,
    feature_columns,
    fit_bending_plane,
    processor_from_table,
    read_dataset,
    target_columns,
    tip_angle_deg,
)
from gtkit.errors import ConfigError, InputError
from gtkit.fbg.processing import read_fbg_csv
from gtkit.sim.rig import rotation

BRAGG = np.array([1530.0, 1545.0, 1560.0, 1575.0])
L_MM = 35.0
DUR = 12.0
# The bench seen from 30 cm, tilted 15° about x so the camera's (x, y) foreshortens the bend.
BENCH_R = rotation("x", np.pi) @ rotation("x", np.radians(15.0)) @ rotation("z", 0.3)
BENCH_T = np.array([4.0, -3.0, 300.0])


KMAX = np.radians(80.0) / L_MM  # 80° at the tip in free space


def kappa(t, kmax=KMAX):
    ph = np.clip((t - 2.0) / (DUR - 4.0), 0.0, 1.0)
    return kmax * 0.5 * (1.0 - np.cos(2.0 * np.pi * ph)) + 1e-9


def centreline_xy(k, s):
    k = k[:, None]
    return np.stack([(1 - np.cos(k * s)) / k, np.sin(k * s) / k], axis=-1)


def make_run(
    root,
    name,
    experiment,
    split,
    *,
    seed,
    offset_s=0.0,
    n_markers=30,
    fibres=2,
    noise_mm=0.0,
    substitute=(),
    reject=(),
    incomplete=(),
    write_markers=True,
):
    """A run folder in the recording format, from constant-curvature physics.

    Returns the truth: camera times, bench marker positions (N, K, 2), camera points (N, K, 3).
    """
    rng = np.random.default_rng(seed)
    d = Path(root) / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "run.json").write_text(json.dumps({"run": name, "experiment": experiment, "split": split}))
    tf = np.arange(0.0, DUR, 0.01) + rng.uniform(0.0, 0.01)
    ang = 2 * np.pi * np.arange(fibres) / fibres
    eps = 0.1 * kappa(tf)[:, None, None] * np.cos(ang)[None, :, None] * np.ones(4)  # δ κ
    temp = np.linspace(0.0, 1.0, tf.size)[:, None, None]
    peaks = BRAGG * (1 + 0.78 * eps + 6.5e-6 * temp) + rng.normal(0, 0.0007, eps.shape)
    names = [f"ch{c}_p{g}" for c in range(1, fibres + 1) for g in range(1, 5)]
    with (d / "fbg.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", *names])
        for ti, row in zip(tf + offset_s, peaks.reshape(tf.size, -1), strict=True):
            w.writerow([f"{ti:.6f}", *(f"{v:.6f}" for v in row)])

    tc = np.arange(0.0, DUR, 1 / 15) + 0.004
    s = 0.6 + 1.2 * np.arange(n_markers)
    xy = centreline_xy(kappa(tc), s)
    bench = np.concatenate([xy, np.full(xy.shape[:2] + (1,), 3.0)], axis=-1)
    cam = bench @ BENCH_R.T + BENCH_T
    meas = cam + rng.normal(0.0, noise_mm, cam.shape)
    N, K = xy.shape[:2]
    frames = np.array([f"{i:06d}" for i in range(N)])
    status = np.full((N, K), "ok", dtype=object)
    for fi, mk in substitute:
        status[fi, mk - 1] = "substituted"
    keep_frame = ~np.isin(np.arange(N), list(reject))
    rows = keep_frame[:, None] & np.ones((N, K), bool)
    for fi, mk in incomplete:
        rows[fi, mk - 1] = False
    if write_markers:
        tab = pa.table(
            {
                "frame": pa.array(np.repeat(frames, K)[rows.ravel()], pa.string()),
                "t": pa.array(np.repeat(tc, K)[rows.ravel()], pa.float64()),
                "marker": pa.array(np.tile(np.arange(1, K + 1), N)[rows.ravel()], pa.int32()),
                "x": meas[..., 0].ravel()[rows.ravel()],
                "y": meas[..., 1].ravel()[rows.ravel()],
                "z": meas[..., 2].ravel()[rows.ravel()],
                "reproj_err": np.full(rows.sum(), 0.1),
                "status": pa.array(status.ravel()[rows.ravel()].tolist(), pa.string()),
            }
        )
        pq.write_table(tab, d / "markers.parquet")
        fst = np.where(keep_frame, "ok", "rejected")
        pq.write_table(
            pa.table(
                {
                    "frame": frames.tolist(),
                    "t": tc,
                    "status": fst.tolist(),
                    "reason": np.where(keep_frame, "", "too_many_outliers").tolist(),
                }
            ),
            d / "markers.frames.parquet",
        )
    return {"t": tc, "bench_xy": xy, "cam": cam, "frames": frames}


RUNS = [  # name, experiment, split, clock offset (s)
    ("base_left_01", "base_left", "test", 0.0),
    ("centre_left_01", "centre_left", "train", 0.0),
    ("centre_left_02", "centre_left", "test", 0.0),
    ("freespace_01", "freespace", "train", 0.0),
    ("freespace_02", "freespace", "test", 0.0),
    ("tip_right_01", "tip_right", "train", 0.173),
]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    truth = {}
    for i, (name, exp, split, off) in enumerate(RUNS):
        extra = {}
        if name == "freespace_01":
            extra = {
                "substitute": [(10, 7), (11, 30)],
                "reject": [20, 21, 22],
                "incomplete": [(40, 5)],
            }
        truth[name] = make_run(root, name, exp, split, seed=i, offset_s=off, **extra)
    return root, truth


@pytest.fixture(scope="module")
def built(recording, tmp_path_factory):
    root, _ = recording
    out = tmp_path_factory.mktemp("out") / "dataset.parquet"
    cfg = DatasetConfig.from_dict({"offset": {"estimate": True, "scope": "run"}})
    res = build_dataset(root, out, config=cfg, progress=False)
    return out, res


def test_table_schema_is_exactly_the_contract(built):
    out, res = built
    schema = pq.read_schema(out)
    expected = (
        ["run", "experiment", "split", "frame", "t", "dt_fbg"]
        + [f"dl_ch{c}_p{g}" for c in (1, 2) for g in (1, 2, 3, 4)]
        + [f"x_{k}" for k in range(1, 31)]
        + [f"y_{k}" for k in range(1, 31)]
        + ["n_substituted", "substituted_marker"]
    )
    assert schema.names == expected
    types = {f.name: f.type for f in schema}
    for c in ("run", "experiment", "split", "frame"):
        assert types[c] == pa.string()
    for c in expected[4:-2]:
        assert types[c] == pa.float64()
    assert types["n_substituted"] == pa.int32() and types["substituted_marker"] == pa.int32()
    meta = schema.metadata
    assert b"gtkit.fbg_processor" in meta and b"gtkit.dataset_config" in meta
    assert feature_columns(schema) == expected[6:14]
    assert target_columns(schema) == expected[14:74]


def test_table_round_trips_through_parquet(built):
    out, res = built
    back = read_dataset(out)
    assert back.schema.equals(res.table.schema, check_metadata=True)
    assert back.equals(res.table)
    proc = processor_from_table(back)
    assert proc.feature_columns == feature_columns(back) and proc.unit == "nm"
    meta = dataset_metadata(back)
    assert DatasetConfig.from_dict(meta["dataset_config"]).offset.estimate is True
    assert set(meta["fbg_references"]) == {
        "base_left_01",
        "centre_left_02",
        "freespace_01",
        "freespace_02",
        "tip_right_01",
    }


def test_default_splits_follow_the_paper_design(built):
    _, res = built
    tab = res.table
    runs = dict(zip(tab.column("run").to_pylist(), tab.column("split").to_pylist(), strict=True))
    assert runs == {
        "base_left_01": "ood",
        "centre_left_02": "ood",  # OOD placements: test runs only
        "freespace_01": "train",
        "freespace_02": "test",
        "tip_right_01": "train",
    }
    st = {r.run: r.status for r in res.summary.runs}
    assert st["centre_left_01"] == "excluded"  # never seen in training


def test_shapes_are_left_camera_xy_relative_to_marker_1(built, recording):
    _, res = built
    _, truth = recording
    tab = res.table.filter(pa.compute.equal(res.table.column("run"), "freespace_02"))
    tr = truth["freespace_02"]
    idx = [int(f) for f in tab.column("frame").to_pylist()]
    xs = np.column_stack([tab.column(f"x_{k}").to_numpy() for k in range(1, 31)])
    ys = np.column_stack([tab.column(f"y_{k}").to_numpy() for k in range(1, 31)])
    rel = tr["cam"][idx] - tr["cam"][idx][:, :1]
    np.testing.assert_allclose(xs, rel[..., 0], atol=1e-9)
    np.testing.assert_allclose(ys, rel[..., 1], atol=1e-9)
    np.testing.assert_allclose(tab.column("t").to_numpy(), tr["t"][idx])


def test_bending_plane_shapes_keep_true_lengths(recording, tmp_path):
    root, truth = recording
    cfg = DatasetConfig.from_dict(
        {"plane": True, "splits": {"exclude_runs": [r[0] for r in RUNS[1:]]}}
    )
    res = build_dataset(root, config=cfg, progress=False)
    tab = res.table
    idx = [int(f) for f in tab.column("frame").to_pylist()]
    xy = np.stack(
        [np.column_stack([tab.column(f"{a}_{k}").to_numpy() for k in range(1, 31)]) for a in "xy"],
        -1,
    )
    b = truth["base_left_01"]["bench_xy"][idx]
    b = b - b[:, :1]
    # the plane is the bench plane: in-plane distances equal the true ones (the camera's
    # (x, y) of a 15° tilted bench would shrink them by up to cos 15° = 0.966)
    np.testing.assert_allclose(np.linalg.norm(xy, axis=-1), np.linalg.norm(b, axis=-1), atol=1e-8)
    summ = res.summary.runs[0]
    assert summ.plane_rms_mm < 1e-9
    cam = truth["base_left_01"]["cam"][idx]
    rel = cam - cam[:, :1]
    assert np.linalg.norm(rel[..., :2], axis=-1).max() < 0.99 * np.linalg.norm(b, axis=-1).max()


def test_out_of_plane_residual_is_reported():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-10, 10, (500, 2)), rng.normal(0, 0.05, 500)]) @ BENCH_R.T
    plane = fit_bending_plane(pts)
    assert plane.rms_mm == pytest.approx(0.05, rel=0.1)
    assert abs(plane.normal @ (BENCH_R @ [0, 0, 1.0])) > 0.999


def test_substituted_markers_kept_and_flagged_rejected_frames_absent(built):
    _, res = built
    tab = res.table.filter(pa.compute.equal(res.table.column("run"), "freespace_01"))
    frames = tab.column("frame").to_pylist()
    for f in ("000020", "000021", "000022", "000040"):  # rejected by extraction; one incomplete
        assert f not in frames
    sub = dict(
        zip(
            frames,
            zip(
                tab.column("n_substituted").to_pylist(),
                tab.column("substituted_marker").to_pylist(),
                strict=True,
            ),
            strict=True,
        )
    )
    assert sub["000010"] == (1, 7) and sub["000011"] == (1, 30) and sub["000012"] == (0, 0)
    s = next(r for r in res.summary.runs if r.run == "freespace_01")
    assert (s.n_rejected, s.n_incomplete) == (3, 1)
    assert s.n_paired == 180 - 4


def test_features_are_the_processor_output_of_the_nearest_sample(built, recording):
    out, res = built
    root, _ = recording
    tab = res.table.filter(pa.compute.equal(res.table.column("run"), "freespace_02"))
    refs = dataset_metadata(res.table)["fbg_references"]
    proc = processor_from_table(res.table).with_reference(np.asarray(refs["freespace_02"]))
    log = read_fbg_csv(root / "freespace_02" / "fbg.csv")
    t = tab.column("t").to_numpy()
    dt = tab.column("dt_fbg").to_numpy()
    off = next(r for r in res.summary.runs if r.run == "freespace_02").clock_offset_s
    # dt_fbg = time of the paired FBG sample - (camera time + clock offset)
    near = np.abs(log.t[None, :] - (t + off)[:, None]).argmin(axis=1)
    np.testing.assert_allclose(dt, log.t[near] - (t + off), atol=1e-12)
    feats = np.column_stack([tab.column(c).to_numpy() for c in feature_columns(tab)])
    np.testing.assert_array_equal(feats, proc.features(log.peaks[near]))
    np.testing.assert_allclose(feats[:, 4:], -feats[:, :4], atol=1e-12)  # antisymmetric


def test_clock_offset_is_estimated_per_run_and_pairing_uses_it(built):
    _, res = built
    s = {r.run: r for r in res.summary.runs}
    assert abs(s["tip_right_01"].clock_offset_s - 0.173) < 0.002
    assert abs(s["freespace_02"].clock_offset_s) < 0.002
    # after the offset, pairing is as tight as 100 Hz allows: mean |dt| ~ 2.5 ms (a frame before
    # the first FBG sample may reach the 10 ms tolerance)
    for r in s.values():
        if r.status == "ok":
            assert 1.5e-3 < r.mean_abs_dt_s < 3.5e-3 and r.max_abs_dt_s <= 0.010
    assert s["tip_right_01"].n_dropped == 0


def test_one_clock_offset_is_pooled_over_the_runs_of_a_recording(tmp_path):
    for i in range(3):
        make_run(
            tmp_path,
            f"freespace_0{i + 1}",
            "freespace",
            "train",
            seed=10 + i,
            offset_s=0.0421,
            noise_mm=0.02,
        )
    cfg = DatasetConfig.from_dict({"offset": {"estimate": True}})
    res = build_dataset(tmp_path, config=cfg, progress=False)
    co = res.summary.clock_offset
    assert co["estimated"] and len(co["runs"]) == 3
    assert abs(co["offset_s"] - 0.0421) < 0.002 and 0 < co["stderr_s"] < 0.002
    assert {r.clock_offset_s for r in res.summary.runs} == {co["offset_s"]}
    assert "pooled over 3 run(s)" in res.summary.format()


def test_build_is_deterministic(recording, tmp_path):
    root, _ = recording
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    cfg = DatasetConfig.from_dict({"pairing": {"method": "interpolate"}})
    build_dataset(root, a, config=cfg, progress=False)
    build_dataset(root, b, config=cfg, progress=False)
    assert a.read_bytes() == b.read_bytes()
    assert json.loads((tmp_path / "a.summary.json").read_text())["n_rows"] > 0


def test_split_config_from_toml(recording, tmp_path):
    root, _ = recording
    cfg_path = tmp_path / "splits.toml"
    cfg_path.write_text(
        '[splits]\nood_experiments = ["centre_left", "tip_right"]\nood_train_runs = "ood"\n'
        '[splits.run_splits]\nfreespace_02 = "train"\n'
    )
    res = build_dataset(root, config=DatasetConfig.from_file(cfg_path), progress=False)
    runs = dict(
        zip(res.table.column("run").to_pylist(), res.table.column("split").to_pylist(), strict=True)
    )
    assert runs == {
        "base_left_01": "test",
        "centre_left_01": "ood",
        "centre_left_02": "ood",
        "freespace_01": "train",
        "freespace_02": "train",
        "tip_right_01": "ood",
    }
    cfg_path.write_text("[splits]\nood_experiment = []\n")
    with pytest.raises(ConfigError, match=r"splits\.toml.*unknown key"):
        DatasetConfig.from_file(cfg_path)


def test_other_rigs_three_fibres_and_twenty_markers(tmp_path):
    make_run(tmp_path, "freespace_01", "freespace", "train", seed=3, n_markers=20, fibres=3)
    cfg = DatasetConfig.from_dict({"layout": {"fibres": 3}})
    res = build_dataset(tmp_path, config=cfg, progress=False)
    assert feature_columns(res.table) == [f"dl_ch{c}_p{g}" for c in (1, 2, 3) for g in (1, 2, 3, 4)]
    assert target_columns(res.table) == [f"x_{k}" for k in range(1, 21)] + [
        f"y_{k}" for k in range(1, 21)
    ]
    f = np.column_stack(
        [res.table.column(c).to_numpy() for c in feature_columns(res.table)]
    ).reshape(-1, 3, 4)
    np.testing.assert_allclose(f.sum(axis=1), 0.0, atol=1e-9)


def test_runs_without_markers_are_skipped_and_listed(tmp_path):
    make_run(tmp_path, "freespace_01", "freespace", "train", seed=0)
    make_run(tmp_path, "freespace_02", "freespace", "test", seed=1, write_markers=False)
    res = build_dataset(tmp_path, config=DatasetConfig(), progress=False)
    s = {r.run: r for r in res.summary.runs}
    assert s["freespace_02"].status == "skipped" and "markers.parquet" in s["freespace_02"].reason
    assert set(res.table.column("run").to_pylist()) == {"freespace_01"}
    (tmp_path / "freespace_01" / "markers.parquet").unlink()
    with pytest.raises(InputError, match="no usable run"):
        build_dataset(tmp_path, progress=False)


def test_markers_dir_overrides_the_recordings_own(tmp_path):
    rec, ext = tmp_path / "rec", tmp_path / "ext"
    make_run(rec, "freespace_01", "freespace", "train", seed=0, write_markers=False)
    make_run(ext, "freespace_01", "freespace", "train", seed=0)
    res = build_dataset(rec, markers_dir=ext, progress=False)
    assert res.summary.runs[0].markers_source == str(ext / "freespace_01" / "markers.parquet")
    assert res.table.num_rows == 180


def test_tip_angle_of_a_constant_curvature_arc():
    s = 0.6 + 1.2 * np.arange(30)
    k = np.array([1e-9, np.radians(40) / 35, np.radians(80) / 35])
    ang = tip_angle_deg(centreline_xy(k, s), 3)
    # line fits over markers 1-3 and 28-30 measure the tangents at markers 2 and 29
    np.testing.assert_allclose(np.abs(ang), np.degrees(k * (s[28] - s[1])), atol=1e-6)


def test_cli_pair_writes_table_plots_and_reports(recording, tmp_path, capsys):
    root, _ = recording
    out = tmp_path / "ds.parquet"
    rc = main(
        [
            "pair",
            str(root),
            "--out",
            str(out),
            "--interpolate",
            "--estimate-offset",
            "--plot",
            str(tmp_path / "plots"),
            "--quiet",
        ]
    )
    assert rc == 0 and out.is_file()
    cfg = dataset_metadata(read_dataset(out))["dataset_config"]
    assert cfg["pairing"]["method"] == "interpolate" and cfg["offset"]["estimate"] is True
    png = tmp_path / "plots" / "freespace_01.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc = main(
        ["pair", str(root), "--out", str(out), "--clock-offset-ms", "5", "--tolerance-ms", "2"]
    )
    text = capsys.readouterr().out
    assert rc == 0 and "total:" in text and "freespace_01" in text
    summ = json.loads((tmp_path / "ds.summary.json").read_text())
    assert summ["n_dropped"] > 0  # a 2 ms tolerance at 100 Hz drops frames


def test_cli_bad_recording_is_one_line_error(tmp_path, capsys):
    rc = main(["pair", str(tmp_path / "missing"), "--out", str(tmp_path / "x.parquet"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "recording folder not found" in err and len(err.strip().splitlines()) == 1


def test_null_marker_times_fall_back_to_timestamps_csv(tmp_path):
    tr = make_run(tmp_path, "freespace_01", "freespace", "train", seed=2)
    mpath = tmp_path / "freespace_01" / "markers.parquet"
    tab = pq.read_table(mpath)
    tab = tab.set_column(1, "t", pa.nulls(tab.num_rows, pa.float64()))
    pq.write_table(tab, mpath)
    with pytest.raises(InputError, match="no frame could be paired.*camera_time_missing"):
        build_dataset(tmp_path, progress=False)
    (tmp_path / "freespace_01" / "frames").mkdir()
    with (tmp_path / "freespace_01" / "frames" / "timestamps.csv").open("w") as fh:
        fh.write(
            "frame,t\n"
            + "".join(f"{f},{t:.6f}\n" for f, t in zip(tr["frames"], tr["t"], strict=True))
        )
    res = build_dataset(tmp_path, progress=False)
    np.testing.assert_allclose(res.table.column("t").to_numpy(), tr["t"], atol=1e-6)


def test_a_run_without_bending_keeps_the_configured_offset(tmp_path):
    make_run(tmp_path, "freespace_01", "freespace", "train", seed=2, noise_mm=0.01)
    # overwrite the markers with a straight, still CDM: the tip angle is only noise
    mpath = tmp_path / "freespace_01" / "markers.parquet"
    tab = pq.read_table(mpath)
    rng = np.random.default_rng(0)
    m = tab.column("marker").to_numpy()
    straight = (
        np.column_stack([np.zeros(m.size), 0.6 + 1.2 * (m - 1), np.full(m.size, 3.0)]) @ BENCH_R.T
        + BENCH_T
    )
    straight += rng.normal(0, 0.01, straight.shape)
    for j, c in enumerate("xyz"):
        tab = tab.set_column(tab.column_names.index(c), c, pa.array(straight[:, j]))
    pq.write_table(tab, mpath)
    cfg = DatasetConfig.from_dict(
        {"offset": {"estimate": True}, "pairing": {"clock_offset_s": 0.004}}
    )
    res = build_dataset(tmp_path, config=cfg, progress=False)
    s = res.summary.runs[0]
    assert s.clock_offset_s == 0.004 and "not trusted" in s.reason
