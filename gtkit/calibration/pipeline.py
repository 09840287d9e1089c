"""Stereo calibration from chessboard (or ChArUco) image pairs: ``gtkit calibrate``.

The pipeline, in order (the choices are argued in ``docs/calibrate.md``):

1. **Pairing** of ``DIR/left`` and ``DIR/right``: identical file names, else the number in the
   name (``left07.jpg`` <-> ``right07.jpg``). Files without a partner are listed and skipped.
2. **Corner detection**, in a thread pool (OpenCV releases the GIL): ``findChessboardCorners``,
   then ``cornerSubPix`` with a window sized *per corner* from the local square size in px.
3. **Consistent corner order**: a chessboard detector may return the board rotated by 180° (or
   mirrored); every detection is put in one canonical order (right-handed, first cell dark when
   the board's colours break the symmetry, else the first corner nearest the image's top-left),
   then a pose-consistency check across pairs catches and fixes any pair whose left and right
   orders still disagree.
4. **Per-camera calibration** (Zhang 2000, ``cv2.calibrateCameraExtended``), **rejection** of
   views whose error is far above the rest (median + k·MAD) with a refit, **stereo calibration**
   with the intrinsics fixed (``cv2.stereoCalibrateExtended``, ``CALIB_FIX_INTRINSIC``), the same
   rejection on the stereo per-view errors, then an optional **joint refinement** of all
   parameters.
5. **Rectification** (Bouguet's ``cv2.stereoRectify``) and the YAML, written through
   :func:`gtkit.camera.save_stereo`, plus a report (table + PNGs) beside it.

Units: object points and ``T`` in mm, image points in px of the original (distorted) images.
"""

from __future__ import annotations

import math
import os
import re
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import StereoCalib, imread, save_stereo
from ..camera import _visible as visible_name
from ..errors import CalibrationError, ConfigError, InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")

# Distortion models: name -> (OpenCV flags without tangential handling, number of coefficients).
_DIST_MODELS = ("k1", "k1k2", "k1k2k3", "rational")


# --------------------------------------------------------------------------------------------
# Boards and options
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ChessboardSpec:
    """A plain chessboard.

    Attributes:
        cols: inner corners per row (the ``9`` of ``9x6``).
        rows: inner corners per column (the ``6`` of ``9x6``).
        square_mm: side of one square, mm.
    """

    cols: int = 9
    rows: int = 6
    square_mm: float = 30.0

    def __post_init__(self) -> None:
        if int(self.cols) < 2 or int(self.rows) < 2:
            raise ConfigError(
                f"chessboard needs at least 2x2 inner corners, got {self.cols}x{self.rows}"
            )
        if not float(self.square_mm) > 0:
            raise ConfigError(f"square size must be > 0 mm, got {self.square_mm}")
        object.__setattr__(self, "cols", int(self.cols))
        object.__setattr__(self, "rows", int(self.rows))
        object.__setattr__(self, "square_mm", float(self.square_mm))

    @property
    def kind(self) -> str:
        return "chessboard"

    @property
    def grid(self) -> tuple[int, int]:
        """``(rows, cols)`` of the inner-corner grid."""
        return self.rows, self.cols

    def object_points(self) -> np.ndarray:
        """``(rows*cols, 3)`` float64 mm, corner ``k = r*cols + c`` at ``(c*s, r*s, 0)``."""
        r, c = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.zeros((self.rows * self.cols, 3))
        pts[:, 0] = c.ravel() * self.square_mm
        pts[:, 1] = r.ravel() * self.square_mm
        return pts

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "chessboard",
            "cols": self.cols,
            "rows": self.rows,
            "square_mm": self.square_mm,
        }


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board (``cv2.aruco``): a chessboard with ArUco markers in its white squares.

    Corners carry ids, so partial views are usable and the corner order is never ambiguous.

    Attributes:
        squares_x, squares_y: number of squares (not inner corners) along x and y.
        square_mm: side of one square, mm.
        marker_mm: side of one ArUco marker, mm.
        dictionary: name of a predefined ``cv2.aruco`` dictionary (``DICT_4X4_50`` ...).
        legacy: the pre-4.6 OpenCV layout for boards with an even number of rows.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 30.0
    marker_mm: float = 22.0
    dictionary: str = "DICT_4X4_50"
    legacy: bool = False

    def __post_init__(self) -> None:
        if int(self.squares_x) < 3 or int(self.squares_y) < 3:
            raise ConfigError(
                f"ChArUco board needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}"
            )
        if not 0 < float(self.marker_mm) < float(self.square_mm):
            raise ConfigError(
                f"ChArUco marker size must be in (0, square size), got {self.marker_mm} mm "
                f"for {self.square_mm} mm squares"
            )
        object.__setattr__(self, "squares_x", int(self.squares_x))
        object.__setattr__(self, "squares_y", int(self.squares_y))

    @property
    def kind(self) -> str:
        return "charuco"

    @property
    def cols(self) -> int:
        return self.squares_x - 1

    @property
    def rows(self) -> int:
        return self.squares_y - 1

    @property
    def grid(self) -> tuple[int, int]:
        return self.rows, self.cols

    def object_points(self) -> np.ndarray:
        """``(rows*cols, 3)`` float64 mm, indexed by ChArUco corner id (row-major)."""
        return ChessboardSpec(self.cols, self.rows, self.square_mm).object_points()

    def cv_board(self) -> Any:
        """The ``cv2.aruco.CharucoBoard``."""
        import cv2

        name = self.dictionary.upper()
        code = getattr(cv2.aruco, name, None)
        if not name.startswith("DICT_") or code is None:
            raise ConfigError(f"unknown ArUco dictionary {self.dictionary!r}")
        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y),
            float(self.square_mm),
            float(self.marker_mm),
            cv2.aruco.getPredefinedDictionary(code),
        )
        board.setLegacyPattern(bool(self.legacy))
        return board

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "charuco",
            "squares_x": self.squares_x,
            "squares_y": self.squares_y,
            "square_mm": float(self.square_mm),
            "marker_mm": float(self.marker_mm),
            "dictionary": self.dictionary,
            "legacy": int(self.legacy),
        }


BoardLike = ChessboardSpec | CharucoSpec


def as_board(board: Any) -> BoardLike:
    """Normalise a board description.

    Accepts a :class:`ChessboardSpec`/:class:`CharucoSpec`, a ``(cols, rows, square_mm)`` tuple,
    any object with ``cols, rows, square_mm`` attributes (e.g. ``gtkit.sim.render.BoardSpec``),
    or a ``board.json``-style dict (``{"cols", "rows", "square_mm"}``, or ``"type": "charuco"``
    with ``squares_x, squares_y, square_mm, marker_mm, dictionary``).
    """
    if isinstance(board, (ChessboardSpec, CharucoSpec)):
        return board
    if isinstance(board, Mapping):
        kind = str(board.get("type", "chessboard")).lower()
        try:
            if kind == "charuco":
                return CharucoSpec(
                    squares_x=int(board["squares_x"]),
                    squares_y=int(board["squares_y"]),
                    square_mm=float(board["square_mm"]),
                    marker_mm=float(board["marker_mm"]),
                    dictionary=str(board.get("dictionary", "DICT_4X4_50")),
                    legacy=bool(board.get("legacy", False)),
                )
            if kind != "chessboard":
                raise ConfigError(f"unknown board type {kind!r} (chessboard or charuco)")
            return ChessboardSpec(int(board["cols"]), int(board["rows"]), float(board["square_mm"]))
        except KeyError as exc:
            raise ConfigError(f"board description lacks {exc.args[0]!r}") from None
    if isinstance(board, (tuple, list)) and len(board) == 3:
        return ChessboardSpec(int(board[0]), int(board[1]), float(board[2]))
    if all(hasattr(board, a) for a in ("cols", "rows", "square_mm")):
        return ChessboardSpec(int(board.cols), int(board.rows), float(board.square_mm))
    raise ConfigError(f"cannot interpret {board!r} as a calibration board")


def read_board_json(path: str | os.PathLike[str]) -> BoardLike:
    """Read ``board.json`` (``{"cols", "rows", "square_mm"}``, inner corners, mm)."""
    import json

    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{p}: board description not found") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: not a readable JSON board description ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{p}: expected a JSON object with cols, rows, square_mm")
    try:
        return as_board(data)
    except ConfigError as exc:
        raise InputError(f"{p}: {exc}") from None


