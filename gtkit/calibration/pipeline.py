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

import os
import sys
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import save_stereo
from ..errors import CalibrationError, ConfigError, InputError
from .board_size import BoardSizeEstimate, detect_board_size, measure_board
from .detection import (
    Detection,
    _detect_one,
    _sort_key,
    detect_board,
    orient_chessboard,
    pair_images,
    refine_corners,
    subpix_windows,
)
from .options import (
    IMAGE_SUFFIXES,
    BoardLike,
    CalibrateOptions,
    CharucoSpec,
    ChessboardSpec,
    as_board,
    read_board_json,
)
from .results import CalibrationResult, SkippedView, ViewResult
from .solver import _Pair, _solve, robust_threshold

# The public names of the stage, importable from here as before the split.
__all__ = [
    "IMAGE_SUFFIXES",
    "BoardLike",
    "BoardSizeEstimate",
    "CalibrateOptions",
    "CalibrationResult",
    "CharucoSpec",
    "ChessboardSpec",
    "Detection",
    "SkippedView",
    "ViewResult",
    "as_board",
    "calibrate",
    "detect_board",
    "detect_board_size",
    "measure_board",
    "orient_chessboard",
    "pair_images",
    "read_board_json",
    "refine_corners",
    "robust_threshold",
    "subpix_windows",
]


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
    timings: dict[str, float] = {}
    spec, source, estimate = _resolve_board(root, board, square_mm, opts, timings)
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


def _resolve_board(
    root: Path,
    board: Any,
    square_mm: float | None,
    opts: CalibrateOptions,
    timings: dict[str, float],
) -> tuple[BoardLike, str, BoardSizeEstimate | None]:
    """The board of :func:`calibrate`: given, from ``root/board.json``, or detected from the
    images (then its time goes into ``timings["board_size"]``, s). Returns ``(spec, source,
    estimate or None)``."""
    if board is None and (root / "board.json").is_file():
        spec = read_board_json(root / "board.json")
        if square_mm is not None:
            spec = replace(spec, square_mm=float(square_mm))
        return spec, "board.json", None
    if board is None:
        if square_mm is None:
            raise InputError(
                f"{root}: no board given and no board.json in the folder: the square size is "
                "required, it sets the scale (use --square MM; the inner-corner count is then "
                "detected from the images, or give it with --board COLSxROWS)"
            )
        if not root.is_dir():
            raise InputError(f"{root}: calibration folder not found")
        t_size = time.perf_counter()
        estimate = detect_board_size(root, float(square_mm), num_threads=opts.num_threads)
        timings["board_size"] = time.perf_counter() - t_size
        return estimate.board, "detected", estimate
    spec = as_board(board)
    if square_mm is not None and float(square_mm) != spec.square_mm:
        raise ConfigError(
            f"square size given twice: {square_mm:g} mm and {spec.square_mm:g} mm in the board"
        )
    return spec, "given", None


def _detect_all(
    pairs: list[tuple[str, Path, Path]], spec: BoardLike, opts: CalibrateOptions, root: Path
) -> list[tuple[Any, Any]]:
    from ..progress import tqdm

    paths = [p for _, lp, rp in pairs for p in (lp, rp)]
    n_threads = opts.num_threads or os.cpu_count() or 1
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


def _write(result: CalibrationResult, out: Path) -> None:
    save_stereo(out, result.calib)
    result.yaml_path = out
    if result.options.report:
        from .report import write_report

        t = time.perf_counter()
        result.report_files = write_report(result, out)
        result.timings_s["report"] = time.perf_counter() - t
