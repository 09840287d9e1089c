"""Chessboard calibration sets: board poses, the board renderer, image writing."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import CalibrationError, ConfigError, InputError
from ...io import atomic_path, write_json_atomic
from ..rig import BenchRig
from .layers import _blur, _blur_radius
from .optics import (
    _PAD,
    _TABLE_CACHE,
    _VIEW_CACHE,
    _add_noise,
    _irradiance_from,
    _lattice,
    _make_table,
    _noise_sigma,
    _rig_key,
    _scene_rng,
    _views,
)
from .params import BoardSpec, RenderStyle


@dataclass(frozen=True)
class BoardPoseRange:
    """Where :func:`board_poses` may put the board.

    Attributes:
        distance_mm: range of the board centre's depth in the left camera frame, mm.
        max_tilt_deg: largest tilt of the board's normal away from the left optical axis, deg.
        max_roll_deg: largest in-plane rotation, deg (kept below 45 so the detector's corner
            order stays unambiguous between the two views).
        margin_px: the whole card (border included) stays this far inside both images, px.
    """

    distance_mm: tuple[float, float] = (250.0, 350.0)
    max_tilt_deg: float = 35.0
    max_roll_deg: float = 25.0
    margin_px: float = 6.0


def _card_outline(board: BoardSpec, n: int = 16) -> np.ndarray:
    """Perimeter points of the printed card in the board frame, ``(4 n, 3)`` mm."""
    s, b = board.square_mm, board.border_mm
    x0, y0 = -s - b, -s - b
    x1, y1 = board.cols * s + b, board.rows * s + b
    t = np.linspace(0, 1, n, endpoint=False)
    edges = [
        np.c_[x0 + (x1 - x0) * t, np.full(n, y0)],
        np.c_[np.full(n, x1), y0 + (y1 - y0) * t],
        np.c_[x1 - (x1 - x0) * t, np.full(n, y1)],
        np.c_[np.full(n, x0), y1 - (y1 - y0) * t],
    ]
    e = np.concatenate(edges)
    return np.c_[e, np.zeros(len(e))]


def _rotvec(axis: np.ndarray, angle: float) -> np.ndarray:
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) * angle)
    return R


def board_poses(
    rig: BenchRig,
    n_pairs: int = 18,
    seed: int = 0,
    board: BoardSpec | None = None,
    poses: BoardPoseRange | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Varied, fully visible chessboard poses for a stereo calibration set.

    Board centres are spread over the shared field of view (a shuffled 3 x 3 grid of targets,
    then jitter) and over the depth range; tilts are 80-100 % of ``max_tilt_deg`` about
    in-plane axes cycling through four directions; each pose is kept only if the whole card
    lies inside both images (otherwise the target moves toward the middle, and after many
    tries the tilt eases and the board steps back).

    Returns:
        ``n_pairs`` tuples ``(R (3, 3), t (3,) mm)`` with ``X_left = R @ X_board + t``
        (board frame: origin at the first inner corner, x along ``cols``, z away from the
        cameras).
    Raises:
        CalibrationError: the board cannot be placed fully inside both views.
    """
    board = board or BoardSpec()
    poses = poses or BoardPoseRange()
    c = rig.calib
    w, h = c.image_size
    rng = _scene_rng(seed, 0xB0A7D)
    outline = _card_outline(board)
    centre_local = np.array(
        [(board.cols - 1) * board.square_mm / 2, (board.rows - 1) * board.square_mm / 2, 0.0]
    )
    # The middle of the shared view at depth Z: halfway between the two principal rays.
    c_r = -c.R.T @ c.T
    a_r = c.R.T @ np.array([0.0, 0.0, 1.0])

    def mid(z: float) -> np.ndarray:
        lam = (z - c_r[2]) / a_r[2]
        return 0.5 * (np.array([0.0, 0.0, z]) + c_r + lam * a_r)

    cells = [(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)]
    out: list[tuple[np.ndarray, np.ndarray]] = []
    lo, hi = poses.distance_mm
    order = rng.permutation(n_pairs)
    for k in range(n_pairs):
        if k % len(cells) == 0:
            cell_order = rng.permutation(len(cells))
        ci, cj = cells[cell_order[k % len(cells)]]
        # The shared view widens with distance: image corners are reached from far away,
        # the middle from close up, so depth follows the target's distance from the centre.
        reach_rank = (abs(ci) + abs(cj)) / 2.0
        z = lo + (hi - lo) * float(
            np.clip(0.5 * reach_rank + 0.5 * (order[k] + rng.uniform(0.2, 0.8)) / n_pairs, 0, 1)
        )
        # Steep tilts about axes that cycle through four directions: with a long lens (a
        # ~24 deg field of view) perspective is all that separates the principal point from
        # a rotation, so every view should carry as much of it as the range allows.
        tilt = math.radians(poses.max_tilt_deg) * rng.uniform(0.8, 1.0)
        phi = 0.5 * np.pi * (k % 4) + rng.normal(0.0, 0.2)
        roll = math.radians(rng.uniform(-poses.max_roll_deg, poses.max_roll_deg))
        shrink = 1.0
        for attempt in range(400):
            if attempt and attempt % 40 == 0:
                # This pose does not fit here (the shared view narrows toward the cameras):
                # ease the tilt and roll and step back a little.
                tilt *= 0.85
                roll *= 0.7
                z = min(z + 4.0, hi)
            R = _rotvec(np.array([math.cos(phi), math.sin(phi), 0.0]), tilt) @ _rotvec(
                np.array([0.0, 0.0, 1.0]), roll
            )
            reach = 0.5 * z * np.array([w / c.K1[0, 0], h / c.K1[1, 1]])
            target = mid(z) + shrink * np.array([ci * reach[0], cj * reach[1], 0.0]) * 0.8
            target[:2] += rng.normal(0, 0.04, 2) * reach * shrink
            t = target - R @ centre_local
            pts = outline @ R.T + t
            if _card_in_view(c, pts, (w, h), poses.margin_px):
                out.append((R, t))
                break
            shrink *= 0.97
        else:
            raise CalibrationError(
                f"cannot fit the {board.cols}x{board.rows} board of {board.square_mm} mm squares "
                f"inside both views at {z:.0f} mm (use a smaller board or larger distances)"
            )
    return out