@dataclass(frozen=True)
class CalibrateOptions:
    """Every parameter of :func:`calibrate`, with its default.

    Attributes:
        dist: radial distortion model: ``k1``, ``k1k2`` (default; MATLAB's default too),
            ``k1k2k3`` or ``rational`` (k1..k6).
        tangential: estimate p1, p2 (else fixed at 0).
        refine: after the fixed-intrinsics stereo fit, refine intrinsics and extrinsics jointly.
        min_pairs: fewest usable pairs accepted; below it :class:`CalibrationError`.
        threads: worker threads for corner detection (None: all CPU cores).
        subpix_fraction: sub-pixel half-window = this x the local square altitude (px); 0.3
            keeps the window's diagonal (sqrt(2) x half-window) at 0.42 of the distance to the
            nearest grid line not through the corner (docs/calibrate.md).
        subpix_min, subpix_max: clamp of the half-window, px.
        subpix_iterations, subpix_eps: cornerSubPix stopping rule (iterations, px).
        fixed_subpix_window: if > 0, use this half-window for every corner (OpenCV's recipe
            uses 5, an 11x11 window); 0 = size from the squares (default).
        fallback_sb: try ``findChessboardCornersSB`` where the classic detector fails.
        reject_k: a view is rejected when its RMS error exceeds median + reject_k x 1.4826 MAD
            of all views' errors (a robust 3-sigma rule, default 3).
        reject_floor_ratio: ... and also exceeds reject_floor_ratio x median; stops a very tight
            set of errors (tiny MAD) from rejecting ordinary views.
        reject_max_fraction: never reject more than this fraction of the pairs in total.
        reject_rounds: at most this many reject-and-refit rounds per stage.
        pose_tolerance_deg: two pairs agree on the left->right rotation when it differs by less
            than this; pairs that disagree are re-ordered (flip fix) or rejected.
        charuco_min_corners: fewest ChArUco corners seen by both cameras for a pair to count.
        report: write the report (markdown table + PNGs) next to the YAML.
        progress: show a tqdm bar on stderr.
    """

    dist: str = "k1k2"
    tangential: bool = True
    refine: bool = False
    min_pairs: int = 6
    threads: int | None = None
    subpix_fraction: float = 0.3
    subpix_min: int = 2
    subpix_max: int = 25
    subpix_iterations: int = 100
    subpix_eps: float = 1e-4
    fixed_subpix_window: int = 0
    fallback_sb: bool = True
    reject_k: float = 3.0
    reject_floor_ratio: float = 2.0
    reject_max_fraction: float = 0.25
    reject_rounds: int = 3
    pose_tolerance_deg: float = 5.0
    charuco_min_corners: int = 8
    report: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if self.dist not in _DIST_MODELS:
            raise ConfigError(f"dist must be one of {', '.join(_DIST_MODELS)}, got {self.dist!r}")
        if int(self.min_pairs) < 3:
            raise ConfigError(
                f"min_pairs must be >= 3 (a planar calibration needs 3 views), got {self.min_pairs}"
            )
        if self.threads is not None and int(self.threads) < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}")
        if not 0.0 < float(self.subpix_fraction) <= 1.0:
            raise ConfigError(f"subpix_fraction must be in (0, 1], got {self.subpix_fraction}")
        if not 1 <= int(self.subpix_min) <= int(self.subpix_max):
            raise ConfigError(
                f"need 1 <= subpix_min <= subpix_max, got {self.subpix_min}, {self.subpix_max}"
            )
        if float(self.reject_k) <= 0 or float(self.reject_floor_ratio) < 1.0:
            raise ConfigError("reject_k must be > 0 and reject_floor_ratio >= 1")
        if not 0.0 <= float(self.reject_max_fraction) < 1.0:
            raise ConfigError(
                f"reject_max_fraction must be in [0, 1), got {self.reject_max_fraction}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "options") -> CalibrateOptions:
        """Defaults overridden by ``data`` (a dict or a TOML ``[calibrate]`` table)."""
        if "calibrate" in data and isinstance(data["calibrate"], Mapping):
            data = data["calibrate"]
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"{source}: unknown calibrate option(s) {', '.join(unknown)}")
        return replace(cls(), **dict(data))

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> CalibrateOptions:
        """Read options from a TOML file (top level or a ``[calibrate]`` table)."""
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # pragma: no cover
            import tomli as tomllib
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{p}: config file not found") from None
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{p}: not valid TOML ({exc})") from None
        return cls.from_dict(data, source=str(p))

    def calib_flags(self) -> int:
        """OpenCV flags for the distortion model."""
        import cv2

        flags = 0
        if self.dist == "k1":
            flags |= cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
        elif self.dist == "k1k2":
            flags |= cv2.CALIB_FIX_K3
        elif self.dist == "rational":
            flags |= cv2.CALIB_RATIONAL_MODEL
        if not self.tangential:
            flags |= cv2.CALIB_ZERO_TANGENT_DIST
        return flags


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass
class ViewResult:
    """One image pair that reached calibration.

    Attributes:
        name: the pair's name (file stem, or the shared number).
        left, right: image paths.
        error_left, error_right: RMS reprojection error of the per-camera fit, px (NaN if the
            view was rejected before being fitted).
        error_stereo: ``(2,)`` px, RMS error (left, right) in the stereo fit (NaN if not fitted).
        used: the view is in the final calibration.
        reason: why it was rejected ("" when used).
        reordered: a note when the corner order was changed by the pose-consistency check.
        n_corners: corners used for this pair.
        window_px: median sub-pixel half-window (left, right), px.
    """

    name: str
    left: Path
    right: Path
    error_left: float = math.nan
    error_right: float = math.nan
    error_stereo: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    used: bool = True
    reason: str = ""
    reordered: str = ""
    n_corners: int = 0
    window_px: tuple[float, float] = (math.nan, math.nan)


@dataclass(frozen=True)
class SkippedView:
    """An input that never reached calibration: ``name``, ``reason``, the file(s) concerned."""

    name: str
    reason: str
    files: tuple[str, ...] = ()


@dataclass
class CalibrationResult:
    """What :func:`calibrate` found.

    Attributes:
        calib: the stereo calibration (``extras`` hold ``E, F, R1, R2, P1, P2, Q``...).
        rms_left, rms_right: per-camera RMS reprojection error with the final intrinsics, px.
        rms_stereo: RMS reprojection error of the stereo fit over both cameras, px.
        views: every detected pair, used or rejected, in name order.
        skipped: inputs that never reached calibration (missing partner, unreadable, no board).
        board: the board used.
        options: the options used.
        board_poses: ``(n_used, 4, 4)`` board -> left camera transforms (mm) of the used views.
        yaml_path: where the YAML was written (None if ``out`` was None).
        report_files: report files written (markdown and PNGs).
        timings_s: seconds spent per stage (``detect``, ``calibrate``, ``report``).
        board_estimate: how the board size was detected (None when given or from board.json).
    """

    calib: StereoCalib
    rms_left: float
    rms_right: float
    rms_stereo: float
    views: list[ViewResult]
    skipped: list[SkippedView]
    board: BoardLike
    options: CalibrateOptions
    board_poses: np.ndarray
    corners: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    yaml_path: Path | None = None
    report_files: list[Path] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    board_estimate: BoardSizeEstimate | None = None

    @property
    def used(self) -> list[ViewResult]:
        """The views in the final calibration."""
        return [v for v in self.views if v.used]

    @property
    def rejected(self) -> list[ViewResult]:
        """Detected views left out by the rejection rules."""
        return [v for v in self.views if not v.used]


# --------------------------------------------------------------------------------------------
# Pairing
# --------------------------------------------------------------------------------------------


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _number_key(stem: str) -> str | None:
    # The last run of digits names the pair: "left07" -> "07", "cam_1_img_012" -> "012".
    found = re.findall(r"\d+", stem)
    return found[-1] if found else None


