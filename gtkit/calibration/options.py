"""Boards (chessboard, ChArUco) and the options of :func:`gtkit.calibration.calibrate`."""

from __future__ import annotations

import numbers
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import from_mapping, load_config_file, section_of
from ..errors import ConfigError, InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")

# Distortion models: name -> (OpenCV flags without tangential handling, number of coefficients).
_DIST_MODELS = ("k1", "k1k2", "k1k2k3", "rational")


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
        num_threads: worker threads for corner detection (None: all CPU cores; a config file
            may still say ``threads``).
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

    CONFIG_ALIASES = {"threads": "num_threads"}  # the old key, still read from files

    dist: str = "k1k2"
    tangential: bool = True
    refine: bool = False
    min_pairs: int = 6
    num_threads: int | None = None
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
        if self.num_threads is not None and (
            isinstance(self.num_threads, bool)
            or not isinstance(self.num_threads, numbers.Integral)
            or self.num_threads < 1
        ):
            raise ConfigError(f"num_threads must be an integer >= 1, got {self.num_threads!r}")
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
        """Defaults overridden by ``data`` (a dict, or a TOML file's top level or its
        ``[calibrate]`` table; other tables beside ``[calibrate]`` are left to their stages).

        Raises:
            ConfigError: one line naming ``source``, the section and the key: an unknown key, a
                value of the wrong type (``min_pairs = "six"``, ``tangential = "no"``) or one out
                of range.
        """
        mapping, where = section_of(dict(data), "calibrate", source)
        # The board is not an option: `gtkit run` files keep it in [calibrate] (`calibrate()`
        # takes it as an argument, the CLI reads it from there).
        mapping.pop("board", None)
        return from_mapping(cls, mapping, where)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> CalibrateOptions:
        """Read options from a TOML file (top level or a ``[calibrate]`` table).

        Raises:
            ConfigError: the file is missing, not TOML, or holds a bad option (see
                :meth:`from_dict`); the message names the file.
        """
        return cls.from_dict(load_config_file(path), source=str(Path(path)))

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
