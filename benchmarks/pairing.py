"""Pairing 100 k camera frames with 700 k FBG samples: vectorised vs per-frame loops.

Run: ``python benchmarks/pairing.py [--frames 100000] [--samples 700000] [--subset 2000]``

Prints the time of :func:`gtkit.dataset.pairing.pair_times` (searchsorted, nearest and interpolated) on
the full data, and of two obvious per-frame Python loops on the same data: ``bisect`` per frame
(run on all frames) and ``argmin(|t - t_frame|)`` per frame (run on a subset and scaled, as it is
O(N M)). Results of all methods are checked to agree.
"""

from __future__ import annotations

import argparse
import bisect
import time

import numpy as np

from gtkit.dataset.pairing import PairingParams, pair_times


def naive_bisect(tc: np.ndarray, tf: list[float], tol: float) -> np.ndarray:
    out = np.full(tc.size, -1, dtype=np.int64)
    for n, q in enumerate(tc.tolist()):
        i = bisect.bisect_left(tf, q)
        best, bd = -1, tol
        for j in (i - 1, i):
            if 0 <= j < len(tf) and abs(tf[j] - q) <= bd:
                # ties go to the earlier sample, as in pair_times
                if best < 0 or abs(tf[j] - q) < bd:
                    best, bd = j, abs(tf[j] - q)
        out[n] = best
    return out


def naive_argmin(tc: np.ndarray, tf: np.ndarray, tol: float) -> np.ndarray:
    out = np.full(tc.size, -1, dtype=np.int64)
    for n, q in enumerate(tc):
        d = np.abs(tf - q)
        j = int(np.argmin(d))
        out[n] = j if d[j] <= tol else -1
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--samples", type=int, default=700_000)
    ap.add_argument("--subset", type=int, default=2000, help="frames for the O(N M) argmin loop")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    rng = np.random.default_rng(a.seed)
    # 100 Hz FBG with 0.2 ms jitter and a few lost samples; 15 Hz camera over the same span.
    tf = np.arange(a.samples) / 100.0 + rng.uniform(-2e-4, 2e-4, a.samples)
    tf = np.delete(tf, rng.choice(a.samples, a.samples // 1000, replace=False))
    tc = np.sort(rng.uniform(0.0, tf[-1], a.frames))
    params = PairingParams()

    t0 = time.perf_counter()
    res = pair_times(tc, tf, params)
    t_vec = time.perf_counter() - t0
    t0 = time.perf_counter()
    res_i = pair_times(tc, tf, PairingParams(method="interpolate"))
    t_int = time.perf_counter() - t0

    tf_list = tf.tolist()
    t0 = time.perf_counter()
    idx_b = naive_bisect(tc, tf_list, params.tolerance_s)
    t_bis = time.perf_counter() - t0
    assert np.array_equal(np.where(res.keep, res.index, -1), idx_b), "bisect loop disagrees"

    sub = slice(0, a.subset)
    t0 = time.perf_counter()
    idx_a = naive_argmin(tc[sub], tf, params.tolerance_s)
    t_arg = (time.perf_counter() - t0) * a.frames / a.subset
    assert np.array_equal(np.where(res.keep, res.index, -1)[sub], idx_a), "argmin loop disagrees"

    print(
        f"{a.frames} frames vs {tf.size} FBG samples ({res.n_paired} paired, "
        f"mean |dt| {res.mean_abs_dt_s * 1e3:.2f} ms; interpolated: {res_i.n_paired} paired)"
    )
    print(f"{'method':<38} {'time (s)':>10} {'ratio':>10}")
    print(f"{'pair_times nearest (searchsorted)':<38} {t_vec:>10.4f} {1.0:>10.1f}")
    print(f"{'pair_times interpolate':<38} {t_int:>10.4f} {t_int / t_vec:>10.1f}")
    print(f"{'per-frame bisect loop':<38} {t_bis:>10.4f} {t_bis / t_vec:>10.1f}")
    print(
        f"{'per-frame argmin loop (scaled)':<38} {t_arg:>10.2f} {t_arg / t_vec:>10.0f}"
        f"   ({a.subset} frames timed)"
    )


if __name__ == "__main__":
    main()