def pair_images(
    directory: str | os.PathLike[str],
) -> tuple[list[tuple[str, Path, Path]], list[SkippedView]]:
    """Match ``DIR/left`` and ``DIR/right`` images into pairs.

    Identical file names pair first; when no name is shared, pairs match by the (last) number in
    the name, compared as an integer (``left7.png`` <-> ``right07.png``).

    Returns:
        ``(pairs, skipped)``: pairs as ``(name, left_path, right_path)`` sorted by name (numbers
        numerically), and the files without a partner.
    Raises:
        InputError: ``left/`` or ``right/`` missing, no images at all, or two files of one side
            carrying the same number.
    """
    root = Path(directory)
    if not root.is_dir():
        raise InputError(f"{root}: calibration folder not found")
    sides = {}
    for side in ("left", "right"):
        folder = root / side
        if not folder.is_dir():
            raise InputError(f"{root}: missing {side}/ folder of calibration images")
        sides[side] = _images_in(folder)
    left, right = sides["left"], sides["right"]
    if not left and not right:
        raise InputError(f"{root}: no images in left/ and right/ ({', '.join(IMAGE_SUFFIXES)})")

    skipped: list[SkippedView] = []
    pairs: list[tuple[str, Path, Path]] = []
    lnames = {p.name: p for p in left}
    rnames = {p.name: p for p in right}
    if set(lnames) & set(rnames):
        for name in sorted(set(lnames) | set(rnames)):
            if name in lnames and name in rnames:
                pairs.append((Path(name).stem, lnames[name], rnames[name]))
            else:
                side, p = ("left", lnames[name]) if name in lnames else ("right", rnames[name])
                skipped.append(
                    SkippedView(Path(name).stem, "missing_partner", (f"{side}/{p.name}",))
                )
    else:
        keyed: dict[str, dict[int, tuple[str, Path]]] = {"left": {}, "right": {}}
        for side, files in (("left", left), ("right", right)):
            for p in files:
                key = _number_key(p.stem)
                if key is None:
                    skipped.append(SkippedView(p.stem, "missing_partner", (f"{side}/{p.name}",)))
                    continue
                other = keyed[side].get(int(key))
                if other is not None:
                    raise InputError(
                        f"{root / side}: {other[1].name} and {p.name} carry the same number {int(key)}"
                    )
                keyed[side][int(key)] = (key, p)
        for num in sorted(set(keyed["left"]) | set(keyed["right"])):
            lk, rk = keyed["left"].get(num), keyed["right"].get(num)
            if lk and rk:
                pairs.append((lk[0], lk[1], rk[1]))
            else:
                side, (key, p) = ("left", lk) if lk else ("right", rk)  # type: ignore[misc]
                skipped.append(SkippedView(key, "missing_partner", (f"{side}/{p.name}",)))
    pairs.sort(key=lambda t: _sort_key(t[0]))
    # View names go into stereo.yaml, the report and its figures: a file name that is not
    # UTF-8 is shown with \xNN escapes (its lone surrogates crash OpenCV and matplotlib).
    pairs = [(visible_name(n), lp, rp) for n, lp, rp in pairs]
    skipped = [
        SkippedView(visible_name(s.name), s.reason, tuple(visible_name(f) for f in s.files))
        for s in skipped
    ]
    return pairs, skipped


def _sort_key(name: str) -> tuple[int, str]:
    key = _number_key(name)
    return (int(key) if key is not None else -1, name)


# --------------------------------------------------------------------------------------------
# Corner detection
# --------------------------------------------------------------------------------------------


def local_square_altitude(grid: np.ndarray) -> np.ndarray:
    """Per corner, the shortest altitude of the grid cells that touch it, px.

    For a cell spanned by edge vectors ``a`` and ``b`` the altitudes ``|a x b| / |a|`` and
    ``|a x b| / |b|`` are the distances from a corner to the grid lines that do not pass through
    it; a sub-pixel window must stay clear of those lines, whatever the perspective or skew.

    Args:
        grid: ``(rows, cols, 2)`` px, NaN where a corner is missing (ChArUco).
    Returns:
        ``(rows, cols)`` px; NaN where no complete cell touches the corner.
    """
    g = np.asarray(grid, dtype=np.float64)
    rows, cols, _ = g.shape
    p00, p01, p10, p11 = g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]
    alt = np.full((rows - 1, cols - 1), np.inf)
    # Both corners of a parallelogram-like cell (top-left and bottom-right) give edge pairs.
    for a, b in ((p01 - p00, p10 - p00), (p10 - p11, p01 - p11)):
        cross = np.abs(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])
        with np.errstate(invalid="ignore", divide="ignore"):
            h = np.minimum(cross / np.linalg.norm(a, axis=-1), cross / np.linalg.norm(b, axis=-1))
        alt = np.fmin(alt, h)
    alt[~np.isfinite(alt)] = np.nan
    out = np.full((rows, cols), np.inf)
    for dy in (0, 1):
        for dx in (0, 1):
            view = out[dy : dy + rows - 1, dx : dx + cols - 1]
            np.fmin(view, alt, out=view)
    out[~np.isfinite(out)] = np.nan
    return out


def subpix_windows(grid: np.ndarray, options: CalibrateOptions = CalibrateOptions()) -> np.ndarray:
    """Sub-pixel half-window per corner, px, from the local square size.

    Args:
        grid: ``(rows, cols, 2)`` px corner estimates (NaN = missing).
    Returns:
        ``(rows*cols,)`` int half-windows (0 where the corner is missing or has no complete cell).
    """
    if options.fixed_subpix_window > 0:
        w = np.full(grid.shape[0] * grid.shape[1], int(options.fixed_subpix_window))
        w[np.isnan(grid.reshape(-1, 2)).any(axis=1)] = 0
        return w
    alt = local_square_altitude(grid).ravel()
    w = np.floor(options.subpix_fraction * alt)
    w = np.where(np.isnan(w), 0, np.clip(w, options.subpix_min, options.subpix_max))
    return w.astype(int)


