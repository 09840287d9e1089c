"""Specification of `gtkit calibrate`: accuracy on real images, robustness, formats, the report."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from gtkit.calibration.pipeline import (
    CalibrateOptions,
    CharucoSpec,
    ChessboardSpec,
    as_board,
    calibrate,
    detect_board,
    detect_board_size,
    measure_board,
    orient_chessboard,
    pair_images,
    robust_threshold,
    subpix_windows,
)
from gtkit.camera import load_stereo
from gtkit.errors import CalibrationError, ConfigError, InputError

SIM_PAIRS = 60  # = gtkit.sim.recording.SimConfig().calib_pairs

# Real external images in shared/ beside the project root (CI lays a copy there).
CALTECH = next(
    (
        p
        for p in (
            Path(__file__).resolve().parents[2] / "shared" / "data" / "stereo_caltech",
            Path("/work/shared/data/stereo_caltech"),
        )
        if p.is_dir()
    ),
    Path(__file__).resolve().parents[2] / "shared" / "data" / "stereo_caltech",
)
BOARD = ChessboardSpec(9, 6, 30.0)
QUIET = CalibrateOptions(progress=False, report=False)


def triangulate(calib, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(N, 3) mm in the left camera frame from distorted px in both images (linear DLT)."""
    nl = cv2.undistortPoints(left.reshape(-1, 1, 2), calib.K1, calib.D1).reshape(-1, 2)
    nr = cv2.undistortPoints(right.reshape(-1, 1, 2), calib.K2, calib.D2).reshape(-1, 2)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([calib.R, calib.T.reshape(3, 1)])
    X = cv2.triangulatePoints(P1, P2, nl.T, nr.T)
    return (X[:3] / X[3]).T


