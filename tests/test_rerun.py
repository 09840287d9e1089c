"""`gtkit inspect --rerun`: one Rerun recording of a run, read back and checked."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("rerun")

from gtkit.cli import main  # noqa: E402
from gtkit.inspection.rerun_log import entity_rows, resolve_inputs, summarise_rrd  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"


@pytest.fixture(scope="module")
def sample_rrd(sample_results, tmp_path_factory):
    out, _ = sample_results
    rrd = tmp_path_factory.mktemp("rerun") / "sample.rrd"
    rc = main(
        ["inspect", str(out), "--rerun", str(rrd), "--recording", str(SAMPLE), "--image-step", "4"]
    )
    assert rc == 0
    return out, rrd


def test_recording_holds_every_stream_on_the_rig_clock(sample_rrd):
    out, rrd = sample_rrd
    s = summarise_rrd(rrd)
    ents = s["entities"]
    frames = pq.read_table(out / "extract" / "base_left_01" / "markers.frames.parquet")
    n = frames.num_rows
    for e in ("world/markers", "world/centreline", "world/frame_status", "estimate/shape"):
        assert ents[e]["rows"] == n and "rig_time" in ents[e]["timelines"]
    # images subsampled: frames 0, 4, 8, 12 of the 16
    assert ents["world/camera_left/image"]["rows"] == ents["world/camera_right/image"]["rows"]
    assert ents["world/camera_left/image"]["rows"] == len(range(0, n, 4))
    for side in ("left", "right"):
        assert ents[f"world/camera_{side}/image/detections"]["rows"] == n
        assert ents[f"world/camera_{side}/image/reprojected"]["rows"] == n
        assert "Pinhole:image_from_camera" in ents[f"world/camera_{side}"]["components"]
    for e in ("world/frusta", "world/bending_plane", "world"):
        assert ents[e]["static"]
    fbg = np.loadtxt(SAMPLE / "base_left_01" / "fbg.csv", delimiter=",", skiprows=1)
    names = [f"ch{c}_p{g}" for c in (1, 2) for g in range(1, 5)]
    for kind in ("raw", "corrected"):
        for name in names:
            assert ents[f"fbg/{kind}/{name}"]["rows"] == len(fbg)
    # frames and FBG share the rig clock: the FBG log spans the camera window
    t_frames = frames.column("t").to_numpy()
    lo, hi = s["timelines"]["rig_time"]
    assert lo <= t_frames.min() and hi >= t_frames.max()
    assert lo == pytest.approx(fbg[0, 0], abs=1e-6) and hi == pytest.approx(fbg[-1, 0], abs=1e-6)


def test_a_known_marker_and_its_reprojection(sample_rrd):
    from gtkit.camera import load_stereo

    out, rrd = sample_rrd
    tab = pq.read_table(out / "extract" / "base_left_01" / "markers.parquet").to_pydict()
    first_frame = min(tab["frame"])
    rows = sorted(
        (i for i, f in enumerate(tab["frame"]) if f == first_frame), key=lambda i: tab["marker"][i]
    )

    def cols(*names):
        return np.array([[tab[c][i] for c in names] for i in rows])

    pts = entity_rows(rrd, "world/markers", "Points3D:positions")
    assert len(pts) == 16
    first = np.asarray(pts[0][1])
    np.testing.assert_allclose(first, cols("x", "y", "z"), atol=1e-4)  # float32
    labels = entity_rows(rrd, "world/markers", "Points3D:labels")[0][1]
    assert labels[:3] == ["1", "2", "3"]
    calib = load_stereo(out / "calib" / "stereo.yaml")
    rep = np.asarray(
        entity_rows(rrd, "world/camera_right/image/reprojected", "Points2D:positions")[0][1]
    )
    np.testing.assert_allclose(rep, calib.project(cols("x", "y", "z"), "right"), atol=1e-3)
    det = np.asarray(
        entity_rows(rrd, "world/camera_left/image/detections", "Points2D:positions")[0][1]
    )
    np.testing.assert_allclose(det, cols("u_left", "v_left"), atol=1e-3)


def test_estimate_is_near_the_truth_and_carries_sigma(sample_rrd):
    _, rrd = sample_rrd
    est = entity_rows(rrd, "estimate/shape", "LineStrips2D:strips")
    truth = entity_rows(rrd, "estimate/truth", "LineStrips2D:strips")
    sig = entity_rows(rrd, "estimate/sigma_max_mm", "Scalars:scalars")
    warn = entity_rows(rrd, "estimate/warning", "Scalars:scalars")
    assert len(est) == len(truth) == len(sig) == len(warn) == 16
    err = [
        np.abs(np.asarray(e[1][0]) - np.asarray(t[1][0])).max()
        for e, t in zip(est, truth, strict=True)
    ]
    assert (
        np.median(err) < 2.0
    )  # mm: the model's error on this OOD run is well under the CDM's 35 mm
    assert all(v[1][0] > 0 for v in sig) and {v[1][0] for v in warn} <= {0.0, 1.0}


def test_a_markers_file_without_calibration_or_model(tmp_path, capsys):
    markers = SAMPLE / "freespace_02" / "markers.parquet"
    rrd = tmp_path / "fs.rrd"
    assert main(["inspect", str(markers), "--rerun", str(rrd)]) == 0
    ents = summarise_rrd(rrd)["entities"]
    n_good = len(set(pq.read_table(markers).column("frame").to_pylist()))
    status = pq.read_table(SAMPLE / "freespace_02" / "markers.frames.parquet").column("status")
    n = len(status)
    assert n > n_good  # this run has rejected frames: each shows its last good shape, greyed
    assert ents["world/markers"]["rows"] == ents["world/frame_status"]["rows"] == n
    texts = [v for _, v in entity_rows(rrd, "world/frame_status", "TextLog:text")]
    assert sum(t[0].startswith("rejected: ") for t in texts) == n - n_good
    assert "fbg/corrected/ch2_p4" in ents  # fbg.csv beside the markers file
    assert not any(e.startswith("estimate") or e.endswith("reprojected") for e in ents)
    assert "world/camera_left" not in ents and "world/frusta" not in ents  # no stereo.yaml
    assert "world/camera_left/image/detections" in ents  # the centroids come from the file
    inp = resolve_inputs(markers)
    assert inp.calib is None and inp.model is None and inp.fbg_csv is not None


def test_missing_rerun_or_display_is_one_line(monkeypatch, tmp_path, capsys):
    markers = SAMPLE / "freespace_02" / "markers.parquet"
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["inspect", str(markers), "--rerun", str(tmp_path / "x.rrd"), "--rerun-spawn"]) == 1
    assert "needs a display" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "rerun", None)
    assert main(["inspect", str(markers), "--rerun", str(tmp_path / "x.rrd")]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (
        "gtkit inspect: error: gtkit inspect --rerun needs rerun-sdk, which is not installed: "
        "pip install 'gtkit[rerun]'"
    )
    assert not (tmp_path / "x.rrd").exists()
