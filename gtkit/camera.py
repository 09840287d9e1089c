"""The stereo camera model and its one file format (OpenCV FileStorage YAML).

Conventions used everywhere in gtkit:

* Points are in the **left camera frame**, in **mm** (x right, y down, z along the optical axis).
* ``X_right = R @ X_left + T``; ``T`` in mm.
* Distortion follows OpenCV: ``D = (k1, k2, p1, p2[, k3[, k4, k5, k6]])``.
* Image size is ``(width, height)`` in px.

Every gtkit command reads calibration through :func:`load_stereo`, which needs only
``image_width, image_height, K1, D1, K2, D2, R, T``; everything else in the file (``E``, ``F``,
rectification, RMS values, per-view errors, board) is kept in :attr:`StereoCalib.extras`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import CalibrationError, visible
from .io import atomic_path

REQUIRED_KEYS = ("image_width", "image_height", "K1", "D1", "K2", "D2", "R", "T")


@dataclass(frozen=True)
class StereoCalib:
    """Intrinsics and extrinsics of a stereo pair.

    Attributes:
        image_size: ``(width, height)`` px.
        K1, K2: ``(3, 3)`` camera matrices, px.
        D1, D2: ``(n,)`` OpenCV distortion coefficients, n in {4, 5, 8}.
        R: ``(3, 3)`` rotation, left to right camera.
        T: ``(3,)`` translation, mm; ``X_right = R @ X_left + T``.
        extras: everything else the YAML held (``E``, ``F``, ``rms_stereo``...), name -> value.
    """

    image_size: tuple[int, int]
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    extras: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for name, shape in (("K1", (3, 3)), ("K2", (3, 3)), ("R", (3, 3))):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != shape:
                raise CalibrationError(f"{name} must be {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)
        for name in ("D1", "D2"):
            arr = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if arr.size not in (4, 5, 8, 12, 14):
                raise CalibrationError(
                    f"{name} must hold 4, 5, 8, 12 or 14 coefficients, got {arr.size}"
                )
            object.__setattr__(self, name, arr)
        t = np.asarray(self.T, dtype=np.float64).reshape(-1)
        if t.size != 3:
            raise CalibrationError(f"T must hold 3 values, got {t.size}")
        object.__setattr__(self, "T", t)
        for name in ("K1", "D1", "K2", "D2", "R", "T"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise CalibrationError(f"{name} holds NaN or infinite values")
        for name in ("K1", "K2"):
            K = getattr(self, name)
            if not (K[0, 0] > 0 and K[1, 1] > 0 and abs(K[2, 2] - 1.0) < 1e-9):
                raise CalibrationError(
                    f"{name} is not a camera matrix (need fx, fy > 0 and K[2, 2] = 1)"
                )
        try:
            w, h = (int(v) for v in self.image_size)
        except (TypeError, ValueError, OverflowError):
            raise CalibrationError(f"image size {self.image_size!r} is not two integers") from None
        if not (0 < w <= 100_000 and 0 < h <= 100_000):
            raise CalibrationError(f"image size {w}x{h} px is not plausible")
        object.__setattr__(self, "image_size", (w, h))

    @property
    def baseline_mm(self) -> float:
        """Distance between the optical centres, mm."""
        return float(np.linalg.norm(self.T))

    def camera(self, which: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(K, D, R, T)`` of ``which`` in {"left", "right"}, as maps from the left frame."""
        if which == "left":
            return self.K1, self.D1, np.eye(3), np.zeros(3)
        if which == "right":
            return self.K2, self.D2, self.R, self.T
        raise ValueError(f"camera must be 'left' or 'right', got {which!r}")

    def project(self, points_left: np.ndarray, which: str) -> np.ndarray:
        """Project points into one image with the full distortion model.

        Args:
            points_left: ``(N, 3)`` mm, left camera frame.
            which: "left" or "right".
        Returns:
            ``(N, 2)`` float64 px in the original (distorted) image.
        """
        import cv2

        K, D, R, T = self.camera(which)
        pts = np.ascontiguousarray(np.asarray(points_left, dtype=np.float64).reshape(-1, 1, 3))
        if pts.shape[0] == 0:
            return np.zeros((0, 2))
        rvec, _ = cv2.Rodrigues(R)
        uv, _ = cv2.projectPoints(pts, rvec, T.reshape(3, 1), K, D)
        return uv.reshape(-1, 2)

    def essential(self) -> np.ndarray:
        """Essential matrix ``E = [T]x R`` (mm units), ``x_r^T E x_l = 0`` for normalised points."""
        tx = np.array(
            [[0, -self.T[2], self.T[1]], [self.T[2], 0, -self.T[0]], [-self.T[1], self.T[0], 0]]
        )
        return tx @ self.R

    def fundamental(self) -> np.ndarray:
        """Fundamental matrix ``F = K2^-T E K1^-1``, ``u_r^T F u_l = 0`` for undistorted px."""
        F = np.linalg.inv(self.K2).T @ self.essential() @ np.linalg.inv(self.K1)
        return F / np.linalg.norm(F)