def mean_square_side(points: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """All side lengths between grid-adjacent corners, mm."""
    g = points.reshape(rows, cols, 3)
    return np.r_[
        np.linalg.norm(np.diff(g, axis=1), axis=2).ravel(),
        np.linalg.norm(np.diff(g, axis=0), axis=2).ravel(),
    ]


@pytest.fixture(scope="module")
def caltech(tmp_path_factory):
    out = tmp_path_factory.mktemp("caltech") / "stereo.yaml"
    result = calibrate(CALTECH, board=BOARD, out=out, options=CalibrateOptions(progress=False))
    return result, out


def link_dir(src: Path, dst: Path, names: list[int] | None = None) -> Path:
    (dst / "left").mkdir(parents=True)
    (dst / "right").mkdir(parents=True)
    for i in names or range(1, 15):
        for side in ("left", "right"):
            (dst / side / f"{side}{i:02d}.jpg").symlink_to(CALTECH / side / f"{side}{i:02d}.jpg")
    return dst


# ---------------------------------------------------------------- accuracy on real images


def test_caltech_reaches_the_paper_accuracy_with_all_pairs(caltech):
    result, _ = caltech
    assert len(result.used) == 14 and not result.rejected and not result.skipped
    assert result.rms_left <= 0.21
    assert result.rms_right <= 0.21
    assert result.rms_stereo <= 0.23
    # The README: cameras roughly 100 mm apart, nearly parallel.
    assert 95.0 < result.calib.baseline_mm < 105.0


def test_triangulated_chessboard_square_measures_30mm(caltech):
    result, _ = caltech
    sides = []
    for v in result.used:
        _, left, right = result.corners[v.name]
        sides.append(mean_square_side(triangulate(result.calib, left, right), 9, 6))
    sides = np.concatenate(sides)
    # 14 x 93 sides. Single sides scatter by ~0.2 mm (0.2 px corner noise at 300-600 mm, f = 530 px),
    # so the mean is known to ~0.01 mm; the calibration's own scale error (baseline known to
    # ~0.1 %) allows ~0.03 mm. 0.05 mm (0.17 %) would catch a wrong square size or baseline.
    assert abs(sides.mean() - 30.0) < 0.05, sides.mean()
    assert np.percentile(np.abs(sides - 30.0), 95) < 0.6


def test_square_sized_subpix_window_beats_the_fixed_11x11_recipe():
    # The README of the data: OpenCV's fixed 11x11 window pulls corners off on small squares.
    sized = calibrate(CALTECH, board=BOARD, options=QUIET)
    fixed = calibrate(
        CALTECH,
        board=BOARD,
        options=CalibrateOptions(
            progress=False,
            report=False,
            fixed_subpix_window=5,
            reject_k=100,
            reject_floor_ratio=100,
        ),
    )
    assert sized.rms_left < fixed.rms_left - 0.01
    assert sized.rms_right < fixed.rms_right - 0.01


@pytest.mark.parametrize(
    ("dist", "tangential", "refine", "n_coef"),
    [
        ("k1", True, False, 5),
        ("k1k2k3", False, True, 5),
        ("rational", True, False, 8),
        ("rational", True, True, 8),
    ],
)
def test_every_distortion_model_calibrates_consistently(dist, tangential, refine, n_coef):
    opts = CalibrateOptions(
        progress=False, report=False, dist=dist, tangential=tangential, refine=refine
    )
    result = calibrate(CALTECH, board=BOARD, options=opts)
    assert result.calib.D1.size == n_coef and result.calib.D2.size == n_coef
    if not tangential:
        assert result.calib.D1[2] == result.calib.D1[3] == 0.0
    if dist == "k1":
        assert result.calib.D1[1] == 0.0
    # k1 alone leaves ~0.25 px (the Caltech lenses need k2); the richer models stay near 0.2 px.
    assert result.rms_stereo < (0.26 if dist == "k1" else 0.21)
    assert result.calib.baseline_mm == pytest.approx(99.8, abs=0.3)


# ---------------------------------------------------------------- the YAML and the report


def test_yaml_holds_every_documented_key_and_reads_in_plain_opencv(caltech):
    result, out = caltech
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert (
        int(fs.getNode("image_width").real()) == 640
        and int(fs.getNode("image_height").real()) == 480
    )
    for key, shape in {
        "K1": (3, 3),
        "K2": (3, 3),
        "R": (3, 3),
        "T": (3, 1),
        "E": (3, 3),
        "F": (3, 3),
        "R1": (3, 3),
        "R2": (3, 3),
        "P1": (3, 4),
        "P2": (3, 4),
        "Q": (4, 4),
    }.items():
        assert fs.getNode(key).mat().shape == shape, key
    assert fs.getNode("D1").mat().size == 5
    for key in ("rms_left", "rms_right", "rms_stereo"):
        assert 0 < fs.getNode(key).real() < 0.3
    fs.release()
    calib = load_stereo(out)
    np.testing.assert_allclose(calib.T, result.calib.T)
    assert calib.extras["board"] == {"type": "chessboard", "cols": 9, "rows": 6, "square_mm": 30.0}
    assert calib.extras["view_names"] == [f"{i:02d}" for i in range(1, 15)]
    assert calib.extras["view_error_stereo"].shape == (14, 2)
    assert calib.extras["rejected_views"] == []
    # E and F from the fit satisfy the epipolar constraint on the corners of a pair.
    _, left, right = result.corners["05"]
    nl = cv2.undistortPoints(left.reshape(-1, 1, 2), calib.K1, calib.D1).reshape(-1, 2)
    nr = cv2.undistortPoints(right.reshape(-1, 1, 2), calib.K2, calib.D2).reshape(-1, 2)
    hl, hr = np.c_[nl, np.ones(len(nl))], np.c_[nr, np.ones(len(nr))]
    E = calib.extras["E"] / np.linalg.norm(calib.T)
    assert np.abs(np.einsum("ni,ij,nj->n", hr, E, hl)).max() < 2e-3


def test_report_has_table_and_pngs_next_to_the_yaml(caltech):
    result, out = caltech
    names = sorted(p.name for p in result.report_files)
    assert names == [
        "stereo_errors.png",
        "stereo_poses.png",
        "stereo_rectified.png",
        "stereo_report.md",
    ]
    for p in result.report_files:
        assert p.parent == out.parent and p.stat().st_size > 1000
        if p.suffix == ".png":
            img = cv2.imread(str(p))
            assert img is not None and img.shape[0] > 300 and img.shape[1] > 500
    text = (out.parent / "stereo_report.md").read_text()
    for i in range(1, 15):
        assert f"| {i:02d} | " in text
    assert "rectified row error" in text


def test_rectification_puts_corners_on_the_same_row(caltech):
    from gtkit.calibration.report import rectified_row_error

    rms, worst = rectified_row_error(caltech[0])
    assert rms < 0.25 and worst < 1.0  # px; a wrong R or T shows as several px


def test_same_inputs_give_byte_identical_outputs(caltech, tmp_path):
    _, out = caltech
    again = tmp_path / "stereo.yaml"
    calibrate(
        CALTECH, board=BOARD, out=again, options=CalibrateOptions(progress=False, num_threads=1)
    )
    for name in (
        "stereo.yaml",
        "stereo_report.md",
        "stereo_errors.png",
        "stereo_poses.png",
        "stereo_rectified.png",
    ):
        assert (tmp_path / name).read_bytes() == (out.parent / name).read_bytes(), name


# ---------------------------------------------------------------- corner order and windows


def _left01():
    gray = cv2.imread(str(CALTECH / "left" / "left01.jpg"), cv2.IMREAD_GRAYSCALE)
    det = detect_board(gray, BOARD)
    assert det is not None
    return gray, det


def test_a_board_returned_rotated_or_mirrored_is_put_back_in_canonical_order():
    gray, det = _left01()
    grid = det.corners.reshape(6, 9, 2)
    for name, shuffled in (
        ("rotated", grid[::-1, ::-1]),
        ("mirrored", grid[:, ::-1]),
        ("flipped rows", grid[::-1, :]),
    ):
        back, note = orient_chessboard(shuffled.reshape(-1, 2), gray, 9, 6)
        np.testing.assert_array_equal(back, det.corners, err_msg=name)
        assert note, name
    same, note = orient_chessboard(det.corners, gray, 9, 6)
    np.testing.assert_array_equal(same, det.corners)
    assert note == ""


def test_corner_order_follows_the_physical_board_not_the_image():
    # 9x6 inner corners: a 180 degree turn swaps the colours of the corner cells, so the
    # canonical first corner is the same physical corner even in an upside-down image.
    gray, det = _left01()
    h, w = gray.shape
    det_rot = detect_board(cv2.rotate(gray, cv2.ROTATE_180), BOARD)
    assert det_rot is not None
    expected = np.c_[w - 1 - det.corners[:, 0], h - 1 - det.corners[:, 1]]
    assert np.abs(det_rot.corners - expected).max() < 0.3


def test_subpix_window_is_sized_from_the_local_square():
    def grid(spacing_x, spacing_y, rows=6, cols=9):
        c, r = np.meshgrid(np.arange(cols) * spacing_x, np.arange(rows) * spacing_y)
        return np.dstack([c + 100.0, r + 100.0])

    opts = CalibrateOptions()
    assert set(subpix_windows(grid(40, 40), opts)) == {12}  # floor(0.3 * 40)
    assert set(subpix_windows(grid(40, 20), opts)) == {6}  # the shorter altitude decides
    assert set(subpix_windows(grid(400, 400), opts)) == {opts.subpix_max}
    assert set(subpix_windows(grid(3, 3), opts)) == {opts.subpix_min}
    # Perspective: squares shrink down the board, so do the windows.
    g = grid(40, 40)
    g[..., 1] = 100 + 40 * np.cumsum(np.r_[0, 0.9 ** np.arange(5)])[:, None] * np.ones(9)
    w = subpix_windows(g, opts).reshape(6, 9)
    assert (np.diff(w[:, 4]) <= 0).all() and w[0, 4] > w[-1, 4]
    assert set(subpix_windows(grid(40, 40), CalibrateOptions(fixed_subpix_window=5))) == {5}


def test_a_pair_whose_right_view_came_back_rotated_is_fixed_not_fitted(monkeypatch, caltech):
    # A 9x8 board is symmetric under 180 degrees (no colour cue); emulate a detector that returns
    # pair 03's right view turned around: the pose-consistency check must re-order it.
    import gtkit.calibration.pipeline as cal

    original = cal._detect_one

    def flipped(path, board, options):
        size, det, reason = original(path, board, options)
        if path.name == "right03.jpg":
            det = cal.Detection(det.corners[::-1].copy(), det.ids, det.windows[::-1].copy(), "")
        return size, det, reason

    monkeypatch.setattr(cal, "_detect_one", flipped)
    result = calibrate(CALTECH, board=BOARD, options=QUIET)
    v03 = next(v for v in result.views if v.name == "03")
    assert v03.used and "rotated_180" in v03.reordered
    assert len(result.used) == 14
    assert result.rms_stereo == pytest.approx(caltech[0].rms_stereo, abs=1e-9)


# ---------------------------------------------------------------- pairing and bad input


def test_pairs_match_by_identical_name_or_by_number(tmp_path):
    a = tmp_path / "a"
    for side in ("left", "right"):
        (a / side).mkdir(parents=True)
        for n in ("000001.png", "000002.png"):
            (a / side / n).write_bytes(b"")
    (a / "left" / "000003.png").write_bytes(b"")
    pairs, skipped = pair_images(a)
    assert [p[0] for p in pairs] == ["000001", "000002"]
    assert [(s.name, s.reason, s.files) for s in skipped] == [
        ("000003", "missing_partner", ("left/000003.png",))
    ]

    b = tmp_path / "b"
    for side in ("left", "right"):
        (b / side).mkdir(parents=True)
    for n in ("left7.jpg", "left10.jpg", "left11.jpg"):
        (b / "left" / n).write_bytes(b"")
    for n in ("right07.JPG", "right10.jpg", "right12.jpg"):
        (b / "right" / n).write_bytes(b"")
    pairs, skipped = pair_images(b)
    assert [(p[0], p[1].name, p[2].name) for p in pairs] == [
        ("7", "left7.jpg", "right07.JPG"),
        ("10", "left10.jpg", "right10.jpg"),
    ]
    assert sorted(s.files[0] for s in skipped) == ["left/left11.jpg", "right/right12.jpg"]

    (b / "left" / "left010.jpg").write_bytes(b"")
    with pytest.raises(InputError, match=r"left010.jpg.*same number 10|left10.jpg.*same number 10"):
        pair_images(b)
    with pytest.raises(InputError, match="missing right/ folder"):
        (tmp_path / "c" / "left").mkdir(parents=True)
        pair_images(tmp_path / "c")


def test_bad_inputs_are_listed_and_skipped(tmp_path):
    d = link_dir(CALTECH, tmp_path / "set", list(range(1, 9)))
    (d / "left" / "left20.jpg").write_bytes(b"this is not a jpeg")
    shutil.copy(CALTECH / "right" / "right01.jpg", d / "right" / "right20.jpg")
    blank = np.full((480, 640), 128, np.uint8)
    cv2.imwrite(str(d / "left" / "left21.png"), blank)
    cv2.imwrite(str(d / "right" / "right21.png"), blank)
    shutil.copy(CALTECH / "left" / "left09.jpg", d / "left" / "left22.jpg")  # no partner
    result = calibrate(
        d, board=BOARD, out=tmp_path / "out" / "s.yaml", options=CalibrateOptions(progress=False)
    )
    assert len(result.used) == 8
    reasons = {s.name: s.reason for s in result.skipped}
    assert reasons == {
        "20": "unreadable_image_left",
        "21": "board_not_found_left+board_not_found_right",
        "22": "missing_partner",
    }
    text = (tmp_path / "out" / "s_report.md").read_text()
    assert "unreadable_image_left" in text and "missing_partner" in text
    assert load_stereo(tmp_path / "out" / "s.yaml").extras["skipped_views"] == ["20", "21", "22"]


def test_mixed_image_sizes_are_an_error_naming_the_files(tmp_path):
    d = link_dir(CALTECH, tmp_path / "set", list(range(1, 7)))
    img = cv2.imread(str(CALTECH / "right" / "right03.jpg"))
    (d / "right" / "right03.jpg").unlink()
    cv2.imwrite(str(d / "right" / "right03.jpg"), cv2.resize(img, (800, 600)))
    with pytest.raises(
        InputError,
        match=r"mixed image sizes: 640x480 \(left/left01.jpg.* vs 800x600 \(right/right03.jpg\)",
    ):
        calibrate(d, board=BOARD, options=QUIET)


def test_too_few_pairs_is_an_error(tmp_path):
    d = link_dir(CALTECH, tmp_path / "set", [1, 2, 3, 4])
    with pytest.raises(
        CalibrationError, match="only 4 usable pairs with a detected board, need at least 6"
    ):
        calibrate(d, board=BOARD, options=QUIET)
    assert (
        len(
            calibrate(
                d, board=BOARD, options=CalibrateOptions(progress=False, report=False, min_pairs=4)
            ).used
        )
        == 4
    )


def test_an_outlier_view_is_rejected_and_the_rest_refitted(monkeypatch, caltech):
    import gtkit.calibration.pipeline as cal

    original = cal._detect_one

    def shaken(path, board, options):
        size, det, reason = original(path, board, options)
        if path.name == "left06.jpg":  # a badly refined view: 1 px noise on every corner
            noise = np.random.default_rng(0).normal(0, 1.0, det.corners.shape)
            det = cal.Detection(det.corners + noise, det.ids, det.windows, "")
        return size, det, reason

    monkeypatch.setattr(cal, "_detect_one", shaken)
    result = calibrate(CALTECH, board=BOARD, options=QUIET)
    assert [v.name for v in result.rejected] == ["06"]
    assert result.rejected[0].reason.startswith("left error")
    assert result.rms_left < 0.21 and result.rms_stereo < 0.23


def test_a_view_off_only_in_stereo_is_rejected_there_and_the_rest_refitted(monkeypatch, tmp_path):
    # Pair 07's right corners shifted 3 px sideways: each camera alone still fits the view (as a
    # slightly moved board), only the fixed left->right geometry disagrees. The stereo stage
    # must reject it, and the refit must be the calibration of the other pairs.
    import gtkit.calibration.pipeline as cal

    original = cal._detect_one

    def shifted(path, board, options):
        size, det, reason = original(path, board, options)
        if path.name == "right07.jpg":
            det = cal.Detection(det.corners + np.array([3.0, 0.0]), det.ids, det.windows, "")
        return size, det, reason

    monkeypatch.setattr(cal, "_detect_one", shifted)
    result = calibrate(CALTECH, board=BOARD, options=QUIET)
    assert [v.name for v in result.rejected] == ["07"]
    assert result.rejected[0].reason.startswith("stereo error")
    monkeypatch.setattr(cal, "_detect_one", original)
    names = [i for i in range(1, 15) if i != 7]
    without = calibrate(link_dir(CALTECH, tmp_path / "no07", names), board=BOARD, options=QUIET)
    assert result.rms_stereo == pytest.approx(without.rms_stereo, abs=1e-9)
    assert np.allclose(result.calib.T, without.calib.T, atol=1e-9)


def test_robust_threshold_ignores_the_outlier_it_judges():
    e = np.r_[np.full(12, 0.2) + np.linspace(-0.02, 0.02, 12), 1.0, 1.0]
    thr = robust_threshold(e)
    assert 0.2 < thr < 1.0
    # mean + 3 std, the naive rule, would let two outliers hide themselves:
    assert e.mean() + 3 * e.std() > 1.0
    # A tight cluster never rejects ordinary views: the floor is 2 x median.
    assert robust_threshold(np.r_[np.full(10, 0.2), 0.3]) == pytest.approx(0.4)


# ---------------------------------------------------------------- boards, options, CLI


def test_board_descriptions_and_options_validate():
    assert as_board((9, 6, 30)) == BOARD
    assert as_board({"cols": 9, "rows": 6, "square_mm": 30}) == BOARD

    class Spec:  # the simulator's BoardSpec shape
        cols, rows, square_mm = 9, 6, 10.0

    assert as_board(Spec()) == ChessboardSpec(9, 6, 10.0)
    with pytest.raises(ConfigError, match="lacks 'square_mm'"):
        as_board({"cols": 9, "rows": 6})
    with pytest.raises(ConfigError, match="unknown key 'dsit'"):
        CalibrateOptions.from_dict({"dsit": "k1"})
    with pytest.raises(ConfigError, match="dist must be one of"):
        CalibrateOptions(dist="k1k2k3k4")
    with pytest.raises(ConfigError, match="unknown ArUco dictionary"):
        CharucoSpec(dictionary="DICT_NOPE").cv_board()


def test_options_come_from_toml(tmp_path):
    p = tmp_path / "gtkit.toml"
    p.write_text('[calibrate]\ndist = "k1k2k3"\ntangential = false\nmin_pairs = 10\n')
    opts = CalibrateOptions.from_file(p)
    assert (opts.dist, opts.tangential, opts.min_pairs, opts.reject_k) == ("k1k2k3", False, 10, 3.0)
    assert opts.calib_flags() == cv2.CALIB_ZERO_TANGENT_DIST


@pytest.mark.parametrize(
    ("toml", "where", "problem"),
    [
        ('[calibrate]\nmin_pairs = "six"\n', "[calibrate].min_pairs", "expected an integer"),
        ('tangential = "no"\n', ".tangential", "expected true/false"),
        ("[calibrate]\nthreads = 2.5\n", "[calibrate]", "num_threads must be an integer"),
        ("[calibrate]\nmin_pairs = 2\n", "[calibrate]", "min_pairs must be >= 3"),
    ],
)
def test_bad_option_values_are_refused_naming_file_section_and_key(tmp_path, toml, where, problem):
    p = tmp_path / "opts.toml"
    p.write_text(toml)
    with pytest.raises(ConfigError) as err:
        CalibrateOptions.from_file(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}{' ' if where.startswith('[') else ''}{where}") and problem in msg
    assert "\n" not in msg


def test_cli_reads_board_json_and_reports_errors_in_one_line(tmp_path, capsys):
    from gtkit.cli import main

    d = link_dir(CALTECH, tmp_path / "set", list(range(1, 9)))
    out = tmp_path / "cli.yaml"
    assert (
        main(
            [
                "calibrate",
                str(d),
                "--out",
                str(out),
                "--quiet",
                "--no-report",
                "--no-tangential",
                "--dist",
                "k1k2k3",
            ]
        )
        == 1
    )
    assert "no board given and no board.json" in capsys.readouterr().err
    (d / "board.json").write_text(json.dumps({"cols": 9, "rows": 6, "square_mm": 30.0}))
    assert (
        main(
            [
                "calibrate",
                str(d),
                "--out",
                str(out),
                "--quiet",
                "--no-report",
                "--no-tangential",
                "--dist",
                "k1k2k3",
            ]
        )
        == 0
    )
    calib = load_stereo(out)
    assert calib.extras["dist_model"] == "k1k2k3" and calib.D1[2] == 0.0 and calib.D1[3] == 0.0
    assert "8 pairs used" in capsys.readouterr().out
    assert main(["calibrate", str(d), "--board", "9by6", "--square", "30", "--out", str(out)]) == 1
    assert "--board must look like 9x6" in capsys.readouterr().err


# ---------------------------------------------------------------- ChArUco, partial views


def _render_views(board_img: np.ndarray, mm_per_px: float, K: np.ndarray, poses, size=(800, 600)):
    """Warp a board image into a pinhole camera: poses are (R, t) board mm -> camera mm."""
    A = np.array([[mm_per_px, 0, 0], [0, mm_per_px, 0], [0, 0, 1.0]])  # board px -> board mm
    out = []
    for R, t in poses:
        H = K @ np.c_[R[:, :2], t] @ A
        img = cv2.warpPerspective(board_img, H, size, flags=cv2.INTER_AREA, borderValue=90)
        out.append(img)
    return out


def test_charuco_calibration_recovers_a_known_rig_from_partial_views(tmp_path):
    spec = CharucoSpec(8, 6, 20.0, 15.0, "DICT_4X4_50")
    board = spec.cv_board()
    ppm = 6  # board image px per mm, finer than the camera sees it
    img = board.generateImage((8 * 20 * ppm, 6 * 20 * ppm), marginSize=0)
    img = cv2.GaussianBlur(img, (0, 0), 1.5 * ppm / 4)
    K = np.array([[700.0, 0, 400], [0, 700, 300], [0, 0, 1]])
    Rlr = cv2.Rodrigues(np.array([0.0, -0.05, 0.0]))[0]
    Tlr = np.array([-60.0, 0.5, 2.0])
    rng = np.random.default_rng(3)
    poses_l, poses_r = [], []
    for i in range(14):
        rv = rng.normal(0, 0.35, 3)
        R = cv2.Rodrigues(rv)[0]
        centre = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(330, 450)])
        if i % 3 == 0:
            centre[0] += 90  # part of the board leaves the image: a partial view
        t = centre - R @ np.array([80.0, 60.0, 0])
        poses_l.append((R, t))
        poses_r.append((Rlr @ R, Rlr @ t + Tlr))
    for side, poses in (("left", poses_l), ("right", poses_r)):
        (tmp_path / side).mkdir()
        for i, im in enumerate(_render_views(img, 1.0 / ppm, K, poses)):
            cv2.imwrite(str(tmp_path / side / f"{i:03d}.png"), im)
    result = calibrate(
        tmp_path,
        board=spec,
        options=CalibrateOptions(progress=False, report=False, dist="k1", tangential=False),
    )
    partial = [v for v in result.used if v.n_corners < 35]
    assert partial, "the test should contain partial views"
    assert len(result.used) >= 10
    assert result.rms_stereo < 0.3
    assert result.calib.baseline_mm == pytest.approx(np.linalg.norm(Tlr), rel=5e-3)
    assert result.calib.K1[0, 0] == pytest.approx(700.0, rel=5e-3)
    ang = math.degrees(np.arccos(np.clip((np.trace(result.calib.R.T @ Rlr) - 1) / 2, -1, 1)))
    assert ang < 0.1


