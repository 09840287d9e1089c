"""Rendering rate of gtkit.sim.render, side by side with the obvious alternative.

    python benchmarks/render.py [--pairs 20] [--seed 0]

Prints, on the same scenes in one run:

* stereo pairs/s of ``render_pair`` (static layers cached, only the tube's region of interest
  re-rendered) vs ``render_pair(..., use_cache=False)`` (every layer, full frame, from scratch);
* seconds per calibration pair (render + PNG write) of ``render_calibration_set``;
* PNG bytes per frame (colour, as cv2.imwrite at compression 6 writes them) and per
  calibration image, and the JPEG alternative (quality 95, 4:4:4 and 4:2:0 chroma) with the
  marker-centroid error it costs, so the size of a shipped sample can be planned.

Times are CPU seconds of this process (``time.process_time``) and wall seconds; on a shared
machine the CPU figure is the steadier one.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from gtkit.sim.render import Scene, clear_caches, render_calibration_set, render_pair
from gtkit.sim.rig import make_rig


def bend_scene(angle_deg: float, length: float = 36.0, n: int = 30, **kw) -> Scene:
    """A constant-curvature CDM (the scene the simulator hands over, without mechanics)."""
    th = np.radians(angle_deg)

    def pts(s: np.ndarray) -> np.ndarray:
        if abs(th) < 1e-9:
            return np.c_[np.zeros_like(s), s, np.zeros_like(s)]
        r = length / th
        return np.c_[r * (1 - np.cos(s / r)), r * np.sin(s / r), np.zeros_like(s)]

    m = pts(0.6 + 1.2 * np.arange(n))
    m[:, 2] = 3.0
    return Scene(centreline=pts(np.linspace(0, length, 200)), markers=m, **kw)


def centroid_error(img: np.ndarray, uv: np.ndarray, thr: float = 25.0) -> float:
    """Largest distance (px) from a projected marker to the nearest red-blob centroid."""
    f = img.astype(np.float64)
    red = f[..., 2] - np.maximum(f[..., 0], f[..., 1])
    n, lab = cv2.connectedComponents((red > thr).astype(np.uint8), connectivity=8)
    w = np.clip(red - thr, 0, None).ravel()
    gy, gx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    idx = lab.ravel()
    sw = np.bincount(idx, w, n)[1:]
    c = np.c_[
        np.bincount(idx, w * gx.ravel(), n)[1:] / sw, np.bincount(idx, w * gy.ravel(), n)[1:] / sw
    ]
    return float(np.linalg.norm(uv[:, None] - c[None], axis=2).min(axis=1).max())


def timed(fn, *args, **kw):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=20, help="stereo pairs per method")
    ap.add_argument("--calib-pairs", type=int, default=4, help="calibration pairs to time")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rig = make_rig(args.seed)
    angles = np.linspace(0.0, 81.0, args.pairs)
    scenes = [bend_scene(a) for a in angles]
    clear_caches()
    _, w_setup, c_setup = timed(render_pair, rig, scenes[0], 0)  # builds the static layers
    frames = []
    w_fast = c_fast = 0.0
    for k, sc in enumerate(scenes):
        out, w, c = timed(render_pair, rig, sc, k)
        frames.append(out)
        w_fast, c_fast = w_fast + w, c_fast + c
    n_ref = max(2, args.pairs // 5)
    w_ref = c_ref = 0.0
    for k, sc in enumerate(scenes[:n_ref]):
        out, w, c = timed(render_pair, rig, sc, k, use_cache=False)
        w_ref, c_ref = w_ref + w, c_ref + c
        same = all(
            np.abs(a.astype(int) - b.astype(int)).max() <= 1
            for a, b in zip(out[:2], frames[k][:2], strict=True)
        )
        assert same, "cached and full-frame renders disagree"
    fast_rate, ref_rate = args.pairs / c_fast, n_ref / c_ref
    print(f"render_pair, {args.pairs} pairs (one-time static setup: {c_setup:.2f} s cpu)")
    print(f"  cached ROI : {fast_rate:7.2f} pairs/s cpu ({args.pairs / w_fast:6.2f} wall)")
    print(f"  full frame : {ref_rate:7.2f} pairs/s cpu ({n_ref / w_ref:6.2f} wall), {n_ref} pairs")
    print(f"  ratio      : {fast_rate / ref_rate:7.1f} x")

    png = [
        len(cv2.imencode(".png", f[i], [cv2.IMWRITE_PNG_COMPRESSION, 6])[1])
        for f in frames
        for i in (0, 1)
    ]
    uv = rig.calib.project(rig.bench_to_left(scenes[-1].markers), "left")
    print("frame bytes (1024 x 768 BGR)")
    print(
        f"  PNG (level 6)      : {np.mean(png) / 1e3:6.0f} kB/frame, {2 * np.mean(png) / 1e6:5.2f} MB/pair;"
        f" marker centroid error {centroid_error(frames[-1][0], uv):.3f} px"
    )
    # JPEG's default 4:2:0 chroma subsampling halves the colour resolution: 7 px red dots
    # smear into one another, so 4:4:4 is the only usable JPEG for these frames.
    for label, extra in (
        ("4:4:4", [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]),
        ("4:2:0", []),
    ):
        params = [cv2.IMWRITE_JPEG_QUALITY, 95, *extra]
        jpg = [len(cv2.imencode(".jpg", f[i], params)[1]) for f in frames for i in (0, 1)]
        dec = cv2.imdecode(cv2.imencode(".jpg", frames[-1][0], params)[1], cv2.IMREAD_COLOR)
        f = dec.astype(np.float64)
        n_blobs = (
            cv2.connectedComponents(
                ((f[..., 2] - np.maximum(f[..., 0], f[..., 1])) > 25).astype(np.uint8)
            )[0]
            - 1
        )
        print(
            f"  JPEG q95 {label}     : {np.mean(jpg) / 1e3:6.0f} kB/frame, {2 * np.mean(jpg) / 1e6:5.2f} MB/pair;"
            f" {n_blobs} red blobs for 30 markers, centroid error {centroid_error(dec, uv):.3f} px"
        )

    with tempfile.TemporaryDirectory() as tmp:
        _, w, c = timed(
            render_calibration_set, rig, Path(tmp), args.calib_pairs, args.seed, progress=False
        )
        sizes = [p.stat().st_size for p in Path(tmp).rglob("*.png")]
    print(f"render_calibration_set, {args.calib_pairs} pairs (render + PNG write)")
    print(
        f"  {c / args.calib_pairs:.2f} s cpu/pair ({w / args.calib_pairs:.2f} wall);"
        f" {np.mean(sizes) / 1e3:.0f} kB per grayscale PNG"
    )


if __name__ == "__main__":
    main()
