"""Specifications of `gtkit inspect`: the 3-D view files and the per-frame overlay."""

from __future__ import annotations

import builtins
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gtkit.camera import save_stereo
from gtkit.errors import ConfigError, GtkitError, InputError
from gtkit.formats.markers import frames_path
from gtkit.inspection import inspector as gi
from gtkit.sim.rig import make_rig

try:  # the dependency users get (gtkit[3d]); its absence is tested below
    import open3d as o3d
except (ImportError, OSError):  # not installed, or a system library it links is missing
    o3d = None
# Only the tests that read open3d's files or drive its renderer need it; the matplotlib PNG,
# the numpy PLY writer, the overlay and the readers run on a lean install.
needs_open3d = pytest.mark.skipif(o3d is None, reason="open3d cannot be imported")

N_MARKERS = 30
MARKER_Z_MM = 3.0  # dots on top of the 6 mm tube, centreline at bench z = 0


def arc_markers(kappa: float, n: int = N_MARKERS) -> np.ndarray:
    """Markers of a constant-curvature CDM in the bench frame, ``(n, 3)`` mm."""
    s = 0.6 + 1.2 * np.arange(n)
    if abs(kappa) < 1e-12:
        x, y = np.zeros(n), s
    else:
        x, y = (1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa
    return np.c_[x, y, np.full(n, MARKER_Z_MM)]


MARKER_TYPES = {
    "frame": pa.string(),
    "t": pa.float64(),
    "marker": pa.int32(),
    "status": pa.string(),
}
FRAME_TYPES = {
    "frame": pa.string(),
    "t": pa.float64(),
    "status": pa.string(),
    "reason": pa.string(),
    "n_left": pa.int32(),
    "n_right": pa.int32(),
    "n_outliers": pa.int32(),
    "max_reproj_err": pa.float64(),
}


def write_markers(path: Path, rig, kappas, *, rejected=(), substituted=None, noise_mm=0.0, seed=0):
    """A markers.parquet + markers.frames.parquet in the extract schema (docs/formats.md).

    Returns ``{frame: (30, 3) points}`` of the frames that have markers.
    """
    substituted = substituted or {}
    rng = np.random.default_rng(seed)
    cols = {
        k: []
        for k in (
            "frame",
            "t",
            "marker",
            "x",
            "y",
            "z",
            "u_left",
            "v_left",
            "u_right",
            "v_right",
            "reproj_err",
            "status",
        )
    }
    fcols = {k: [] for k in FRAME_TYPES}
    truth = {}
    for i, kappa in enumerate(kappas):
        name, t = f"{i:06d}", i / 15.0
        sub = substituted.get(i, [])
        fcols["frame"].append(name)
        fcols["t"].append(t)
        if i in rejected:
            for k, v in (
                ("status", "rejected"),
                ("reason", "too_many_outliers"),
                ("n_left", 28),
                ("n_right", 30),
                ("n_outliers", 2),
                ("max_reproj_err", np.nan),
            ):
                fcols[k].append(v)
            continue
        pts = rig.bench_to_left(arc_markers(kappa)) + rng.normal(0, noise_mm, (N_MARKERS, 3))
        truth[name] = pts
        ul, ur = rig.calib.project(pts, "left"), rig.calib.project(pts, "right")
        for k in range(N_MARKERS):
            is_sub = (k + 1) in sub
            cols["frame"].append(name)
            cols["t"].append(t)
            cols["marker"].append(k + 1)
            for c, v in zip("xyz", pts[k], strict=True):
                cols[c].append(float(v))
            cols["u_left"].append(np.nan if is_sub else ul[k, 0])
            cols["v_left"].append(np.nan if is_sub else ul[k, 1])
            cols["u_right"].append(ur[k, 0])
            cols["v_right"].append(ur[k, 1])
            cols["reproj_err"].append(np.nan if is_sub else 0.05 + 0.01 * i)
            cols["status"].append("substituted" if is_sub else "ok")
        for k, v in (
            ("status", "substituted" if sub else "ok"),
            ("reason", ""),
            ("n_left", 30),
            ("n_right", 30),
            ("n_outliers", len(sub)),
            ("max_reproj_err", 0.1 + 0.01 * i),
        ):
            fcols[k].append(v)
    pq.write_table(
        pa.table({k: pa.array(v, type=MARKER_TYPES.get(k, pa.float64())) for k, v in cols.items()}),
        path,
    )
    pq.write_table(
        pa.table({k: pa.array(v, type=FRAME_TYPES[k]) for k, v in fcols.items()}),
        frames_path(path),
    )
    return truth


@pytest.fixture(scope="module")
def rig():
    return make_rig(5)


@pytest.fixture(scope="module")
def recording(tmp_path_factory, rig):
    """12 frames bending from straight to 0.045 /mm; frame 5 and 9 rejected, 3 substituted."""
    root = tmp_path_factory.mktemp("rec")
    markers = root / "markers.parquet"
    truth = write_markers(
        markers, rig, np.linspace(0.0, 0.045, 12), rejected={5, 9}, substituted={3: [17]}
    )
    calib = root / "stereo.yaml"
    save_stereo(calib, rig.calib)
    return SimpleNamespace(root=root, markers=markers, calib=calib, truth=truth)


# ------------------------------------------------------------------------------ 3-D view


@needs_open3d
def test_ply_of_a_known_frame_holds_exactly_its_30_triangulated_points(recording, tmp_path):
    res = gi.inspect_markers(
        recording.markers, frames=["000004"], calib=recording.calib, out_dir=tmp_path, show=False
    )
    pc = o3d.io.read_point_cloud(str(res.points_ply))
    got = np.asarray(pc.points)
    assert got.shape == (30, 3)
    # Binary PLY of doubles: the coordinates must come back bit for bit.
    np.testing.assert_array_equal(got, recording.truth["000004"])
    attrs = o3d.t.io.read_point_cloud(str(res.points_ply)).point
    np.testing.assert_array_equal(attrs.marker.numpy().ravel(), np.arange(1, 31))
    assert res.frames == ["000004"] and res.rejected == []


@needs_open3d
def test_substituted_markers_get_their_own_colour_and_attribute(recording, tmp_path):
    res = gi.inspect_markers(recording.markers, frames=[3], out_dir=tmp_path, show=False)
    t = o3d.t.io.read_point_cloud(str(res.points_ply)).point
    sub = t.substituted.numpy().ravel().astype(bool)
    assert np.flatnonzero(sub).tolist() == [16]  # marker 17
    colours = t.colors.numpy()
    expected = np.round(np.array(gi.COLOUR_SUBSTITUTED) * 255).astype(np.uint8)
    np.testing.assert_array_equal(colours[16], expected)
    assert not np.any(np.all(colours[~sub] == expected, axis=1))
    assert res.n_substituted_markers == 1


@needs_open3d
def test_rejected_frames_are_listed_and_drawn_as_their_last_good_shape(recording, tmp_path, rig):
    res = gi.inspect_markers(
        recording.markers, frames=slice(4, 10), calib=recording.calib, out_dir=tmp_path, show=False
    )
    assert res.frames == [f"{i:06d}" for i in range(4, 10)]
    assert res.rejected == [("000005", "too_many_outliers"), ("000009", "too_many_outliers")]
    assert res.ghosts == {"000005": "000004", "000009": "000008"}
    summary = __import__("json").loads(res.summary.read_text())
    assert summary["rejected"][0] == {
        "frame": "000005",
        "reason": "too_many_outliers",
        "last_good": "000004",
    }
    # 4 shown frames + 2 ghosts, 29 segments each, and two frusta of 10 edges.
    ls = o3d.io.read_line_set(str(res.lines_ply))
    assert len(ls.lines) == 6 * 29 + 2 * 10
    pts = np.asarray(o3d.io.read_point_cloud(str(res.points_ply)).points)
    assert pts.shape == (4 * 30, 3)


@needs_open3d
def test_bending_plane_is_the_bench_plane(rig, tmp_path):
    markers = tmp_path / "markers.parquet"
    write_markers(markers, rig, np.linspace(0.0, 0.05, 8), noise_mm=0.02, seed=3)
    res = gi.inspect_markers(markers, out_dir=tmp_path / "out", show=False)
    bench_z = rig.bench_R[:, 2]  # bench normal in the left camera frame
    # 0.02 mm noise on 240 points spread over ~30 mm tilts the plane by well under 0.1 deg.
    assert abs(abs(res.plane.normal @ bench_z) - 1.0) < 1e-5
    assert res.plane.normal[2] > 0  # along +z, away from the camera: the table's convention
    # The residual is the noise's normal component: sigma = 0.02 mm.
    assert 0.014 < res.plane.rms_mm < 0.026
    mesh = o3d.io.read_triangle_mesh(str(res.plane_ply))
    d = (np.asarray(mesh.vertices) - res.plane.origin) @ res.plane.normal
    np.testing.assert_allclose(d, 0.0, atol=1e-9)


def test_straight_cdm_has_no_plane(rig, tmp_path):
    markers = tmp_path / "markers.parquet"
    write_markers(markers, rig, [0.0, 0.0])
    res = gi.inspect_markers(markers, out_dir=tmp_path / "out", show=False)
    assert res.plane is None and res.plane_ply is None
    assert not (tmp_path / "out" / "plane.ply").exists()
    assert res.png.stat().st_size > 10_000


def test_same_inputs_give_byte_identical_files(recording, tmp_path):
    a = gi.inspect_markers(
        recording.markers, calib=recording.calib, out_dir=tmp_path / "a", show=False
    )
    b = gi.inspect_markers(
        recording.markers, calib=recording.calib, out_dir=tmp_path / "b", show=False
    )
    for name in ("points.ply", "lines.ply", "plane.ply", "view.png"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert a.summary.read_text().replace("/a/", "/b/") == b.summary.read_text()


def test_frusta_apexes_and_corners_match_the_calibration(rig):
    c = rig.calib
    for which in ("left", "right"):
        v, e = gi.camera_frustum(c, which, 25.0)
        centre = np.zeros(3) if which == "left" else -c.R.T @ c.T
        np.testing.assert_allclose(v[0], centre, atol=1e-9)
        # Corners, projected through the full lens model, land on the image corners.
        uv = c.project(v[1:5], which)
        w, h = c.image_size
        np.testing.assert_allclose(
            uv, [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], atol=1e-3
        )
        _, _, R, T = c.camera(which)
        np.testing.assert_allclose((v[1:5] @ R.T + T)[:, 2], 25.0, atol=1e-9)
        assert e.max() == len(v) - 1


def test_frame_selection():
    order = [f"{i:06d}" for i in range(100, 120)]
    assert gi.select_frames(order, slice(105, 108)) == ["000105", "000106", "000107"]
    assert gi.select_frames(order, slice(100, 120, 5)) == ["000100", "000105", "000110", "000115"]
    assert gi.select_frames(order, [117, "000101"]) == ["000117", "000101"]
    assert gi.select_frames(["a", "b", "c"], slice(1, None)) == ["b", "c"]
    with pytest.raises(InputError, match="'000999' is not in the recording"):
        gi.select_frames(order, ["000999"])
    with pytest.raises(InputError, match="matches no frame"):
        gi.select_frames(order, slice(0, 50))
    assert gi.parse_frame_selection("100:200") == slice(100, 200)
    assert gi.parse_frame_selection(":50:2") == slice(None, 50, 2)
    assert gi.parse_frame_selection("000123,150") == ["000123", "150"]
    with pytest.raises(ConfigError, match="integers"):
        gi.parse_frame_selection("a:b")


def test_many_frames_are_thinned_evenly_keeping_first_and_last(rig, tmp_path):
    markers = tmp_path / "markers.parquet"
    write_markers(markers, rig, np.linspace(0.0, 0.04, 9))
    res = gi.inspect_markers(
        markers, out_dir=tmp_path / "o", show=False, params=gi.InspectParams(max_frames=4)
    )
    assert res.thinned_from == 9
    assert res.frames == ["000000", "000003", "000005", "000008"]


def test_unsorted_rows_are_grouped_by_frame_and_marker(rig, tmp_path):
    markers = tmp_path / "markers.parquet"
    truth = write_markers(markers, rig, [0.01, 0.03])
    table = pq.read_table(markers)
    perm = np.random.default_rng(1).permutation(table.num_rows)
    pq.write_table(table.take(pa.array(perm)), markers)
    shapes = gi.read_shapes(markers)
    assert list(shapes) == sorted(truth)
    for name, pts in truth.items():
        np.testing.assert_array_equal(shapes[name].points, pts)
        np.testing.assert_array_equal(shapes[name].markers, np.arange(1, 31))


def test_bad_markers_file_names_the_file_and_the_problem(tmp_path):
    bad = tmp_path / "m.parquet"
    pq.write_table(pa.table({"frame": ["0"], "marker": pa.array([1], pa.int32())}), bad)
    with pytest.raises(InputError, match=r"m\.parquet: missing column\(s\) x, y, z, status"):
        gi.read_shapes(bad)
    (tmp_path / "junk.parquet").write_text("not parquet")
    with pytest.raises(InputError, match=r"junk\.parquet: not a Parquet file"):
        gi.read_shapes(tmp_path / "junk.parquet")


def test_params_from_toml(tmp_path):
    f = tmp_path / "gtkit.toml"
    f.write_text("[inspect]\nfrustum_depth_mm = 20\nmax_frames = 50\n")
    p = gi.InspectParams.from_file(f)
    assert (p.frustum_depth_mm, p.max_frames, p.dpi) == (20.0, 50, gi.InspectParams().dpi)
    f.write_text("[inspect]\nfrustrum = 3\n")
    with pytest.raises(ConfigError, match=r"gtkit\.toml \[inspect\]: unknown key 'frustrum'"):
        gi.InspectParams.from_file(f)
    with pytest.raises(ConfigError, match="png_renderer"):
        gi.InspectParams(png_renderer="vtk")


def test_worth_inspecting_names_rejected_substituted_and_worst_frames(recording):
    w = gi.worth_inspecting(frames_path(recording.markers), top=2)
    assert w == {
        "rejected": ["000005", "000009"],
        "substituted": ["000003"],
        "highest_reproj_err": ["000011", "000010"],
    }


@needs_open3d
def test_open3d_offscreen_renderer_makes_a_png_or_says_what_is_missing(recording, tmp_path):
    params = gi.InspectParams(png_renderer="open3d")
    try:
        res = gi.inspect_markers(
            recording.markers, frames=slice(0, 4), out_dir=tmp_path, show=False, params=params
        )
    except GtkitError as exc:  # headless without a Vulkan driver: the message says what to do
        assert "Vulkan" in str(exc) and "\n" not in str(exc)
        return
    import cv2

    img = cv2.imread(str(res.png))
    assert img.shape == (900, 1280, 3)
    # Something other than the white background was drawn.
    assert (img.min(axis=2) < 200).sum() > 200


@needs_open3d
def test_a_hung_open3d_renderer_is_killed_with_a_one_line_error(recording, tmp_path):
    # Filament on a software Vulkan driver can hang for good; the renderer runs in a child
    # process killed after open3d_timeout_s (here too short for it even to start).
    params = gi.InspectParams(png_renderer="open3d", open3d_timeout_s=0.01)
    with pytest.raises(GtkitError, match=r"view\.png: open3d offscreen rendering did not finish"):
        gi.inspect_markers(
            recording.markers, frames=slice(0, 4), out_dir=tmp_path, show=False, params=params
        )
    assert (tmp_path / "points.ply").is_file() and not (tmp_path / "view.png").exists()
    with pytest.raises(ConfigError, match="open3d_timeout_s"):
        gi.InspectParams(open3d_timeout_s=0)


# ------------------------------------------------------------------------------ open3d missing


def _block_open3d(monkeypatch, message):
    real_import = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "open3d" or name.startswith("open3d."):
            raise ImportError(message)
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(sys.modules, "open3d", raising=False)
    monkeypatch.setattr(builtins, "__import__", fake)


def test_missing_libusb_gives_a_one_line_error_naming_it(monkeypatch, recording, tmp_path):
    _block_open3d(monkeypatch, "libusb-1.0.so.0: cannot open shared object file: No such file")
    with pytest.raises(GtkitError) as info:
        gi.inspect_markers(recording.markers, out_dir=tmp_path, show=False)
    msg = str(info.value)
    assert "\n" not in msg
    assert "libusb-1.0.so.0" in msg and "apt-get install libusb-1.0-0" in msg


def test_cli_reports_missing_open3d_in_one_line(monkeypatch, recording, tmp_path, capsys):
    _block_open3d(monkeypatch, "No module named 'open3d'")
    from gtkit.cli import main

    rc = main(["inspect", str(recording.markers), "--out", str(tmp_path), "--no-show"])
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert err.startswith("gtkit inspect: error: open3d cannot be imported") and "\n" not in err


# ------------------------------------------------------------------------------ the command


@needs_open3d
def test_command_runs_without_a_display(recording, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = tmp_path / "view"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gtkit",
            "inspect",
            str(recording.markers),
            "--frames",
            "2:8",
            "--calib",
            str(recording.calib),
            "--out",
            str(out),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    for name in ("points.ply", "lines.ply", "plane.ply", "view.png", "summary.json"):
        assert (out / name).is_file(), name
    # Only among the selected frames 2-7 (000009, rejected too, is outside --frames 2:8).
    assert "worth a look (rejected): 000005\n" in proc.stderr
    n = len(o3d.io.read_point_cloud(str(out / "points.ply")).points)
    assert n == 5 * 30  # frames 2..7 without the rejected frame 5


# ------------------------------------------------------------------------------ overlay


def _seg_dist(p, curve):
    """Distance from point ``p`` to the polyline ``curve`` (NaN breaks skipped), px."""
    c = curve[np.all(np.isfinite(curve), axis=1)]
    a, b = c[:-1], c[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0, 1)
    return np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1))


def test_epipolar_curves_pass_through_the_correspondence_despite_distortion(rig):
    c = rig.calib
    # Points spread to the image corners, where barrel distortion bends epipolar lines most.
    corners = np.array([[60, 50], [960, 60], [950, 720], [70, 700], [512, 384], [300, 600]], float)
    import cv2

    rays = cv2.undistortPoints(corners.reshape(-1, 1, 2), c.K1, c.D1).reshape(-1, 2)
    pts = np.c_[rays, np.ones(len(rays))] * 300.0
    ul, ur = c.project(pts, "left"), c.project(pts, "right")
    curves_in_left = gi.epipolar_curves(c, ur, src="right", n_samples=400)
    curves_in_right = gi.epipolar_curves(c, ul, src="left", n_samples=400)
    # Chord error of 400 samples on a gently bent curve is far below 0.01 px.
    assert max(_seg_dist(ul[k], cv) for k, cv in enumerate(curves_in_left)) < 0.01
    assert max(_seg_dist(ur[k], cv) for k, cv in enumerate(curves_in_right)) < 0.01
    # A straight F line through distorted pixels misses the corner points by tenths of a
    # pixel, 30 times the curves' tolerance: the distortion handling matters.
    line = np.c_[ur, np.ones(len(ur))] @ c.fundamental()
    naive = np.abs((np.c_[ul, np.ones(len(ul))] * line).sum(1)) / np.linalg.norm(
        line[:, :2], axis=1
    )
    assert naive.max() > 0.3
    assert gi.epipolar_curves(c, np.array([[np.nan, np.nan]]), src="left")[0].shape == (0, 2)


def _synthetic_pair(rig, kappa, *, hide_left=(), seed=0):
    """Dark images with red dots at the projected markers and a matching fake analysis."""
    import cv2

    pts = rig.bench_to_left(arc_markers(kappa))
    uvs = [rig.calib.project(pts, "left"), rig.calib.project(pts, "right")]
    imgs = []
    for which, uv in enumerate(uvs):
        img = np.full((768, 1024, 3), 35, np.uint8)
        for k, (u, v) in enumerate(uv):
            if which == 0 and (k + 1) in hide_left:
                continue
            cv2.circle(img, (int(round(u * 4)), int(round(v * 4))), 14, (40, 40, 210), -1, shift=2)
        imgs.append(img)
    rng = np.random.default_rng(seed)
    keep = np.array([(k + 1) not in hide_left for k in range(N_MARKERS)])
    blobs_left = uvs[0][keep] + rng.normal(0, 0.15, (keep.sum(), 2))
    chain_left = np.full(N_MARKERS, -1)
    chain_left[keep] = np.arange(keep.sum())
    return imgs, pts, blobs_left, chain_left, uvs[1] + rng.normal(0, 0.15, uvs[1].shape)


@pytest.mark.parametrize("case", ["ok", "substituted", "rejected"])
def test_overlay_png_for_ok_substituted_and_rejected_frames(rig, tmp_path, case):
    hide = {"ok": (), "substituted": (14,), "rejected": (10, 20)}[case]
    imgs, pts, bl, cl, br = _synthetic_pair(rig, 0.035, hide_left=hide)
    status = np.array(["substituted" if (k + 1) in hide else "ok" for k in range(30)], object)
    markers = (
        None
        if case == "rejected"
        else {
            "marker": np.arange(1, 31),
            "x": pts[:, 0],
            "y": pts[:, 1],
            "z": pts[:, 2],
            "status": status,
        }
    )
    analysis = SimpleNamespace(
        frame=f"{case}_frame",
        status=case,
        reason="too_many_outliers" if case == "rejected" else "",
        blobs_left=bl,
        blobs_right=br,
        chain_left=cl,
        chain_right=np.arange(30),
        outliers=list(hide),
        markers=markers,
    )
    out = gi.draw_overlay(
        imgs[0],
        imgs[1] if case != "rejected" else None,
        analysis,
        rig.calib,
        tmp_path / f"overlay_{case}.png",
    )
    import cv2

    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 1000 and img.shape[1] > 1500


# ------------------------------------------------------------------------------ overlay on the
# extraction engine: rendered frames -> analyze_pair -> PNG


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, rig):
    """Frames 000000 (clean), 000001 (marker 14 hidden), 000002 (left PNG truncated)."""
    import cv2

    from gtkit.sim import render

    root = tmp_path_factory.mktemp("frames")
    (root / "left").mkdir()
    (root / "right").mkdir()
    kappa = 0.035
    s = np.linspace(0.0, 35.0, 200)
    centre = np.c_[(1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa, np.zeros_like(s)]
    for i, (hard, k) in enumerate([("", 0), ("hidden", 14), ("", 0)]):
        scene = render.Scene(
            centreline=centre, markers=arc_markers(kappa), hard_case=hard, hard_marker=k
        )
        left, right, _ = render.render_pair(rig, scene, seed=i)
        cv2.imwrite(str(root / "left" / f"{i:06d}.png"), left)
        cv2.imwrite(str(root / "right" / f"{i:06d}.png"), right)
    data = (root / "left" / "000002.png").read_bytes()
    (root / "left" / "000002.png").write_bytes(data[: len(data) // 3])
    return root


@pytest.mark.parametrize(
    ("frame", "expected"), [("000000", "ok"), ("000001", "ok"), ("2", "rejected")]
)
def test_overlay_frame_on_rendered_frames(rendered, rig, tmp_path, frame, expected):
    import gtkit.extraction.pipeline as extract

    left, right = gi.find_pair(rendered, frame)
    analysis = extract.analyze_pair(left, right, rig.calib)
    assert analysis.status == expected, analysis.reason
    if expected == "rejected":
        assert analysis.reason and analysis.markers is None
    else:
        # a marker the probe hides or cuts in one view is placed on the other view's ray
        source = np.asarray(analysis.markers["source"])
        assert (source == "one_view").sum() == (frame == "000001"), source
        # The triangulated points reproject onto the chain's blobs (sub-pixel on clean frames).
        ok = (source != "substituted") & (np.asarray(analysis.chain_left) >= 0)
        xyz = np.c_[[np.asarray(analysis.markers[c], float) for c in "xyz"]].T
        uv = rig.calib.project(xyz[ok], "left")
        blobs = np.asarray(analysis.blobs_left)[np.asarray(analysis.chain_left)[ok]]
        assert np.median(np.linalg.norm(uv - blobs, axis=1)) < 0.5
    png = gi.overlay_frame(rendered, frame, calib=rig.calib, out_png=tmp_path / f"o_{frame}.png")
    import cv2

    assert cv2.imread(str(png)).shape[1] > 1500


def test_find_pair_matches_names_and_numbers(tmp_path):
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        (tmp_path / side / "000150.png").write_bytes(b"")
    assert gi.find_pair(tmp_path, 150)[1] == tmp_path / "right" / "000150.png"
    assert gi.find_pair(tmp_path, "000150")[0] == tmp_path / "left" / "000150.png"
    with pytest.raises(InputError, match="no image of frame '151'"):
        gi.find_pair(tmp_path, 151)


# ------------------------------------------------------------------------------ lean install


@needs_open3d
def test_without_open3d_the_numpy_writer_gives_the_same_ply_content(
    monkeypatch, recording, tmp_path
):
    """A lean install (no gtkit[3d]): same points, attributes, lines and plane as open3d's files."""
    ref = gi.inspect_markers(
        recording.markers,
        frames=slice(3, 10),
        calib=recording.calib,
        out_dir=tmp_path / "o3d",
        show=False,
    )
    real_import = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "open3d" or name.startswith("open3d."):
            raise ModuleNotFoundError(f"No module named {name!r}", name="open3d")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    lean = gi.inspect_markers(
        recording.markers,
        frames=slice(3, 10),
        calib=recording.calib,
        out_dir=tmp_path / "np",
        show=None,
    )
    monkeypatch.setattr(builtins, "__import__", real_import)
    assert not lean.window and lean.png.is_file()
    a = o3d.t.io.read_point_cloud(str(ref.points_ply)).point
    b = o3d.t.io.read_point_cloud(str(lean.points_ply)).point
    for key in ("positions", "colors", "marker", "frame_index", "substituted"):
        np.testing.assert_array_equal(getattr(a, key).numpy(), getattr(b, key).numpy())
    la, lb = (o3d.io.read_line_set(str(p.lines_ply)) for p in (ref, lean))
    np.testing.assert_array_equal(np.asarray(la.points), np.asarray(lb.points))
    np.testing.assert_array_equal(np.asarray(la.lines), np.asarray(lb.lines))
    np.testing.assert_allclose(np.asarray(la.colors), np.asarray(lb.colors), atol=1 / 255)
    ma, mb = (o3d.io.read_triangle_mesh(str(p.plane_ply)) for p in (ref, lean))
    np.testing.assert_array_equal(np.asarray(ma.vertices), np.asarray(mb.vertices))
    np.testing.assert_array_equal(np.asarray(ma.triangles), np.asarray(mb.triangles))
    # asking for the window itself says which extra is missing
    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(GtkitError, match=r"pip install 'gtkit\[3d\]'"):
        gi.inspect_markers(recording.markers, out_dir=tmp_path / "w", show=True)
