"""Specifications of the bench renderer (gtkit.sim.render).

Scenes are built here without the mechanics: a constant-curvature CDM in the bench plane with
markers at s = 0.6 + 1.2 (k - 1) mm lifted to the tube top (z = +3 mm).
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from gtkit.errors import ConfigError, InputError
from gtkit.sim.render import (
    BoardSpec,
    RenderStyle,
    Scene,
    board_poses,
    clear_caches,
    render_board_view,
    render_calibration_set,
    render_pair,
)
from gtkit.sim.rig import make_rig

N = 30
W, H = 1024, 768


def arc_scene(angle_deg: float = 60.0, length: float = 36.0, **kw) -> Scene:
    """A planar constant-curvature CDM bending toward +x (negative angle: toward -x)."""
    th = np.radians(angle_deg)

    def pts(s: np.ndarray) -> np.ndarray:
        if abs(th) < 1e-9:
            return np.c_[np.zeros_like(s), s, np.zeros_like(s)]
        r = length / th
        return np.c_[r * (1 - np.cos(s / r)), r * np.sin(s / r), np.zeros_like(s)]

    markers = pts(0.6 + 1.2 * np.arange(N))
    markers[:, 2] = 3.0
    return Scene(centreline=pts(np.linspace(0, length, 200)), markers=markers, **kw)


def red_blobs(img: np.ndarray, thr: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """Red blobs of a BGR image: intensity-weighted centroids (B, 2) px and areas (B,)."""
    f = img.astype(np.float64)
    red = f[..., 2] - np.maximum(f[..., 0], f[..., 1])
    n, lab = cv2.connectedComponents((red > thr).astype(np.uint8), connectivity=4)
    w = np.clip(red - thr, 0, None).ravel()
    gy, gx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    idx = lab.ravel()
    sw = np.bincount(idx, w, n)[1:]
    cx = np.bincount(idx, w * gx.ravel(), n)[1:] / sw
    cy = np.bincount(idx, w * gy.ravel(), n)[1:] / sw
    return np.c_[cx, cy], np.bincount(idx, minlength=n)[1:]


def projections(rig, scene: Scene) -> list[np.ndarray]:
    pts = rig.bench_to_left(scene.markers)
    return [rig.calib.project(pts, which) for which in ("left", "right")]


@pytest.fixture(scope="module")
def rig():
    return make_rig(0)


# ------------------------------------------------------------------------------------------
# Frames
# ------------------------------------------------------------------------------------------


def test_frames_have_the_camera_format(rig):
    left, right, vis = render_pair(rig, arc_scene(40), seed=1)
    for img in (left, right):
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
    assert vis.shape == (N, 2) and vis.dtype == bool and vis.all()


@pytest.mark.parametrize("rig_seed", [0, 3])
@pytest.mark.parametrize("angle", [0.0, 45.0, 85.0, -60.0])
def test_marker_blob_centroids_land_on_projected_truth(rig_seed, angle):
    # The must-show: on clean frames (no hard case; normal sensor noise) every marker is one
    # red blob whose intensity-weighted centroid is within 0.1 px of calib.project(marker).
    rig = make_rig(rig_seed)
    scene = arc_scene(angle)
    left, right, vis = render_pair(rig, scene, seed=11)
    for img, uv in zip((left, right), projections(rig, scene), strict=True):
        cen, area = red_blobs(img)
        assert len(cen) == N, "one blob per marker"
        d = np.linalg.norm(uv[:, None] - cen[None], axis=2)
        err = d.min(axis=1)
        assert len(set(d.argmin(axis=1))) == N  # a one-to-one match
        assert err.max() < 0.1, err.max()
        # 0.8 mm dots at ~300 mm with f ~ 2400 px: 6-8 px across.
        diameter = 2 * np.sqrt(area / np.pi)
        assert 5.5 < np.median(diameter) < 8.5


def test_markers_are_about_ten_pixels_apart(rig):
    uv = projections(rig, arc_scene(30))[0]
    gaps = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    assert 8.0 < gaps.mean() < 12.0


def test_same_seed_gives_identical_bytes_with_or_without_caches(rig):
    scene = arc_scene(55, hard_case="distractor")
    a = render_pair(rig, scene, seed=4)
    clear_caches()
    b = render_pair(rig, scene, seed=4)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    c = render_pair(rig, scene, seed=5)
    assert not np.array_equal(a[0], c[0])


def test_cached_region_of_interest_matches_full_frame_render(rig):
    # The speed path (static layers cached, only the tube's region re-rendered and pasted)
    # must equal rendering everything over the whole frame; float rounding may flip a DN.
    scene = arc_scene(35, obstacle_xy=np.array([-14.0, 22.0]))
    fast = render_pair(rig, scene, seed=2)
    slow = render_pair(rig, scene, seed=2, use_cache=False)
    for x, y in zip(fast[:2], slow[:2], strict=True):
        d = np.abs(x.astype(int) - y.astype(int))
        assert d.max() <= 1 and (d > 0).sum() < 20
    assert np.array_equal(fast[2], slow[2])


def _noise_std(
    img: np.ndarray, other: np.ndarray, box: tuple[int, int, int, int]
) -> tuple[float, float]:
    x0, y0, x1, y1 = box
    a = img[y0:y1, x0:x1, 1].astype(float)
    b = other[y0:y1, x0:x1, 1].astype(float)
    return float((a - b).std() / np.sqrt(2)), float(0.5 * (a + b).mean())


def test_sensor_noise_follows_shot_plus_read_model(rig):
    style = RenderStyle()
    scene = arc_scene(20)
    a = render_pair(rig, scene, seed=1, style=style)[0]
    b = render_pair(rig, scene, seed=2, style=style)[0]
    box = (20, 20, 220, 160)  # bare table, far from the CDM
    std, mean = _noise_std(a, b, box)
    expected = np.sqrt(mean / style.gain_e_per_dn + style.read_noise_dn**2 + 1 / 12)
    assert abs(std / expected - 1) < 0.1, (std, expected)


def test_noise_hard_case_is_much_noisier(rig):
    s1 = [render_pair(rig, arc_scene(20), seed=k)[1] for k in (1, 2)]
    s5 = [render_pair(rig, arc_scene(20, hard_case="noise"), seed=k)[1] for k in (1, 2)]
    box = (20, 20, 220, 160)
    ratio = _noise_std(*s5, box)[0] / _noise_std(*s1, box)[0]
    assert abs(ratio / RenderStyle().hard_noise_factor - 1) < 0.15


def test_tube_is_grey_and_brighter_than_the_table_on_its_axis(rig):
    scene = arc_scene(10)
    left = render_pair(rig, scene, seed=3)[0].astype(float)
    axis = rig.calib.project(rig.bench_to_left(scene.centreline[20:180:10]), "left")
    # Sample beside the marker line: the markers sit on the top, which parallax shifts a few
    # px away from the left camera (to +u), so look 8 px the other way.
    side = np.round(axis - [8, 0]).astype(int)
    px = left[side[:, 1], side[:, 0]]
    assert np.all(np.abs(px[:, 2] - px[:, 1]) < 12)  # grey, not red
    table = left[20:160, 20:220].reshape(-1, 3).mean(axis=0)
    assert px[:, 1].mean() > table[1] + 10


# ------------------------------------------------------------------------------------------
# Occlusion and hard cases
# ------------------------------------------------------------------------------------------


def _raycast_visibility(rig, scene: Scene, style: RenderStyle) -> np.ndarray:
    """Independent check with open3d's RaycastingScene on a meshed obstacle."""
    o3d = pytest.importorskip("open3d")
    height = style.obstacle_height_mm
    mesh = o3d.geometry.TriangleMesh.create_cylinder(
        radius=scene.obstacle_radius_mm, height=height, resolution=256, split=1
    )
    mesh.translate([scene.obstacle_xy[0], scene.obstacle_xy[1], -3.0 + height / 2])
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    out = np.zeros((len(scene.markers), 2), bool)
    for c, which in enumerate(("left", "right")):
        cam = rig.camera_centre_bench(which)
        d = cam - scene.markers
        dist = np.linalg.norm(d, axis=1)
        rays = np.c_[scene.markers, d / dist[:, None]].astype(np.float32)
        t_hit = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        out[:, c] = ~(t_hit < dist)
    return out