def refine_corners(
    gray: np.ndarray, grid: np.ndarray, options: CalibrateOptions = CalibrateOptions()
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel refinement (Förstner-style gradient orthogonality, ``cv2.cornerSubPix``).

    Corners are grouped by their half-window so each group is one OpenCV call.

    Args:
        gray: ``(H, W)`` uint8 image.
        grid: ``(rows, cols, 2)`` px initial corners (NaN = missing).
    Returns:
        ``(refined (rows*cols, 2) px, half_windows (rows*cols,) int)``; corners without a window
        are returned unchanged.
    """
    import cv2

    pts = np.asarray(grid, dtype=np.float64).reshape(-1, 2).copy()
    win = subpix_windows(grid, options)
    # A window must fit in the image: shrink it near the border (partial ChArUco views); a
    # corner too close to the border to refine keeps the detector's estimate.
    h, w_img = gray.shape[:2]
    with np.errstate(invalid="ignore"):
        room = (
            np.floor(
                np.min(
                    np.c_[pts[:, 0], pts[:, 1], w_img - 1 - pts[:, 0], h - 1 - pts[:, 1]], axis=1
                )
            )
            - 1
        )
    room = np.where(np.isfinite(room), room, 0).astype(int)
    win = np.where(room < 1, 0, np.minimum(win, room))
    crit = (
        cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER,
        int(options.subpix_iterations),
        float(options.subpix_eps),
    )
    for w in np.unique(win[win > 0]):
        idx = np.flatnonzero(win == w)
        sub = np.ascontiguousarray(pts[idx].reshape(-1, 1, 2), dtype=np.float32)
        pts[idx] = cv2.cornerSubPix(gray, sub, (int(w), int(w)), (-1, -1), crit).reshape(-1, 2)
    return pts, win


def _cell_intensity(gray: np.ndarray, grid: np.ndarray, r: int, c: int) -> float:
    # Mean over the central half of cell (r, c) (bilinear corner interpolation, 5x5 samples):
    # the centre is far from the blurred edges, so the value is the square's true colour.
    t = np.linspace(0.3, 0.7, 5)
    s, u = np.meshgrid(t, t)
    p00, p01, p10, p11 = grid[r, c], grid[r, c + 1], grid[r + 1, c], grid[r + 1, c + 1]
    pts = (
        (1 - s)[..., None] * (1 - u)[..., None] * p00
        + s[..., None] * (1 - u)[..., None] * p01
        + (1 - s)[..., None] * u[..., None] * p10
        + s[..., None] * u[..., None] * p11
    ).reshape(-1, 2)
    h, w = gray.shape
    x = np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1)
    return float(gray[y, x].mean())


def _grid_candidates(grid: np.ndarray) -> list[tuple[str, np.ndarray]]:
    # The proper (non-mirroring) symmetries of the corner grid: 0 and 180 degrees, plus 90 and
    # 270 degrees for a square grid.
    out = [("", grid), ("rotated_180", grid[::-1, ::-1])]
    if grid.shape[0] == grid.shape[1]:
        out += [("rotated_90", np.rot90(grid, 1)), ("rotated_270", np.rot90(grid, 3))]
    return out


def orient_chessboard(
    corners: np.ndarray, gray: np.ndarray | None, cols: int, rows: int
) -> tuple[np.ndarray, str]:
    """Put detected chessboard corners into the canonical order.

    The order is fixed by the physical board wherever the image allows it:

    1. **handedness**: rows and columns are read so that (column direction) x (row direction)
       points into the image, as for a board seen from its printed side; a mirrored detection
       is un-mirrored.
    2. **colour cue**: the first cell (between corners 0, 1, cols, cols+1) is dark. When
       ``cols + rows`` is odd, a 180° turn maps the first cell onto a cell of the other colour,
       so this picks one order from the board itself, identically in both cameras.
    3. **position**: when the colours cannot tell (``cols + rows`` even, or no image), the first
       corner is the one nearest the image's top-left.

    Args:
        corners: ``(rows*cols, 2)`` px, row-major as OpenCV returns them (``cols`` per row).
        gray: ``(H, W)`` uint8 image for the colour cue, or None.
        cols, rows: inner corners.
    Returns:
        ``(corners (rows*cols, 2) px in canonical order, note)``; note is "" or says what changed
        (``mirrored``, ``rotated_180``...).
    """
    grid = np.asarray(corners, dtype=np.float64).reshape(rows, cols, 2)
    notes = []
    a = (grid[:, -1] - grid[:, 0]).mean(axis=0)  # along a row (column index grows)
    b = (grid[-1, :] - grid[0, :]).mean(axis=0)  # down the columns (row index grows)
    if a[0] * b[1] - a[1] * b[0] < 0:
        grid = grid[:, ::-1]
        notes.append("mirrored")
    candidates = _grid_candidates(grid)
    if gray is not None:
        dark = []
        for _note, g in candidates:
            first = _cell_intensity(gray, g, 0, 0)
            right = _cell_intensity(gray, g, 0, 1)
            below = _cell_intensity(gray, g, 1, 0)
            dark.append(first < min(right, below))
        if any(dark) and not all(dark):
            candidates = [c for c, d in zip(candidates, dark, strict=True) if d]
    note, best = min(candidates, key=lambda c: float(np.hypot(*c[1][0, 0])))
    if note:
        notes.append(note)
    return best.reshape(-1, 2), "+".join(notes)


@dataclass(frozen=True)
class Detection:
    """Corners found in one image.

    Attributes:
        corners: ``(n, 2)`` float64 px (original image).
        ids: ``(n,)`` int corner indices into the board's object points.
        windows: ``(n,)`` int sub-pixel half-windows used, px.
        note: what the orientation step changed ("" if nothing).
    """

    corners: np.ndarray
    ids: np.ndarray
    windows: np.ndarray
    note: str = ""


def detect_board(
    gray: np.ndarray, board: BoardLike, options: CalibrateOptions = CalibrateOptions()
) -> Detection | None:
    """Find and refine the board's corners in one grayscale image.

    Args:
        gray: ``(H, W)`` uint8.
        board: the board.
    Returns:
        The :class:`Detection`, or None when the board is not found.
    """
    import cv2

    if isinstance(board, CharucoSpec):
        return _detect_charuco(gray, board, options)
    size = (board.cols, board.rows)
    # No CALIB_CB_FAST_CHECK: on boards that are present (the usual case) it only adds time.
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, size, flags=flags)
    if not found and options.fallback_sb:
        found, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found or corners is None or len(corners) != board.cols * board.rows:
        return None
    ordered, note = orient_chessboard(corners.reshape(-1, 2), gray, board.cols, board.rows)
    refined, win = refine_corners(gray, ordered.reshape(board.rows, board.cols, 2), options)
    return Detection(refined, np.arange(len(refined)), win, note)


def _detect_charuco(
    gray: np.ndarray, board: CharucoSpec, options: CalibrateOptions
) -> Detection | None:
    import cv2

    detector = cv2.aruco.CharucoDetector(board.cv_board())
    ch_corners, ch_ids, _, _ = detector.detectBoard(gray)
    if ch_ids is None or len(ch_ids) < 4:
        return None
    ids = ch_ids.reshape(-1).astype(int)
    pts = ch_corners.reshape(-1, 2).astype(np.float64)
    grid = np.full((board.rows * board.cols, 2), np.nan)
    grid[ids] = pts
    refined, win = refine_corners(gray, grid.reshape(board.rows, board.cols, 2), options)
    order = np.argsort(ids)
    ids = ids[order]
    return Detection(refined[ids], ids, win[ids], "")


def _detect_one(
    path: Path, board: BoardLike, options: CalibrateOptions
) -> tuple[tuple[int, int] | None, Detection | None, str]:
    import cv2

    gray = imread(path, cv2.IMREAD_GRAYSCALE)
    if gray is None or gray.size == 0:
        return None, None, "unreadable_image"
    det = detect_board(gray, board, options)
    return (gray.shape[1], gray.shape[0]), det, "" if det is not None else "board_not_found"


# --------------------------------------------------------------------------------------------
# Board size detection (no --board, no board.json)
# --------------------------------------------------------------------------------------------

_RING_SAMPLES = 32
_RING_RADII = (0.2, 0.3)  # x the local corner spacing: inside the four squares, clear of edges


def _ring_harmonics(gray: np.ndarray, pts: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """``(n, 3)``: odd and second-harmonic amplitudes of the intensity on rings around points,
    and the second harmonic's phase (rad).

    An inner chessboard corner (an X-junction) is point-symmetric: the ring profile repeats
    every 180°, so its odd harmonics vanish whatever the perspective, and its second harmonic
    carries the full square contrast. The corner of a square against the board's white margin
    (an L-junction, which a grower such as ``findChessboardCornersSB`` with ``CALIB_CB_LARGER``
    takes for one more row) has odd harmonics ~1.4x its second, which is half the contrast.
    Neighbouring inner corners have their dark squares swapped: second-harmonic phases
    differ by ~180°.

    Args:
        gray: ``(H, W)`` float32 image.
        pts: ``(n, 2)`` px; spacing: ``(n,)`` px, the corner spacing there (sets the radii).
    """
    import cv2

    th = 2.0 * np.pi * np.arange(_RING_SAMPLES) / _RING_SAMPLES
    prof = np.zeros((len(pts), _RING_SAMPLES), np.float32)
    for f in _RING_RADII:
        r = f * spacing[:, None]
        mx = (pts[:, :1] + r * np.cos(th)).astype(np.float32)
        my = (pts[:, 1:2] + r * np.sin(th)).astype(np.float32)
        prof += cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    spec = np.fft.rfft(prof, axis=1) * (2.0 / _RING_SAMPLES)
    mag = np.abs(spec)
    return np.c_[np.hypot(mag[:, 1], mag[:, 3]), mag[:, 2], np.angle(spec[:, 2])]


def _x_junctions(gray: np.ndarray, pts: np.ndarray, spacing: np.ndarray, ref: float) -> np.ndarray:
    # Point-symmetric (odd < half the 2nd harmonic) and with at least half the contrast of the
    # board's own corners (ref): an L-junction fails the first, plain margin or table the second.
    h = _ring_harmonics(gray, pts, spacing)
    return (h[:, 0] < 0.5 * h[:, 1]) & (h[:, 1] > 0.5 * ref)


def _grid_spacing(grid: np.ndarray) -> np.ndarray:
    """``(R, C)`` px: mean distance of each corner to its grid neighbours."""
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    s = np.zeros(grid.shape[:2])
    n = np.zeros(grid.shape[:2])
    s[:, :-1] += dx
    s[:, 1:] += dx
    s[:-1] += dy
    s[1:] += dy
    n[:, :-1] += 1
    n[:, 1:] += 1
    n[:-1] += 1
    n[1:] += 1
    return s / n


def _next_row(grid: np.ndarray) -> np.ndarray:
    """``(C, 2)`` px: the row after the last one, from a homography of the last three rows
    (local, so lens distortion over the whole board does not bend the prediction)."""
    import cv2

    rows, cols, _ = grid.shape
    k = min(3, rows)
    jj, ii = np.meshgrid(
        np.arange(cols, dtype=np.float64), np.arange(rows - k, rows, dtype=np.float64)
    )
    src = np.c_[jj.ravel(), ii.ravel()]
    H, _ = cv2.findHomography(src, grid[rows - k :].reshape(-1, 2), 0)
    new = np.c_[np.arange(cols, dtype=np.float64), np.full(cols, float(rows)), np.ones(cols)]
    p = new @ H.T
    return p[:, :2] / p[:, 2:]


def _densify(grid: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Insert the skipped corners of a grid grown with a step of two squares along an axis.

    On a real chessboard the second-harmonic phase flips from each corner to the next; a grid
    whose neighbours keep the same phase along an axis stepped over every other corner (the
    grower can lock onto that sub-lattice, itself made of X-junctions). The midpoints of
    consecutive lines are then added along that axis.
    """
    for axis in (0, 1):
        if grid.shape[axis] < 2:
            continue
        agree = np.cos(np.diff(phase, axis=axis)).mean()
        if agree > 0:
            g = np.moveaxis(grid, axis, 0)
            ph = np.moveaxis(phase, axis, 0)
            mids = 0.5 * (g[:-1] + g[1:])
            out = np.empty((2 * g.shape[0] - 1,) + g.shape[1:])
            out[0::2], out[1::2] = g, mids
            outp = np.empty((2 * g.shape[0] - 1,) + g.shape[1:2])
            outp[0::2], outp[1::2] = ph, ph[:-1] + np.pi
            grid, phase = np.moveaxis(out, 0, axis), np.moveaxis(outp, 0, axis)
    return grid


# The four sides of a grid as rotations that bring each to the bottom: (to_bottom, back).
_SIDES = {
    "bottom": (lambda g: g, lambda g: g),
    "top": (lambda g: g[::-1], lambda g: g[::-1]),
    "right": (lambda g: np.swapaxes(g, 0, 1), lambda g: np.swapaxes(g, 0, 1)),
    "left": (lambda g: np.swapaxes(g, 0, 1)[::-1], lambda g: np.swapaxes(g[::-1], 0, 1)),
}


def measure_board(gray: np.ndarray, max_side: int = 1280) -> tuple[tuple[int, int] | None, str]:
    """The inner-corner count of the one chessboard in a view, from the corner structure.

    ``findChessboardCornersSB`` with ``CALIB_CB_LARGER`` grows a grid of corners from a 4x4
    seed (on a copy downscaled to at most ``max_side`` px, else at full size); it may stop
    short or take the squares' outer corners against the white margin for one more row. The
    grid is then corrected side by side: a border line whose points are mostly not
    X-junctions (:func:`_ring_harmonics`) is dropped, and the line beyond a side, predicted
    by a local homography, is added while nearly all its points are X-junctions. A next line
    partly off the image with inner corners on the part in view means the board is cut (no
    measurement); one wholly off the image (the board's margin runs out of the view) leaves that
    side open: the size is then a lower bound, said in the note.

    Args:
        gray: ``(H, W)`` uint8.
    Returns:
        ``((cols, rows) with cols >= rows, note)``, note "" when every side was seen to end,
        else ``"at the image border (top, ...)"``; or ``(None, why)``.
    """
    import cv2

    h, w = gray.shape[:2]
    scale = min(1.0, max_side / max(h, w))
    flags = cv2.CALIB_CB_LARGER | cv2.CALIB_CB_NORMALIZE_IMAGE
    found = False
    # A 4x4 seed is found far more reliably than a 3x3 one (which also locks onto clutter);
    # 3x3 only for boards smaller than that.
    for s, seed in dict.fromkeys(((scale, (4, 4)), (1.0, (4, 4)), (1.0, (3, 3)))):
        img = gray if s == 1.0 else cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        found, corners, meta = cv2.findChessboardCornersSBWithMeta(img, seed, flags)
        if found and meta is not None and corners is not None:
            break
    if not found:
        return None, "no chessboard found"
    rows, cols = meta.shape[:2]
    grid = corners.reshape(rows, cols, 2).astype(np.float64)
    g32 = img.astype(np.float32)
    ih, iw = img.shape[:2]
    h0 = _ring_harmonics(g32, grid.reshape(-1, 2), _grid_spacing(grid).ravel())
    sym = h0[:, 0] < 0.5 * h0[:, 1]
    if sym.sum() < 4:
        return None, "no chessboard corners found"
    ref = float(np.median(h0[sym, 1]))
    grid = _densify(grid, h0[:, 2].reshape(rows, cols))

    def is_x(line: np.ndarray, spacing: np.ndarray) -> np.ndarray:
        return _x_junctions(g32, line, spacing, ref)

    # Drop border lines of the grown grid that are not inner corners (hysteresis: < 50 % X).
    for _ in range(rows + cols):
        dropped = False
        for to_b, back in _SIDES.values():
            g = to_b(grid)
            if g.shape[0] > 3 and g.shape[1] >= 3:
                sp = _grid_spacing(g)[-1]
                if is_x(g[-1], sp).mean() < 0.5:
                    grid = back(g[:-1])
                    dropped = True
        if not dropped:
            break
    if min(grid.shape[:2]) < 3:
        return None, "chessboard too small to measure"
    # Grow while the next line is inner corners (>= 80 % X), stop at the margin.
    open_sides: set[str] = set()
    for _ in range(64):
        grown = False
        for to_b, back in _SIDES.values():
            g = to_b(grid)
            nxt = _next_row(g)
            sp = np.linalg.norm(nxt - g[-1], axis=1)
            pad = max(_RING_RADII) * sp + 2.0
            inside = (
                (nxt[:, 0] - pad >= 0)
                & (nxt[:, 1] - pad >= 0)
                & (nxt[:, 0] + pad <= iw - 1)
                & (nxt[:, 1] + pad <= ih - 1)
            )
            ok = is_x(nxt, sp)
            if not inside.all():
                # Part of the next line is off the image: inner corners on the part still in
                # view mean the board goes on (cut); none in view leaves the side open.
                edges = {
                    "left": nxt[:, 0] - pad < 0,
                    "top": nxt[:, 1] - pad < 0,
                    "right": nxt[:, 0] + pad > iw - 1,
                    "bottom": nxt[:, 1] + pad > ih - 1,
                }
                where = ", ".join(e for e, out in edges.items() if out.any())
                if inside.any() and ok[inside].mean() >= 0.5:
                    return None, f"chessboard cut by the image border ({where})"
                open_sides.update(e for e, out in edges.items() if out.any())
                continue
            if ok.mean() >= 0.8:
                grid = back(np.concatenate([g, nxt[None]], axis=0))
                grown = True
        if not grown:
            break
    r, c = grid.shape[:2]
    order = ("left", "top", "right", "bottom")
    note = (
        f"at the image border ({', '.join(e for e in order if e in open_sides)})"
        if open_sides
        else ""
    )
    return (max(r, c), min(r, c)), note


def _contained(small: tuple[int, int], big: tuple[int, int]) -> bool:
    return small[0] <= big[0] and small[1] <= big[1]


@dataclass
class BoardSizeEstimate:
    """The chessboard size found in the calibration images (:func:`detect_board_size`).

    Attributes:
        board: the board, ``cols >= rows`` inner corners, with the given square size (mm).
        views_agreeing: probed views that measured exactly this size.
        views_partial: probed views that measured a part of it (a smaller grid); they do not
            contradict it.
        views_measured: probed views with any measurement.
        pairs_probed: pairs probed (an even spread of at most ``probe`` pairs).
        lower_bound: no view saw all four sides of the board end inside the image, so the
            board could be larger.
        views: probed view (``left/001.png``) -> what it measured (``"9x6"``, ``"9x6, at the
            image border (top)"``) or why nothing.
        pairs_confirmed: set by :func:`calibrate`: pairs in which the corner detector then
            found this board in both views (None before).
    """

    board: ChessboardSpec
    views_agreeing: int
    views_partial: int
    views_measured: int
    pairs_probed: int
    lower_bound: bool
    views: dict[str, str]
    pairs_confirmed: int | None = None

    def format(self) -> str:
        b = self.board
        text = (
            f"chessboard {b.cols}x{b.rows} inner corners detected ({b.square_mm:g} mm squares, "
            f"given): {self.views_agreeing} of {self.views_measured} measured views in "
            f"{self.pairs_probed} probed pairs agree"
        )
        if self.views_partial:
            text += f", {self.views_partial} saw part of it"
        if self.lower_bound:
            text += " (every view runs into the image border: a lower bound, check it)"
        if self.pairs_confirmed is not None:
            text += f"; found in both views of {self.pairs_confirmed} pairs"
        return text


def detect_board_size(
    directory: str | os.PathLike[str],
    square_mm: float,
    *,
    probe: int = 8,
    threads: int | None = None,
) -> BoardSizeEstimate:
    """Find a plain chessboard's inner-corner count from the images themselves, as MATLAB's
    Stereo Camera Calibrator does, so only the square size has to be given.

    Each view of an even spread of at most ``probe`` pairs is measured (:func:`measure_board`).
    The size measured most often by views that saw the board end on all four sides wins (by
    the views at the image border only when there are no others). A view measuring a grid that
    fits inside it saw part of the board and does not count against it; a view that saw a grid
    not fitting inside it contradicts it. More than a fifth of the views contradicting it, or a
    tie, is refused. Sizes are unordered: a 9x6 board turned by 90° in a view is still 9x6.

    Args:
        directory: the calibration folder (``left/``, ``right/``).
        square_mm: side of one square, mm (the images cannot tell the scale).
    Returns:
        The :class:`BoardSizeEstimate`.
    Raises:
        CalibrationError: no view measured, or the views disagree (the message lists the
            sizes and views, and asks for ``--board COLSxROWS``).
    """
    from collections import Counter

    import cv2

    root = Path(directory)
    ChessboardSpec(3, 3, square_mm)  # a bad square size fails before any image is read
    pairs, _ = pair_images(root)
    if not pairs:
        raise InputError(f"{root}: no image pairs to detect the board size from")
    n = max(1, min(int(probe), len(pairs)))
    idx = np.unique(np.round(np.linspace(0, len(pairs) - 1, n)).astype(int))
    picks = [pairs[i] for i in idx]
    views = [
        (f"{side}/{p.name}", p) for _, lp, rp in picks for side, p in (("left", lp), ("right", rp))
    ]

    def one(path: Path) -> tuple[tuple[int, int] | None, str]:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None or gray.size == 0:
            return None, "unreadable image"
        return measure_board(gray)

    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with ThreadPoolExecutor(max_workers=threads or os.cpu_count() or 1) as pool:
            measured = list(pool.map(one, [p for _, p in views]))
    finally:
        cv2.setNumThreads(old)
    text: dict[str, str] = {}
    closed: list[tuple[str, tuple[int, int]]] = []
    bounded: list[tuple[str, tuple[int, int]]] = []
    for (name, _), (size, note) in zip(views, measured, strict=True):
        if size is None:
            text[name] = note
            continue
        text[name] = f"{size[0]}x{size[1]}" + (f", {note}" if note else "")
        (bounded if note else closed).append((name, size))
    if not closed and not bounded:
        why = sorted(set(text.values()))
        raise CalibrationError(
            f"{root}: could not measure the chessboard in any of {len(views)} probed views "
            f"({'; '.join(why)}); give its inner corners with --board COLSxROWS"
        )
    voters = closed or bounded
    # Most views first, then the larger grid (deterministic on ties of count and area).
    tally = sorted(
        Counter(sz for _, sz in voters).items(),
        key=lambda kv: (-kv[1], -kv[0][0] * kv[0][1], kv[0]),
    )
    best, _ = tally[0]
    everyone = closed + bounded
    agree = [nm for nm, sz in everyone if sz == best]
    partial = [nm for nm, sz in everyone if sz != best and _contained(sz, best)]
    against = [(nm, sz) for nm, sz in everyone if not _contained(sz, best)]
    tie = len(tally) > 1 and tally[1][1] == tally[0][1] and not _contained(tally[1][0], best)
    if tie or len(against) > len(everyone) // 5:
        parts = []
        for size, k in Counter(sz for _, sz in everyone).most_common():
            names = [nm for nm, sz in everyone if sz == size]
            parts.append(
                f"{size[0]}x{size[1]} in {k} ({', '.join(names[:3])}{', ...' if k > 3 else ''})"
            )
        raise CalibrationError(
            f"{root}: the views disagree on the chessboard's inner-corner count: "
            f"{'; '.join(parts)} of {len(everyone)} measured views; give it with --board "
            "COLSxROWS (and check that every image shows the same, whole board)"
        )
    return BoardSizeEstimate(
        board=ChessboardSpec(best[0], best[1], square_mm),
        views_agreeing=len(agree),
        views_partial=len(partial),
        views_measured=len(everyone),
        pairs_probed=len(picks),
        lower_bound=not closed,
        views=text,
    )


# --------------------------------------------------------------------------------------------
# Robust rejection
# --------------------------------------------------------------------------------------------


def robust_threshold(errors: np.ndarray, k: float = 3.0, floor_ratio: float = 2.0) -> float:
    """Error above which a view is an outlier: ``max(median + k*1.4826*MAD, floor_ratio*median)``.

    The median and the MAD (scaled by 1.4826 to estimate a Gaussian sigma) are not moved by the
    outliers themselves, unlike mean + k*std, which one bad view inflates enough to hide itself.

    Args:
        errors: ``(n,)`` per-view RMS errors, px (NaN ignored).
    Returns:
        The threshold, px.
    """
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return math.inf
    med = float(np.median(e))
    mad = float(np.median(np.abs(e - med))) * 1.4826
    return max(med + k * mad, floor_ratio * med)


def _select_rejections(scores: Sequence[tuple[int, float, float]], budget: int) -> list[int]:
    # scores: (view index, error, threshold). Worst relative excess first, within the budget.
    over = [(e / thr, i) for i, e, thr in scores if e > thr]
    over.sort(key=lambda t: (-t[0], t[1]))
    return [i for _, i in over[: max(budget, 0)]]


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _mono(
    obj: list[np.ndarray],
    img: list[np.ndarray],
    size: tuple[int, int],
    flags: int,
    K0: np.ndarray | None = None,
    D0: np.ndarray | None = None,
) -> tuple[float, np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray], np.ndarray]:
    import cv2

    if K0 is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, D, rv, tv, _, _, per = cv2.calibrateCameraExtended(
        [o.astype(np.float32) for o in obj],
        [p.astype(np.float32).reshape(-1, 1, 2) for p in img],
        size,
        None if K0 is None else K0.copy(),
        None if D0 is None else D0.copy(),
        flags=flags,
        criteria=crit,
    )
    # OpenCV 5 may return up to 14 coefficients; keep the model's own (5, or 8 for rational)
    # so that every later call and the YAML agree on one model.
    n_coef = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
    D = D.reshape(-1)[:n_coef].copy()
    return float(rms), K, D, list(rv), list(tv), per.reshape(-1)


