"""Warning candidates compared at their calibrated thresholds, from the per-row scores of saved models.

``dump`` runs a trained model (``.pt``) over its table and writes the per-row scores and roles
(``.npz``: ``run``, ``t`` s, ``split``, ``role`` fit/val/calib, ``err_max`` mm (largest marker
error), ``sigma`` mm, ``distance``, the model's ``thr``). ``compare`` reads such files and, for
every candidate, sets its threshold on the ``calib`` rows only (as
:func:`gtkit.shape.training.conformal_calibrate` does: 98 % quantile, the distance's times
``warn_margin``, the held parts' opening threshold at a 2 % held false-alarm rate on the calib
bends, held as ``gtkit live`` holds them), then grades it on the test / OOD rows: recall of
samples whose largest marker error exceeds 1 mm, false-positive rate among in-distribution
test samples without one, and the AUROC OOD vs test of the candidate's score.

Candidates: ``sigma`` (MC), ``distance`` (per frame), ``distance_held`` (gtkit's default),
``combined`` (max of sigma and distance over their thresholds), ``combined_held`` (the combined
score opened and held like the distance), ``held_and_sigmaQ`` / ``dist_and_sigmaQ``
(distance_held / the per-frame distance, but only where the sample sigma is over its calib
Q % quantile too: novelty the network is not confident on).

Usage: ``python benchmarks/warning_candidates.py dump MODEL.pt TABLE.parquet OUT.npz``;
``python benchmarks/warning_candidates.py compare [--margin=1.25] A.npz B.npz ...``
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from gtkit.evaluation.metrics import auroc
from gtkit.shape.uncertainty import held_novelty, held_open_threshold

QUANTILE, MARGIN, RATE, OPEN_S, HOLD_S, LARGE_MM = 0.98, 1.25, 0.02, 0.6, 20.0, 1.0
GATE_QUANTILES = (0.5, 0.75, 0.9)  # calib quantiles of sigma the gated candidates require


def dump(model: str, table: str, out: str) -> None:
    import torch

    from gtkit.shape.estimator import ShapeEstimator
    from gtkit.shape.training import _prepare

    torch.set_num_threads(1)
    est = ShapeEstimator.load(model)
    p = _prepare(table, est.config)
    d = p.data
    role = np.where(
        p.fit, "fit", np.where(p.val, "val", np.where(p.cal, "calib", d.split.astype(str)))
    )
    shapes, sig, dist = [], [], []
    for i0 in range(0, len(d.t), 4096):
        u = est.uncertainty(d.features[i0 : i0 + 4096], k=est.config.k, seed=1000 + i0)
        shapes.append(u["shape"])
        sig.append(u["scores"]["mc"])
        dist.append(u["scores"]["distance"])
    err = np.linalg.norm(np.concatenate(shapes) - d.shapes[:, p.idx, :], axis=-1).max(axis=1)
    hidden = hidden_scores(est, d.features, role == "fit")
    np.savez_compressed(
        out,
        run=d.run.astype(str),
        t=d.t,
        split=d.split.astype(str),
        role=role,
        experiment=d.experiment.astype(str),
        err_max=err,
        sigma=np.concatenate(sig),
        distance=np.concatenate(dist),
        thr=json.dumps(est.warn_thresholds),
        **hidden,
    )


def hidden_scores(est, features: np.ndarray, fit: np.ndarray, k: int = 10) -> dict:
    """k-NN distances in the network's hidden layers (dropout off) to the fit rows.

    ``hidden1`` / ``hidden2``: mean distance to the ``k`` nearest fit rows (subsampled to
    4000) of the layer's post-ReLU activations, z-scored on the fit rows and reduced to the
    principal components holding 99 % of their variance (k-d trees need few dimensions).
    """
    from scipy.spatial import cKDTree

    xn = est._normalise(features).astype(np.float64)
    acts, h = [], xn
    for w, b in est._weights_np_all[0][:-1]:
        h = np.maximum(h @ w.T.astype(np.float64) + b, 0.0)
        acts.append(h)
    rng = np.random.default_rng(0)
    ref = rng.choice(np.flatnonzero(fit), size=min(4000, int(fit.sum())), replace=False)
    out = {}
    for i, a in enumerate(acts, start=1):
        mu, sd = a[ref].mean(0), a[ref].std(0)
        live = sd > 1e-6
        z = (a[:, live] - mu[live]) / sd[live]
        _, sv, vt = np.linalg.svd(z[ref], full_matrices=False)
        frac = np.cumsum(sv**2) / np.sum(sv**2)
        n_pc = int(np.searchsorted(frac, 0.99) + 1)
        zp = z @ vt[:n_pc].T
        tree = cKDTree(zp[ref])
        dd, _ = tree.query(zp, k=k + 1)
        # fit rows in the reference find themselves first: drop that zero
        self_hit = np.zeros(len(zp), bool)
        self_hit[ref] = True
        dd = np.where(self_hit[:, None], dd[:, 1:], dd[:, :k])
        out[f"hidden{i}"] = dd.mean(1)
        print(f"hidden{i}: {int(live.sum())} live units, {n_pc} components", flush=True)
    return out


def _held(score, run, t, cal, c, gap_s):
    """Calibrated held flags: ``(score > c) | (held > c_open)`` on every row, and ``c_open``."""
    c_open, _ = held_open_threshold(
        score[cal], run[cal], t[cal], c, OPEN_S, HOLD_S, RATE, gap_s=gap_s
    )
    ev = ~cal
    h = np.full(len(score), -np.inf)
    h[ev] = held_novelty(score[ev], run[ev], t[ev], OPEN_S, HOLD_S)  # test runs: one stream
    hc = held_novelty(score[cal], run[cal], t[cal], OPEN_S, HOLD_S, gap_s)
    h[cal] = hc
    # gtkit's distance_held score: the excess over the thresholds (0 = quiet, the quiet frames tie)
    return (score > c) | (h > c_open), np.maximum(np.maximum(score / c, h / c_open), 1.0), c_open


def candidates(z: dict, margin: float = MARGIN) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """``{name: (flags (N,), score (N,), calib false-alarm (scalar))}`` for one dump."""
    cal = z["role"] == "calib"
    run, t, s, d = z["run"], z["t"], z["sigma"], z["distance"]
    dts = np.concatenate([np.diff(np.sort(t[cal & (run == r)])) for r in np.unique(run[cal])])
    gap_s = 5.0 * float(np.median(dts[dts > 0]))
    ts = float(np.quantile(s[cal], QUANTILE))
    td = float(np.quantile(d[cal], QUANTILE)) * margin
    comb = np.maximum(s / ts, d / td)
    tc = float(np.quantile(comb[cal], QUANTILE))
    out = {
        "sigma": (s > ts, s),
        "distance": (d > td, d),
        "combined": (comb > tc, comb),
    }
    for name in ("hidden1", "hidden2"):
        if name in z:
            h = z[name]
            th = float(np.quantile(h[cal], QUANTILE)) * margin
            out[name] = (h > th, h)
            both = np.maximum(d / td, h / th)
            out[f"distance_or_{name}"] = (both > 1.0, both)
            gate = np.minimum(d / td, h / th)
            out[f"distance_and_{name}"] = (gate > 1.0, gate)
    w, sc, _ = _held(d, run, t, cal, td, gap_s)
    out["distance_held"] = (w, sc)
    w, sc, _ = _held(comb, run, t, cal, tc, gap_s)
    out["combined_held"] = (w, sc)
    # the held distance warning, but only where MC dropout is not confident either
    wd, scd = out["distance_held"]
    for q in GATE_QUANTILES:
        s_q = float(np.quantile(s[cal], q))
        out[f"held_and_sigma{int(q * 100)}"] = (wd & (s > s_q), np.minimum(scd, s / s_q))
        out[f"dist_and_sigma{int(q * 100)}"] = (
            (d > td) & (s > s_q),
            np.minimum(d / td, s / s_q),
        )
    return {k: (w, sc, float(np.mean(w[cal]))) for k, (w, sc) in out.items()}


def grade(z: dict, margin: float = MARGIN) -> dict[str, dict[str, float]]:
    ind, ood = z["split"] == "test", z["split"] == "ood"
    large = z["err_max"] > LARGE_MM
    res = {}
    for name, (w, sc, fa) in candidates(z, margin).items():
        lg = large & (ind | ood)
        res[name] = {
            "recall": float(np.mean(w[lg])) if lg.any() else float("nan"),
            "fpr": float(np.mean(w[ind & ~large])),
            "auroc": auroc(sc[ood], sc[ind]) if ood.any() else float("nan"),
            "calib_fa": fa,
            "n_large": int(lg.sum()),
        }
    return res


def main(argv: list[str]) -> None:
    if argv[0] == "dump":
        dump(*argv[1:4])
        return
    margin = MARGIN
    if argv[1].startswith("--margin="):
        margin, argv = float(argv[1].split("=")[1]), argv[1:]
    table = {}
    for path in argv[1:]:
        z = dict(np.load(path))
        table[Path(path).stem] = grade(z, margin)
    names = list(next(iter(table.values())))
    print("recall / FPR / AUROC (calib false-alarm) per data set; n_large in the header")
    print(
        f"{'':>15} "
        + " ".join(f"{k + ' n=' + str(v['sigma']['n_large']):>26}" for k, v in table.items())
    )
    for n in names:
        row = " ".join(
            f"{v[n]['recall']:6.3f}/{v[n]['fpr'] * 100:5.2f}%/{v[n]['auroc']:.3f}({v[n]['calib_fa'] * 100:3.1f})"
            for v in table.values()
        )
        print(f"{n:>15} {row}")


if __name__ == "__main__":
    main(sys.argv[1:])
