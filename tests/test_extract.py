"""Specification of `gtkit extract` (the Rust ground-truth engine and its Python driver).

Frames come from the simulator's renderer (gtkit.sim.render) with known truth: a constant-
curvature CDM in the bench plane, markers painted on the tube top (bench z = +3 mm).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gtkit import _gtkit
from gtkit.camera import StereoCalib, save_stereo
from gtkit.errors import ConfigError, InputError
from gtkit.extraction.params import ExtractParams
from gtkit.extraction.pipeline import analyze_pair, extract
from gtkit.formats.markers import frames_path as frames_path_for
from gtkit.sim.render import RenderStyle, Scene, render_pair
from gtkit.sim.rig import make_rig

N = 30
SPACING_MM = 1.18  # 30 markers from s = 0.6 to 34.8 mm on the 35 mm CDM


def cc_scene(tip_angle_rad: float, hard: str = "") -> Scene:
    """Constant-curvature CDM bending in the bench plane; markers 3 mm above the axis."""
    k = tip_angle_rad / 35.0

    def arc(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if abs(k) < 1e-9:
            return np.zeros_like(s), s
        return (1 - np.cos(k * s)) / k, np.sin(k * s) / k

    s = np.linspace(0.0, 35.0, 200)
    x, y = arc(s)
    sm = 0.6 + SPACING_MM * np.arange(N)
    mx, my = arc(sm)
    return Scene(
        centreline=np.stack([x, y, np.zeros_like(s)], 1),
        markers=np.stack([mx, my, np.full_like(sm, 3.0)], 1),
        hard_case=hard,
    )


def calib_dict(c: StereoCalib) -> dict:
    return dict(
        K1=c.K1,
        D1=c.D1,
        K2=c.K2,
        D2=c.D2,
        R=c.R,
        T=c.T,
        image_width=c.image_size[0],
        image_height=c.image_size[1],
    )


def write_recording(
    root: Path, rig, angles, hard: str = "", seed0: int = 0, style: RenderStyle | None = None
) -> np.ndarray:
    """Render pairs into root/left, root/right (+ timestamps.csv); returns truth (F, N, 3) mm."""
    (root / "left").mkdir(parents=True, exist_ok=True)
    (root / "right").mkdir(parents=True, exist_ok=True)
    truth = []
    lines = ["frame,t"]
    for i, a in enumerate(angles):
        sc = cc_scene(a, hard)
        left, right, _ = render_pair(rig, sc, seed=seed0 + i, style=style)
        cv2.imwrite(str(root / "left" / f"{i:06d}.png"), left)
        cv2.imwrite(str(root / "right" / f"{i:06d}.png"), right)
        lines.append(f"{i:06d},{i / 15:.6f}")
        truth.append(rig.bench_to_left(sc.markers))
    (root / "timestamps.csv").write_text("\n".join(lines) + "\n")
    return np.array(truth)


@pytest.fixture(scope="module")
def rig():
    return make_rig(0)


@pytest.fixture(scope="module")
def clean(tmp_path_factory, rig):
    """Ten frames of a bend from straight to 80 degrees and back to the other side."""
    root = tmp_path_factory.mktemp("clean")
    angles = 1.4 * np.sin(np.linspace(0, 2 * np.pi, 10, endpoint=False))
    truth = write_recording(root / "frames", rig, angles)
    save_stereo(root / "stereo.yaml", rig.calib)
    return root, truth


def read_xyz(path: Path) -> tuple[np.ndarray, list]:
    t = pq.read_table(path)
    return np.stack([t.column(c).to_numpy() for c in "xyz"], 1), t


# --- parameters -------------------------------------------------------------------------------


def test_python_defaults_are_the_rust_defaults():
    assert ExtractParams().core_dict() == dict(_gtkit.default_params())


def test_params_from_toml_and_yaml_and_errors_name_the_file(tmp_path):
    (tmp_path / "p.toml").write_text("[extract]\nn_markers = 20\nhue_tol = 10.5\nrefine = false\n")
    p = ExtractParams.from_file(tmp_path / "p.toml")
    assert (p.n_markers, p.hue_tol, p.refine) == (20, 10.5, False)
    (tmp_path / "p.yaml").write_text(
        "extract:\n  chroma_min: 30\n  base_left: [10, 20]\n  base_right: [30, 40]\n"
    )
    p = ExtractParams.from_file(tmp_path / "p.yaml")
    assert p.chroma_min == 30.0 and p.base_left == (10.0, 20.0)
    (tmp_path / "bad.toml").write_text("no_such_thing = 1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*no_such_thing"):
        ExtractParams.from_file(tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match="hue_centre"):
        ExtractParams(hue_centre=200.0)
    with pytest.raises(ConfigError, match="n_markers"):
        ExtractParams.from_dict({"n_markers": 2.5})


# --- geometry against OpenCV ------------------------------------------------------------------


def rational_camera():
    K = np.array([[2310.0, 0.0, 518.0], [0.0, 2305.0, 379.0], [0.0, 0.0, 1.0]])
    D = np.array([-0.14, 0.21, 3e-4, -2e-4, 0.05, 0.01, 0.02, 0.04])
    return K, D


@pytest.mark.parametrize("which", ["rig_left", "rig_right", "rational8"])
def test_undistortion_matches_cv2_undistortPoints(rig, which):
    K, D = {
        "rig_left": (rig.calib.K1, rig.calib.D1),
        "rig_right": (rig.calib.K2, rig.calib.D2),
        "rational8": rational_camera(),
    }[which]
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [1023, 767], size=(500, 2))
    ours = _gtkit.undistort_points(uv, K, D)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    theirs = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, D, None, None, None, crit).reshape(-1, 2)
    # Compare in pixels of the ideal camera: normalised difference times the focal length.
    assert np.abs((ours - theirs) * K[0, 0]).max() < 1e-4
    default = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    assert np.abs((ours - default) * K[0, 0]).max() < 1e-4


def test_projection_matches_cv2_projectPoints(rig):
    K, D = rational_camera()
    rng = np.random.default_rng(2)
    X = rng.uniform([-40, -40, 250], [40, 40, 350], size=(200, 3))
    ours = _gtkit.project_points(X, K, D, rig.calib.R, rig.calib.T)
    rvec, _ = cv2.Rodrigues(rig.calib.R)
    theirs, _ = cv2.projectPoints(X, rvec, rig.calib.T, K, D)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-9


def test_triangulation_matches_cv2_triangulatePoints(rig):
    c = rig.calib
    rng = np.random.default_rng(3)
    X = rng.uniform([-20, -20, 280], [20, 20, 320], size=(300, 3))
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([c.R, c.T.reshape(3, 1)])
    x1 = X[:, :2] / X[:, 2:]
    Xr = X @ c.R.T + c.T
    x2 = Xr[:, :2] / Xr[:, 2:]
    # Noise of ~0.3 px so that the least-squares solution is not the exact point.
    x1 = x1 + rng.normal(0, 0.3 / 2300, x1.shape)
    x2 = x2 + rng.normal(0, 0.3 / 2300, x2.shape)
    ours = _gtkit.triangulate_points(P1, P2, x1, x2)
    h = cv2.triangulatePoints(P1, P2, x1.T.copy(), x2.T.copy())
    theirs = (h[:3] / h[3]).T
    assert np.abs(ours - theirs).max() < 1e-6
    assert np.abs(ours - X).max() < 1.0  # and both are near the truth (0.3 px of noise)


# --- accuracy on rendered frames --------------------------------------------------------------


def test_clean_frames_are_complete_and_accurate(clean, tmp_path):
    root, truth = clean
    out = tmp_path / "markers.parquet"
    s = extract(root / "frames", out, calib=root / "stereo.yaml", num_threads=2, progress=False)
    assert (s.n_frames, s.n_ok, s.n_rejected) == (10, 10, 0)
    xyz, t = read_xyz(out)
    assert t.num_rows == 10 * N
    assert t.column("marker").to_pylist() == list(range(1, N + 1)) * 10
    err = np.linalg.norm(xyz - truth.reshape(-1, 3), axis=1)
    assert np.median(err) <= 0.05 and np.percentile(err, 95) <= 0.15, (
        np.median(err),
        np.percentile(err, 95),
    )
    assert np.nanmax(t.column("reproj_err").to_numpy()) < 0.5
    # The base anchor was located without help, at marker 1's image position.
    m1 = rig_project(truth[0, :1])
    assert s.anchor_source == "estimated" and not s.anchor_ambiguous
    assert np.linalg.norm(np.array(s.anchors["left"]) - m1[0]) < 1.0


def rig_project(points):
    return make_rig(0).calib.project(points, "left")


def test_output_schemas_are_exact(clean, tmp_path):
    root, _ = clean
    out = tmp_path / "m.parquet"
    extract(root / "frames", out, calib=root / "stereo.yaml", num_threads=2, progress=False)
    m = pq.read_schema(out)
    assert [(f.name, str(f.type)) for f in m] == [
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
        ("source", "string"),
    ]
    t = pq.read_table(out)
    assert set(t.column("source").to_pylist()) <= {"measured", "split", "searched", "substituted"}
    # status and source agree: a substituted marker is exactly one not measured.
    assert [s == "substituted" for s in t.column("status").to_pylist()] == [
        s == "substituted" for s in t.column("source").to_pylist()
    ]
    f = pq.read_table(frames_path_for(out))
    assert frames_path_for(out).name == "m.frames.parquet"
    assert [(x.name, str(x.type)) for x in f.schema] == [
        ("frame", "string"),
        ("t", "double"),
        ("status", "string"),
        ("reason", "string"),
        ("n_left", "int32"),
        ("n_right", "int32"),
        ("n_outliers", "int32"),
        ("max_reproj_err", "double"),
        ("n_searched", "int32"),
        ("n_split", "int32"),
        ("n_tracked", "int32"),
        ("n_one_view", "int32"),
        ("realigned", "bool"),
    ]
    assert f.column("frame").to_pylist() == [f"{i:06d}" for i in range(10)]
    assert f.column("t").to_pylist()[3] == pytest.approx(3 / 15, abs=1e-6)


@pytest.fixture(scope="module")
def hard(tmp_path_factory, rig):
    """Five frames of each hard case, with the renderer's defaults (a glint about one marker
    long; a longer one whites out neighbours too, see the test below)."""
    root = tmp_path_factory.mktemp("hard")
    rng = np.random.default_rng(5)
    out = {}
    for j, case in enumerate(("glare", "hidden", "distractor", "noise")):
        angles = rng.uniform(-1.4, 1.4, 5)
        out[case] = write_recording(root / case, rig, angles, hard=case, seed0=100 * j)
    save_stereo(root / "stereo.yaml", rig.calib)
    return root, out


def test_hard_cases_keep_frames_substitute_accurately_and_never_misorder(hard, tmp_path):
    root, truths = hard
    kept = total = 0
    for case, truth in truths.items():
        out = tmp_path / f"{case}.parquet"
        s = extract(root / case, out, calib=root / "stereo.yaml", num_threads=2, progress=False)
        xyz, t = read_xyz(out)
        frames = np.array([int(f) for f in t.column("frame").to_pylist()])
        err = np.linalg.norm(xyz - truth[frames, np.asarray(t.column("marker")) - 1], axis=1)
        # Wrong order would put a marker a spacing (1.18 mm) from its truth; a partly hidden
        # or glared marker's centroid alone would be 0.2-0.5 px off (about 0.1-0.3 mm).
        assert err.max() < 0.15, (case, err.max())
        sub = np.asarray(t.column("status").to_pylist()) == "substituted"
        assert np.all(err[sub] <= 0.3), (case, err[sub])
        if case in ("glare", "hidden"):
            # the bad marker is seen whole in the other view: kept from that view's ray, or
            # substituted on the arc
            assert s.recovered["one_view"] + s.n_substituted >= 3, (case, s.format())
        if case in ("distractor", "noise"):
            assert s.n_rejected == 0, (case, s.format())
        kept += s.n_ok + s.n_substituted
        total += s.n_frames
    # The issue asks for >= 97 % kept over a large hard-case set (benchmarks/extract.py reports
    # it); each of these frames has exactly one bad marker, so none may be lost.
    assert kept == total, (kept, total)


def test_long_glare_over_three_markers_is_rejected_not_wrong(tmp_path, rig):
    # A glint of 1-sigma 0.9 mm along the tube at 2.5x saturation whites out three neighbouring
    # markers: more than one outlier, so the paper's rule rejects the frame.
    long_glare = RenderStyle(glare_length_mm=0.9, glare_width_mm=0.45)
    truth = write_recording(
        tmp_path / "g", rig, [0.5, -0.9], hard="glare", seed0=7, style=long_glare
    )
    save_stereo(tmp_path / "stereo.yaml", rig.calib)
    s = extract(
        tmp_path / "g",
        tmp_path / "m.parquet",
        calib=tmp_path / "stereo.yaml",
        num_threads=1,
        progress=False,
    )
    xyz, t = read_xyz(tmp_path / "m.parquet")
    frames = np.array([int(f) for f in t.column("frame").to_pylist()], dtype=int)
    if t.num_rows:
        assert (
            np.linalg.norm(xyz - truth[frames, np.asarray(t.column("marker")) - 1], axis=1).max()
            < 0.3
        )
    assert s.n_rejected + s.n_substituted + s.n_ok == 2
    # Three whited-out markers are more than the one outlier the paper's rule substitutes: both
    # frames are rejected, and the frame table says why.
    assert s.n_rejected == 2, s.format()
    ft = pq.read_table(frames_path_for(tmp_path / "m.parquet"))
    assert ft.column("status").to_pylist() == ["rejected", "rejected"]
    assert all(r for r in ft.column("reason").to_pylist()), ft.column("reason").to_pylist()
    assert t.num_rows == 0  # a rejected frame writes no markers


# --- bad input ---------------------------------------------------------------------------------


def copy_frames(clean, dst: Path, n: int = 4) -> Path:
    root, _ = clean
    for side in ("left", "right"):
        (dst / side).mkdir(parents=True)
        for i in range(n):
            shutil.copy(root / "frames" / side / f"{i:06d}.png", dst / side / f"{i:06d}.png")
    return dst


def test_bad_frames_are_recorded_rejections(clean, tmp_path):
    root, _ = clean
    d = copy_frames(clean, tmp_path / "f", n=6)
    (d / "right" / "000001.png").unlink()  # missing partner
    (d / "left" / "000002.png").write_bytes(np.random.default_rng(0).bytes(5000))  # corrupt
    data = (d / "right" / "000003.png").read_bytes()
    (d / "right" / "000003.png").write_bytes(data[: len(data) // 3])  # truncated
    blank = np.full((768, 1024, 3), 120, np.uint8)
    cv2.imwrite(str(d / "left" / "000004.png"), blank)
    cv2.imwrite(str(d / "right" / "000004.png"), blank)  # no markers
    cv2.imwrite(str(d / "left" / "000005.png"), blank[:100, :100])  # wrong size mid-run
    s = extract(
        d,
        tmp_path / "m.parquet",
        calib=root / "stereo.yaml",
        num_threads=2,
        progress=False,
        params=ExtractParams(base_left=(636.2, 547.0), base_right=(400.8, 551.3)),
    )
    f = pq.read_table(tmp_path / "m.frames.parquet").to_pylist()
    assert [(r["status"], r["reason"]) for r in f] == [
        ("ok", ""),
        ("rejected", "missing_right_image"),
        ("rejected", "decode_error"),
        ("rejected", "decode_error"),
        ("rejected", "no_markers"),
        ("rejected", "wrong_image_size"),
    ]
    assert s.rejected_by_reason == {
        "decode_error": 2,
        "missing_right_image": 1,
        "no_markers": 1,
        "wrong_image_size": 1,
    }
    assert pq.read_table(tmp_path / "m.parquet").column("frame").unique().to_pylist() == ["000000"]
    assert any("missing_right_image" in why for _, why in s.worth_looking)


def test_unusable_inputs_raise_one_line_errors_naming_the_file(clean, tmp_path):
    root, _ = clean
    calib = root / "stereo.yaml"
    (tmp_path / "empty" / "left").mkdir(parents=True)
    (tmp_path / "empty" / "right").mkdir()
    with pytest.raises(InputError, match="empty.*no frames"):
        extract(tmp_path / "empty", tmp_path / "m.parquet", calib=calib, progress=False)
    (tmp_path / "noright" / "left").mkdir(parents=True)
    with pytest.raises(InputError, match="no right/ folder"):
        extract(tmp_path / "noright", tmp_path / "m.parquet", calib=calib, progress=False)
    d = copy_frames(clean, tmp_path / "small", n=1)
    img = cv2.imread(str(d / "left" / "000000.png"))
    cv2.imwrite(str(d / "left" / "000000.png"), cv2.resize(img, (640, 480)))
    with pytest.raises(InputError, match=r"000000\.png.*640x480.*1024x768"):
        extract(d, tmp_path / "m.parquet", calib=calib, progress=False)
    assert not (tmp_path / "m.parquet").exists()
    (tmp_path / "bad_ts" / "left").mkdir(parents=True)
    d = copy_frames(clean, tmp_path / "ts", n=1)
    (d / "timestamps.csv").write_text("frame,t\n000000,abc\n")
    with pytest.raises(InputError, match=r"timestamps\.csv:2"):
        extract(d, tmp_path / "m.parquet", calib=calib, progress=False)


# --- determinism and resume --------------------------------------------------------------------


def test_rerun_gives_identical_bytes_and_resume_after_interruption(clean, tmp_path, monkeypatch):
    root, _ = clean
    p = ExtractParams(chunk_size=3)
    kw = dict(calib=root / "stereo.yaml", params=p, progress=False)
    a = tmp_path / "a" / "markers.parquet"
    extract(root / "frames", a, num_threads=2, **kw)
    b = tmp_path / "b" / "markers.parquet"
    extract(root / "frames", b, num_threads=1, **kw)
    assert a.read_bytes() == b.read_bytes()
    assert frames_path_for(a).read_bytes() == frames_path_for(b).read_bytes()
    assert pq.ParquetFile(a).num_row_groups == 4  # one per chunk of 3 of the 10 frames

    real = _gtkit.extract_chunk
    calls = {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    c = tmp_path / "c" / "markers.parquet"
    monkeypatch.setattr(_gtkit, "extract_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        extract(root / "frames", c, num_threads=2, **kw)
    assert not c.exists() and not frames_path_for(c).exists()
    assert len(list((c.parent / ".markers.parquet.parts").glob("*.frames.parquet"))) == 2
    monkeypatch.setattr(_gtkit, "extract_chunk", real)
    s = extract(root / "frames", c, num_threads=2, **kw)
    assert s.chunks_reused == 2 and s.chunks_total == 4
    assert c.read_bytes() == a.read_bytes()
    assert frames_path_for(c).read_bytes() == frames_path_for(a).read_bytes()
    assert not (c.parent / ".markers.parquet.parts").exists()


# --- inspection and CLI ------------------------------------------------------------------------


def test_analyze_pair_exposes_blobs_chain_and_markers(clean):
    root, truth = clean
    r = analyze_pair(
        root / "frames/left/000002.png", root / "frames/right/000002.png", root / "stereo.yaml"
    )
    assert r.status == "ok" and r.reason == "" and r.outliers == []
    assert r.blobs_left.shape == (30, 2) and r.chain_left.shape == (30,)
    assert sorted(r.chain_left.tolist()) == list(range(30))
    xyz = np.stack([r.markers[c] for c in "xyz"], 1)
    assert np.median(np.linalg.norm(xyz - truth[2], axis=1)) < 0.05
    assert list(r.markers["status"]) == ["ok"] * 30
    miss = analyze_pair(root / "frames/left/000002.png", None, root / "stereo.yaml")
    assert (miss.status, miss.reason, miss.markers) == ("rejected", "missing_right_image", None)


def test_cli_extract_prints_summary_and_fails_cleanly(clean, tmp_path, capsys):
    from gtkit.cli import main

    root, _ = clean
    rc = main(
        [
            "extract",
            str(root / "frames"),
            "--calib",
            str(root / "stereo.yaml"),
            "--out",
            str(tmp_path / "m.parquet"),
            "--markers",
            "30",
            "--threads",
            "2",
            "--quiet",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "frames: 10" in out and "pairs/s" in out
    rc = main(["extract", str(root / "frames"), "--calib", str(tmp_path / "nope.yaml"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "nope.yaml" in err and "\n" not in err


def test_calibration_is_looked_up_in_the_documented_order(tmp_path, monkeypatch):
    from gtkit.extraction.inputs import calibration_candidates, find_calibration

    rec = tmp_path / "rec"
    (rec / "run_01" / "frames").mkdir(parents=True)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    frames = "../rec/run_01/frames"
    order = [
        "./stereo.yaml",
        "../rec/run_01/stereo.yaml",
        "../rec/stereo.yaml",
        "../rec/calib/stereo.yaml",
        "../rec/results/calib/stereo.yaml",
        "./results/calib/stereo.yaml",
    ]
    assert [str(c) for c in calibration_candidates(frames)] == [str(Path(o)) for o in order]
    with pytest.raises(InputError) as exc:
        find_calibration(frames)
    msg = str(exc.value)
    assert "\n" not in msg and "--calib" in msg and "gtkit calibrate" in msg
    assert msg.index("./stereo.yaml") < msg.index("../rec/stereo.yaml") < msg.index("./results")
    # Every candidate, created from the last to the first: the earliest existing one wins.
    for o in reversed(order):
        Path(o).parent.mkdir(parents=True, exist_ok=True)
        Path(o).write_text("%YAML:1.0\n")
        assert find_calibration(frames) == Path(o)
    # The frames folder's own run: the simulator's truth is never taken for a calibration.
    (rec / "truth").mkdir()
    (rec / "truth" / "stereo.yaml").write_text("%YAML:1.0\n")
    assert all("truth" not in str(c) for c in calibration_candidates(frames))


def test_cli_extract_without_calib_uses_the_recordings_own_and_names_it(
    clean, tmp_path, monkeypatch, capsys
):
    from gtkit.cli import main

    root, _ = clean
    run = tmp_path / "rec" / "run_01"
    run.mkdir(parents=True)
    shutil.copytree(root / "frames", run / "frames")
    shutil.copy(root / "stereo.yaml", tmp_path / "rec" / "stereo.yaml")
    monkeypatch.chdir(run)
    assert main(["extract", "frames/", "--out", "markers.parquet", "--quiet"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"calibration: {Path('../stereo.yaml')} (found; --calib not given)"
    assert pq.read_table("markers.frames.parquet").num_rows == 10
    (tmp_path / "rec" / "stereo.yaml").unlink()
    assert main(["extract", "frames/", "--out", "markers.parquet", "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no stereo.yaml found" in err and "../stereo.yaml" in err


# --- fuzzing the Rust entry points -------------------------------------------------------------


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.binary(min_size=0, max_size=2000), st.booleans())
def test_random_bytes_never_crash_the_pair_entry_point(rig, data, png_header):
    if png_header:
        data = b"\x89PNG\r\n\x1a\n" + data
    res = _gtkit.analyze_pair_bytes(
        data, data, calib_dict(rig.calib), None, (500.0, 500.0, 400.0, 500.0)
    )
    assert _gtkit.status_names()[res["status"][0]] == "rejected"
    assert _gtkit.reason_names()[res["reason"][0]] == "decode_error"
    with pytest.raises(ValueError, match="cannot decode"):
        _gtkit.decode_image(data)


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-50, 1100), st.floats(-50, 800)), min_size=0, max_size=80),
    st.tuples(st.floats(0, 1024), st.floats(0, 768)),
)
def test_random_blob_layouts_give_a_valid_chain_or_none(points, anchor):
    pts = np.array(points, dtype=np.float64).reshape(-1, 2)
    ch = _gtkit.order_chain(pts, anchor)
    if ch is not None:
        assert ch.shape == (30,)
        used = ch[ch >= 0]
        assert len(set(used.tolist())) == len(used) and np.all(used < len(pts))
        assert (ch < 0).sum() <= ExtractParams().max_missing


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 40), st.integers(1, 40))
def test_random_images_segment_inside_the_image(seed, h, w):
    img = np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    seg = _gtkit.segment_image(img)
    assert np.all((seg["u"] >= -1) & (seg["u"] <= w) & (seg["v"] >= -1) & (seg["v"] <= h))


def test_chunk_entry_point_handles_missing_and_odd_paths(rig, tmp_path):
    (tmp_path / "x.png").write_bytes(b"")
    cols = _gtkit.extract_chunk(
        [None, str(tmp_path / "x.png"), str(tmp_path / "nope.png")],
        [str(tmp_path / "x.png"), None, str(tmp_path / "nope.png")],
        calib_dict(rig.calib),
        None,
        (1.0, 2.0, 3.0, 4.0),
        2,
    )
    names = _gtkit.reason_names()
    assert [names[c] for c in cols["reason"]] == [
        "missing_left_image",
        "missing_right_image",
        "read_error",
    ]
    assert len(cols["frame_index"]) == 0
    with pytest.raises(ValueError, match="unknown extract parameter"):
        _gtkit.extract_chunk([], [], calib_dict(rig.calib), {"bogus": 1.0}, (0, 0, 0, 0), 1)
    bad = dataclasses.replace(rig.calib)
    d = calib_dict(bad)
    d["R"] = np.eye(3) * 2
    with pytest.raises(ValueError, match="rotation"):
        _gtkit.extract_chunk([], [], d, None, (0, 0, 0, 0), 1)


# --- learned colour model ---------------------------------------------------------------------


def test_summary_names_a_view_whose_dimmest_markers_cannot_seed_a_blob(tmp_path):
    from gtkit.extraction.pipeline import ExtractSummary

    def camera(peak_p02: float, seed: float) -> dict:
        return {
            "hue_centre": 178.0,
            "hue_tol": 14.0,
            "chroma_min": 40.0,
            "seed_chroma": seed,
            "sat_min": 0.15,
            "gains": [1.0, 1.0, 1.0],
            "stats": {
                "markers_used": 350,
                "frames_used": 12,
                "peak_chroma_p02": peak_p02,
                "background_chroma_p999": 6.0,
                "saddle_chroma_p90": 33.0,
            },
        }

    s = ExtractSummary(
        markers_path=tmp_path / "m.parquet",
        frames_path=tmp_path / "m.frames.parquet",
        n_frames=30,
        n_ok=0,
        n_substituted=0,
        n_rejected=30,
        rejected_by_reason={"chain_not_found": 30},
        elapsed_s=1.0,
        pairs_per_s=30.0,
        chunks_total=1,
        chunks_reused=0,
        anchors={},
        anchor_source="none",
        anchor_ambiguous=False,
        colour_model={"left": camera(25.0, 41.0), "right": camera(50.0, 40.0)},
    )
    text = s.format()
    assert (
        "note (left): the dimmest markers peak at chroma 25, below the seed level 41, which is "
        "held above the chroma bleeding between bright neighbours (33)" in text
    )
    assert "note (right)" not in text
    # the learned marker area is named where the model has one (older models: none)
    assert "marker area" not in text
    s.colour_model["right"]["marker_area_px"] = 31.4
    assert "background p99.9 6, marker area 31 px" in s.format()
    # A camera left on the fixed thresholds (no marker chain to learn from) gets no note.
    s.colour_model["left"]["stats"].update(markers_used=0, peak_chroma_p02=0.0)
    assert "note (" not in s.format()


def test_green_markers_extract_with_only_marker_colour_changed(tmp_path, rig):
    from gtkit.sim.appearance import hsv_to_bgr

    angles = 1.2 * np.sin(np.linspace(0, 2 * np.pi, 8, endpoint=False))
    root = tmp_path / "frames"
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir(parents=True)
    green = np.broadcast_to(hsv_to_bgr(np.array([60.0]), [0.8], [0.7]), (N, 3)).copy()
    truth = []
    for i, a in enumerate(angles):
        sc = dataclasses.replace(cc_scene(a), marker_bgr=green)
        left, right, _ = render_pair(rig, sc, seed=i)
        cv2.imwrite(str(root / "left" / f"{i:06d}.png"), left)
        cv2.imwrite(str(root / "right" / f"{i:06d}.png"), right)
        truth.append(rig.bench_to_left(sc.markers))
    save_stereo(tmp_path / "stereo.yaml", rig.calib)
    fixed = extract(
        root,
        tmp_path / "f.parquet",
        calib=tmp_path / "stereo.yaml",
        params={"marker_colour": "fixed"},
        num_threads=2,
        progress=False,
    )
    assert fixed.n_ok + fixed.n_substituted == 0  # red thresholds see no green marker
    for colour in ("green", "auto"):
        s = extract(
            root,
            tmp_path / f"{colour}.parquet",
            calib=tmp_path / "stereo.yaml",
            params={"marker_colour": colour},
            num_threads=2,
            progress=False,
        )
        assert s.n_ok + s.n_substituted == len(angles), s.format()
        assert abs(s.colour_model["left"]["hue_centre"] - 60) < 10
        xyz, t = read_xyz(tmp_path / f"{colour}.parquet")
        fr = np.array([int(f) for f in t.column("frame").to_pylist()])
        err = np.linalg.norm(xyz - np.array(truth)[fr, t.column("marker").to_numpy() - 1], axis=1)
        assert np.median(err) < 0.05
        meta = pq.read_schema(tmp_path / f"{colour}.parquet").metadata
        assert b"gtkit.colour_model" in meta and b"stats" in meta[b"gtkit.colour_model"]
        # the markers' learned area (px) travels with the model: the simulator's markers are
        # discs of about 5-10 px across in these views
        assert 20 < s.colour_model["left"]["marker_area_px"] < 80, s.colour_model["left"]
        stored = json.loads(meta[b"gtkit.colour_model"])
        assert stored["left"]["marker_area_px"] == s.colour_model["left"]["marker_area_px"]


def test_marker_colour_names_and_hex_map_to_hues():
    from gtkit.extraction.params import marker_hue

    assert marker_hue("auto") is None and marker_hue("fixed") is None
    assert marker_hue("green") == 60.0
    assert marker_hue("#00ff00") == pytest.approx(60.0)
    assert marker_hue("#ff0000") == pytest.approx(0.0)
    with pytest.raises(ConfigError, match="marker_colour"):
        ExtractParams(marker_colour="chartreuse-ish")
    with pytest.raises(ConfigError, match="grey"):
        ExtractParams(marker_colour="#808080")


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.integers(0, 2**31 - 1),
    st.floats(0, 179.9),
    st.booleans(),
)
def test_fit_colour_and_segmentation_never_crash_on_random_images(tmp_path, seed, hue, named):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    paths = []
    for side in ("l", "r"):
        p = tmp_path / f"{side}{seed}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    m = _gtkit.fit_colour([paths[0]], [paths[1]], None, hue if named else None, 1)
    assert m is None or set(m) == {"left", "right"}
    seg = _gtkit.segment_image(img, None, m, 1)
    assert len(seg["u"]) == len(seg["v"])


def test_realigned_frames_are_counted_as_a_recovery_and_worth_a_look():
    import pyarrow as pa

    from gtkit.extraction.pipeline import _FrameTally
    from gtkit.formats.markers import frames_schema

    rows = {
        "frame": ["a", "b", "c"],
        "t": [0.0, 1.0, 2.0],
        "status": ["ok", "rejected", "substituted"],
        "reason": ["", "too_many_outliers", ""],
        "n_left": [30, 30, 30],
        "n_right": [30, 30, 30],
        "n_outliers": [0, 24, 1],
        "max_reproj_err": [0.2, float("nan"), 0.3],
        "n_searched": [0, 0, 1],
        "n_split": [0, 0, 0],
        "n_tracked": [0, 0, 0],
        "n_one_view": [0, 0, 0],
        # "b" was realigned but still rejected: no recovery.
        "realigned": [True, True, False],
    }
    tally = _FrameTally()
    tally.add(pa.Table.from_pydict(rows, schema=frames_schema()))
    assert tally.recovered["realigned"] == 1
    assert "realigned" not in tally.recovered_markers
    assert ("a", "kept after re-aligning the two views' chains") in tally.worth_looking()
