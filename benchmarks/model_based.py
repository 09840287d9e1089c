"""Speed of the model-based reconstruction: fit on the paper preset, predict throughput.

    python benchmarks/model_based.py [--table dataset.parquet] [--n 200000]

Without ``--table`` the paper preset is simulated (no rendering, about 40 s) and paired into a
temporary folder. Prints, best of ``--repeat`` rounds (wall and CPU seconds, the machine is
shared): the fit time of :class:`ModelBasedEstimator` on the table's training rows; predict
throughput (shape + sigma) beside Poly's predict (a 45-column design matrix times its
coefficients) and beside a plain per-sample loop (per sample: curvatures, the profile on a
0.05 mm grid, cumulative trapezoids for the angle and the position, sigma by G finite
differences), which is what the model looks like written straight from its equations.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def best_of(fn, repeat: int) -> tuple[float, float]:
    """Best wall and CPU seconds of ``repeat`` calls."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def plain_loop(est, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The model written per sample, straight from its equations (the fitted profile on a
    0.05 mm grid, trapezoids, sigma by finite differences along the noise's principal axes)."""
    from gtkit.shape.model_based import basis_ppoly

    s0 = est.config.base_offset_mm
    grid = np.arange(0.0, s0 + est.marker_s[-1] + 0.05, 0.05)
    s_mark = s0 + est.marker_s
    basis = basis_ppoly(est.positions, 0.0, grid[-1], est.interpolation, est.extrapolation)(
        grid
    )  # (S, G)
    w, v = np.linalg.eigh(est.kappa_cov)
    axes = v * np.sqrt(np.clip(w, 0.0, None))  # Sigma_kappa = axes @ axes.T

    def shape_of(kappa_g: np.ndarray) -> np.ndarray:
        k = basis @ kappa_g
        th = est.phi0 + np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * 0.05)])
        c, s = np.cos(th), np.sin(th)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * 0.05)])
        y = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * 0.05)])
        xm, ym = np.interp(s_mark, grid, x), np.interp(s_mark, grid, y)
        return np.stack([xm - xm[0], ym - ym[0]], axis=-1)

    shapes, sigmas = [], []
    for f in features:
        kg = est.gain @ f + est.offset
        base = shape_of(kg)
        var = np.zeros_like(base)
        for j in range(kg.size):  # finite-difference Jacobian along each noise axis
            var += ((shape_of(kg + 1e-3 * axes[:, j]) - base) / 1e-3) ** 2
        shapes.append(base)
        sigmas.append(np.sqrt(var))
    return np.array(shapes), np.array(sigmas)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--table", type=Path, help="a training table (default: simulate the paper preset)"
    )
    ap.add_argument("--n", type=int, default=200_000, help="samples for the throughput test")
    ap.add_argument("--loop", type=int, default=2000, help="samples for the per-sample loop")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from gtkit.shape.baselines import RegressionBaseline
    from gtkit.shape.model_based import ModelBasedEstimator
    from gtkit.shape.network import load_table

    table = args.table
    if table is None:
        from gtkit.dataset.builder import build_dataset
        from gtkit.sim import simulate

        tmp = Path(tempfile.mkdtemp(prefix="gtkit_mb_"))
        simulate(tmp / "rec", preset="paper", seed=0, render="none", progress=False)
        table = tmp / "dataset.parquet"
        build_dataset(tmp / "rec", table, progress=False)
    data = load_table(table)
    tr = data.subset(data.split == "train")
    print(f"table: {table}, {len(data.t)} rows, {len(tr.t)} training rows")

    holder: dict[str, ModelBasedEstimator] = {}
    wall, cpu = best_of(lambda: holder.__setitem__("m", ModelBasedEstimator.fit(data)), args.repeat)
    est = holder["m"]
    print(
        f"fit (training rows, auto profile and window: {len(est.info['auto_rms_mm'])} candidates): "
        f"{wall:.3f} s wall, {cpu:.3f} s CPU -> {est.interpolation}/{est.extrapolation}, "
        f"window {est.info['window_mm']:g} mm"
    )
    poly = RegressionBaseline.fit("poly2", tr.features, tr.shapes, feature_names=tr.feature_names)

    rng = np.random.default_rng(0)
    feats = data.features[rng.integers(0, len(data.t), args.n)]
    w_m, c_m = best_of(lambda: est.predict(feats), args.repeat)
    w_p, c_p = best_of(lambda: poly.predict(feats), args.repeat)
    sub = feats[: args.loop]
    w_l, c_l = best_of(lambda: plain_loop(est, sub), 1)
    ref, ref_sig = plain_loop(est, sub[:200])
    got, got_sig = est.predict(sub[:200])
    rate_m, rate_p, rate_l = args.n / w_m, args.n / w_p, args.loop / w_l
    print(f"predict {args.n} samples (shape + sigma):")
    print(f"  Model (vectorised)  {rate_m:12.0f} samples/s  ({w_m:.3f} s wall, {c_m:.3f} s CPU)")
    print(f"  Poly predict        {rate_p:12.0f} samples/s  ({w_p:.3f} s wall, {c_p:.3f} s CPU)")
    print(f"  plain per-sample    {rate_l:12.0f} samples/s  ({args.loop} samples, {w_l:.2f} s)")
    print(
        f"  ratio Model / plain loop: {rate_m / rate_l:.0f}x; Model / Poly: {rate_m / rate_p:.2f}x"
    )
    print(
        "  agreement with the plain loop (its 0.05 mm trapezoids), 200 samples: "
        f"shape {np.abs(got - ref).max():.2e} mm, sigma {np.abs(got_sig - ref_sig).max():.2e} mm"
    )


if __name__ == "__main__":
    main()
