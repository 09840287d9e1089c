"""What a calibration returns: per-view results, skipped views, the whole result."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..camera import StereoCalib
from .options import BoardLike, CalibrateOptions

if TYPE_CHECKING:
    from .board_size import BoardSizeEstimate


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