def _view_rms(
    obj: np.ndarray,
    img: np.ndarray,
    K: np.ndarray,
    D: np.ndarray,
    rvec: np.ndarray,
    tvec: np.ndarray,
) -> float:
    import cv2

    proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, D)
    d = proj.reshape(-1, 2) - img.reshape(-1, 2)
    return float(np.sqrt((d**2).sum(axis=1).mean()))


def _solve_pose(
    obj: np.ndarray, img: np.ndarray, K: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    ok, rvec, tvec = cv2.solvePnP(
        obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, D, flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok:  # pragma: no cover - iterative PnP on a full board does not fail in practice
        raise CalibrationError("solvePnP failed on a board view")
    return rvec, tvec


@dataclass
class _Pair:
    view: ViewResult
    obj: np.ndarray  # (n, 3) mm, corners seen in both views
    left: np.ndarray  # (n, 2) px
    right: np.ndarray  # (n, 2) px
    grid_right: np.ndarray | None  # (rows, cols, 2) full right grid for flip fixes (chessboard)


def calibrate(
    directory: str | os.PathLike[str],
    *,
    board: Any = None,
    square_mm: float | None = None,
    out: str | os.PathLike[str] | None = None,
    options: CalibrateOptions | Mapping[str, Any] | None = None,
) -> CalibrationResult:
    """Calibrate a stereo pair from board images in ``directory/left`` and ``directory/right``.

    Args:
        directory: folder with ``left/`` and ``right/`` images (PNG/JPEG, colour or grayscale).
        board: the board (see :func:`as_board`); None reads ``directory/board.json``, and
            without one detects a plain chessboard's inner-corner count from the images
            (:func:`detect_board_size`; ``result.board_estimate`` says what agreed).
        square_mm: side of one square, mm: needed when the board is detected (the images
            cannot tell the scale); with a ``board.json`` it overrides the file's.
        out: path of the ``stereo.yaml`` to write (the report goes beside it), or None to only
            return the result.
        options: :class:`CalibrateOptions` or a dict of overrides.
    Returns:
        The :class:`CalibrationResult`.
    Raises:
        InputError: missing folders, no images, mixed image sizes (the message names the files),
            no board, no board.json and no square size.
        CalibrationError: fewer usable pairs than ``options.min_pairs``, OpenCV fails, or the
            views disagree on the detected board size.
    """
    import cv2

    root = Path(directory)
    opts = (
        options
        if isinstance(options, CalibrateOptions)
        else CalibrateOptions.from_dict(options or {})
    )
    estimate: BoardSizeEstimate | None = None
    if board is None and (root / "board.json").is_file():
        spec = read_board_json(root / "board.json")
        if square_mm is not None:
            spec = replace(spec, square_mm=float(square_mm))
        source = "board.json"
    elif board is None:
        if square_mm is None:
            raise InputError(
                f"{root}: no board given and no board.json in the folder: the square size is "
                "required, it sets the scale (use --square MM; the inner-corner count is then "
                "detected from the images, or give it with --board COLSxROWS)"
            )
        if not root.is_dir():
            raise InputError(f"{root}: calibration folder not found")
        t_size = time.perf_counter()
        estimate = detect_board_size(root, float(square_mm), threads=opts.threads)
        board_size_s = time.perf_counter() - t_size
        spec = estimate.board
        source = "detected"
    else:
        spec = as_board(board)
        if square_mm is not None and float(square_mm) != spec.square_mm:
            raise ConfigError(
                f"square size given twice: {square_mm:g} mm and {spec.square_mm:g} mm in the board"
            )
        source = "given"

    timings: dict[str, float] = {} if estimate is None else {"board_size": board_size_s}
    t0 = time.perf_counter()
    pairs, skipped = pair_images(root)
    old_threads = cv2.getNumThreads()
    # One OpenCV thread per call: the detection pool supplies the parallelism, and OpenCV 5's
    # calibration sums per-view terms in a thread-dependent order unless single-threaded (its
    # docs say so), which would break byte-identical outputs.
    cv2.setNumThreads(1)
    try:
        detections = _detect_all(pairs, spec, opts, root)
        timings["detect"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        size, work, more_skipped = _collect(pairs, detections, spec, opts, root)
        skipped = sorted(skipped + more_skipped, key=lambda s: _sort_key(s.name))
        if estimate is not None:
            estimate.pairs_confirmed = len(work)
        result = _solve(work, size, spec, opts, root, skipped)
        timings["calibrate"] = time.perf_counter() - t1
    finally:
        cv2.setNumThreads(old_threads)
    result.timings_s = timings
    result.board_estimate = estimate
    result.calib.extras["board_source"] = (
        f"detected: {estimate.format()}" if estimate is not None else source
    )
    if out is not None:
        _write(result, Path(out))
    return result


def _detect_all(
    pairs: list[tuple[str, Path, Path]], spec: BoardLike, opts: CalibrateOptions, root: Path
) -> list[tuple[Any, Any]]:
    from ..progress import tqdm

    paths = [p for _, lp, rp in pairs for p in (lp, rp)]
    n_threads = opts.threads or os.cpu_count() or 1
    results: list[Any] = [None] * len(paths)
    with ThreadPoolExecutor(max_workers=n_threads) as pool:
        futures = {pool.submit(_detect_one, p, spec, opts): i for i, p in enumerate(paths)}
        bar = tqdm(
            total=len(paths),
            desc="detect corners",
            unit="img",
            file=sys.stderr,
            disable=not opts.progress or None,
        )
        try:
            from concurrent.futures import as_completed

            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                bar.update(1)
        finally:
            bar.close()
    return [(results[2 * i], results[2 * i + 1]) for i in range(len(pairs))]


def _collect(
    pairs: list[tuple[str, Path, Path]],
    detections: list[tuple[Any, Any]],
    spec: BoardLike,
    opts: CalibrateOptions,
    root: Path,
) -> tuple[tuple[int, int], list[_Pair], list[SkippedView]]:
    skipped: list[SkippedView] = []
    sizes: dict[tuple[int, int], list[str]] = {}
    for (_, lp, rp), (dl, dr) in zip(pairs, detections, strict=True):
        for side, p, d in (("left", lp, dl), ("right", rp, dr)):
            if d[0] is not None:
                sizes.setdefault(d[0], []).append(f"{side}/{p.name}")
    if len(sizes) > 1:
        parts = [
            f"{w}x{h} ({', '.join(files[:3])}{', ...' if len(files) > 3 else ''})"
            for (w, h), files in sorted(sizes.items(), key=lambda kv: -len(kv[1]))
        ]
        raise InputError(f"{root}: mixed image sizes: {' vs '.join(parts)}")
    if not sizes:
        raise CalibrationError(f"{root}: no readable image pairs (of {len(pairs)} pairs)")
    size = next(iter(sizes))
    objp = spec.object_points()
    work: list[_Pair] = []
    for (name, lp, rp), (dl, dr) in zip(pairs, detections, strict=True):
        bad = [
            (f"{r}_{side}", f"{side}/{p.name}")
            for side, p, (_, _, r) in (("left", lp, dl), ("right", rp, dr))
            if r
        ]
        if bad:
            skipped.append(SkippedView(name, "+".join(b[0] for b in bad), tuple(b[1] for b in bad)))
            continue
        det_l, det_r = dl[1], dr[1]
        common = np.intersect1d(det_l.ids, det_r.ids)
        min_corners = opts.charuco_min_corners if isinstance(spec, CharucoSpec) else len(objp)
        if len(common) < min_corners:
            skipped.append(
                SkippedView(
                    name,
                    f"too_few_common_corners ({len(common)} < {min_corners})",
                    (f"left/{lp.name}", f"right/{rp.name}"),
                )
            )
            continue
        il = np.searchsorted(det_l.ids, common)
        ir = np.searchsorted(det_r.ids, common)
        view = ViewResult(
            name=name,
            left=lp,
            right=rp,
            n_corners=len(common),
            window_px=(float(np.median(det_l.windows[il])), float(np.median(det_r.windows[ir]))),
        )
        grid_r = (
            det_r.corners.reshape(spec.rows, spec.cols, 2)
            if isinstance(spec, ChessboardSpec)
            else None
        )
        work.append(_Pair(view, objp[common], det_l.corners[il], det_r.corners[ir], grid_r))
    return size, work, skipped


def _check_min(
    work: list[_Pair], opts: CalibrateOptions, root: Path, skipped: list[SkippedView], stage: str
) -> None:
    n = sum(1 for w in work if w.view.used)
    if n < opts.min_pairs:
        rejected = [w.view for w in work if not w.view.used]
        detail = []
        if skipped:
            detail.append(
                f"{len(skipped)} skipped: "
                + ", ".join(f"{s.name} ({s.reason})" for s in skipped[:6])
                + (" ..." if len(skipped) > 6 else "")
            )
        if rejected:
            detail.append(
                f"{len(rejected)} rejected: "
                + ", ".join(f"{v.name} ({v.reason})" for v in rejected[:6])
            )
        raise CalibrationError(
            f"{root}: only {n} usable pairs {stage}, need at least {opts.min_pairs}"
            + (f" ({'; '.join(detail)})" if detail else "")
        )


def _solve(
    work: list[_Pair],
    size: tuple[int, int],
    spec: BoardLike,
    opts: CalibrateOptions,
    root: Path,
    skipped: list[SkippedView],
) -> CalibrationResult:
    import cv2

    flags = opts.calib_flags()
    budget = int(math.floor(opts.reject_max_fraction * len(work)))
    _check_min(work, opts, root, skipped, "with a detected board")

    def active() -> list[_Pair]:
        return [w for w in work if w.view.used]

    def fit_mono() -> tuple[Any, ...]:
        cur = active()
        obj = [w.obj for w in cur]
        rl, K1, D1, rvl, _, el = _mono(obj, [w.left for w in cur], size, flags)
        rr, K2, D2, rvr, _, er = _mono(obj, [w.right for w in cur], size, flags)
        for w, a, b in zip(cur, el, er, strict=True):
            w.view.error_left, w.view.error_right = float(a), float(b)
        return cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er

    # Stage 1: per-camera calibration; pose consistency (flip fix) until every pair agrees.
    cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er = fit_mono()
    for _ in range(3):
        if not _fix_orientation(cur, spec, opts, K2, D2, rvl, rvr):
            break
        _check_min(work, opts, root, skipped, "after the pose-consistency check")
        cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er = fit_mono()

    # Robust rejection on the per-camera errors, with a refit after each round.
    for _ in range(opts.reject_rounds):
        thr_l = robust_threshold(el, opts.reject_k, opts.reject_floor_ratio)
        thr_r = robust_threshold(er, opts.reject_k, opts.reject_floor_ratio)
        # A pair is as bad as its worse camera, measured against that camera's threshold.
        scores = [
            (i, max(a / thr_l, b / thr_r), 1.0) for i, (a, b) in enumerate(zip(el, er, strict=True))
        ]
        idx = _select_rejections(scores, budget)
        if not idx:
            break
        for i in idx:
            side, e, t = (
                ("left", el[i], thr_l)
                if el[i] / thr_l >= er[i] / thr_r
                else ("right", er[i], thr_r)
            )
            cur[i].view.used = False
            cur[
                i
            ].view.reason = f"{side} error {e:.3f} px > {t:.3f} px (median + {opts.reject_k:g} MAD)"
        budget -= len(idx)
        _check_min(work, opts, root, skipped, "after rejecting outlier views")
        cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er = fit_mono()

    # Stage 2: stereo calibration with intrinsics fixed, the same rejection on its errors.
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for round_ in range(opts.reject_rounds + 1):
        obj = [w.obj.astype(np.float32) for w in cur]
        L = [w.left.astype(np.float32).reshape(-1, 1, 2) for w in cur]
        Rt = [w.right.astype(np.float32).reshape(-1, 1, 2) for w in cur]
        rs, _, _, _, _, R, T, E, F, rvs, tvs, pv = cv2.stereoCalibrateExtended(
            obj,
            L,
            Rt,
            K1,
            D1,
            K2,
            D2,
            size,
            None,
            None,
            # The model flags too: without CALIB_RATIONAL_MODEL, OpenCV ignores k4..k6 here.
            flags=flags | cv2.CALIB_FIX_INTRINSIC,
            criteria=crit,
        )
        pv = pv.reshape(-1, 2)
        for w, e in zip(cur, pv, strict=True):
            w.view.error_stereo = e.astype(np.float64).copy()
        es = np.sqrt((pv**2).mean(axis=1))
        thr = robust_threshold(es, opts.reject_k, opts.reject_floor_ratio)
        idx = _select_rejections([(i, float(e), thr) for i, e in enumerate(es)], budget)
        if not idx or round_ == opts.reject_rounds:
            break
        for i in idx:
            cur[i].view.used = False
            cur[
                i
            ].view.reason = (
                f"stereo error {es[i]:.3f} px > {thr:.3f} px (median + {opts.reject_k:g} MAD)"
            )
        budget -= len(idx)
        _check_min(work, opts, root, skipped, "after rejecting outlier views")
        cur, rl, K1, D1, rvl, el, rr, K2, D2, rvr, er = fit_mono()

    # Stage 3: optional joint refinement of everything, started from the staged solution.
    if opts.refine:
        rs, K1, D1, K2, D2, R, T, E, F, rvs, tvs, pv = cv2.stereoCalibrateExtended(
            obj,
            L,
            Rt,
            K1.copy(),
            D1.copy(),
            K2.copy(),
            D2.copy(),
            size,
            R.copy(),
            T.copy(),
            flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS,
            criteria=crit,
        )
        pv = pv.reshape(-1, 2)
        for w, e in zip(cur, pv, strict=True):
            w.view.error_stereo = e.astype(np.float64).copy()
        # Per-camera errors with the refined intrinsics (each camera's own best board pose).
        sq_l, sq_r, n_pts = 0.0, 0.0, 0
        for w in cur:
            pl = _solve_pose(w.obj, w.left, K1, D1)
            pr = _solve_pose(w.obj, w.right, K2, D2)
            w.view.error_left = _view_rms(w.obj, w.left, K1, D1, *pl)
            w.view.error_right = _view_rms(w.obj, w.right, K2, D2, *pr)
            sq_l += w.view.error_left**2 * len(w.obj)
            sq_r += w.view.error_right**2 * len(w.obj)
            n_pts += len(w.obj)
        rl, rr = math.sqrt(sq_l / n_pts), math.sqrt(sq_r / n_pts)

    n_coef = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
    D1, D2 = D1.reshape(-1)[:n_coef].copy(), D2.reshape(-1)[:n_coef].copy()
    R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(
        # No CALIB_ZERO_DISPARITY: a close-range, toed-in rig (the bench: 300 mm, f ~ 2400 px)
        # has ~750 px of disparity at the working distance, and forcing equal principal points
        # would push the scene out of one rectified image. Free principal points keep it in view.
        K1,
        D1,
        K2,
        D2,
        size,
        R,
        T,
        flags=0,
        alpha=0,
    )
    poses = np.zeros((len(cur), 4, 4))
    for i, (rv, tv) in enumerate(zip(rvs, tvs, strict=True)):
        poses[i, :3, :3] = _rodrigues(rv)
        poses[i, :3, 3] = np.asarray(tv).reshape(3)
        poses[i, 3, 3] = 1.0
    used = [w.view for w in cur]
    rejected = [w.view for w in work if not w.view.used]
    extras: dict[str, Any] = {
        "E": E,
        "F": F,
        "R1": R1,
        "R2": R2,
        "P1": P1,
        "P2": P2,
        "Q": Q,
        "roi_left": np.asarray(roi1, dtype=np.float64),
        "roi_right": np.asarray(roi2, dtype=np.float64),
        "rms_left": float(rl),
        "rms_right": float(rr),
        "rms_stereo": float(rs),
        "dist_model": opts.dist + ("+tangential" if opts.tangential else ""),
        "refined": int(opts.refine),
        "board": spec.to_dict(),
        "view_names": [v.name for v in used],
        "view_error_left": np.array([v.error_left for v in used]),
        "view_error_right": np.array([v.error_right for v in used]),
        "view_error_stereo": np.array([v.error_stereo for v in used]).reshape(-1, 2),
        "rejected_views": [v.name for v in rejected],
        "rejected_reasons": [v.reason for v in rejected],
        "skipped_views": [s.name for s in skipped],
        "skipped_reasons": [s.reason for s in skipped],
    }
    calib = StereoCalib(
        image_size=size, K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=np.asarray(T).reshape(3), extras=extras
    )
    corners = {w.view.name: (w.obj, w.left, w.right) for w in work}
    return CalibrationResult(
        calib=calib,
        rms_left=float(rl),
        rms_right=float(rr),
        rms_stereo=float(rs),
        views=[w.view for w in work],
        skipped=skipped,
        board=spec,
        options=opts,
        board_poses=poses,
        corners=corners,
    )


def _fix_orientation(
    cur: list[_Pair],
    spec: BoardLike,
    opts: CalibrateOptions,
    K2: np.ndarray,
    D2: np.ndarray,
    rvl: list[np.ndarray],
    rvr: list[np.ndarray],
) -> bool:
    """Make every pair's left and right corner orders agree; True if anything changed.

    With a rigid rig, ``R_rel = R_right_board @ R_left_board^T`` is the same for every pair. A
    pair whose right corners are in a rotated order shows up as a ``R_rel`` off by 180° (or 90°)
    from the consensus; its right grid is re-ordered to the symmetry that agrees, or the pair is
    rejected when none does. ChArUco ids make the order unique, so only chessboards are fixed.
    """
    n = len(cur)
    if n < 3:
        return False
    rel = [_rodrigues(r) @ _rodrigues(lv).T for lv, r in zip(rvl, rvr, strict=True)]
    tol = opts.pose_tolerance_deg
    agree = np.array(
        [[_rotation_angle_deg(rel[i], rel[j]) < tol for j in range(n)] for i in range(n)]
    )
    counts = agree.sum(axis=1)
    ref = int(np.argmax(counts))  # first of the largest agreeing group: deterministic
    if counts[ref] == n:
        return False
    changed = False
    Rl_ref = rel[ref]
    for i in np.flatnonzero(~agree[ref]):
        w = cur[i]
        fixed = False
        if w.grid_right is not None:
            for note, g in _grid_candidates(w.grid_right)[1:]:
                pts = g.reshape(-1, 2)
                rv, _ = _solve_pose(w.obj, pts, K2, D2)
                if _rotation_angle_deg(_rodrigues(rv) @ _rodrigues(rvl[i]).T, Rl_ref) < tol:
                    w.right = pts
                    w.grid_right = g
                    w.view.reordered = f"right {note} to match the left view"
                    fixed = True
                    break
        if not fixed:
            w.view.used = False
            w.view.reason = f"left->right rotation disagrees with the other pairs by > {tol:g}°"
        changed = True
    return changed


def _write(result: CalibrationResult, out: Path) -> None:
    save_stereo(out, result.calib)
    result.yaml_path = out
    if result.options.report:
        from .report import write_report

        t = time.perf_counter()
        result.report_files = write_report(result, out)
        result.timings_s["report"] = time.perf_counter() - t