def _card_in_view(calib: Any, pts: np.ndarray, size: tuple[int, int], margin: float) -> bool:
    """Whether the card outline ``pts`` ``(N, 3)`` mm (left camera frame) is in front of both
    cameras and at least ``margin`` px inside both images of ``size`` ``(w, h)`` px."""
    w, h = size
    ok = bool((pts[:, 2] > 1.0).all())
    for which in ("left", "right"):
        if not ok:
            break
        uv = calib.project(pts, which)
        m = margin
        ok = bool(
            (
                (uv[:, 0] >= m)
                & (uv[:, 0] <= w - 1 - m)
                & (uv[:, 1] >= m)
                & (uv[:, 1] <= h - 1 - m)
            ).all()
        )
    return ok


def _board_albedo(
    X: np.ndarray, Y: np.ndarray, board: BoardSpec, black: float, white: float
) -> np.ndarray:
    """Albedo of the card at board coordinates (mm); NaN off the card."""
    s, b = board.square_mm, board.border_mm
    on_card = (X >= -s - b) & (X <= board.cols * s + b) & (Y >= -s - b) & (Y <= board.rows * s + b)
    i, j = np.floor(X / s), np.floor(Y / s)
    in_squares = (i >= -1) & (i <= board.cols - 1) & (j >= -1) & (j <= board.rows - 1)
    # Square (-1, -1), the corner before the first inner corner, is black.
    is_black = in_squares & ((i + j) % 2 == 0)
    alb = np.where(is_black, black, white)
    return np.where(on_card, alb, np.nan)