# ---------------------------------------------------------------- the simulator's cameras


@pytest.fixture(scope="session")
def sim_set(tmp_path_factory):
    from gtkit.sim import render
    from gtkit.sim.rig import make_rig

    rig = make_rig(0)
    out = tmp_path_factory.mktemp("simcal")
    # The paper preset's calibration set: 60 pairs (see the principal-point test for why).
    render.render_calibration_set(rig, out, n_pairs=SIM_PAIRS, seed=0, progress=False)
    return rig, out


@pytest.fixture(scope="session")
def sim_result(sim_set):
    rig, d = sim_set
    out = d.parent / (d.name + "_out") / "stereo.yaml"
    return rig, calibrate(d, out=out, options=CalibrateOptions(progress=False))  # board.json


def _angle_deg(Ra, Rb):
    return math.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def test_simulated_set_recovers_the_true_cameras(sim_result):
    rig, result = sim_result
    truth, est = rig.calib, result.calib
    assert len(result.used) == SIM_PAIRS and not result.skipped
    for K, Kt in ((est.K1, truth.K1), (est.K2, truth.K2)):
        assert K[0, 0] == pytest.approx(Kt[0, 0], rel=2e-3)
        assert K[1, 1] == pytest.approx(Kt[1, 1], rel=2e-3)
    assert est.baseline_mm == pytest.approx(truth.baseline_mm, rel=2e-3)
    assert _angle_deg(est.R, truth.R) < 0.05
    assert result.rms_left <= 0.23 and result.rms_right <= 0.23 and result.rms_stereo <= 0.23
    # Triangulating the true board corners' projections gives back the board, 6 mm squares.
    obj = result.corners[result.used[0].name][0]
    X = obj[:, :3] + np.array([0.0, 0.0, 300.0])
    back = triangulate(est, truth.project(X, "left"), truth.project(X, "right"))
    # Shape (what ground truth needs: marker positions relative to marker 1) to 0.01 mm; the
    # absolute position carries the principal point's ~1 px scatter (0.12 mm at 300 mm).
    d_est = np.linalg.norm(back[:, None] - back[None], axis=-1)
    d_true = np.linalg.norm(X[:, None] - X[None], axis=-1)
    assert np.abs(d_est - d_true).max() < 0.01
    assert np.abs(back - X).max() < 0.25


