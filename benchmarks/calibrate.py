"""Detection + calibration time of ``gtkit.calibration.pipeline`` vs the plain sequential OpenCV recipe.

The recipe is what OpenCV's C++ stereo sample does: for each image in turn, ``imread``,
``findChessboardCorners``, ``cornerSubPix`` with a fixed 11x11 window; then ``calibrateCamera``
per camera and ``stereoCalibrate`` with the intrinsics fixed. No threads, no rejection.

Data sets: the 14 real Caltech pairs (640x480) and 40 simulated pairs (1024x768) rendered by
``gtkit.sim.render.render_calibration_set`` into a temporary folder (skipped if the renderer is
not available). Prints wall times (best of ``--repeat``) and RMS errors side by side.

    .venv/bin/python benchmarks/calibrate.py [--repeat 3] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from gtkit.calibration.pipeline import CalibrateOptions, as_board, calibrate, pair_images

CALTECH = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stereo_caltech"


def plain_recipe(directory: Path, board) -> tuple[float, float, float]:
    """Sequential OpenCV calibration with the fixed 11x11 sub-pixel window; returns RMS (L, R, stereo)."""
    pairs, _ = pair_images(directory)
    objp = board.object_points().astype(np.float32)
    size = (board.cols, board.rows)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    obj, L, R, img_size = [], [], [], None
    for _, lp, rp in pairs:
        found = []
        for p in (lp, rp):
            gray = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            img_size = (gray.shape[1], gray.shape[0])
            ok, c = cv2.findChessboardCorners(
                gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            )
            if not ok:
                break
            found.append(cv2.cornerSubPix(gray, c, (5, 5), (-1, -1), crit))
        if len(found) == 2:
            obj.append(objp)
            L.append(found[0])
            R.append(found[1])
    rl, K1, D1, _, _ = cv2.calibrateCamera(obj, L, img_size, None, None, flags=cv2.CALIB_FIX_K3)
    rr, K2, D2, _, _ = cv2.calibrateCamera(obj, R, img_size, None, None, flags=cv2.CALIB_FIX_K3)
    rs = cv2.stereoCalibrate(obj, L, R, K1, D1, K2, D2, img_size, flags=cv2.CALIB_FIX_INTRINSIC)[0]
    return rl, rr, rs


def best_of(fn, repeat: int):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def bench(label: str, directory: Path, board, repeat: int, threads: int | None) -> None:
    n_pairs = len(pair_images(directory)[0])
    opts = CalibrateOptions(progress=False, report=False, num_threads=threads)
    # The plain recipe gets OpenCV's own internal threading, as a user would run it.
    cv2.setNumThreads(os.cpu_count() or 1)
    t_plain, (pl, pr, ps) = best_of(lambda: plain_recipe(directory, board), repeat)
    t_gt, res = best_of(lambda: calibrate(directory, board=board, options=opts), repeat)
    print(
        f"\n{label}: {n_pairs} pairs, board {board.cols}x{board.rows} @ {board.square_mm:g} mm, {repeat} repeats (best)"
    )
    print(f"  {'':32s} {'time (s)':>9s} {'RMS L':>7s} {'RMS R':>7s} {'stereo':>7s} {'pairs':>6s}")
    print(
        f"  {'plain OpenCV (11x11, sequential)':32s} {t_plain:9.3f} {pl:7.3f} {pr:7.3f} {ps:7.3f} {n_pairs:6d}"
    )
    print(
        f"  {'gtkit.calibration.pipeline':32s} {t_gt:9.3f} {res.rms_left:7.3f} {res.rms_right:7.3f} {res.rms_stereo:7.3f} {len(res.used):6d}"
    )
    print(
        f"  gtkit detect {res.timings_s['detect']:.3f} s + calibrate {res.timings_s['calibrate']:.3f} s; "
        f"speed ratio plain/gtkit = {t_plain / t_gt:.2f}x"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--sim-pairs", type=int, default=40)
    args = ap.parse_args()
    print(f"CPU cores: {os.cpu_count()}, OpenCV {cv2.__version__}")
    bench("caltech (real, 640x480)", CALTECH, as_board((9, 6, 30.0)), args.repeat, args.threads)
    try:
        from gtkit.sim import render
        from gtkit.sim.rig import make_rig

        render_set = render.render_calibration_set
    except (ImportError, AttributeError):
        print("\nsimulated set: gtkit.sim.render.render_calibration_set not available, skipped")
        return
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        render_set(make_rig(0), Path(tmp), n_pairs=args.sim_pairs, seed=0)
        print(f"\n(rendered {args.sim_pairs} simulated pairs in {time.perf_counter() - t:.1f} s)")
        board = as_board(json.loads((Path(tmp) / "board.json").read_text()))
        bench("simulated (1024x768)", Path(tmp), board, args.repeat, args.threads)


if __name__ == "__main__":
    main()
