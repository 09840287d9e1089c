"""Pairing of left/right images and corner detection with a per-corner sub-pixel window."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import _visible as visible_name
from ..camera import imread
from ..errors import InputError
from .options import IMAGE_SUFFIXES, BoardLike, CalibrateOptions, CharucoSpec
from .results import SkippedView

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