def test_simulated_set_recovers_the_true_principal_points(sim_result):
    rig, result = sim_result
    # With f ~ 2400 px the field of view is only ~24 deg, so the principal point is the least
    # determined intrinsic: calibrating these poses from exact projections plus 0.03 px noise
    # scatters it by 0.23-0.33 % (1 sigma) with 18 views, 0.14-0.25 % with 40 and <= 0.15 %
    # with 60 (docs/calibrate.md) -- hence the simulator's 60-pair set.
    for K, Kt in ((result.calib.K1, rig.calib.K1), (result.calib.K2, rig.calib.K2)):
        assert K[0, 2] == pytest.approx(Kt[0, 2], rel=2e-3)
        assert K[1, 2] == pytest.approx(Kt[1, 2], rel=2e-3)


# ---------------------------------------------------------------- board size detection


def test_board_size_is_detected_on_the_real_pairs_and_calibrates_as_if_given(caltech, tmp_path):
    given, _ = caltech
    out = tmp_path / "stereo.yaml"
    result = calibrate(
        CALTECH, square_mm=30.0, out=out, options=CalibrateOptions(progress=False, report=False)
    )
    est = result.board_estimate
    assert result.board == ChessboardSpec(9, 6, 30.0)
    # 8 of the 14 pairs probed; every probed view measures 9x6 (none only part of it), and
    # the corner detector then finds that board in both views of all 14 pairs.
    assert (est.pairs_probed, est.views_measured, est.views_agreeing) == (8, 16, 16)
    assert est.views_partial == 0 and not est.lower_bound
    assert est.pairs_confirmed == 14
    assert "9x6 inner corners detected" in est.format()
    for name in ("K1", "D1", "K2", "D2", "R", "T"):
        assert np.array_equal(getattr(result.calib, name), getattr(given.calib, name)), name
    assert load_stereo(out).extras["board_source"].startswith("detected: chessboard 9x6")


