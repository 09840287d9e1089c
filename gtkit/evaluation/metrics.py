"""Evaluation of the shape network against the baselines: the paper's tables and uncertainty.

:func:`evaluate` runs the DNN (MC dropout), the linear and the quadratic baselines on the
``test`` and ``ood`` rows of a training table and computes

* **Tables I and II** of the paper: median and max Euclidean error (mm) of Lin, Poly and DNN for
  the tip (TPE) and the whole shape (DSE), per experiment group: Freespace, Obstacles (all) and
  each obstacle placement, OOD placements marked. An error is the Euclidean distance of one
  marker's estimate from its truth; "max" is the highest single-marker error of the group; the
  shape statistics pool all markers of all samples, the tip statistics the last marker only.
* **Uncertainty**: Spearman correlation of sigma and error, the false-positive rate (error above
  a threshold while sigma is below one), the AUROC of sigma for telling OOD from in-distribution
  samples, coverage of the conformal intervals ``u = omega * sigma`` on test and OOD rows.

Per-sample quantities: a sample's error is its largest marker error, its sigma the largest
radial marker sigma (:meth:`ShapeEstimator.sample_sigma`). :mod:`gtkit.evaluation.report` draws the figures
and writes ``metrics.json`` and ``index.md``.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import from_file
from ..errors import ConfigError, InputError
from ..formats.table import TableData, read_table
from ..formats.vocab import PLACEMENTS
from ..shape.estimator import ShapeEstimator
from ..shape.scores import interval_scale, recent_max
from ..shape.uncertainty import conformal_scores, held_novelty
from .paper import PAPER_DNN


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation parameters.

    Attributes:
        k: Monte-Carlo passes K.
        seed: seeds the dropout masks.
        error_threshold_mm: an error above this is "large" (false-positive rate).
        sigma_threshold_mm: a sample sigma below this is "confident"; 0 = the model's
            calibrated ``sigma_threshold_mm``.
        hist_bins: bins per axis of the Fig. 7 error-vs-sigma histograms.
        shapes_run: run drawn in Fig. 5 ("" = the first freespace test run).
        tracking_run: run drawn in Fig. 6 ("" = the first OOD run, else the first obstacle run).
        stages: bending stages drawn in Fig. 5.
        backend: MC-dropout backend (``auto`` | ``rust`` | ``torch``).
        chunk: samples per prediction call (progress granularity).
        recent_window_s: window (s) of the ``distance_recent`` candidate score, the causal
            trailing maximum of the k-NN distance within a run (0 = not computed); the
            ``distance_held`` score takes its windows from the model (``warn_open_s``,
            ``warn_hold_s``).
    """

    k: int = 100
    seed: int = 0
    error_threshold_mm: float = 1.0
    sigma_threshold_mm: float = 0.0
    hist_bins: int = 60
    shapes_run: str = ""
    tracking_run: str = ""
    stages: int = 4
    backend: str = "auto"
    chunk: int = 4096
    recent_window_s: float = 10.0

    def __post_init__(self) -> None:
        if self.k < 1 or self.stages < 1 or self.hist_bins < 2 or self.chunk < 1:
            raise ConfigError("k, stages, chunk must be >= 1 and hist_bins >= 2")
        if self.error_threshold_mm <= 0 or self.sigma_threshold_mm < 0:
            raise ConfigError("error_threshold_mm must be > 0 and sigma_threshold_mm >= 0")

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> EvalConfig:
        """Read a TOML file: top-level keys or an ``[evaluate]`` table."""
        return from_file(cls, path, "evaluate")


@dataclass
class Predictions:
    """One method's estimates on the evaluated rows.

    Attributes:
        name: ``"Lin"``, ``"Poly"``, ``"DNN"`` (or ``"DNN-TPE"``).
        markers: ``(M,)`` 1-based markers it estimates.
        shape: ``(N, M, 2)`` mm; sigma: ``(N, M, 2)`` mm (zero for point estimates).
    """

    name: str
    markers: np.ndarray
    shape: np.ndarray
    sigma: np.ndarray

    def errors(self, truth: np.ndarray) -> np.ndarray:
        """Euclidean error per marker, ``(N, M)`` mm, against ``truth (N, all markers, 2)``."""
        return np.linalg.norm(self.shape - truth[:, self.markers - 1, :], axis=-1)


