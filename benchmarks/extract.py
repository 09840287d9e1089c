"""Benchmark and accuracy report of `gtkit extract` against a plain OpenCV + numpy pipeline.

Usage: python benchmarks/extract.py [--pairs 200] [--hard 25] [--rss 1000,10000] [--cache DIR]

The same rendered frames (gtkit.sim.render, cached under --cache) go through
* gtkit: the Rust core (decode, segment, chain, triangulate, outliers) on 2 threads, and
* OpenCV: imread, cvtColor(HSV), inRange (two hue bands: red wraps at 0/180),
  connectedComponentsWithStats, area filter, ordering by the image v axis, undistortPoints,
  triangulatePoints, in a 2-process pool,
printed side by side as pairs/s and their ratio: end to end on PNG files, after decoding (the
frames pre-decoded in memory on both sides), and decode only. Then the peak RSS of whole
`gtkit.extraction.pipeline` runs over 1 k and 10 k frames (the same files listed repeatedly through
symlinks), and the accuracy against the simulator's truth (clean sweep, hard cases, and
frames where the obstacle cylinder's silhouette cuts markers in one view).
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_extract import (  # noqa: E402  (scene builder shared with the tests)
    calib_dict,
    cc_scene,
    write_recording,
)

from gtkit import _gtkit  # noqa: E402
from gtkit.camera import load_stereo, save_stereo  # noqa: E402
from gtkit.extraction.params import ExtractParams  # noqa: E402
from gtkit.extraction.pipeline import extract  # noqa: E402
from gtkit.sim.render import RenderStyle, render_pair  # noqa: E402
from gtkit.sim.rig import make_rig  # noqa: E402

N = 30


def write_obstacle_recording(root: Path, rig, n: int, seed: int = 3) -> np.ndarray:
    """n pairs with the obstacle cylinder standing just beside the tip region, where its
    silhouette cuts markers in one view (the constrained-environment case); frames where more
    than one marker centre is hidden are re-drawn. Returns the truth (n, N, 3) mm."""
    (root / "left").mkdir(parents=True, exist_ok=True)
    (root / "right").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    truth: list[np.ndarray] = []
    while len(truth) < n:
        a = rng.uniform(-1.3, 1.3)
        sc = cc_scene(a)
        side = 1.0 if a >= 0 else -1.0
        cxy = sc.markers[-8, :2] + np.array([side * rng.uniform(11.5, 14.0), rng.uniform(-4, 4)])
        sc = dataclasses.replace(sc, obstacle_xy=cxy)
        left, right, vis = render_pair(rig, sc, seed=500 + len(truth))
        if (~vis).sum() > 1:
            continue
        name = f"{len(truth):06d}.png"
        cv2.imwrite(str(root / "left" / name), left)
        cv2.imwrite(str(root / "right" / name), right)
        truth.append(rig.bench_to_left(sc.markers))
    return np.array(truth)


def ensure_frames(cache: Path, pairs: int, hard: int) -> None:
    rig = make_rig(0)
    if not (cache / "stereo.yaml").is_file():
        cache.mkdir(parents=True, exist_ok=True)
        save_stereo(cache / "stereo.yaml", rig.calib)
    clean = cache / f"clean{pairs}"
    if not (clean / "truth.npy").is_file():
        print(f"rendering {pairs} clean pairs into {clean} (once) ...", file=sys.stderr)
        clean.mkdir(parents=True, exist_ok=True)
        angles = 1.4 * np.sin(np.linspace(0, 4 * np.pi, pairs, endpoint=False))
        np.save(clean / "truth.npy", write_recording(clean, rig, angles))
    for j, case in enumerate(("glare", "hidden", "distractor", "noise")):
        d = cache / f"{case}{hard}"
        if hard and not (d / "truth.npy").is_file():
            print(f"rendering {hard} {case} pairs into {d} (once) ...", file=sys.stderr)
            d.mkdir(parents=True, exist_ok=True)
            # The renderer's default glint covers one marker; a long one (reported last,
            # "glarelong") whites out three, which the paper's rule rejects.
            angles = np.random.default_rng(11 + j).uniform(-1.4, 1.4, hard)
            np.save(
                d / "truth.npy", write_recording(d, rig, angles, hard=case, seed0=1000 * (j + 1))
            )
        if case == "noise" and hard:
            d2 = cache / f"obstacle{hard}"
            if not (d2 / "truth.npy").is_file():
                print(f"rendering {hard} obstacle pairs into {d2} (once) ...", file=sys.stderr)
                np.save(d2 / "truth.npy", write_obstacle_recording(d2, rig, hard))
        if case == "glare" and hard:
            d1 = cache / f"glarelong{hard}"
            if not (d1 / "truth.npy").is_file():
                d1.mkdir(parents=True, exist_ok=True)
                angles = np.random.default_rng(11).uniform(-1.4, 1.4, hard)
                style = RenderStyle(glare_length_mm=0.9, glare_width_mm=0.45)  # long glint
                np.save(
                    d1 / "truth.npy",
                    write_recording(d1, rig, angles, hard="glare", seed0=1000, style=style),
                )


# --- the OpenCV + numpy baseline ---------------------------------------------------------------

_CAL: dict = {}
_IMAGES: list = []


def _cv_init(cal: dict, images: list) -> None:
    global _CAL, _IMAGES
    _CAL, _IMAGES = cal, images
    cv2.setNumThreads(1)


def _cv_blobs(bgr: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, (0, 100, 50), (14, 255, 255)) | cv2.inRange(
        hsv, (166, 100, 50), (180, 255, 255)
    )
    n, _, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = (stats[1:, cv2.CC_STAT_AREA] >= 5) & (stats[1:, cv2.CC_STAT_AREA] <= 200)
    pts = cent[1:][keep]
    return pts[np.argsort(-pts[:, 1], kind="stable")]  # base at the bottom of the image


def _cv_pair(left: np.ndarray, right: np.ndarray) -> np.ndarray | None:
    c = _CAL
    bl, br = _cv_blobs(left), _cv_blobs(right)
    if len(bl) != N or len(br) != N:
        return None
    ul = cv2.undistortPoints(bl.reshape(-1, 1, 2), c["K1"], c["D1"]).reshape(-1, 2)
    ur = cv2.undistortPoints(br.reshape(-1, 1, 2), c["K2"], c["D2"]).reshape(-1, 2)
    h = cv2.triangulatePoints(c["P1"], c["P2"], ul.T, ur.T)
    return (h[:3] / h[3]).T


def _cv_files(job: tuple[str, str]) -> np.ndarray | None:
    return _cv_pair(cv2.imread(job[0]), cv2.imread(job[1]))


def _cv_mem(i: int) -> np.ndarray | None:
    return _cv_pair(*_IMAGES[i])


def _cv_decode(job: tuple[str, str]) -> int:
    return int(cv2.imread(job[0]) is not None) + int(cv2.imread(job[1]) is not None)


def opencv_cal(calib) -> dict:
    return {
        "K1": calib.K1,
        "D1": calib.D1,
        "K2": calib.K2,
        "D2": calib.D2,
        "P1": np.hstack([np.eye(3), np.zeros((3, 1))]),
        "P2": np.hstack([calib.R, calib.T.reshape(3, 1)]),
    }


def timed(fn, repeat: int = 3) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def interleaved(fns: dict[str, object], rounds: int = 5) -> tuple[dict[str, float], list[float]]:
    """Best time (s) of each function over `rounds`, run alternately so that every round sees
    the same machine state, and the per-round ratio of the first function to the second (a
    shared VM's speed drifts by 10-30 % between minutes, which a far-apart pair of timings
    would read as a ratio)."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    a, b = list(fns)[:2]
    return {k: min(v) for k, v in times.items()}, [
        x / y for x, y in zip(times[a], times[b], strict=True)
    ]