def test_obstacle_hides_exactly_the_markers_behind_it(rig):
    # A tall peg touching the straight CDM on the left camera's side: the markers behind it
    # (as seen from the left camera) are hidden there and visible from the right camera.
    style = RenderStyle(obstacle_height_mm=40.0)
    scene = arc_scene(0.0, obstacle_xy=np.array([-13.2, 18.0]))
    left, right, vis = render_pair(rig, scene, seed=6, style=style)
    assert np.array_equal(vis, _raycast_visibility(rig, scene, style))
    hidden_left = np.flatnonzero(~vis[:, 0])
    assert 3 <= hidden_left.size <= 25 and vis[:, 1].all()
    # The image agrees: no blob where a hidden marker projects, a blob for the others.
    uv_l, uv_r = projections(rig, scene)
    cen, _ = red_blobs(left)
    d = (
        np.linalg.norm(uv_l[:, None] - cen[None], axis=2).min(axis=1)
        if len(cen)
        else np.full(N, 1e9)
    )
    # A marker at the silhouette's edge is partly visible; those deep in the hidden run not.
    deep = [k for k in hidden_left if not vis[max(k - 1, 0) : k + 2, 0].any()]
    assert len(deep) >= 1 and np.all(d[deep] > 3.0)
    fully = [k for k in range(N) if vis[k, 0] and all(vis[max(k - 1, 0) : k + 2, 0])]
    assert np.all(d[fully] < 0.5)
    cen_r, _ = red_blobs(right)
    assert len(cen_r) == N