@dataclass
class EvalResult:
    """What :func:`evaluate` computed: the metrics dict and the arrays behind the figures."""

    metrics: dict[str, Any]
    data: TableData
    predictions: dict[str, Predictions]
    dnn: ShapeEstimator
    contact: dict[str, np.ndarray] = field(default_factory=dict)
    out: Path | None = None
    scores: dict[str, np.ndarray] = field(default_factory=dict)


def _predict_chunked(
    est: Any, features: np.ndarray, cfg: EvalConfig, desc: str, progress: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    from ..progress import tqdm

    shapes, sigmas = [], []
    starts = range(0, len(features), cfg.chunk)
    for i, i0 in enumerate(
        tqdm(starts, desc=desc, unit="chunk", file=sys.stderr, leave=False, disable=not progress)
    ):
        s, g = est.predict(
            features[i0 : i0 + cfg.chunk], k=cfg.k, seed=cfg.seed + i, backend=cfg.backend
        )
        shapes.append(s)
        sigmas.append(g)
    return np.concatenate(shapes), np.concatenate(sigmas)


def auroc(scores_pos: np.ndarray, scores_neg: np.ndarray) -> float:
    """Area under the ROC curve of a score separating positives from negatives.

    Mann-Whitney form with average ranks for ties: ``(R_pos - n_pos (n_pos + 1) / 2) /
    (n_pos n_neg)``; 0.5 = no separation, 1 = positives always score higher.
    """
    from scipy.stats import rankdata

    pos, neg = np.asarray(scores_pos, float).ravel(), np.asarray(scores_neg, float).ravel()
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    ranks = rankdata(np.concatenate([pos, neg]))
    r_pos = ranks[: len(pos)].sum()
    return float((r_pos - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two equally long vectors (NaN when undefined)."""
    from scipy.stats import spearmanr

    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    if len(a) < 3 or np.all(a == a[0]) or np.all(b == b[0]):
        return float("nan")
    return float(spearmanr(a, b).statistic)


def error_stats(err: np.ndarray) -> dict[str, float]:
    """``{"median", "mean", "p95", "max", "n"}`` of an error array (mm), pooled over all entries."""
    e = np.asarray(err, float).ravel()
    if e.size == 0:
        return {
            "median": float("nan"),
            "mean": float("nan"),
            "p95": float("nan"),
            "max": float("nan"),
            "n": 0,
        }
    return {
        "median": float(np.median(e)),
        "mean": float(np.mean(e)),
        "p95": float(np.quantile(e, 0.95)),
        "max": float(np.max(e)),
        "n": int(e.size),
    }


def experiment_groups(data: TableData) -> list[tuple[str, np.ndarray, bool]]:
    """The table groups: ``(name, row mask (N,), is_ood)`` for freespace, obstacles (all) and
    each placement present, in the paper's order; a placement is OOD when its rows are ``ood``."""
    groups: list[tuple[str, np.ndarray, bool]] = []
    free = data.experiment == "freespace"
    if free.any():
        groups.append(("freespace", free, bool((data.split[free] == "ood").all())))
    obst = ~free
    if obst.any():
        groups.append(("obstacles", obst, False))
    known = [p for p in PLACEMENTS if (data.experiment == p).any()]
    others = sorted(set(data.experiment[obst]) - set(PLACEMENTS))
    for name in known + others:
        m = data.experiment == name
        groups.append((name, m, bool((data.split[m] == "ood").all())))
    return groups


def _uncertainty(
    dnn: ShapeEstimator, pred: Predictions, data: TableData, cfg: EvalConfig
) -> dict[str, Any]:
    truth = data.shapes[:, pred.markers - 1, :]
    err_m = np.linalg.norm(pred.shape - truth, axis=-1)  # (N, M)
    sig_m = ShapeEstimator.marker_sigma(pred.sigma)  # (N, M)
    err_s, sig_s = err_m.max(axis=1), sig_m.max(axis=1)
    scores = conformal_scores(pred.shape - truth, interval_scale(dnn, pred.sigma, data.features))
    sig_thr = cfg.sigma_threshold_mm or dnn.sigma_threshold_mm
    ind, ood = data.split == "test", data.split == "ood"
    om = dnn.interval_omega()[None, :]
    out: dict[str, Any] = {
        "omega": dnn.omega,
        "interval_mode": dnn.config.interval_mode,
        "omega_markers": [float(v) for v in dnn.interval_omega()],
        "coverage_target": dnn.config.coverage,
        "sigma_threshold_mm": sig_thr,
        "error_threshold_mm": cfg.error_threshold_mm,
        "per_sample_definition": "error = largest marker error; sigma = largest radial marker sigma",
        "auroc_ood_vs_test": auroc(sig_s[ood], sig_s[ind]),
    }
    for name, m in (("test", ind), ("ood", ood), ("all", ind | ood)):
        large = err_s[m] > cfg.error_threshold_mm
        confident = sig_s[m] < sig_thr
        out[name] = {
            "n_samples": int(m.sum()),
            "mean_sigma_mm": float(np.mean(sig_s[m])) if m.any() else float("nan"),
            "median_sigma_mm": float(np.median(sig_s[m])) if m.any() else float("nan"),
            "mean_error_mm": float(np.mean(err_s[m])) if m.any() else float("nan"),
            "spearman_sample": spearman(sig_s[m], err_s[m]),
            "spearman_marker": spearman(sig_m[m], err_m[m]),
            "coverage_markers": float(np.mean(scores[m] <= om)) if m.any() else float("nan"),
            "coverage_markers_pooled_omega": float(np.mean(scores[m] <= dnn.omega))
            if m.any()
            else float("nan"),
            "coverage_samples_all_markers": float(np.mean((scores[m] <= om).all(axis=1)))
            if m.any()
            else float("nan"),
            "n_large_error": int(large.sum()),
            # of the samples with a large error, the share the sigma test would have let through
            "fpr_large_error_missed": float(np.mean(confident[large])) if large.any() else 0.0,
            # of all samples, the share that are confidently wrong
            "rate_confident_and_wrong": float(np.mean(large & confident))
            if m.any()
            else float("nan"),
            "warning_rate": float(np.mean(~confident)) if m.any() else float("nan"),
        }
    return out


BASELINE_LABELS = {"linear": "Lin", "poly2": "Poly", "model": "Model"}
# the uncertainty scores compared side by side (ShapeEstimator.uncertainty), in report order
SCORE_LABELS = {
    "mc": "MC dropout (1st network)",
    "ensemble": "deep ensemble spread",
    "sigma": "predictive sigma",
    "distance": "k-NN input distance",
    "knn_disagreement": "k-NN disagreement (estimate vs the neighbours' shapes, mm)",
    "knn_warning": "k-NN disagreement or far distance, each over its threshold",
    "combined": "combined (sigma, distance)",
    "disagreement": "DNN vs model-based disagreement (candidate, no threshold)",
    "distance_recent": "k-NN distance, causal max over the recent window",
    "distance_held": "k-NN distance, opened and held, excess over its threshold",
}

# a candidate score warned with another score's calibrated threshold
THRESHOLD_OF = {"distance_recent": "distance"}
# scores that are already relative to their threshold: they warn above this value
FIXED_THRESHOLD = {"distance_held": 0.0, "knn_warning": 1.0}
# the score a warning method warns by, where it is not the method's own name
WARNING_SCORE = {"knn_disagreement": "knn_warning"}
# The score gtkit names for OOD detection (ranking samples by how far outside the training
# runs they are), fixed in advance: the best AUROC OOD vs test on every validation set
# (family rigs 101-103: 0.861 / 0.849 / 0.903, blind physics 501 / 503 / 505: 0.876 / 0.601 /
# 0.840; the per-frame distance 0.52-0.74, MC sigma at chance). Not the warning: it holds a
# new run's harmless novelty too (README, "More validation draws"). Where a score is missing
# (no run order, no k-NN reference), the next one.
OOD_SCORES = ("distance_held", "distance_recent", "distance", "sigma")


def held_distance_score(dnn: Any, distance: np.ndarray, data: TableData) -> np.ndarray:
    """The ``distance_held`` score ``(N,)``: the k-NN distance opened over the model's
    ``warn_open_s`` and held for ``warn_hold_s`` within each run
    (:class:`gtkit.shape.uncertainty.HeldWarning`, causal, as ``gtkit live`` holds it), as its
    excess over the calibrated thresholds, ``max(d / c, h / c_open, 1) - 1`` (``d`` the
    per-frame distance over its threshold ``c``, ``h`` the held distance over the opening
    threshold ``c_open``, which is ``c`` for a model calibrated before it): 0 for every frame
    without novelty (they tie), > 0 exactly when the held warning is on."""
    thr = dnn.warn_thresholds
    c = max(float(thr["distance"]), 1e-12)
    c_open = max(float(thr.get("distance_open", c)), c)
    d = np.asarray(distance, dtype=np.float64)
    h = held_novelty(d, data.run, data.t, dnn.config.warn_open_s, dnn.config.warn_hold_s)
    return np.maximum(np.maximum(d / c, h / c_open) - 1.0, 0.0)


def baseline_label(kind: str, model: Any) -> str:
    """The table/figure label of a baseline: Lin, Poly, or the model's own ``label``."""
    return BASELINE_LABELS.get(kind) or str(getattr(model, "label", kind))


def _uncertainty_chunked(
    est: ShapeEstimator, features: np.ndarray, cfg: EvalConfig, progress: bool
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """:meth:`ShapeEstimator.uncertainty` over chunks: shape, sigma ``(N, M, 2)`` mm, scores."""
    from ..progress import tqdm

    shapes, sigmas, scores = [], [], []
    starts = range(0, len(features), cfg.chunk)
    for i, i0 in enumerate(
        tqdm(
            starts,
            desc="DNN uncertainty",
            unit="chunk",
            file=sys.stderr,
            leave=False,
            disable=not progress,
        )
    ):
        u = est.uncertainty(
            features[i0 : i0 + cfg.chunk], k=cfg.k, seed=cfg.seed + i, backend=cfg.backend
        )
        shapes.append(u["shape"])
        sigmas.append(u["sigma"])
        scores.append(u["scores"])
    keys = scores[0].keys() if scores else []
    return (
        np.concatenate(shapes),
        np.concatenate(sigmas),
        {k: np.concatenate([np.atleast_1d(c[k]) for c in scores]) for k in keys},
    )


def uncertainty_methods(
    dnn: ShapeEstimator,
    pred: Predictions,
    data: TableData,
    scores: dict[str, np.ndarray],
    cfg: EvalConfig,
    contact: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Every uncertainty score side by side: AUROC (OOD vs test), Spearman with the sample
    error, and the warning at the model's calibrated threshold: recall of large errors
    (largest marker error > ``cfg.error_threshold_mm``) and the false-positive rate (warnings
    among in-distribution samples without a large error).

    With ``contact`` (``{run: (rows,) bool}`` from a simulator truth folder) the AUROC is also
    given for the OOD rows in contact with their obstacle only: before contact an OOD run is
    physically the same bend as a training one, and no score can tell them apart."""
    err = pred.errors(data.shapes).max(axis=1)
    ind, ood = data.split == "test", data.split == "ood"
    in_contact = np.zeros(len(data.t), dtype=bool)
    for run, c in (contact or {}).items():
        in_contact[data.run == run] = c
    large = err > cfg.error_threshold_mm
    out: dict[str, Any] = {
        "default": dnn.config.warn_method,
        # the row the default warning warns by (its own name but for knn_disagreement)
        "default_score": WARNING_SCORE.get(dnn.config.warn_method, dnn.config.warn_method),
        "error_threshold_mm": cfg.error_threshold_mm,
        "labels": dict(SCORE_LABELS),
        "methods": {},
    }
    for name in SCORE_LABELS:
        if name not in scores:
            continue
        sc = np.asarray(scores[name], dtype=np.float64)
        thr = FIXED_THRESHOLD.get(
            name, dnn.warn_thresholds.get(THRESHOLD_OF.get(name, name), float("nan"))
        )
        warn = sc > thr
        row: dict[str, Any] = {
            "threshold": thr,
            "auroc_ood_vs_test": auroc(sc[ood], sc[ind]),
            "auroc_ood_in_contact_vs_test": auroc(sc[ood & in_contact], sc[ind])
            if (ood & in_contact).any()
            else float("nan"),
            # OOD rows before/after contact are the training bends' shapes: a check that no
            # score can separate them (about 0.5), which bounds the all-rows AUROC
            "auroc_ood_not_in_contact_vs_test": auroc(sc[ood & ~in_contact], sc[ind])
            if contact and (ood & ~in_contact).any()
            else float("nan"),
            "spearman_test": spearman(sc[ind], err[ind]),
            "spearman_ood": spearman(sc[ood], err[ood]),
            "spearman_all": spearman(sc[ind | ood], err[ind | ood]),
        }
        for split, m in (("test", ind), ("ood", ood), ("all", ind | ood)):
            lg = large & m
            row[f"n_large_{split}"] = int(lg.sum())
            row[f"recall_large_{split}"] = float(np.mean(warn[lg])) if lg.any() else float("nan")
            row[f"warning_rate_{split}"] = float(np.mean(warn[m])) if m.any() else float("nan")
        ok = ind & ~large
        row["fpr_test"] = float(np.mean(warn[ok])) if ok.any() else float("nan")
        out["methods"][name] = row
    name = next((n for n in OOD_SCORES if n in out["methods"]), None)
    if name is not None:
        out["ood_detection"] = {
            "score": name,
            "auroc_ood_vs_test": out["methods"][name]["auroc_ood_vs_test"],
        }
    if contact and ood.any():
        fc = float(np.mean(in_contact[ood]))
        out["ood_in_contact_fraction"] = fc
        # a score that ranks every in-contact OOD row above every test row and the rest at
        # chance reaches fc + (1 - fc) / 2
        out["auroc_bound_chance_before_contact"] = fc + 0.5 * (1.0 - fc)
    return out


def disagreement_score(dnn: Predictions, model: Predictions) -> dict[str, np.ndarray]:
    """``{"disagreement": (N,) mm}``: the largest marker distance between the network's and
    the model-based estimate (two estimators that fail differently off their training data)."""
    return {"disagreement": np.linalg.norm(dnn.shape - model.shape, axis=-1).max(axis=1)}


def warning_summary(methods: dict[str, Any]) -> dict[str, Any]:
    """The default warning's two headline numbers (issue 15's goal: recall >= 0.8 of samples
    whose largest marker error exceeds the error threshold, false positives <= 0.05 among the
    in-distribution test samples without one), from :func:`uncertainty_methods`' output."""
    name = methods["default"]
    row = methods["methods"].get(methods.get("default_score", name), {})
    return {
        "method": name,
        "error_threshold_mm": methods["error_threshold_mm"],
        "recall_large_error_all": row.get("recall_large_all", float("nan")),
        "recall_large_error_test": row.get("recall_large_test", float("nan")),
        "recall_large_error_ood": row.get("recall_large_ood", float("nan")),
        "n_large_error_all": row.get("n_large_all", 0),
        "false_positive_rate_test": row.get("fpr_test", float("nan")),
    }


def coverage_breakdown(dnn: ShapeEstimator, pred: Predictions, data: TableData) -> dict[str, Any]:
    """Conformal coverage (markers inside ``omega * sigma``) per experiment and per marker,
    in-distribution test rows and OOD rows apart."""
    truth = data.shapes[:, pred.markers - 1, :]
    scale = interval_scale(dnn, pred.sigma, data.features)
    inside = conformal_scores(pred.shape - truth, scale) <= dnn.interval_omega()[None, :]
    out: dict[str, Any] = {"target": dnn.config.coverage, "per_experiment": {}, "per_marker": {}}
    for exp in sorted(set(data.experiment.tolist())):
        m = data.experiment == exp
        out["per_experiment"][exp] = {
            "split": "ood" if (data.split[m] == "ood").all() else "test",
            "n_samples": int(m.sum()),
            "coverage": float(np.mean(inside[m])),
        }
    for split in ("test", "ood"):
        m = data.split == split
        if m.any():
            out["per_marker"][split] = [float(v) for v in inside[m].mean(axis=0)]
    return out


# Long (166 lines) on purpose: the evaluation's sequence (predict, tables, uncertainty, methods, metrics dict) in the order metrics.json lists it.
def evaluate(
    model: str | os.PathLike[str] | ShapeEstimator,
    dataset: Any,
    out: str | os.PathLike[str] | None = None,
    *,
    tpe_model: str | os.PathLike[str] | ShapeEstimator | None = None,
    baselines: str | os.PathLike[str] | dict[str, Any] | None = None,
    truth: str | os.PathLike[str] | None = None,
    config: EvalConfig = EvalConfig(),
    progress: bool = True,
) -> EvalResult:
    """Evaluate a trained model (and the baselines) on the test and OOD rows of a table.

    Args:
        model: a DSE (or TPE) model file or :class:`ShapeEstimator`.
        dataset: the training table (path or ``pyarrow.Table``); ``test`` and ``ood`` rows are
            evaluated.
        out: report folder; when given, :func:`gtkit.evaluation.report.write_report` writes
            ``metrics.json``, ``index.md`` and the PNG figures there.
        tpe_model: an optional tip-only model for Table I (else the DSE model's tip is used).
        baselines: the baselines file or ``{kind: model}``; default: the file beside the model
            (``X.baselines.json``), else they are fitted on the table's ``train`` rows.
        truth: a simulator ``truth/`` folder; its ``<run>/frames.parquet`` ``in_contact`` shades
            the contact intervals in Fig. 6.
        config: :class:`EvalConfig`.
        progress: show a progress bar over prediction chunks (stderr).

    Returns:
        :class:`EvalResult` (``metrics`` holds every table number).
    """
    from ..shape.baselines import baselines_path, fit_table_baselines, load_baselines

    models: list[ShapeEstimator] = []
    for m in (model, tpe_model):
        if m is None:
            continue
        models.append(m if isinstance(m, ShapeEstimator) else ShapeEstimator.load(m))
    dse = next((m for m in models if m.variant == "dse"), None)
    tpe = next((m for m in models if m.variant == "tpe"), None)
    dnn = dse or tpe
    assert dnn is not None
    table = read_table(dataset)
    if table.feature_names != dnn.feature_names:
        raise InputError(
            f"{table.source}: feature columns {table.feature_names} do not match the model's "
            f"{dnn.feature_names}"
        )
    if int(dnn.markers.max()) > table.n_markers:
        raise InputError(
            f"{table.source}: has {table.n_markers} markers, the model needs {dnn.markers.max()}"
        )

    if baselines is None:
        path = baselines_path(model) if not isinstance(model, ShapeEstimator) else None
        if path is not None and path.is_file():
            base = load_baselines(path)
        else:
            tr = table.subset(table.split == "train")
            if len(tr.t) == 0:
                raise InputError(
                    f"{table.source}: no baselines file and no train rows to fit them on"
                )
            base = fit_table_baselines(table)
    elif isinstance(baselines, dict):
        base = baselines
    else:
        base = load_baselines(baselines)

    data = table.subset(np.isin(table.split, ["test", "ood"]))
    if len(data.t) == 0:
        raise InputError(f"{table.source}: no test or ood rows to evaluate")
    preds: dict[str, Predictions] = {}
    for kind, bmodel in base.items():
        label = baseline_label(kind, bmodel)
        s, g = bmodel.predict(data.features)
        preds[label] = Predictions(label, bmodel.markers, s, g)
    scores: dict[str, np.ndarray] = {}
    if dse is not None:
        s, g, scores = _uncertainty_chunked(dse, data.features, config, progress)
        preds["DNN"] = Predictions("DNN", dse.markers, s, g)
    if tpe is not None:
        s, g = _predict_chunked(tpe, data.features, config, "DNN (TPE) MC dropout", progress)
        preds["DNN-TPE"] = Predictions("DNN-TPE", tpe.markers, s, g)

    tip = table.n_markers
    tables: dict[str, Any] = {"shape": {}, "tip": {}}
    groups = experiment_groups(data)
    for gname, mask, is_ood in groups:
        for which in ("shape", "tip"):
            row: dict[str, Any] = {"ood": is_ood, "n_samples": int(mask.sum())}
            for label, p in preds.items():
                if which == "shape" and p.markers.size < table.n_markers:
                    continue
                err = p.errors(data.shapes)[mask]
                if which == "tip":
                    col = np.flatnonzero(p.markers == tip)
                    if col.size == 0:
                        continue
                    err = err[:, col[0]]
                key = label
                if which == "tip" and label == "DNN" and tpe is not None:
                    key = "DNN-DSE"
                if which == "tip" and label == "DNN-TPE":
                    key = "DNN"
                row[key] = error_stats(err)
            tables[which][gname] = row
    main = preds.get("DNN") or preds["DNN-TPE"]
    contact = _read_contact(truth, data) if truth is not None else {}
    if not scores:
        _, _, scores = _uncertainty_chunked(dnn, data.features, config, progress)
    if "Model" in preds and preds["Model"].markers.size == main.markers.size:
        scores = {**scores, **disagreement_score(main, preds["Model"])}
    if "distance" in scores and config.recent_window_s > 0:
        recent = recent_max(scores["distance"], data.run, data.t, config.recent_window_s)
        scores = {**scores, "distance_recent": recent}
    if "distance" in scores and "distance" in dnn.warn_thresholds:
        scores = {**scores, "distance_held": held_distance_score(dnn, scores["distance"], data)}
    metrics: dict[str, Any] = {
        "table_I_tip": tables["tip"],
        "table_II_shape": tables["shape"],
        "uncertainty": _uncertainty(dnn, main, data, config),
        # the model-based sigma (FBG noise through the model), conformally scaled on train rows
        **(
            {"uncertainty_model": _uncertainty(base["model"], preds["Model"], data, config)}
            if "Model" in preds
            else {}
        ),
        "uncertainty_methods": uncertainty_methods(dnn, main, data, scores, config, contact),
        "coverage": coverage_breakdown(dnn, main, data),
        "paper_dnn": PAPER_DNN,
        "models": {
            "dnn_variant": dnn.variant,
            "tip_from": "TPE model" if tpe is not None else "DSE model (tip marker)",
            "table_I_dnn": "DNN = the TPE (tip-only) network; DNN-DSE = the tip marker of the "
            "DSE (whole-shape) network"
            if tpe is not None
            else "DNN = the tip marker of the DSE (whole-shape) network",
            "warn_method": dnn.config.warn_method,
            "ensemble_members": dnn.n_members,
            "recipe": dnn.history.get("recipe"),
            "recipe_search": dnn.history.get("search"),
            "train_seconds": dnn.timing.get("total_s"),
            "k": config.k,
            "seed": config.seed,
            "n_markers": table.n_markers,
            "n_eval_samples": int(len(data.t)),
            "ood_experiments": sorted({g for g, _, o in groups if o}),
            "training": {
                v.variant: {
                    "epochs_run": v.history.get("epochs_run"),
                    "best_epoch": v.history.get("best_epoch"),
                    "split": v.history.get("split"),
                    "calibration": v.history.get("calibration"),
                }
                for v in models
            },
        },
        "per_marker_median_error_mm": {
            label: [
                float(v) for v in np.median(p.errors(data.shapes)[data.split == "test"], axis=0)
            ]
            for label, p in preds.items()
            if (data.split == "test").any()
        },
    }
    metrics["warning"] = warning_summary(metrics["uncertainty_methods"])
    # the same warning's false alarms on the calibration bends it was set on
    calib = dnn.history.get("calibration") or {}
    fa = (calib.get("false_alarm_calib") or {}).get(dnn.config.warn_method)
    if fa is not None:
        metrics["warning"]["false_alarm_rate_calib"] = fa
        metrics["warning"]["false_alarm_target"] = 1.0 - dnn.config.warn_quantile
    result = EvalResult(
        metrics, data, preds, dnn, contact, Path(out) if out is not None else None, scores
    )
    if out is not None:
        from .report import write_report

        write_report(result, Path(out), config)
    return result


def _read_contact(truth: str | os.PathLike[str], data: TableData) -> dict[str, np.ndarray]:
    """``{run: in_contact (n_rows_of_run,) bool}`` aligned with the table rows, from
    ``truth/<run>/frames.parquet`` (joined on ``frame``); runs without a file are skipped."""
    import pyarrow.parquet as pq

    root = Path(truth)
    if not root.is_dir():
        raise InputError(f"{root}: truth folder not found")
    out: dict[str, np.ndarray] = {}
    for run in np.unique(data.run):
        path = root / run / "frames.parquet"
        if not path.is_file():
            continue
        try:
            t = pq.read_table(path, columns=["frame", "in_contact"])
        except Exception as exc:  # noqa: BLE001 - any unreadable truth file is reported alike
            raise InputError(f"{path}: cannot read frame/in_contact ({exc})") from exc
        lookup = dict(
            zip(t.column("frame").to_pylist(), t.column("in_contact").to_pylist(), strict=True)
        )
        frames = data.frame[data.run == run]
        out[str(run)] = np.array([bool(lookup.get(f, False)) for f in frames])
    return out