@pytest.mark.parametrize(
    "path",
    [
        # the grower takes the squares' outer corners against the margin for a 7th row
        Path(__file__).resolve().parents[1] / "sample_data" / "calib" / "left" / "003.jpg",
        # ... misses the first column and adds an outer row (an 8x7 grid)
        Path(__file__).resolve().parents[1] / "sample_data" / "calib" / "left" / "005.jpg",
        # ... locks onto every other row of corners (real image)
        CALTECH / "right" / "right11.jpg",
    ],
    ids=["outer_row", "shifted", "every_other_row"],
)
def test_a_wrongly_grown_corner_grid_is_corrected_to_the_inner_corners(path):
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    flags = cv2.CALIB_CB_LARGER | cv2.CALIB_CB_NORMALIZE_IMAGE
    _, _, meta = cv2.findChessboardCornersSBWithMeta(gray, (4, 4), flags)
    assert sorted(meta.shape) != [6, 9]  # what OpenCV's grower alone says
    assert measure_board(gray)[0] == (9, 6)


def _board_image(cols: int, rows: int, px: int = 36, margin: int = 30) -> np.ndarray:
    """A printed chessboard: (cols+1) x (rows+1) squares, top-left dark, a white margin."""
    img = np.full(((rows + 1) * px + 2 * margin, (cols + 1) * px + 2 * margin), 235, np.uint8)
    for r in range(rows + 1):
        for c in range(cols + 1):
            if (r + c) % 2 == 0:
                y, x = margin + r * px, margin + c * px
                img[y : y + px, x : x + px] = 25
    return img