def test_obstacle_is_drawn_over_the_tube_behind_it(rig):
    style = RenderStyle(obstacle_height_mm=40.0)
    scene = arc_scene(0.0, obstacle_xy=np.array([-13.2, 18.0]))
    left = render_pair(rig, scene, seed=6, style=style)[0].astype(float)
    hidden = np.flatnonzero(~render_pair(rig, scene, seed=6, style=style)[2][:, 0])
    k = int(hidden[len(hidden) // 2])
    u, v = np.round(projections(rig, scene)[0][k]).astype(int)
    patch = left[v - 2 : v + 3, u - 2 : u + 3]
    # The obstacle's top face (off-white) covers where the hidden marker would be.
    assert np.all(np.abs(patch[..., 2] - patch[..., 1]) < 15)


def test_hidden_case_hides_the_marker_in_exactly_one_view(rig):
    scene = arc_scene(50, hard_case="hidden", hard_marker=12)
    left, right, vis = render_pair(rig, scene, seed=8)
    assert (~vis).sum() == 1 and not vis[11].all()
    view = int(np.flatnonzero(~vis[11])[0])
    imgs = (left, right)
    uv = projections(rig, scene)
    for c in (0, 1):
        cen, _ = red_blobs(imgs[c])
        d = np.linalg.norm(uv[c][:, None] - cen[None], axis=2).min(axis=1)
        if c == view:
            assert d[11] > 3.0  # covered by the instrument tip
            assert np.all(np.delete(d, [10, 11, 12]) < 0.1)
        else:
            assert np.all(d < 0.1)


def test_glare_saturates_one_view_over_the_marker(rig):
    scene = arc_scene(30, hard_case="glare", hard_marker=15)
    imgs = render_pair(rig, scene, seed=9)[:2]
    uv = projections(rig, scene)
    saturated = []
    for c in (0, 1):
        u, v = np.round(uv[c][14]).astype(int)
        patch = imgs[c][v - 5 : v + 6, u - 5 : u + 6]
        saturated.append(int((patch.min(axis=2) >= 250).sum()))
    assert sorted(s > 10 for s in saturated) == [False, True]


def test_distractor_is_one_extra_red_blob_unlike_a_marker(rig):
    scene = arc_scene(-40, hard_case="distractor")
    for img, uv in zip(render_pair(rig, scene, seed=10)[:2], projections(rig, scene), strict=True):
        cen, area = red_blobs(img)
        assert len(cen) == N + 1
        d = np.linalg.norm(cen[:, None] - uv[None], axis=2).min(axis=1)
        extra = int(np.argmax(d))
        assert d[extra] > 30.0  # away from the CDM
        # Bigger than a marker, or elongated (a bar), or with a hole (a ring).
        f = img.astype(float)
        mask = ((f[..., 2] - np.maximum(f[..., 0], f[..., 1])) > 25).astype(np.uint8)
        _, lab = cv2.connectedComponents(mask, connectivity=8)
        u, v = np.round(cen[extra]).astype(int)
        lab_id = np.bincount(lab[v - 15 : v + 16, u - 15 : u + 16].ravel())[1:].argmax() + 1
        blob = (lab == lab_id).astype(np.uint8)
        ys, xs = np.nonzero(blob)
        ev = np.linalg.eigvalsh(np.cov(np.c_[xs, ys].T))
        contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        filled = cv2.contourArea(contours[0]) + 0.5 * len(contours[0])
        bigger = blob.sum() > 1.5 * np.median(np.delete(area, extra))
        elongated = ev[1] > 4 * ev[0]
        ring = filled > 1.3 * blob.sum()
        assert bigger or elongated or ring


# ------------------------------------------------------------------------------------------
# Parameters and bad input
# ------------------------------------------------------------------------------------------


def test_render_style_reads_toml_and_rejects_unknown_keys(tmp_path):
    good = tmp_path / "gtkit.toml"
    good.write_text(
        "[render]\nblur_sigma_px = 0.6\nlamp_mm = [0.0, 0.0, 500.0]\nsupersamples = 34\n"
    )
    st = RenderStyle.from_file(good)
    assert st.blur_sigma_px == 0.6 and st.lamp_mm == (0.0, 0.0, 500.0) and st.supersamples == 34
    bad = tmp_path / "bad.toml"
    bad.write_text("[render]\nblurr = 1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*blurr"):
        RenderStyle.from_file(bad)
    with pytest.raises(ConfigError, match="supersamples"):
        RenderStyle(supersamples=20)
    with pytest.raises(ConfigError, match="not found"):
        RenderStyle.from_file(tmp_path / "missing.toml")


def test_scene_rejects_malformed_input():
    with pytest.raises(InputError, match="centreline"):
        Scene(centreline=np.zeros((5, 2)), markers=np.zeros((30, 3)))
    with pytest.raises(InputError, match="hard_case"):
        arc_scene(10, hard_case="smoke")
    with pytest.raises(InputError, match="hard_marker"):
        arc_scene(10, hard_case="glare", hard_marker=31)


# ------------------------------------------------------------------------------------------
# Chessboards
# ------------------------------------------------------------------------------------------


def test_board_poses_are_varied_and_fully_visible(rig):
    board = BoardSpec()
    poses = board_poses(rig, 18, seed=0, board=board)
    s, b = board.square_mm, board.border_mm
    card = np.array(
        [
            [-s - b, -s - b, 0],
            [board.cols * s + b, -s - b, 0],
            [board.cols * s + b, board.rows * s + b, 0],
            [-s - b, board.rows * s + b, 0],
        ]
    )
    tilts = [np.degrees(np.arccos(abs(R[2, 2]))) for R, _ in poses]
    depths = [(R @ card.mean(axis=0) + t)[2] for R, t in poses]
    assert max(tilts) <= 35.5 and min(tilts) >= 15.0 and np.median(tilts) > 25.0
    assert 245 <= min(depths) < 275 and 325 < max(depths) <= 355
    for which in ("left", "right"):
        cover = np.zeros((H, W), np.uint8)
        for R, t in poses:
            uv = rig.calib.project(card @ R.T + t, which)
            assert np.all((uv >= 0) & (uv <= [W - 1, H - 1])), "the whole card in both views"
            m = np.zeros_like(cover)
            cv2.fillConvexPoly(m, np.round(uv).astype(np.int32), 1)
            cover |= m
        # Coverage is bounded by the stereo overlap (each image's outer ~100-200 px are seen
        # by that camera only), yet every quadrant gets a good share.
        assert cover.mean() > 0.65
        for qy in (0, H // 2):
            for qx in (0, W // 2):
                assert cover[qy : qy + H // 2, qx : qx + W // 2].mean() > 0.4


def test_clean_board_corners_are_unbiased(rig):
    # Geometric exactness of the supersampled board: on noise-free images the detected
    # corners sit on the projected truth (the residual is the detector's own sampling error).
    board = BoardSpec()
    obj = board.object_points()
    style = RenderStyle(read_noise_dn=1e-6, gain_e_per_dn=1e12)
    errs = []
    for k, (R, t) in enumerate(board_poses(rig, 18, seed=0, board=board)[::4]):
        for which in ("left", "right"):
            img = render_board_view(rig, which, R, t, seed=k, board=board, style=style)
            ok, c = cv2.findChessboardCorners(img, (board.cols, board.rows))
            assert ok
            c = cv2.cornerSubPix(img, c, (8, 8), (-1, -1), (3, 100, 1e-5)).reshape(-1, 2)
            truth = rig.calib.project(obj @ R.T + t, which)
            if np.linalg.norm(c[0] - truth[0]) > np.linalg.norm(c[0] - truth[-1]):
                c = c[::-1]
            errs.append(c - truth)
    e = np.concatenate(errs)
    assert np.abs(e.mean(axis=0)).max() < 0.01
    assert np.sqrt((e**2).sum(axis=1).mean()) < 0.05


@pytest.mark.slow
def test_calibration_set_recovers_the_true_cameras(rig, tmp_path):
    board = BoardSpec()
    names = render_calibration_set(rig, tmp_path / "calib", seed=0, progress=False)
    assert names == [f"{k:03d}.png" for k in range(18)]
    assert json.loads((tmp_path / "calib" / "board.json").read_text()) == {
        "cols": 9,
        "rows": 6,
        "square_mm": board.square_mm,
    }
    obj = board.object_points().astype(np.float32)
    truth_poses = board_poses(rig, 18, seed=0, board=board)
    pts = {"left": [], "right": []}
    for name, (R, t) in zip(names, truth_poses, strict=True):
        for which in ("left", "right"):
            img = cv2.imread(str(tmp_path / "calib" / which / name), cv2.IMREAD_UNCHANGED)
            assert img.shape == (H, W) and img.dtype == np.uint8
            ok, c = cv2.findChessboardCorners(
                img, (9, 6), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            )
            assert ok, f"{which}/{name}: board not found"
            # Window ~ a third of the square (~48 px at 300 mm).
            c = cv2.cornerSubPix(img, c, (8, 8), (-1, -1), (3, 100, 1e-5)).reshape(-1, 2)
            # The detector may report the grid from either end; take the order that matches
            # the board frame (any calibration tool must make the two views agree).
            tr = rig.calib.project(obj @ R.T + t, which)
            if np.linalg.norm(c[0] - tr[0]) > np.linalg.norm(c[0] - tr[-1]):
                c = c[::-1]
            pts[which].append(c.astype(np.float32))
    objs = [obj] * len(names)
    size = (W, H)
    flags = cv2.CALIB_FIX_K3  # the true lenses have k3 = 0
    rms_l, K1, D1, _, _ = cv2.calibrateCamera(objs, pts["left"], size, None, None, flags=flags)
    rms_r, K2, D2, _, _ = cv2.calibrateCamera(objs, pts["right"], size, None, None, flags=flags)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        objs,
        pts["left"],
        pts["right"],
        K1,
        D1,
        K2,
        D2,
        size,
        flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=(3, 200, 1e-12),
    )
    c = rig.calib
    assert max(rms_l, rms_r, rms) <= 0.23
    for K, Kt in ((K1, c.K1), (K2, c.K2)):
        assert abs(K[0, 0] / Kt[0, 0] - 1) < 0.002 and abs(K[1, 1] / Kt[1, 1] - 1) < 0.002
        # Principal point: 0.5 %. With f ~ 2400 px (a 24 deg field of view) perspective is
        # all that separates it from a camera rotation; 18 views of a 9 x 6 board with
        # ~0.025 px corner error leave ~0.1-0.45 % (the same spread as synthetic corners
        # with that error, so it is the geometry, not the rendering).
        assert abs(K[0, 2] / Kt[0, 2] - 1) < 0.005 and abs(K[1, 2] / Kt[1, 2] - 1) < 0.005
    assert abs(np.linalg.norm(T) / c.baseline_mm - 1) < 0.002
    angle = np.degrees(np.arccos(np.clip((np.trace(R @ c.R.T) - 1) / 2, -1, 1)))
    assert angle < 0.05


# Domain-randomised appearance (gtkit.sim.appearance)


def test_per_marker_colour_and_size_are_rendered(rig):
    from gtkit.sim.appearance import hsv_to_bgr

    scene = arc_scene(30)
    n = len(scene.markers)
    cols = hsv_to_bgr(np.full(n, 60.0), np.full(n, 0.8), np.full(n, 0.7))  # green
    green = dataclasses.replace(scene, marker_bgr=cols)
    left, _, _ = render_pair(rig, green, seed=1)
    uv = projections(rig, scene)[0]
    u, v = np.round(uv[n // 2]).astype(int)
    b, g, r = left[v, u].astype(int)
    assert g > r + 40 and g > b + 40, (b, g, r)
    big = dataclasses.replace(scene, marker_scale=np.where(np.arange(n) == 10, 1.5, 1.0))
    l0, _, _ = render_pair(rig, scene, seed=1)
    l1, _, _ = render_pair(rig, big, seed=1)
    red0 = (l0[:, :, 2].astype(int) - l0[:, :, 1]) > 40
    red1 = (l1[:, :, 2].astype(int) - l1[:, :, 1]) > 40
    assert red1.sum() > red0.sum() + 10  # the one enlarged marker covers more pixels
    with pytest.raises(InputError, match="marker_bgr"):
        dataclasses.replace(scene, marker_bgr=np.ones((3, 3)))


def test_camera_look_applies_gain_cast_and_jpeg_deterministically():
    from gtkit.sim.appearance import CameraLook, apply_camera, draw_appearance

    img = np.full((64, 96, 3), 100, np.uint8)
    look = CameraLook(gain_bgr=(1.1, 1.0, 0.8), jpeg_quality=85, jpeg_subsampling="422")
    a, b = apply_camera(img, look), apply_camera(img, look)
    assert np.array_equal(a, b)
    med = np.median(a.reshape(-1, 3), axis=0)
    assert abs(med[0] - 110) <= 2 and abs(med[2] - 80) <= 2
    app1, app2 = draw_appearance(5), draw_appearance(5)
    assert np.array_equal(app1.marker_bgr, app2.marker_bgr) and app1.cameras == app2.cameras
    assert not np.array_equal(draw_appearance(6).marker_bgr, app1.marker_bgr)
    with pytest.raises(InputError, match="jpeg_subsampling"):
        CameraLook(jpeg_subsampling="411")