def render_board_view(
    rig: BenchRig,
    which: str,
    R: np.ndarray,
    t: np.ndarray,
    seed: int,
    board: BoardSpec | None = None,
    style: RenderStyle | None = None,
    *,
    black: float = 0.06,
    white: float = 0.85,
) -> np.ndarray:
    """One grayscale calibration image of the board at pose ``(R, t)`` (left camera frame).

    Every pixel's ray (exact distorted model) is intersected with the board plane; pixels
    whose footprint may meet a square edge or the card's outline are supersampled
    (``style.supersamples`` sub-pixel rays), the rest take the value at the pixel centre.
    Then the bench lamp (on the tilted card) and vignetting, blur and sensor noise.

    Args:
        which: "left" or "right".
        R, t: ``X_left = R @ X_board + t`` (see :func:`board_poses`), mm.
        seed: seeds the noise.
        black, white: albedos of the printed squares and the card.
    Returns:
        ``(H, W)`` uint8 image.
    """

    board = board or BoardSpec()
    style = style or RenderStyle()
    rk = _rig_key(rig)
    views = _VIEW_CACHE.get(rk, lambda: _views(rig))
    tables = _TABLE_CACHE.get((rk, style), lambda: [_make_table(v, style) for v in views])
    ci = {"left": 0, "right": 1}[which]
    view, table = views[ci], tables[ci]
    _, _, R_cl, t_cl = rig.calib.camera(which)
    R_cb, t_cb = R_cl @ R, R_cl @ t + t_cl  # board -> this camera
    nrm = R_cb[:, 2]
    ex, ey = R_cb[:, 0], R_cb[:, 1]
    w, h = view.size

    img = table.gray.copy()
    # Only the card's bounding box (plus blur margin) needs ray casting.
    uv = rig.calib.project(_card_outline(board, 64) @ R.T + t, which)
    m = _blur_radius(style.blur_sigma_px) + 3
    x0, x1 = max(int(np.floor(uv[:, 0].min())) - m, 0), min(int(np.ceil(uv[:, 0].max())) + m + 1, w)
    y0, y1 = max(int(np.floor(uv[:, 1].min())) - m, 0), min(int(np.ceil(uv[:, 1].max())) + m + 1, h)
    if x1 > x0 and y1 > y0:

        def board_xy(xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            den = nrm[0] * xn + nrm[1] * yn + nrm[2]
            lam = (nrm @ t_cb) / den
            px, py, pz = lam * xn - t_cb[0], lam * yn - t_cb[1], lam - t_cb[2]
            return px * ex[0] + py * ex[1] + pz * ex[2], px * ey[0] + py * ey[1] + pz * ey[2], lam

        xn = view.norm[_PAD + y0 : _PAD + y1, _PAD + x0 : _PAD + x1]
        X, Y, lam = board_xy(xn[..., 0], xn[..., 1])
        alb = _board_albedo(X, Y, board, black, white)
        edge = _edge_pixels(X, Y, lam, board)

        cover = np.where(np.isnan(alb), 0.0, 1.0)
        mean_alb = np.nan_to_num(alb)
        ev, eu = np.nonzero(edge)
        if ev.size:
            lat = _lattice(style.supersamples)
            ns = len(lat)
            sub = view.norm_subpixel(eu + x0, ev + y0, lat).reshape(-1, 2)
            Xs, Ys, _ = board_xy(sub[:, 0], sub[:, 1])
            a = _board_albedo(Xs, Ys, board, black, white).reshape(-1, ns)
            cnt = (~np.isnan(a)).sum(axis=1)
            cover[ev, eu] = cnt / ns
            mean_alb[ev, eu] = np.where(cnt > 0, np.nansum(a, axis=1) / np.maximum(cnt, 1), 0.0)

        e = _card_irradiance(rig, R, R_cl, t_cl, (lam * xn[..., 0], lam * xn[..., 1], lam), style)
        card = style.white_dn * mean_alb * e
        img[y0:y1, x0:x1] = cover * card + (1.0 - cover) * img[y0:y1, x0:x1]
    img *= table.vignette
    img = _blur(img, style.blur_sigma_px)
    noise_seed = int(_scene_rng(seed, 0xCA1 + ci).integers(0, 2**31 - 1))
    return _add_noise(img, _noise_sigma(img, style), noise_seed, 1.0)


def _edge_pixels(X: np.ndarray, Y: np.ndarray, lam: np.ndarray, board: BoardSpec) -> np.ndarray:
    """Pixels a square edge or the card's outline may cross, ``(h, w)`` bool, from the board
    coordinates ``X, Y`` (mm) of the pixel centres and their ray depth ``lam``."""
    s, b = board.square_mm, board.border_mm
    xlo, xhi = -s - b, board.cols * s + b
    ylo, yhi = -s - b, board.rows * s + b
    # Footprint of a pixel on the board (mm): the sum of the neighbour steps is a safe
    # bound for "an edge may cross this pixel" (the pixel spans half of it each way).
    fx = np.abs(np.gradient(X, axis=1)) + np.abs(np.gradient(X, axis=0))
    fy = np.abs(np.gradient(Y, axis=1)) + np.abs(np.gradient(Y, axis=0))
    dx = np.minimum(np.abs(X - s * np.round(X / s)), np.minimum(np.abs(X - xlo), np.abs(X - xhi)))
    dy = np.minimum(np.abs(Y - s * np.round(Y / s)), np.minimum(np.abs(Y - ylo), np.abs(Y - yhi)))
    near_card = (
        (X >= xlo - 2 * fx) & (X <= xhi + 2 * fx) & (Y >= ylo - 2 * fy) & (Y <= yhi + 2 * fy)
    )
    return near_card & ((dx < fx) | (dy < fy)) & (lam > 0)


def _card_irradiance(
    rig: BenchRig,
    R: np.ndarray,
    R_cl: np.ndarray,
    t_cl: np.ndarray,
    pc: tuple[np.ndarray, np.ndarray, np.ndarray],
    style: RenderStyle,
) -> np.ndarray:
    """Lamp irradiance on the card at the points ``pc`` (x, y, z arrays, mm, this camera's
    frame; ``R`` the board's rotation in the left camera frame, ``R_cl, t_cl`` left -> this)."""
    # Camera frame -> bench in one affine map, written out per component (a (N, 3) @ (3, 3)
    # matmul is far slower here).
    M = rig.bench_R.T @ R_cl.T
    off = -rig.bench_R.T @ (R_cl.T @ t_cl + rig.bench_t)
    pb = [M[i, 0] * pc[0] + M[i, 1] * pc[1] + M[i, 2] * pc[2] + off[i] for i in range(3)]
    n_b = rig.bench_R.T @ (-R[:, 2])  # the printed face looks at the cameras
    lamp = np.asarray(style.lamp_mm)
    dl = [lamp[i] - pb[i] for i in range(3)]
    r2 = dl[0] ** 2 + dl[1] ** 2 + dl[2] ** 2
    cos = (dl[0] * n_b[0] + dl[1] * n_b[1] + dl[2] * n_b[2]) / np.sqrt(r2)
    return _irradiance_from(cos, r2, style)


def write_image(
    path: str | os.PathLike[str],
    image: np.ndarray,
    *,
    jpeg_quality: int = 95,
    png_compression: int = 6,
) -> None:
    """Write an 8-bit image (``(H, W)`` gray or ``(H, W, 3)`` BGR) atomically; the suffix
    (``.png`` or ``.jpg``) picks the format.

    JPEG is written with 4:4:4 chroma: the default 4:2:0 halves the colour resolution and smears
    neighbouring 7 px red markers into one blob (measured: 4:4:4 at quality 95 keeps the
    centroid error at 0.04 px).
    """
    import cv2

    suffix = Path(path).suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        params = [
            cv2.IMWRITE_JPEG_QUALITY,
            int(jpeg_quality),
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
        ]
    elif suffix == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
    else:
        raise ConfigError(f"{path}: image format must be .png or .jpg")
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), image, params):
            raise InputError(f"{path}: could not write the image")


