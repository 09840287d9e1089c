"""stereo.yaml is the one calibration format: it must round-trip and be readable by plain OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gtkit.camera import StereoCalib, load_stereo, save_stereo
from gtkit.errors import CalibrationError
from gtkit.sim.rig import make_rig


def test_save_load_round_trip_is_exact_and_opencv_readable(tmp_path):
    calib = make_rig(3).calib
    path = tmp_path / "stereo.yaml"
    save_stereo(
        path, calib, {"rms_stereo": 0.21, "board": "9x6 squares 30 mm", "per_view_left": [0.1, 0.2]}
    )
    back = load_stereo(path)
    for name in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_array_equal(getattr(back, name), getattr(calib, name))
    assert back.image_size == (1024, 768)
    assert back.extras["rms_stereo"] == pytest.approx(0.21)
    assert back.extras["board"] == "9x6 squares 30 mm"
    # Any OpenCV program reads it with FileStorage alone.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("T").mat().ravel(), calib.T)
    assert int(fs.getNode("image_width").real()) == 1024
    fs.release()


def test_same_calibration_gives_identical_bytes(tmp_path):
    calib = make_rig(1).calib
    save_stereo(tmp_path / "a.yaml", calib)
    save_stereo(tmp_path / "b.yaml", calib)
    assert (tmp_path / "a.yaml").read_bytes() == (tmp_path / "b.yaml").read_bytes()


def test_loader_needs_only_the_eight_required_keys(tmp_path):
    calib = make_rig(2).calib
    path = tmp_path / "minimal.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1024)
    fs.write("image_height", 768)
    for name in ("K1", "D1", "K2", "D2", "R"):
        fs.write(name, getattr(calib, name))
    fs.write("T", calib.T.reshape(3, 1))
    fs.release()
    back = load_stereo(path)
    np.testing.assert_allclose(back.R, calib.R)


def test_missing_key_error_names_file_and_key(tmp_path):
    path = tmp_path / "broken.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1024)
    fs.release()
    with pytest.raises(
        CalibrationError, match=r"broken\.yaml: missing required key\(s\) image_height, K1"
    ):
        load_stereo(path)


def test_missing_file_is_a_calibration_error(tmp_path):
    with pytest.raises(CalibrationError, match="nope.yaml: calibration file not found"):
        load_stereo(tmp_path / "nope.yaml")


def test_projection_matches_pinhole_model_without_distortion():
    K = np.array([[2000.0, 0, 500], [0, 2000.0, 400], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.0, 0.1, 0.0]))[0]
    calib = StereoCalib((1024, 768), K, np.zeros(5), K, np.zeros(5), R, np.array([-80.0, 0, 0]))
    X = np.array([[10.0, -5.0, 300.0], [0.0, 0.0, 250.0]])
    uv = calib.project(X, "left")
    np.testing.assert_allclose(uv, (X[:, :2] / X[:, 2:]) * 2000.0 + [500, 400], atol=1e-9)
    Xr = X @ R.T + calib.T
    np.testing.assert_allclose(
        calib.project(X, "right"), (Xr[:, :2] / Xr[:, 2:]) * 2000.0 + [500, 400], atol=1e-9
    )


def test_fundamental_matrix_satisfies_epipolar_constraint():
    rig = make_rig(5)
    c = rig.calib
    X = rig.bench_to_left(np.array([[0, s, 3.0] for s in np.linspace(0, 35, 8)]))
    zero = StereoCalib(c.image_size, c.K1, np.zeros(5), c.K2, np.zeros(5), c.R, c.T)
    ul = np.c_[zero.project(X, "left"), np.ones(len(X))]
    ur = np.c_[zero.project(X, "right"), np.ones(len(X))]
    F = c.fundamental()
    # Distance of each right point to its epipolar line, px.
    lines = ul @ F.T
    d = np.abs(np.sum(lines * ur, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert d.max() < 1e-6


def test_bench_rig_puts_the_cdm_in_both_images():
    rig = make_rig(0)
    X = rig.bench_to_left(np.array([[x, y, 3.0] for x in (-25, 0, 25) for y in (0, 35)]))
    for which in ("left", "right"):
        uv = rig.calib.project(X, which)
        assert np.all((uv[:, 0] > 20) & (uv[:, 0] < 1004) & (uv[:, 1] > 20) & (uv[:, 1] < 748)), (
            which
        )
    # The cameras are about 30 cm above the CDM's plane.
    assert 290 < np.linalg.norm(X.mean(axis=0)) < 320
