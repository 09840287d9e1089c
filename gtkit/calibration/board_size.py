"""Inner-corner count of a plain chessboard measured from the images (no --board, no board.json)."""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CalibrationError, InputError
from .detection import pair_images
from .options import ChessboardSpec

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
    seeded = _seed_grid(gray, max_side)
    if seeded is None:
        return None, "no chessboard found"
    img, grid = seeded
    rows, cols = grid.shape[:2]
    g32 = img.astype(np.float32)
    h0 = _ring_harmonics(g32, grid.reshape(-1, 2), _grid_spacing(grid).ravel())
    sym = h0[:, 0] < 0.5 * h0[:, 1]
    if sym.sum() < 4:
        return None, "no chessboard corners found"
    ref = float(np.median(h0[sym, 1]))
    grid = _densify(grid, h0[:, 2].reshape(rows, cols))

    def is_x(line: np.ndarray, spacing: np.ndarray) -> np.ndarray:
        return _x_junctions(g32, line, spacing, ref)

    grid = _drop_outer_lines(grid, is_x)
    if min(grid.shape[:2]) < 3:
        return None, "chessboard too small to measure"
    grown = _grow_to_margin(grid, is_x, img.shape[:2])
    if isinstance(grown, str):
        return None, grown
    grid, open_sides = grown
    r, c = grid.shape[:2]
    order = ("left", "top", "right", "bottom")
    note = (
        f"at the image border ({', '.join(e for e in order if e in open_sides)})"
        if open_sides
        else ""
    )
    return (max(r, c), min(r, c)), note


def _seed_grid(gray: np.ndarray, max_side: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The grid ``findChessboardCornersSB`` grows, ``(rows, cols, 2)`` px of the image it was
    found in (returned too: downscaled to ``max_side`` px, or full size), or None."""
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
        return None
    rows, cols = meta.shape[:2]
    return img, corners.reshape(rows, cols, 2).astype(np.float64)


def _drop_outer_lines(grid: np.ndarray, is_x: Callable[..., np.ndarray]) -> np.ndarray:
    """Drop border lines of the grown grid that are not inner corners (hysteresis: < 50 % X)."""
    rows, cols = grid.shape[:2]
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
    return grid


def _grow_to_margin(
    grid: np.ndarray, is_x: Callable[..., np.ndarray], shape: tuple[int, int]
) -> tuple[np.ndarray, set[str]] | str:
    """Grow while the next line is inner corners (>= 80 % X), stop at the margin.

    Returns ``(grid, sides left open at the image border)``, or why the board cannot be
    measured (cut by the image border).
    """
    ih, iw = shape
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
                    return f"chessboard cut by the image border ({where})"
                open_sides.update(e for e, out in edges.items() if out.any())
                continue
            if ok.mean() >= 0.8:
                grid = back(np.concatenate([g, nxt[None]], axis=0))
                grown = True
        if not grown:
            break
    return grid, open_sides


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
    num_threads: int | None = None,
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

    measured = _measure_views([p for _, p in views], num_threads)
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
        raise _disagreement(root, everyone)
    return BoardSizeEstimate(
        board=ChessboardSpec(best[0], best[1], square_mm),
        views_agreeing=len(agree),
        views_partial=len(partial),
        views_measured=len(everyone),
        pairs_probed=len(picks),
        lower_bound=not closed,
        views=text,
    )


def _measure_views(
    paths: list[Path], num_threads: int | None
) -> list[tuple[tuple[int, int] | None, str]]:
    """:func:`measure_board` of each image, in a thread pool (OpenCV single-threaded inside)."""
    import cv2

    def one(path: Path) -> tuple[tuple[int, int] | None, str]:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None or gray.size == 0:
            return None, "unreadable image"
        return measure_board(gray)

    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with ThreadPoolExecutor(max_workers=num_threads or os.cpu_count() or 1) as pool:
            return list(pool.map(one, paths))
    finally:
        cv2.setNumThreads(old)


def _disagreement(root: Path, everyone: list[tuple[str, tuple[int, int]]]) -> CalibrationError:
    """The error listing each measured size with (up to three of) its views."""
    from collections import Counter

    parts = []
    for size, k in Counter(sz for _, sz in everyone).most_common():
        names = [nm for nm, sz in everyone if sz == size]
        parts.append(
            f"{size[0]}x{size[1]} in {k} ({', '.join(names[:3])}{', ...' if k > 3 else ''})"
        )
    return CalibrationError(
        f"{root}: the views disagree on the chessboard's inner-corner count: "
        f"{'; '.join(parts)} of {len(everyone)} measured views; give it with --board "
        "COLSxROWS (and check that every image shows the same, whole board)"
    )