def write_png(path: str | os.PathLike[str], image: np.ndarray, compression: int = 6) -> None:
    """Write an 8-bit image as PNG, atomically (see :func:`write_image`)."""
    write_image(Path(path).with_suffix(".png"), image, png_compression=compression)


def render_calibration_set(
    rig: BenchRig,
    out_dir: str | os.PathLike[str],
    n_pairs: int = 18,
    seed: int = 0,
    board: BoardSpec | None = None,
    *,
    style: RenderStyle | None = None,
    poses: BoardPoseRange | None = None,
    progress: bool = True,
    image_format: str = "png",
    jpeg_quality: int = 95,
) -> list[str]:
    """Write a stereo chessboard calibration set.

    Writes ``out_dir/left/NNN.png`` and ``out_dir/right/NNN.png`` (grayscale 8-bit, identical
    names ``000.png``, ``001.png``, ...) and ``out_dir/board.json``
    (``{"cols", "rows", "square_mm"}``, inner corners).

    Args:
        rig: the true bench.
        out_dir: the ``calib`` folder of a recording.
        n_pairs: number of stereo pairs (>= 1; calibration wants >= 15).
        seed: seeds the poses and the noise.
        board: the printed board (default :class:`BoardSpec`).
        style, poses: rendering parameters and pose ranges.
        progress: show a tqdm bar on stderr.
        image_format: ``png`` (default) or ``jpg`` (quality ``jpeg_quality``; the shipped sample
            uses it to stay small).
    Returns:
        The file names written in each of ``left/`` and ``right/`` (``["000.png", ...]``).
    """
    import sys

    from ...progress import tqdm

    if n_pairs < 1:
        raise ConfigError(f"n_pairs must be >= 1, got {n_pairs}")
    board = board or BoardSpec()
    out = Path(out_dir)
    pose_list = board_poses(rig, n_pairs, seed, board, poses)
    width = max(3, len(str(n_pairs - 1)))
    names: list[str] = []
    for k, (R, t) in enumerate(
        tqdm(pose_list, desc="chessboards", unit="pair", file=sys.stderr, disable=not progress)
    ):
        name = f"{k:0{width}d}.{image_format}"
        for which in ("left", "right"):
            sub_seed = int(np.random.SeedSequence([seed, k]).generate_state(1)[0])
            img = render_board_view(rig, which, R, t, sub_seed, board, style)
            write_image(out / which / name, img, jpeg_quality=jpeg_quality)
        names.append(name)
    write_json_atomic(out / "board.json", board.to_dict())
    return names