def _board_views(cols: int, rows: int, n: int, seed: int) -> list[np.ndarray]:
    board = _board_image(cols, rows)
    mm_per_px = 0.25
    K = np.array([[800.0, 0, 400], [0, 800.0, 300], [0, 0, 1]])
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        R = cv2.Rodrigues(rng.uniform(-0.35, 0.35, 3))[0]
        centre = np.array(board.shape[::-1]) * mm_per_px / 2
        t = np.r_[rng.uniform(-30, 30, 2), rng.uniform(260, 320)] - R[:, :2] @ centre
        poses.append((R, t))
    return _render_views(board, mm_per_px, K, poses)


@pytest.mark.parametrize("cols,rows", [(7, 5), (11, 8), (6, 6), (4, 3)])
def test_other_board_sizes_are_measured(cols, rows):
    for view in _board_views(cols, rows, 3, seed=cols * rows):
        assert measure_board(view) == ((cols, rows), "")


@pytest.mark.parametrize("shift_mm", [105, 115, 120, 140])
def test_a_board_cut_by_the_image_border_is_never_measured_as_whole(shift_mm):
    board = _board_image(9, 6)
    K = np.array([[800.0, 0, 400], [0, 800.0, 300], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.1, -0.1, 0.05]))[0]
    t = np.r_[shift_mm, 0, 280] - R[:, :2] @ (np.array(board.shape[::-1]) * 0.25 / 2)
    size, note = measure_board(_render_views(board, 0.25, K, [(R, t)])[0])
    # Either no measurement, or a grid that fits in the board flagged as a lower bound.
    assert "image border" in note
    assert size is None or (size[0] <= 9 and size[1] <= 6 and size != (9, 6))


