"""Training: :func:`train` (recipe race, ensemble) and :func:`conformal_calibrate` (omegas)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..formats.table import TableData, read_table
from .estimator import ShapeEstimator
from .mlp import _fit_network, _rows_with_bad_values, _target_normalisation
from .race import race_rows, rung_sizes, successive_halving
from .recipes import _RANGE_FLOOR, RECIPES, TrainConfig
from .scores import choose_point_estimate, fit_interval_spread, fit_local_error, interval_scale
from .splits import split_roles
from .uncertainty import (
    conformal_quantile,
    conformal_scores,
    held_open_threshold,
    knn_warning_score,
)


def _tensor(x: np.ndarray) -> Any:
    import torch

    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


@dataclass
class _Prepared:
    """A training table split into fit / val / calib bends, with the min-max input scaling of
    the fit rows: ``x_fit (n, F)`` nm, ``y_fit``/``y_val`` ``(n, 2M)`` mm (x block, y block),
    ``xf``/``xv`` the normalised inputs as float32 tensors."""

    data: TableData
    markers: list[int]
    idx: np.ndarray
    fit: np.ndarray
    val: np.ndarray
    cal: np.ndarray
    split_info: dict[str, Any]
    dropped: dict[str, int]
    x_fit: np.ndarray
    x_min: np.ndarray
    x_range: np.ndarray
    y_fit: np.ndarray
    y_val: np.ndarray
    xf: Any
    xv: Any


def _prepare(table: Any, config: TrainConfig) -> _Prepared:
    data = read_table(table)
    bad = _rows_with_bad_values(data)
    dropped = {"non_finite_values": int(bad[data.split == "train"].sum())}
    data = data.subset(~bad)
    role, split_info = split_roles(data, config)
    m_all = data.n_markers
    markers = list(range(1, m_all + 1)) if config.variant == "dse" else [m_all]
    idx = np.asarray(markers) - 1

    def targets(mask: np.ndarray) -> np.ndarray:
        s = data.shapes[mask][:, idx, :]
        return np.concatenate([s[..., 0], s[..., 1]], axis=1)  # x block, y block

    fit, val, cal = (role == "fit"), (role == "val"), (role == "calib")
    x_fit = data.features[fit]
    x_min = x_fit.min(axis=0)
    x_range = x_fit.max(axis=0) - x_min
    x_range = np.where(x_range > _RANGE_FLOOR, x_range, 1.0)
    return _Prepared(
        data=data,
        markers=markers,
        idx=idx,
        fit=fit,
        val=val,
        cal=cal,
        split_info=split_info,
        dropped=dropped,
        x_fit=x_fit,
        x_min=x_min,
        x_range=x_range,
        y_fit=targets(fit),
        y_val=targets(val),
        xf=_tensor((x_fit - x_min) / x_range),
        xv=_tensor((data.features[val] - x_min) / x_range),
    )


def _race(
    p: _Prepared, config: TrainConfig, progress: bool, timing: dict[str, Any]
) -> tuple[str, TrainConfig, list[dict[str, Any]]]:
    """Pick the recipe: ``config.search`` raced by successive halving on nested seeded
    subsamples of the fit rows, scored on the val bends. Returns ``(name, its config, the
    race's records)``; seconds per training go to ``timing``."""
    if len(config.search) == 1:
        return config.search[0], config.replace(**RECIPES[config.search[0]]), []
    if not config.search:
        return "as_configured", config, []
    # nested seeded subsamples: every rung's rows contain the smaller rung's
    order_s = np.random.default_rng([config.seed, 0x5EA2C4]).permutation(len(p.x_fit))
    rungs = rung_sizes(
        len(p.x_fit), config.search_rows, max(1, math.ceil(math.log2(len(config.search))))
    )
    # the race's trainings share its budget in proportion to their rows
    planned = race_rows(len(config.search), rungs)

    def race_fit(name: str, rows: int) -> dict[str, Any]:
        c = config.replace(**RECIPES[name])
        # the race's epochs are fixed (search_epochs), whatever the sample budget
        c_search = c.replace(max_epochs=min(c.max_epochs, config.search_epochs), train_samples=1e18)
        sub = np.sort(order_s[:rows])
        y_off, y_sc = _target_normalisation(p.y_fit[sub], c.target_norm)
        f = _fit_network(
            c_search,
            p.xf[sub],
            _tensor((p.y_fit[sub] - y_off) / y_sc),
            p.xv,
            _tensor((p.y_val - y_off) / y_sc),
            y_sc,
            config.seed,
            config.search_budget_s * rows / planned,
            f"search {config.variant} [{name}, {rows} rows]",
            progress,
            # on a loaded box the first fit's first epoch alone overran its share
            # and lost the race after 1 epoch: every candidate gets half its epochs
            min_epochs=math.ceil(config.search_epochs / 2),
        )
        timing[f"search_{name}_{rows}_s"] = round(f.seconds, 2)
        # scored on its last epochs, not its best: the best of a noisy (constant-rate)
        # run's epochs is biased low, and on validation rig 101 that picked the plain
        # recipe, whose final training then stopped early at twice the error
        last = f.history["val_median_mm"][-3:]
        return {
            "score": float(np.mean(last)),
            "score_last_epochs_mm": float(np.mean(last)),
            "overrides": {
                k: list(v) if isinstance(v, tuple) else v for k, v in RECIPES[name].items()
            },
            "fit_rows": int(rows),
            "val_median_mm": f.val_median_mm,
            "val_rmse_mm": f.val_rmse_mm,
            "epochs_run": f.history["epochs_run"],
            "best_epoch": f.history["best_epoch"],
            "stopped_by_budget": f.stopped_by_budget,
        }

    chosen, records = successive_halving(config.search, rungs, race_fit)
    for rec in records:
        rec.pop("score")
        rec.pop("rows")
    return chosen, config.replace(**RECIPES[chosen]), records


def _history(
    p: _Prepared, config: TrainConfig, chosen: str, search: list[dict[str, Any]], members: list
) -> dict[str, Any]:
    """What the model file records of its training (no wall-clock times: the file's bytes
    must not depend on them)."""
    return {
        **members[0].history,
        "split": p.split_info,
        "dropped_rows": p.dropped,
        "table": p.data.source,
        "recipe": chosen,
        "search": search,
        "search_budget_s": config.search_budget_s if len(config.search) > 1 else None,
        "max_train_s": config.max_train_s,
        "members": [
            {
                "epochs_run": f.history["epochs_run"],
                "best_epoch": f.history["best_epoch"],
                "val_rmse_mm": f.val_rmse_mm,
                "val_median_mm": f.val_median_mm,
                "stopped_by_budget": f.stopped_by_budget,
            }
            for f in members
        ],
    }


def train(
    table: Any,
    config: TrainConfig = TrainConfig(),
    *,
    out: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> ShapeEstimator:
    """Train the shape network on the ``train`` rows of a training table.

    Steps: the ``train`` rows are split by whole bends into fit / val / calib
    (:func:`split_roles`); when ``config.search`` names several recipes, they are raced by
    successive halving on nested subsamples of (up to ``search_rows`` of) the fit rows
    within ``search_budget_s``, and the lowest median marker error on the val bends of the
    last rung wins (:func:`_race`); ``config.ensemble`` networks of the winning recipe are
    then trained on all fit rows from their own seeds within ``max_train_s``, early-stopped
    on the val bends; the k-NN reference of the distance score is taken from the fit rows;
    the point estimate and the interval spread are chosen on the val bends; finally
    :func:`conformal_calibrate` sets the conformal omegas and the warning thresholds on the
    calib bends.

    Args:
        table: a ``pyarrow.Table`` in the training-table schema (docs/formats.md) or its path.
        config: the recipe (:class:`TrainConfig`).
        out: if given, the model is saved there.
        progress: show a tqdm bar over epochs (stderr).

    Returns:
        The trained :class:`ShapeEstimator`; ``history["search"]`` holds every recipe's
        validation scores and ``history["recipe"]`` the one chosen.
    """
    import time

    import torch

    t_start = time.perf_counter()
    p = _prepare(table, config)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads)
    # wall-clock times stay out of the saved model, whose bytes must not depend on them
    timing: dict[str, Any] = {}
    try:
        chosen, cfg, search = _race(p, config, progress, timing)
        y_offset, y_scale = _target_normalisation(p.y_fit, cfg.target_norm)
        yf = _tensor((p.y_fit - y_offset) / y_scale)
        yv = _tensor((p.y_val - y_offset) / y_scale)
        members = [
            _fit_network(
                cfg,
                p.xf,
                yf,
                p.xv,
                yv,
                y_scale,
                config.seed + 7919 * j,
                config.max_train_s / config.ensemble,
                f"train {config.variant} [{chosen}, {j + 1}/{config.ensemble}]",
                progress,
            )
            for j in range(config.ensemble)
        ]
    finally:
        torch.set_num_threads(old_threads)
    # the distance score's reference: standardised fit inputs, a seeded subsample when large
    rng = np.random.default_rng(config.seed)
    keep = np.arange(len(p.x_fit))
    if len(keep) > config.knn_max_ref:
        keep = np.sort(rng.choice(len(keep), config.knn_max_ref, replace=False))
    data, idx, val, cal = p.data, p.idx, p.val, p.cal
    # the stored config is the chosen recipe (the search list kept for the record)
    est = ShapeEstimator(
        config=cfg,
        state_dict=members[0].state,
        members=[f.state for f in members[1:]],
        feature_names=data.feature_names,
        markers=p.markers,
        x_min=p.x_min,
        x_range=p.x_range,
        y_offset=y_offset,
        y_scale=y_scale,
        knn_ref=p.x_fit[keep],
        knn_ref_shapes=p.data.shapes[p.fit][:, p.idx, :][keep],
        fbg_processor=data.fbg_processor(),
        history=_history(p, config, chosen, search, members),
    )
    if val.any():
        est.history["point_estimate"] = choose_point_estimate(
            est, data.features[val], data.shapes[val][:, idx, :], cfg.point_estimate
        )
    if cfg.interval_scale in ("spread", "local") and est.knn_ref is not None and val.any():
        # learned on the val bends, so the calib bends stay exchangeable with the test
        fv, sv = data.features[val], data.shapes[val][:, idx, :]
        res = est.uncertainty(fv, k=cfg.k, seed=cfg.seed + 2)
        fit_interval_spread(est, fv, sv, res=res)
        if cfg.interval_scale == "local":
            fit_local_error(est, fv, sv, pred=res["shape"])
    conformal_calibrate(
        est,
        data.features[cal],
        data.shapes[cal][:, idx, :],
        data.experiment[cal],
        run=data.run[cal],
        t=data.t[cal],
    )
    timing["members_s"] = [round(f.seconds, 2) for f in members]
    timing["total_s"] = round(time.perf_counter() - t_start, 2)
    est.timing = timing
    if out is not None:
        est.save(out)
    return est


def conformal_calibrate(
    est: ShapeEstimator,
    features: np.ndarray,
    shapes: np.ndarray,
    experiment: np.ndarray | None = None,
    *,
    run: np.ndarray | None = None,
    t: np.ndarray | None = None,
) -> dict[str, Any]:
    """Set the conformal multipliers and the warning thresholds from held-out calibration
    bends (split conformal, Lei et al. 2018).

    Sets ``est.omega`` (pooled), ``est.omega_markers`` (per marker), ``est.sigma_threshold_mm``
    (MC sigma at ``sigma_quantile``) and ``est.warn_thresholds`` (every score of
    :meth:`ShapeEstimator.uncertainty` at ``warn_quantile``; the combined score's threshold
    last, since it divides the others by theirs). With ``run`` and ``t`` the held warning
    (``distance_held``) gets its own opening threshold ``distance_open``: the calibration
    bends are held in time order per run as ``gtkit live`` would hold them, and
    ``distance_open`` is the smallest value (>= the per-frame distance threshold) at which
    at most ``1 - warn_quantile`` of them warn (:func:`held_open_threshold`). Without it the
    hold of a novelty that lasts ``warn_open_s`` is not calibrated at all: on the calibration
    bends of the blind validation recording (``benchmarks/shape_blind.py``, seed 501) 1.5 %
    of the frames were over the per-frame threshold and 5.1 % were held at it.

    Args:
        est: the estimator (modified in place).
        features: ``(N, F)`` nm, calibration inputs.
        shapes: ``(N, M, 2)`` mm, their true marker positions (the estimator's markers).
        experiment: ``(N,)`` experiment labels (for the per-experiment calib coverage).
        run, t: ``(N,)`` run names and times (s) of the calibration rows (for the held
            warning's opening threshold; both or neither).

    Returns:
        The calibration numbers (also stored in ``est.history["calibration"]``).
    """
    cfg = est.config
    if len(features) == 0:
        raise ConfigError("calibration split is empty: raise calib_fraction")
    est.warn_thresholds = {}
    res = est.uncertainty(features, k=cfg.k, seed=cfg.seed + 1)
    mean, sigma, u = res["shape"], res["sigma"], res["scores"]
    scores = conformal_scores(mean - shapes, interval_scale(est, sigma, features))
    est.omega = conformal_quantile(scores, cfg.coverage)
    est.omega_markers = np.array(
        [conformal_quantile(scores[:, m], cfg.coverage) for m in range(scores.shape[1])]
    )
    est.sigma_threshold_mm = float(np.quantile(u["mc"], cfg.sigma_quantile))
    thr = {}
    for name in ("sigma", "mc", "ensemble", "distance"):
        if name in u:
            thr[name] = float(np.quantile(u[name], cfg.warn_quantile))
    if "distance" in thr:
        thr["distance"] *= cfg.warn_margin
    if "knn_disagreement" in u:
        # mm: at least warn_knn_fraction of the error the warning exists to flag; higher where
        # the calibration bends themselves part from their neighbours by more (a sparse
        # table), so that no more than about 1 - warn_quantile of them warn
        thr["knn_disagreement"] = max(
            cfg.warn_knn_fraction * cfg.error_threshold_mm,
            float(np.quantile(u["knn_disagreement"], cfg.warn_quantile)) * cfg.warn_margin,
        )
        if "distance" in u:
            thr["distance_far"] = (
                float(np.quantile(u["distance"], cfg.warn_quantile)) * cfg.warn_far_margin
            )
    est.warn_thresholds = thr
    # the combined score (max of the normalised ones) gets its own quantile, so its false-alarm
    # rate on the calibration bends is 1 - warn_quantile like the single scores'
    comb = est._combined(u)
    thr["combined"] = float(np.quantile(comb, cfg.warn_quantile))
    held: dict[str, float] = {}
    if "distance" in thr and run is not None and t is not None:
        tt = np.asarray(t, dtype=np.float64)
        # rows of a run farther apart than a few frame periods lie in different bends
        dts = [np.diff(np.sort(tt[np.asarray(run) == r])) for r in np.unique(run)]
        dt = np.concatenate(dts) if dts else np.zeros(0)
        period = float(np.median(dt[dt > 0])) if (dt > 0).any() else 1.0
        thr["distance_open"], held = held_open_threshold(
            u["distance"],
            np.asarray(run),
            tt,
            thr["distance"],
            cfg.warn_open_s,
            cfg.warn_hold_s,
            1.0 - cfg.warn_quantile,
            gap_s=5.0 * period,
        )
    est.warn_thresholds = thr
    knn_fa: dict[str, float] = {}
    if "knn_disagreement" in thr:
        # the warning as it warns (with its far-distance part), and the disagreement alone
        w = knn_warning_score(u["knn_disagreement"], u.get("distance"), thr)
        knn_fa = {
            "knn_disagreement": float(np.mean(w > 1.0)),
            "knn_disagreement_alone": float(
                np.mean(u["knn_disagreement"] > thr["knn_disagreement"])
            ),
        }
    inside = scores <= est.interval_omega()[None, :]
    info: dict[str, Any] = {
        "n_samples": int(len(features)),
        "omega": est.omega,
        "sigma_threshold_mm": est.sigma_threshold_mm,
        "warn_method": cfg.warn_method,
        "warn_thresholds": dict(thr),
        "warn_quantile": cfg.warn_quantile,
        # every warning's false-alarm rate on these bends (the held one as gtkit live holds
        # it; "distance_held_at_distance_threshold": held at the per-frame threshold)
        "false_alarm_calib": {
            **{
                name: float(np.mean(np.asarray(sc) > thr[name]))
                for name, sc in {**u, "combined": comb}.items()
                if name in thr
            },
            **(
                {
                    "distance_held": held["held"],
                    "distance_held_at_distance_threshold": held["held_at_threshold"],
                }
                if held
                else {}
            ),
            **knn_fa,
        },
        "coverage_target": cfg.coverage,
        "coverage_calib": float(np.mean(inside)),
        "coverage_calib_pooled": float(np.mean(scores <= est.omega)),
        "omega_markers": [float(v) for v in est.omega_markers],
        "median_error_mm": float(np.median(np.linalg.norm(mean - shapes, axis=-1))),
    }
    if experiment is not None:
        info["experiments"] = sorted(set(np.asarray(experiment).tolist()))
    est.history["calibration"] = info
    return info