def load_stereo(path: str | os.PathLike[str]) -> StereoCalib:
    """Read a stereo calibration from OpenCV FileStorage YAML.

    Only ``image_width, image_height, K1, D1, K2, D2, R, T`` are required; other nodes are
    returned in ``extras`` (matrices as arrays, scalars as float, strings as str).

    Raises:
        CalibrationError: the file is missing, not FileStorage YAML, or lacks a required key
            (the message names the file and the key).
    """
    import cv2

    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: calibration file not found")
    try:
        head = p.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read ({exc.strerror or exc})") from None
    if not head.strip():
        raise CalibrationError(f"{p}: empty file, expected OpenCV FileStorage YAML")
    if b"\x00" in head:
        raise CalibrationError(f"{p}: binary data, expected OpenCV FileStorage YAML")
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CalibrationError(
            f"{p}: not UTF-8 text (byte {exc.start}), expected OpenCV FileStorage YAML"
        ) from None
    # OpenCV's Python binding turns a parse failure into a SystemError whose cause is the
    # cv2.error; either way the file is not usable, and the parser's own words help.
    try:
        fs = cv2.FileStorage(_cv_path(p), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
    except (cv2.error, SystemError) as exc:
        raise CalibrationError(
            f"{p}: not an OpenCV FileStorage YAML file ({_cv_message(exc)})"
        ) from None
    if not fs.isOpened():
        raise CalibrationError(f"{p}: not an OpenCV FileStorage YAML file")
    try:
        values: dict[str, Any] = {}
        root = fs.root()
        if not root.isMap():
            raise CalibrationError(
                f"{p}: not an OpenCV FileStorage YAML file (top level is not a map of keys)"
            )
        for key in root.keys():
            values[key] = _read_node(fs.getNode(key))
    except (cv2.error, SystemError) as exc:
        raise CalibrationError(f"{p}: unreadable FileStorage node ({_cv_message(exc)})") from None
    finally:
        fs.release()
    missing = [k for k in REQUIRED_KEYS if values.get(k) is None]
    if missing:
        raise CalibrationError(f"{p}: missing required key(s) {', '.join(missing)}")
    for key in ("image_width", "image_height"):
        v = values[key]
        if isinstance(v, float) and v.is_integer() and abs(v) < 1e9:
            v = int(v)
        if not isinstance(v, int) or isinstance(v, bool):
            raise CalibrationError(f"{p}: {key} must be an integer, got {visible(v)}")
        values[key] = v
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        if not isinstance(values[key], np.ndarray):
            raise CalibrationError(
                f"{p}: {key} must be an !!opencv-matrix, got {type(values[key]).__name__}"
            )
    try:
        return StereoCalib(
            image_size=(int(values["image_width"]), int(values["image_height"])),
            K1=values["K1"],
            D1=values["D1"],
            K2=values["K2"],
            D2=values["D2"],
            R=values["R"],
            T=values["T"],
            extras={k: v for k, v in values.items() if k not in REQUIRED_KEYS},
        )
    except CalibrationError as exc:
        raise CalibrationError(f"{p}: {exc}") from None


def _cv_message(exc: BaseException) -> str:
    """The first line of OpenCV's own message, from a cv2.error or the SystemError wrapping one."""
    inner = exc.__cause__ or exc.__context__ or exc
    msg = getattr(inner, "msg", None) or str(inner)
    import re

    lines = [ln.strip() for ln in str(msg).splitlines() if ln.strip()]
    text = lines[-1] if lines else type(inner).__name__
    # "OpenCV(5.1.0) /path/persistence_yml.cpp:871: error: (-212:Parsing error) parse in ..."
    m = re.search(r"error: \([^)]*\)\s*(.*)", text)
    return m.group(1) if m else text


def _cv_path(p: str | os.PathLike[str]) -> str:
    """``p`` as a str OpenCV can take: its binding encodes str as UTF-8 and crashes on the lone
    surrogates Python uses for non-UTF-8 bytes in file names."""
    s = os.fspath(p)
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        raise CalibrationError(
            f"{_visible(s)}: path is not valid UTF-8, which OpenCV cannot open; rename it"
        ) from None
    return s


def _visible(s: str) -> str:
    """``s`` with bytes that are not UTF-8 (lone surrogates) shown as ``\\xNN`` escapes."""
    return os.fsencode(s).decode("utf-8", "backslashreplace") if isinstance(s, str) else str(s)


def _read_node(node: Any) -> Any:
    if node.isNone():
        return None
    # Only an !!opencv-(nd-)matrix map may go through mat(): OpenCV 5 asserts on other maps.
    is_matrix = node.isMap() and {"dt", "data"} <= set(node.keys())
    if is_matrix and node.mat() is not None:
        return np.asarray(node.mat(), dtype=np.float64)
    if node.isString():
        return node.string()
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isSeq():
        return [_read_node(node.at(i)) for i in range(node.size())]
    if node.isMap():
        return {k: _read_node(node.getNode(k)) for k in node.keys()}
    return None


def save_stereo(
    path: str | os.PathLike[str], calib: StereoCalib, extras: dict[str, Any] | None = None
) -> None:
    """Write ``calib`` as OpenCV FileStorage YAML, atomically.

    Always written: ``image_width, image_height, K1, D1, K2, D2, R, T (mm), E, F``; then every
    entry of ``calib.extras`` and ``extras`` (numpy arrays as matrices, numbers, strings,
    lists of numbers as a ``(n, 1)`` matrix). Keys are written in a fixed order so the same
    calibration gives byte-identical files.
    """
    import cv2

    merged: dict[str, Any] = dict(calib.extras)
    if extras:
        merged.update(extras)
    merged.setdefault("E", calib.essential())
    merged.setdefault("F", calib.fundamental())
    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(_cv_path(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        fs.write("image_width", int(calib.image_size[0]))
        fs.write("image_height", int(calib.image_size[1]))
        fs.write("K1", calib.K1)
        fs.write("D1", calib.D1.reshape(1, -1))
        fs.write("K2", calib.K2)
        fs.write("D2", calib.D2.reshape(1, -1))
        fs.write("R", calib.R)
        fs.write("T", calib.T.reshape(3, 1))
        for key in sorted(merged):
            _write_node(fs, key, merged[key])
        fs.release()


def _write_node(fs: Any, key: str, value: Any) -> None:
    if value is None:
        return
    if isinstance(value, np.ndarray):
        arr = value.astype(np.float64)
        fs.write(key, arr.reshape(-1, 1) if arr.ndim == 1 else arr)
    elif isinstance(value, bool):
        fs.write(key, int(value))
    elif isinstance(value, (int, np.integer)):
        fs.write(key, int(value))
    elif isinstance(value, (float, np.floating)):
        fs.write(key, float(value))
    elif isinstance(value, str):
        fs.write(key, _visible(value))
    elif isinstance(value, (list, tuple)):
        if all(isinstance(v, str) for v in value):
            fs.startWriteStruct(key, cv2_seq())
            for v in value:
                # A file name that is not UTF-8 (lone surrogates) would crash OpenCV's binding.
                fs.write("", _visible(v))
            fs.endWriteStruct()
        else:
            fs.write(key, np.asarray(value, dtype=np.float64).reshape(-1, 1))
    elif isinstance(value, dict):
        import cv2

        fs.startWriteStruct(key, cv2.FILE_NODE_MAP)
        for k in sorted(value):
            _write_node(fs, k, value[k])
        fs.endWriteStruct()
    else:
        raise TypeError(f"cannot write {key!r} of type {type(value).__name__} to FileStorage")


def cv2_seq() -> int:
    import cv2

    return cv2.FILE_NODE_SEQ


def imread(path: str | os.PathLike[str], flags: int | None = None) -> np.ndarray | None:
    """``cv2.imread`` for any file name: the bytes are read by Python and decoded by OpenCV.

    OpenCV's binding encodes a ``str`` path as UTF-8 and crashes (SIGSEGV) on the lone
    surrogates Python uses for file names that are not UTF-8. Returns ``None`` where
    ``cv2.imread`` would (unreadable or undecodable file).
    """
    import cv2

    try:
        data = np.fromfile(os.fspath(path), dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    return cv2.imdecode(data, cv2.IMREAD_COLOR if flags is None else flags)
