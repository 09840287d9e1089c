"""Synthetic training tables from a known planar bending model, for tests and benchmarks."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from ..formats.vocab import EXPERIMENTS, PAPER_OOD

# The experiments of a synthetic table: the recording vocabulary's list, in its order.
SYNTHETIC_EXPERIMENTS = EXPERIMENTS


# Long (about 100 lines) on purpose: most of it is the signature and docstring of a test
# fixture generator whose steps (bends, curvature, FBG features) read top to bottom.
def make_synthetic_table(
    *,
    n_markers: int = 30,
    runs_per_experiment: int = 2,
    bends_per_run: int = 2,
    bend_s: float = 12.0,
    fps: float = 15.0,
    noise_nm: float = 0.002,
    ood: tuple[str, ...] = PAPER_OOD,
    test_runs: int = 1,
    seed: int = 0,
) -> Any:
    """A small training table in the contract schema, from a known planar bending model.

    Each bend sweeps a latent tip angle 0 -> theta_max -> 0 (a raised cosine); the curvature
    along the 35 mm CDM is uniform in free space and reshaped near the obstacle for the other
    experiments (a Gaussian bump whose place and sign depend on the placement). Markers sit every
    1.2 mm from s = 0.6 mm, relative to marker 1; the four gratings of fibre 1 read
    ``delta * kappa`` (delta = 0.1 mm, 1545 nm, gauge 0.796) at s = 4, 12, 20, 28 mm, fibre 2
    the negative (mode-corrected antisymmetry), plus white noise ``noise_nm``.

    Per experiment the last ``test_runs`` runs are ``test``; all runs of the ``ood`` placements
    are ``ood`` (never trained on). Returns a ``pyarrow.Table`` (rows: frames, 15 Hz).
    """
    import pyarrow as pa

    rng = np.random.default_rng(seed)
    length, s_dense = 35.0, np.linspace(0.0, 35.0, 701)
    s_mark = 0.6 + 1.2 * np.arange(n_markers)
    s_grat = np.array([4.0, 12.0, 20.0, 28.0])
    bump = {"base": 6.0, "centre": 17.0, "tip": 30.0}
    cols: dict[str, list[Any]] = {c: [] for c in ("run", "experiment", "split", "frame", "t")}
    feats: list[np.ndarray] = []
    shapes: list[np.ndarray] = []
    for exp in SYNTHETIC_EXPERIMENTS:
        for r in range(runs_per_experiment):
            run = f"{exp}_{r + 1:02d}"
            split = (
                "ood"
                if exp in ood
                else ("test" if r >= runs_per_experiment - test_runs else "train")
            )
            n = int(bends_per_run * bend_s * fps)
            t = np.arange(n) / fps
            phase = (t % bend_s) / bend_s
            theta_max = np.deg2rad(rng.uniform(60.0, 85.0, bends_per_run))[
                (t // bend_s).astype(int)
            ]
            theta = theta_max * 0.5 * (1 - np.cos(2 * np.pi * phase))
            if exp == "freespace":
                shape_k = np.ones_like(s_dense)
            else:
                place, side = exp.split("_")
                sign = -1.0 if side == "left" else 1.0
                shape_k = 1.0 + 0.8 * sign * np.exp(-0.5 * ((s_dense - bump[place]) / 4.0) ** 2)
            shape_k = shape_k / np.trapezoid(shape_k, s_dense) * length
            kappa = theta[:, None] / length * shape_k[None, :]  # (n, S) 1/mm
            ds = np.diff(s_dense)
            phi = np.concatenate(
                [np.zeros((n, 1)), np.cumsum(0.5 * (kappa[:, 1:] + kappa[:, :-1]) * ds, 1)], 1
            )
            xd = np.concatenate([np.zeros((n, 1)), np.cumsum(np.sin(phi[:, 1:]) * ds, 1)], 1)
            yd = np.concatenate([np.zeros((n, 1)), np.cumsum(np.cos(phi[:, 1:]) * ds, 1)], 1)
            xm = np.stack([np.interp(s_mark, s_dense, row) for row in xd])
            ym = np.stack([np.interp(s_mark, s_dense, row) for row in yd])
            shapes.append(np.stack([xm - xm[:, :1], ym - ym[:, :1]], axis=-1))
            k_g = np.stack([np.interp(s_grat, s_dense, row) for row in kappa])
            f1 = 1545.0 * 0.796 * 0.1 * k_g
            feats.append(np.concatenate([f1, -f1], axis=1) + rng.normal(0.0, noise_nm, (n, 8)))
            cols["run"] += [run] * n
            cols["experiment"] += [exp] * n
            cols["split"] += [split] * n
            cols["frame"] += [f"{i:06d}" for i in range(n)]
            cols["t"] += list(t)
    f = np.concatenate(feats)
    sh = np.concatenate(shapes)
    nrow = len(f)
    arrays: dict[str, Any] = {
        "run": pa.array(cols["run"], pa.string()),
        "experiment": pa.array(cols["experiment"], pa.string()),
        "split": pa.array(cols["split"], pa.string()),
        "frame": pa.array(cols["frame"], pa.string()),
        "t": pa.array(np.asarray(cols["t"], dtype=np.float64)),
        "dt_fbg": pa.array(np.zeros(nrow)),
    }
    for i, name in enumerate([f"dl_ch{c}_p{g}" for c in (1, 2) for g in range(1, 5)]):
        arrays[name] = pa.array(f[:, i])
    for k in range(n_markers):
        arrays[f"x_{k + 1}"] = pa.array(sh[:, k, 0])
    for k in range(n_markers):
        arrays[f"y_{k + 1}"] = pa.array(sh[:, k, 1])
    arrays["n_substituted"] = pa.array(np.zeros(nrow, dtype=np.int32))
    arrays["substituted_marker"] = pa.array(np.zeros(nrow, dtype=np.int32))
    meta = {
        "gtkit.fbg_processor": json.dumps({"synthetic": True, "fibres": 2, "gratings": 4}),
        "gtkit.dataset_config": json.dumps({"synthetic": True, "seed": seed}),
    }
    return pa.table(arrays).replace_schema_metadata(meta)