def peak_rss_mb(frames_dir: Path, calib: Path, n: int, out_dir: Path) -> tuple[float, float]:
    """Peak RSS (MiB) and wall time of a whole `gtkit extract` over n frames (symlinks)."""
    src = sorted((frames_dir / "left").glob("*.png"))
    d = out_dir / f"rss{n}"
    for side in ("left", "right"):
        (d / side).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            link = d / side / f"{i:07d}.png"
            if not link.exists():
                link.symlink_to(frames_dir / side / src[i % len(src)].name)
    code = (
        "import time; from gtkit.extraction.pipeline import extract; t=time.perf_counter(); "
        f"extract({str(d)!r}, {str(out_dir / f'm{n}.parquet')!r}, calib={str(calib)!r}, num_threads=2, progress=False); "
        # VmHWM, not ru_maxrss: Linux carries ru_maxrss across fork + exec, so the child would
        # report this (frame-holding) benchmark's own peak.
        "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]; "
        "print(int(hwm) / 1024, time.perf_counter() - t)"
    )
    res = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    rss, wall = res.stdout.split()
    return float(rss), float(wall)


def accuracy(frames: Path, calib: Path, tmp: Path, name: str) -> str:
    truth = np.load(frames / "truth.npy")
    s = extract(frames, tmp / f"{name}.parquet", calib=calib, num_threads=2, progress=False)
    import pyarrow.parquet as pq

    t = pq.read_table(tmp / f"{name}.parquet")
    xyz = np.stack([t.column(c).to_numpy() for c in "xyz"], 1)
    fr = np.array([int(f) for f in t.column("frame").to_pylist()], dtype=int)
    mk = t.column("marker").to_numpy() - 1
    err = np.linalg.norm(xyz - truth[fr, mk], axis=1) if len(fr) else np.zeros(0)
    sub = np.asarray(t.column("status").to_pylist()) == "substituted"
    misordered = len({int(f) for f in fr[err > 0.59]})  # half a marker spacing
    kept = s.n_ok + s.n_substituted
    med = np.median(err) if len(err) else np.nan
    p95 = np.percentile(err, 95) if len(err) else np.nan
    submax = err[sub].max() if sub.any() else np.nan
    return (
        f"{name:>12}: kept {kept}/{s.n_frames} ({100 * kept / s.n_frames:5.1f} %), substituted {s.n_substituted}, "
        f"3-D error median {med:.4f} mm, p95 {p95:.4f} mm, substituted max {submax:.3f} mm, "
        f"misordered frames {misordered}; rejected {s.rejected_by_reason}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--hard", type=int, default=25, help="pairs per hard case (0 = skip)")
    ap.add_argument(
        "--rss", default="1000,10000", help="frame counts for the peak-RSS runs ('' = skip)"
    )
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "gtkit_bench_frames"))
    args = ap.parse_args()
    cache = Path(args.cache)
    ensure_frames(cache, args.pairs, args.hard)
    calib_path = cache / "stereo.yaml"
    calib = load_stereo(calib_path)
    frames = cache / f"clean{args.pairs}"
    names = sorted(p.name for p in (frames / "left").glob("*.png"))
    lp = [str(frames / "left" / n) for n in names]
    rp = [str(frames / "right" / n) for n in names]
    n = len(names)
    cd = calib_dict(calib)
    params = ExtractParams()
    a = extract(
        frames,
        Path(tempfile.mkdtemp()) / "warm.parquet",
        calib=calib_path,
        num_threads=2,
        progress=False,
    ).anchors
    a4 = (*a["left"], *a["right"])
    # spawn, not fork: the parent has live OpenCV/rayon worker threads (rendering, gtkit runs),
    # and a forked child can deadlock on a lock one of them held.
    ctx = mp.get_context("spawn")

    # The learned colour model as `gtkit extract` fits it (auto), timed against the fixed
    # thresholds on the same files: its share of the per-frame time.
    colour = _gtkit.fit_colour(lp[:12], rp[:12], params.core_dict(), None, 2)
    best, ratios = interleaved(
        {
            "e2e": lambda: _gtkit.extract_chunk(lp, rp, cd, params.core_dict(), a4, 2),
            "decode": lambda: _gtkit.decode_only(lp + rp, 2),
            "e2e_model": lambda: _gtkit.extract_chunk(
                lp, rp, cd, params.core_dict(), a4, 2, colour
            ),
        }
    )
    t_g, t_g_dec, t_g_model = best["e2e"], best["decode"], best["e2e_model"]
    t_api, _ = timed(
        lambda: extract(
            frames,
            Path(tempfile.mkdtemp()) / "m.parquet",
            calib=calib_path,
            num_threads=2,
            progress=False,
        ),
        repeat=1,
    )
    with ctx.Pool(2, initializer=_cv_init, initargs=(opencv_cal(calib), [])) as pool:
        t_cv, res = timed(lambda: pool.map(_cv_files, list(zip(lp, rp, strict=True)), chunksize=8))
        t_cv_dec, _ = timed(
            lambda: pool.map(_cv_decode, list(zip(lp, rp, strict=True)), chunksize=8)
        )
    cv_ok = sum(r is not None for r in res)

    images = [(cv2.imread(x), cv2.imread(y)) for x, y in zip(lp, rp, strict=True)]
    rgb_l = [np.ascontiguousarray(i[0][:, :, ::-1]) for i in images]
    rgb_r = [np.ascontiguousarray(i[1][:, :, ::-1]) for i in images]
    t_g_mem, _ = timed(lambda: _gtkit.extract_images(rgb_l, rgb_r, cd, params.core_dict(), a4, 2))
    with ctx.Pool(2, initializer=_cv_init, initargs=(opencv_cal(calib), images)) as pool:
        t_cv_mem, _ = timed(lambda: pool.map(_cv_mem, range(n), chunksize=8))

    print(f"\n{n} PNG pairs of 1024x768, 2 cores (gtkit: 2 rayon threads; OpenCV: 2-process pool)")
    print(f"{'stage':<28}{'gtkit pairs/s':>15}{'OpenCV pairs/s':>16}{'ratio':>8}")
    for label, tg, tc in (
        ("end to end (PNG files)", t_g, t_cv),
        ("after decoding (in memory)", t_g_mem, t_cv_mem),
        ("decode only", t_g_dec, t_cv_dec),
    ):
        print(f"{label:<28}{n / tg:>15.1f}{n / tc:>16.1f}{tc / tg:>7.1f}x")
    print(
        f"gtkit end to end / gtkit decode only: {t_g / t_g_dec:.2f}x the decode time "
        f"(best of 5 interleaved rounds each; per-round ratios median {np.median(ratios):.2f}, "
        f"range {min(ratios):.2f}-{max(ratios):.2f})\n"
        f"full gtkit.extraction.pipeline (anchor search, Parquet parts and merge): {n / t_api:.1f} pairs/s, "
        f"{t_api / t_g_dec:.2f}x the decode time"
    )
    print(f"OpenCV baseline complete frames: {cv_ok}/{n} (no chain, outlier or epipolar handling)")
    print(
        f"learned colour model: {1000 * t_g_model / n:.2f} ms/pair end to end vs "
        f"{1000 * t_g / n:.2f} with the fixed thresholds: "
        f"{100 * max(t_g_model - t_g, 0.0) / t_g_model:.1f} % of the per-frame time "
        f"({'with' if colour else 'no model fitted,'} best of 5 interleaved rounds)"
    )

    if args.rss:
        tmp = Path(tempfile.mkdtemp())
        for count in (int(c) for c in args.rss.split(",") if c):
            rss, wall = peak_rss_mb(frames, calib_path, count, tmp)
            print(
                f"peak RSS of gtkit.extraction.pipeline over {count:>6} frames: {rss:7.1f} MiB ({count / wall:.1f} pairs/s)"
            )

    print("\naccuracy against the simulator's truth:")
    tmp = Path(tempfile.mkdtemp())
    print(accuracy(frames, calib_path, tmp, "clean"))
    if args.hard:
        for case in ("glare", "hidden", "distractor", "noise", "obstacle", "glarelong"):
            print(accuracy(cache / f"{case}{args.hard}", calib_path, tmp, case))


if __name__ == "__main__":
    main()