def test_real_views_whose_board_fills_the_image_are_flagged_as_lower_bounds():
    gray = cv2.imread(str(CALTECH / "left" / "left02.jpg"), cv2.IMREAD_GRAYSCALE)
    assert measure_board(gray) == ((9, 6), "at the image border (top)")


def _write_set(folder: Path, views: list[np.ndarray], start: int = 0) -> None:
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True, exist_ok=True)
    for i, v in enumerate(views):
        # The same view for both cameras: the size vote only needs what each view shows.
        for side in ("left", "right"):
            cv2.imwrite(str(folder / side / f"{start + i:03d}.png"), v)


def test_views_that_disagree_on_the_board_size_are_refused(tmp_path):
    d = tmp_path / "mixed"
    _write_set(d, _board_views(7, 5, 3, seed=1))
    _write_set(d, _board_views(10, 4, 3, seed=2), start=3)
    with pytest.raises(CalibrationError) as exc:
        detect_board_size(d, 20.0)
    msg = str(exc.value)
    assert "disagree" in msg and "7x5 in 6" in msg and "10x4 in 6" in msg and "--board" in msg
    # A minority measuring a grid that fits inside the board (as when a hand or the image
    # border hides a column) does not contradict it.
    ok = tmp_path / "partial"
    _write_set(ok, _board_views(7, 5, 4, seed=3))
    _write_set(ok, _board_views(6, 5, 1, seed=4), start=4)
    est = detect_board_size(ok, 20.0)
    assert (est.board.cols, est.board.rows, est.board.square_mm) == (7, 5, 20.0)
    assert (est.views_agreeing, est.views_partial, est.pairs_probed) == (8, 2, 5)


def test_cli_detects_the_board_when_only_the_square_is_given(tmp_path, capsys):
    from gtkit.cli import main

    d = link_dir(CALTECH, tmp_path / "set", list(range(1, 9)))
    out = tmp_path / "cli.yaml"
    assert main(["calibrate", str(d), "--out", str(out), "--quiet", "--no-report"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "square size is required" in err and "--square MM" in err
    assert main(["calibrate", str(d), "--board", "9x6", "--out", str(out), "--quiet"]) == 1
    assert "--board needs --square MM" in capsys.readouterr().err
    assert main(["calibrate", str(d), "--square", "30", "--out", str(out), "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("chessboard 9x6 inner corners detected (30 mm squares, given)")
    assert "found in both views of 8 pairs" in lines[0] and "8 pairs used" in lines[1]
