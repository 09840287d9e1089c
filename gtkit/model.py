"""The uncertainty-aware shape network: an MLP from FBG wavelength shifts to marker positions.

The model is the paper's: a fully connected network ``F -> 512 -> 256 -> 2M`` with ReLU and
dropout ``d = 0.3`` after each hidden layer, trained with Adam on the MSE of per-feature min-max
normalised inputs. Two variants share the code: **DSE** (distal shape estimation, all M = 30
markers) and **TPE** (tip position estimation, M = 1, the last marker).

Uncertainty is Monte-Carlo dropout (Gal & Ghahramani, "Dropout as a Bayesian approximation",
ICML 2016): K stochastic passes with dropout on give the predictive mean and the per-coordinate
standard deviation sigma (the paper's Eq. 4, ``sigma^2 = 1/K sum_k (y_k - mean)^2``). Beyond the
paper, the interval multiplier omega of ``u = omega * sigma`` comes from split-conformal
calibration (Vovk et al. 2005; Lei et al., JASA 2018) on a calibration split held out of the
training runs, so that a stated fraction of markers falls inside its ``omega * sigma`` ellipse.
By default omega is calibrated per marker (``omega_markers``): near the fixed base MC-dropout
sigma is tiny while the labels keep their measurement noise, so one pooled multiplier would be
set by the base markers and make the tip intervals many times too wide.

Splits carved from the table's ``train`` rows (never from ``test``/``ood``): rows are grouped in
whole bends (found from the tip's chord; each bend's loading and unloading sweeps apart on a
table with few bends), runs or blocks (see :class:`TrainConfig`); whole groups go to *fit*, *val*
(early stopping and the recipe race) or *calib* (conformal omega and the warning thresholds),
round-robin over the experiments. Random frames would leak: neighbouring frames at 15 Hz are
near-duplicates.

Beyond MC dropout, :meth:`ShapeEstimator.uncertainty` gives a deep ensemble's spread
(Lakshminarayanan et al., NeurIPS 2017) when ``ensemble > 1`` and a k-NN distance of the
standardised inputs to the fit rows; :meth:`ShapeEstimator.warning` (and ``gtkit live``) warns
on the score ``TrainConfig.warn_method`` names, by default the distance.

A saved model is one ``torch.save`` file holding the weights (every ensemble member), the
normalisation, the config (the chosen recipe), the training history (every raced recipe's
validation scores), the table's FbgProcessor dict, omega, the warning thresholds and the k-NN
reference rows.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import json
import math
import os
import re
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .config import from_mapping, load_toml
from .errors import ConfigError, InputError
from .io import atomic_path, write_bytes_atomic
from .recipes import SCHEDULES, lr_factor, planned_epochs, rung_sizes, successive_halving
from .uncertainty_scores import (
    POINT_ESTIMATES,
    choose_point_estimate,
    deterministic_mean,
    fit_interval_spread,
    interval_scale,
)

MODEL_FORMAT = "gtkit.shape_estimator"
MODEL_FORMAT_VERSION = 2
_READABLE_VERSIONS = (1, 2)
VARIANTS = ("dse", "tpe")
_FEATURE_RE = re.compile(r"^dl_ch(\d+)_p(\d+)$")
_TARGET_RE = re.compile(r"^([xy])_(\d+)$")
_RANGE_FLOOR = 1e-9  # a feature or coordinate with a smaller training range is treated as constant


class SigmaSummary:
    """Per-marker and per-sample summaries of a predicted sigma, shared by every estimator
    (:class:`ShapeEstimator`, the model-based and the ONNX one)."""

    @staticmethod
    def marker_sigma(sigma: np.ndarray) -> np.ndarray:
        """Radial sigma per marker ``sqrt(sx^2 + sy^2)``: ``(..., M, 2)`` -> ``(..., M)`` mm."""
        return np.sqrt(np.sum(np.square(sigma), axis=-1))

    def sample_sigma(self, sigma: np.ndarray) -> np.ndarray:
        """One uncertainty per sample, the largest radial marker sigma: ``(N, M, 2)`` -> ``(N,)`` mm."""
        return self.marker_sigma(np.asarray(sigma)).max(axis=-1)


class DistanceScore:
    """k-NN distance score: mean Euclidean distance of standardised inputs to their ``k``
    nearest reference rows (z-scored with the reference's own mean and std).

    ``ref``: ``(R, F)`` nm, the fit rows kept as reference; ``k``: neighbours. Calling it on
    ``(N, F)`` nm features returns ``(N,)``, unitless (in reference standard deviations).
    Torch-free, so the ONNX path (:mod:`gtkit.onnx_model`) scores exactly as the torch one.
    """

    def __init__(self, ref: np.ndarray, k: int) -> None:
        self.ref = np.asarray(ref, dtype=np.float64)
        self.k = int(k)
        self._tree: Any = None

    def __call__(self, features: np.ndarray, k: int | None = None) -> np.ndarray:
        from scipy.spatial import cKDTree

        f = np.asarray(features, dtype=np.float64).reshape(-1, self.ref.shape[1])
        if self._tree is None:
            mu, sd = self.ref.mean(axis=0), self.ref.std(axis=0)
            self._norm = (mu, np.where(sd > _RANGE_FLOOR, sd, 1.0))
            self._tree = cKDTree((self.ref - mu) / self._norm[1])
        kk = int(min(k or self.k, len(self.ref)))
        d, _ = self._tree.query((f - self._norm[0]) / self._norm[1], k=kk)
        return np.asarray(d, dtype=np.float64).reshape(len(f), kk).mean(axis=1)


def combined_score(scores: dict[str, Any], thresholds: dict[str, float]) -> np.ndarray:
    """Largest of the sample sigma and distance scores, each over its threshold ``(N,)``."""
    parts = [
        np.asarray(scores[name], dtype=np.float64) / max(thresholds[name], 1e-12)
        for name in ("sigma", "distance")
        if name in scores and name in thresholds
    ]
    if not parts:
        return np.asarray(scores["sigma"], dtype=np.float64)
    return np.max(parts, axis=0)


def warning_flags(
    sample_sigma: np.ndarray,
    distance: np.ndarray | None,
    method: str,
    thresholds: dict[str, float],
    sigma_threshold_mm: float,
) -> np.ndarray:
    """``(N,)`` bool warnings from the per-sample sigma ``(N,)`` mm and distance ``(N,)`` (or
    None) by ``method`` (``sigma``, ``distance``, ``combined``); without calibrated
    ``thresholds`` the sigma is compared with ``sigma_threshold_mm``."""
    if not thresholds:
        return sample_sigma > sigma_threshold_mm
    if method == "sigma":
        return sample_sigma > thresholds["sigma"]
    u: dict[str, Any] = {"sigma": sample_sigma}
    if distance is not None:
        u["distance"] = np.atleast_1d(distance)
    if method == "distance" and "distance" in u:
        return u["distance"] > thresholds["distance"]
    return combined_score(u, thresholds) > thresholds.get("combined", 1.0)


# --------------------------------------------------------------------------------------------
# configuration


# The recipes `train` chooses among on the table's own held-out bends (TrainConfig.search).
# Each overrides a few TrainConfig fields; "paper" is the paper's method with standardised
# outputs. Kept few and different on purpose: a search over many near-duplicates would overfit
# the validation bends and cost the user's time.
RECIPES: dict[str, dict[str, Any]] = {
    "paper": {},
    "low_dropout": {"dropout": 0.1},
    "wide": {"hidden": (1024, 512)},
    "large_batch": {"batch_size": 1024, "lr": 2e-3},
    "global_norm": {"target_norm": "global"},
    # the plain recipe of the paper's method (issue 15's reference): constant Adam 1e-3,
    # batch 256, early stop with patience 10; raced so the default is never worse than it
    # on the user's own validation bends
    "plain": {"lr_schedule": "constant", "patience": 10, "lr_patience": 0},
}
WARN_METHODS = ("sigma", "distance", "combined")


@dataclass(frozen=True)
class TrainConfig:
    """Training recipe of the shape network and its uncertainty (defaults chosen on randomised
    validation rigs, see ``benchmarks/uncertainty_family.py``).

    Attributes:
        variant: ``"dse"`` (all markers, output 2M) or ``"tpe"`` (tip only, output 2).
        hidden: hidden layer widths (paper: 512, 256).
        dropout: dropout probability after each hidden layer (paper: 0.3); also the MC rate.
        lr: Adam learning rate.
        weight_decay: Adam L2 weight decay (0 = none).
        batch_size: mini-batch size (samples).
        min_steps_per_epoch: on small tables the batch shrinks (never below 32) so an epoch
            still takes at least this many optimiser steps.
        max_epochs: hard cap on epochs.
        patience: stop after this many epochs without a better validation loss.
        lr_patience: halve the learning rate after this many epochs without improvement
            (``ReduceLROnPlateau``; 0 disables).
        min_lr: floor of the learning-rate schedule.
        target_norm: ``"standard"`` z-scores every output coordinate on the fit rows (the
            paper's recipe); ``"global"`` centres every coordinate on its mid-range and divides
            all by one common scale (loss proportional to mm^2: under-weights the base markers);
            ``"per_coordinate"`` min-max scales each output to [-1, 1]; ``"none"``: raw mm.
        holdout_unit: how validation/calibration rows are carved from the ``train`` rows:
            ``"bend"`` (whole bends, found from the tip's excursion from rest; each bend split
            into its loading and unloading sweeps when there are fewer than
            ``min_bends_for_whole`` bends), ``"run"`` (whole runs), ``"block"`` (contiguous
            ``block_s`` blocks of a run) or ``"auto"`` (= bend).
        block_s: length of one hold-out block (s) for ``holdout_unit = "block"``.
        min_bends_for_whole: see ``holdout_unit``.
        min_runs_for_run_split: kept for old config files; unused.
        val_fraction: fraction of training rows (by whole groups) for early stopping and the
            recipe choice.
        calib_fraction: fraction of training rows (by whole groups) for conformal calibration
            and the warning thresholds.
        coverage: target fraction of markers inside ``omega * sigma`` (split conformal).
        interval_mode: ``"per_marker"`` (one conformal omega per marker, each covering
            ``coverage`` of its marker) or ``"pooled"`` (one omega over all markers).
        sigma_quantile: quantile of the per-sample MC sigma on the calibration split used as
            the MC-only warning threshold (``sigma_threshold_mm``).
        warn_method: the score behind :meth:`ShapeEstimator.warning` (and ``gtkit live``):
            ``"sigma"`` (the predictive sigma: MC dropout, pooled over the members of an
            ensemble), ``"distance"`` (k-NN distance of the standardised inputs to the fit
            rows) or ``"combined"`` (the larger of the two, each divided by its calibration
            threshold).
        warn_quantile: each warning threshold is this quantile of its score on the calibration
            bends, so about ``1 - warn_quantile`` of in-distribution samples warn.
        warn_margin: the distance threshold is this multiple of its calibration quantile. Bends
            of a new run (a new reference state, drift) sit farther from the fit rows than
            held-out bends of the training runs: on validation rigs 101-103 the test runs'
            warning rate at the plain quantile was 0.6 / 7.5 / 1.4 % and at 2x 0 / 0 / 0.2 %,
            while the OOD rows' rate fell by 1-2 points only.
        The default warning is ``"distance"``: on validation rig 101 it caught every sample
        with a marker error > 1 mm at 0.6 % false alarms, against 1.8 % for ``"combined"`` and
        1 % recall for the MC sigma alone (``benchmarks/uncertainty_family.py``).
        ensemble: members of the deep ensemble (Lakshminarayanan et al., NeurIPS 2017), each
            trained from its own seed and batch order; 1 = a single network.
        knn_k: neighbours of the distance score.
        knn_max_ref: at most this many fit rows (seeded subsample) are kept as its reference.
        search: recipes from :data:`RECIPES` raced on the held-out validation bends by
            successive halving (:func:`gtkit.recipes.successive_halving`: all on half of
            ``search_rows``, the better half on ``search_rows``); the lowest median marker error
            on the val bends, averaged over its last 3 epochs, of the last rung wins (empty: use
            this config as it is). The default races the paper's recipe, a low-dropout variant
            and the plain recipe (constant Adam, patience 10), which cost the same per epoch; on
            validation rig 101 a race that also ran ``large_batch`` picked it for its fast start
            and ended worse.
        search_budget_s: wall-clock cap of the whole race (s), shared by its trainings in
            proportion to their rows; a training is cut only after half its epochs. A safety cap
            only: the race is by epochs (about 30 s of one core on 8 k rows); a tighter cap cut
            the first recipe to 1 epoch on a loaded box and decided the race by the load.
        search_epochs: epochs each recipe gets in every rung. Equal epochs, not equal time:
            under a loaded CPU a time share gave the first recipe 1 epoch and the second 13.
        search_rows: the last rung trains on at most this many fit rows (a seeded subsample;
            the validation bends stay whole), so that the race costs a fraction of the final
            training.
        max_train_s: wall-clock cap of the final network(s) after the search (s; shared
            equally by the members of an ensemble); each keeps its best epoch within it. With
            the defaults the paper preset (60 k training rows) trains in under 3 min on the
            2-core box; the cap only binds on a heavily loaded machine, and the cosine
            schedule then anneals by elapsed time so the run still ends on small steps.
        lr_schedule: ``"cosine"`` (anneal ``lr`` to ``min_lr`` over the planned epochs),
            ``"plateau"`` (halve after ``lr_patience`` epochs without improvement) or
            ``"constant"``.
        interval_scale: what the conformal omegas multiply: ``"spread"`` (the MC sigma's
            x/y direction with a size learned from the validation bends' errors, sigma and
            k-NN distance; :mod:`gtkit.uncertainty_scores`) or ``"sigma"`` (the MC sigma).
        point_estimate: the shape :meth:`ShapeEstimator.predict` returns with ``mc=True``:
            ``"mc_mean"`` (the mean of the K passes, the paper's Eq. 3), ``"deterministic"``
            (the network with dropout off, averaged over ensemble members: the net that early
            stopping selected; sigma stays the MC one) or ``"auto"`` (the one with the lower
            median marker error on the validation bends, stored in
            ``history["point_estimate"]``).
        train_samples: the final training's budget in sample passes (epochs x fit rows): the
            planned epochs are ``train_samples / fit rows`` within ``[5, max_epochs]``, so a
            table trains the same way whatever the load (60 k training rows: 36 epochs).
        mc_samples: default K of Monte-Carlo dropout (paper: 100); with an ensemble the K
            passes are shared among the members.
        seed: seeds the split, the weight init, the batch order and dropout.
        num_threads: torch intra-op threads for training. 1 by default: measured on the 2-core
            box, an epoch of 60 k samples at batch 1024 took 2.2 s with 1 thread and 19 s with 2
            when other work shares the cores (OpenMP barriers stall on a descheduled thread).
    """

    variant: str = "dse"
    hidden: tuple[int, ...] = (512, 256)
    dropout: float = 0.3
    lr: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 256
    min_steps_per_epoch: int = 32
    max_epochs: int = 300
    patience: int = 20
    lr_patience: int = 8
    min_lr: float = 1e-5
    target_norm: str = "standard"
    holdout_unit: str = "auto"
    block_s: float = 60.0
    min_bends_for_whole: int = 10
    min_runs_for_run_split: int = 30
    val_fraction: float = 0.15
    calib_fraction: float = 0.2
    coverage: float = 0.95
    interval_mode: str = "per_marker"
    sigma_quantile: float = 0.99
    warn_method: str = "distance"
    warn_quantile: float = 0.98
    warn_margin: float = 2.0
    ensemble: int = 1
    knn_k: int = 10
    knn_max_ref: int = 20000
    search: tuple[str, ...] = ("paper", "low_dropout", "plain")
    search_budget_s: float = 90.0
    search_epochs: int = 12
    search_rows: int = 8000
    max_train_s: float = 140.0
    lr_schedule: str = "cosine"
    train_samples: float = 1.4e6
    interval_scale: str = "spread"
    point_estimate: str = "auto"
    mc_samples: int = 100
    seed: int = 0
    num_threads: int = 1

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if not self.hidden or any(int(h) <= 0 for h in self.hidden):
            raise ConfigError(f"hidden must be positive widths, got {self.hidden!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "search", tuple(str(r) for r in self.search))
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.target_norm not in ("standard", "global", "per_coordinate", "none"):
            raise ConfigError(
                f"target_norm must be standard|global|per_coordinate|none, got {self.target_norm!r}"
            )
        if self.interval_mode not in ("per_marker", "pooled"):
            raise ConfigError(
                f"interval_mode must be per_marker|pooled, got {self.interval_mode!r}"
            )
        if self.holdout_unit not in ("auto", "bend", "block", "run"):
            raise ConfigError(
                f"holdout_unit must be auto|bend|block|run, got {self.holdout_unit!r}"
            )
        if self.warn_method not in WARN_METHODS:
            raise ConfigError(
                f"warn_method must be one of {WARN_METHODS}, got {self.warn_method!r}"
            )
        unknown = [r for r in self.search if r not in RECIPES]
        if unknown:
            raise ConfigError(f"search: unknown recipe(s) {unknown} (known: {sorted(RECIPES)})")
        for name in ("val_fraction", "calib_fraction"):
            if not 0.0 < getattr(self, name) < 0.5:
                raise ConfigError(f"{name} must be in (0, 0.5), got {getattr(self, name)}")
        if not 0.0 < self.coverage < 1.0 or not 0.0 < self.sigma_quantile <= 1.0:
            raise ConfigError("coverage must be in (0, 1) and sigma_quantile in (0, 1]")
        if self.warn_margin < 1.0:
            raise ConfigError(f"warn_margin must be >= 1, got {self.warn_margin}")
        if not 0.5 <= self.warn_quantile < 1.0:
            raise ConfigError(f"warn_quantile must be in [0.5, 1), got {self.warn_quantile}")
        for name in ("batch_size", "max_epochs", "mc_samples", "num_threads", "ensemble", "knn_k"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if min(self.lr, self.block_s, self.search_budget_s, self.max_train_s) <= 0:
            raise ConfigError("lr, block_s, search_budget_s and max_train_s must be > 0")
        if self.search_epochs < 1:
            raise ConfigError(f"search_epochs must be >= 1, got {self.search_epochs}")
        if self.search_rows < 100:
            raise ConfigError(f"search_rows must be >= 100, got {self.search_rows}")
        if self.lr_schedule not in SCHEDULES:
            raise ConfigError(f"lr_schedule must be one of {SCHEDULES}, got {self.lr_schedule!r}")
        if self.point_estimate not in POINT_ESTIMATES:
            raise ConfigError(
                f"point_estimate must be one of {POINT_ESTIMATES}, got {self.point_estimate!r}"
            )
        if self.interval_scale not in ("spread", "sigma"):
            raise ConfigError(f"interval_scale must be spread|sigma, got {self.interval_scale!r}")
        if not self.train_samples > 0:
            raise ConfigError(f"train_samples must be > 0, got {self.train_samples}")

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        """Build from a dict (e.g. the ``[train]`` table of a TOML file); unknown keys raise."""
        return from_mapping(cls, dict(data), source)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> TrainConfig:
        """Read a TOML file: either top-level keys or a ``[train]`` table."""
        data = load_toml(path)
        if "train" in data and isinstance(data["train"], dict):
            data = data["train"]
        return cls.from_dict(data, source=str(path))

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (tuples as lists) for saving."""
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["search"] = list(self.search)
        return d


# --------------------------------------------------------------------------------------------
# the training table


def feature_columns(schema: Any) -> list[str]:
    """Names of the mode-corrected FBG feature columns ``dl_ch{c}_p{g}`` in (c, g) order.

    ``schema``: a ``pyarrow.Schema``/``Table`` or a list of column names.
    """
    names = _names(schema)
    found = [(int(m[1]), int(m[2]), n) for n in names if (m := _FEATURE_RE.match(n))]
    return [n for _, _, n in sorted(found)]


def target_columns(schema: Any) -> list[str]:
    """Names of the marker columns: ``x_1..x_N`` then ``y_1..y_N`` (marker order)."""
    names = _names(schema)
    found = [(m[1], int(m[2]), n) for n in names if (m := _TARGET_RE.match(n))]
    xs = [n for c, _, n in sorted(found) if c == "x"]
    ys = [n for c, _, n in sorted(found) if c == "y"]
    return xs + ys


def _names(schema: Any) -> list[str]:
    if hasattr(schema, "schema"):
        schema = schema.schema
    if hasattr(schema, "names"):
        return list(schema.names)
    return list(schema)


@dataclass
class TableData:
    """The numeric content of a training table, as numpy arrays.

    Attributes:
        features: ``(N, F)`` float64 nm, mode-corrected shifts.
        shapes: ``(N, M, 2)`` float64 mm, marker positions relative to marker 1.
        run, experiment, split, frame: ``(N,)`` str arrays.
        t: ``(N,)`` float64 s.
        feature_names: the F feature column names.
        metadata: the table's key/value metadata, decoded as str.
        source: where it came from (for error messages).
    """

    features: np.ndarray
    shapes: np.ndarray
    run: np.ndarray
    experiment: np.ndarray
    split: np.ndarray
    frame: np.ndarray
    t: np.ndarray
    feature_names: list[str]
    metadata: dict[str, str]
    source: str

    @property
    def n_markers(self) -> int:
        """Number of markers N of the table."""
        return int(self.shapes.shape[1])

    def subset(self, mask: np.ndarray) -> TableData:
        """Rows where the boolean ``mask`` (N,) is true."""
        return dataclasses.replace(
            self,
            features=self.features[mask],
            shapes=self.shapes[mask],
            run=self.run[mask],
            experiment=self.experiment[mask],
            split=self.split[mask],
            frame=self.frame[mask],
            t=self.t[mask],
        )

    def fbg_processor(self) -> dict[str, Any] | None:
        """The FbgProcessor dict stored under ``gtkit.fbg_processor``, or None."""
        raw = self.metadata.get("gtkit.fbg_processor")
        if raw is None:
            return None
        try:
            return json.loads(raw)
        except json.JSONDecodeError as exc:
            raise InputError(f"{self.source}: metadata gtkit.fbg_processor is not JSON") from exc


def load_table(table: Any) -> TableData:
    """Read a training table (``pyarrow.Table`` or path to Parquet) into :class:`TableData`.

    Raises :class:`InputError` naming the file when columns are missing or malformed.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    if isinstance(table, TableData):
        return table
    source = "<table>"
    if isinstance(table, (str, os.PathLike)):
        source = str(table)
        try:
            table = pq.read_table(source)
        except FileNotFoundError as exc:
            raise InputError(f"{source}: training table not found") from exc
        except (OSError, pa.ArrowInvalid) as exc:
            raise InputError(f"{source}: not a readable Parquet file ({exc})") from exc
    if not isinstance(table, pa.Table):
        raise InputError(f"{source}: expected a pyarrow.Table or a Parquet path")
    feats = feature_columns(table)
    targs = target_columns(table)
    missing = [
        c for c in ("run", "experiment", "split", "frame", "t") if c not in table.column_names
    ]
    if missing:
        raise InputError(f"{source}: training table lacks column(s) {missing}")
    if not feats:
        raise InputError(f"{source}: training table has no dl_ch*_p* feature columns")
    n_x = sum(1 for c in targs if c.startswith("x_"))
    if n_x == 0 or len(targs) != 2 * n_x:
        raise InputError(f"{source}: training table needs matching x_k/y_k marker columns")
    expected = [f"x_{k}" for k in range(1, n_x + 1)] + [f"y_{k}" for k in range(1, n_x + 1)]
    if targs != expected:
        raise InputError(f"{source}: marker columns must be x_1..x_{n_x}, y_1..y_{n_x}")
    if table.num_rows == 0:
        raise InputError(f"{source}: training table is empty")

    def num(cols: list[str]) -> np.ndarray:
        return np.column_stack(
            [table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in cols]
        )

    def text(col: str) -> np.ndarray:
        return np.asarray(table.column(col).to_pylist(), dtype=object).astype(str)

    xy = num(targs)
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    return TableData(
        features=num(feats),
        shapes=np.stack([xy[:, :n_x], xy[:, n_x:]], axis=-1),
        run=text("run"),
        experiment=text("experiment"),
        split=text("split"),
        frame=text("frame"),
        t=table.column("t").to_numpy(zero_copy_only=False).astype(np.float64),
        feature_names=feats,
        metadata=meta,
        source=source,
    )


def bend_labels(data: TableData, halves: bool = False, min_rows: int = 15) -> np.ndarray:
    """Number the bends of every run: ``(N,)`` int, -1 for rows at rest between bends.

    A bend is a maximal stretch of rows whose chord (tip distance from marker 1, longest when
    the CDM is straight) is shorter than the run's longest by more than 10 % of the run's
    largest shortening; stretches under ``min_rows`` rows are noise and count as rest. Rest
    rows then join the nearest bend in time, so every row belongs to a bend of its run. With
    ``halves`` each bend is split at its largest excursion into its loading and unloading
    sweep. Labels are unique over the table and numbered in (run, time) order.
    """
    labels = np.full(len(data.t), -1, dtype=np.int64)
    nxt = 0
    for r in sorted(np.unique(data.run).tolist()):
        idx = np.flatnonzero(data.run == r)
        idx = idx[np.argsort(data.t[idx], kind="stable")]
        chord = np.linalg.norm(data.shapes[idx, -1, :], axis=1)
        d = float(chord.max()) - chord
        moving = d > 0.1 * max(float(d.max()), 1e-9)
        lab = np.full(len(idx), -1, dtype=np.int64)
        starts = np.flatnonzero(moving & ~np.concatenate([[False], moving[:-1]]))
        k = 0
        for s0 in starts:
            e = s0
            while e + 1 < len(idx) and moving[e + 1]:
                e += 1
            if e + 1 - s0 < min_rows:
                continue
            lab[s0 : e + 1] = k
            if halves and e > s0:
                peak = s0 + int(np.argmax(d[s0 : e + 1]))
                lab[s0 : e + 1] = 2 * k
                lab[peak + 1 : e + 1] = 2 * k + 1
            k += 1
        if (lab < 0).all():
            lab[:] = 0
        else:
            # rest rows join the nearest moving row's bend (ties: the earlier one)
            mv = np.flatnonzero(lab >= 0)
            pos = np.searchsorted(mv, np.arange(len(idx)))
            left = mv[np.clip(pos - 1, 0, len(mv) - 1)]
            right = mv[np.clip(pos, 0, len(mv) - 1)]
            near = np.where(
                np.abs(np.arange(len(idx)) - left) <= np.abs(right - np.arange(len(idx))),
                left,
                right,
            )
            lab = np.where(lab >= 0, lab, lab[near])
        _, lab = np.unique(lab, return_inverse=True)
        labels[idx] = lab + nxt
        nxt += int(lab.max()) + 1
    return labels


def holdout_groups(data: TableData, config: TrainConfig) -> tuple[np.ndarray, str]:
    """Assign every row to a hold-out group; returns ``(group id (N,) int, unit name)``.

    Groups are whole bends (or their loading/unloading sweeps on tables with few bends),
    whole runs or contiguous ``block_s`` blocks of one run (see :class:`TrainConfig`); ids are
    numbered in sorted (run, time) order so they are stable.
    """
    unit = config.holdout_unit
    if unit in ("auto", "bend"):
        gid = bend_labels(data)
        if int(gid.max()) + 1 >= config.min_bends_for_whole:
            return gid, "bend"
        return bend_labels(data, halves=True), "half-bend"
    if unit == "run":
        _, gid = np.unique(data.run, return_inverse=True)
        return gid.astype(np.int64), "run"
    runs = np.unique(data.run)
    keys = np.empty(len(data.t), dtype=object)
    for r in runs:
        m = data.run == r
        block = np.floor((data.t[m] - data.t[m].min()) / config.block_s).astype(np.int64)
        keys[m] = [f"{r}\x00{b:09d}" for b in block]
    _, gid = np.unique(keys.astype(str), return_inverse=True)
    return gid.astype(np.int64), f"block:{config.block_s:g}s"


def split_roles(data: TableData, config: TrainConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """Split the ``train`` rows into fit / val / calib by whole groups (seeded).

    Returns ``(role (N,) str array with "fit"|"val"|"calib"|"" (not a train row), info)``.
    Raises :class:`ConfigError` when there are too few groups to hold any out.
    """
    is_train = data.split == "train"
    if not is_train.any():
        raise InputError(f"{data.source}: no rows with split == 'train'")
    train = data.subset(is_train)
    gid, unit = holdout_groups(train, config)
    n_groups = int(gid.max()) + 1
    if n_groups < 3:
        raise ConfigError(
            f"{data.source}: only {n_groups} hold-out group(s) ({unit}) in the training rows; "
            "need >= 3 (lower block_s or use holdout_unit='block')"
        )
    rng = np.random.default_rng(config.seed)
    # stratified by experiment: groups are taken round-robin over the experiments (each
    # experiment's groups and the experiments' order shuffled), so val and calib each see as
    # many placements as their size allows, as the test runs do
    exp_of_group = np.empty(n_groups, dtype=object)
    exp_of_group[gid] = train.experiment
    per_exp = [
        rng.permutation(np.flatnonzero(exp_of_group == e)).tolist()
        for e in rng.permutation(sorted(set(exp_of_group.tolist())))
    ]
    order = []
    while any(per_exp):
        for q in per_exp:
            if q:
                order.append(q.pop(0))
    order = np.asarray(order, dtype=np.int64)
    sizes = np.bincount(gid, minlength=n_groups)
    n = len(gid)
    role_of_group = np.full(n_groups, "fit", dtype=object)
    pos = 0
    for name, frac in (("val", config.val_fraction), ("calib", config.calib_fraction)):
        goal, acc = frac * n, 0
        # whole groups until the next one would overshoot the goal by more than half its size;
        # at least one group per role and at least one left over for fitting
        while pos < n_groups - 1:
            size = sizes[order[pos]]
            if acc > 0 and acc + size / 2 > goal:
                break
            role_of_group[order[pos]] = name
            acc += size
            pos += 1
    role_train = role_of_group[gid].astype(str)
    if not (role_train == "fit").any():
        raise ConfigError(f"{data.source}: no training rows left to fit after the hold-out")
    role = np.full(len(data.t), "", dtype=object)
    role[is_train] = role_train
    info = {
        "unit": unit,
        "n_groups": n_groups,
        "rows": {r: int((role_train == r).sum()) for r in ("fit", "val", "calib")},
    }
    return role.astype(str), info


# --------------------------------------------------------------------------------------------
# the network


def _build_mlp(n_in: int, hidden: tuple[int, ...], n_out: int, dropout: float) -> Any:
    import torch.nn as nn

    layers: list[Any] = []
    width = n_in
    for h in hidden:
        layers += [nn.Linear(width, int(h)), nn.ReLU(), nn.Dropout(dropout)]
        width = int(h)
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


def _linear_weights(net: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ``(W (out, in), b (out,))`` float32 pairs of the network's Linear layers, in order."""
    import torch.nn as nn

    return [
        (
            m.weight.detach().cpu().numpy().astype(np.float32),
            m.bias.detach().cpu().numpy().astype(np.float32),
        )
        for m in net
        if isinstance(m, nn.Linear)
    ]


def mc_forward_torch(
    weights: list[tuple[Any, Any]], x: Any, k: int, p: float, generator: Any, chunk: int = 64
) -> tuple[Any, Any]:
    """Monte-Carlo dropout through a ReLU MLP in torch, all K passes in one batched call.

    The first layer's pre-activation does not depend on the dropout masks (dropout acts on its
    output), so it is computed once per sample and only expanded to the K passes afterwards.

    Args:
        weights: ``[(W (out, in), b (out,))]`` float32 tensors, the last pair the output layer.
        x: ``(N, F)`` float32 tensor, normalised inputs.
        k: number of passes K.
        p: dropout probability; kept units are scaled by ``1 / (1 - p)`` (inverted dropout).
        generator: a ``torch.Generator`` for the masks.
        chunk: samples per batched call (bounds memory at ``chunk * K * width`` floats).

    Returns:
        ``(mean (N, O), std (N, O))`` float32 tensors, std with the 1/K normalisation (Eq. 4).
    """
    import torch

    keep = 1.0 - p
    means, stds = [], []
    with torch.inference_mode():
        for i0 in range(0, x.shape[0], chunk):
            xb = x[i0 : i0 + chunk]
            nb = xb.shape[0]
            w0, b0 = weights[0]
            h = torch.relu(torch.addmm(b0, xb, w0.T))  # (nb, H1), shared by all passes
            h = h.unsqueeze(1).expand(nb, k, h.shape[1]).reshape(nb * k, -1)
            for w, b in weights[1:]:
                if p > 0:
                    mask = torch.empty_like(h).bernoulli_(keep, generator=generator)
                    h = h * mask * (1.0 / keep)
                h = torch.addmm(b, h, w.T)
                if w is not weights[-1][0]:
                    h = torch.relu(h)
            y = h.reshape(nb, k, -1)
            means.append(y.mean(1))
            stds.append(y.std(1, correction=0))
    return torch.cat(means), torch.cat(stds)


def _rust_kernel() -> Any:
    """The compiled MC-dropout kernel class ``gtkit._gtkit.McDropoutMlp``, or None if absent."""
    try:
        from . import _gtkit
    except ImportError:
        return None
    return getattr(_gtkit, "McDropoutMlp", None)


class ShapeEstimator(SigmaSummary):
    """A trained shape network with its normalisation, uncertainty calibration and metadata.

    Use :func:`train` to make one and :meth:`load` to read one. :meth:`predict` maps
    mode-corrected FBG shifts ``(N, F)`` nm to marker positions ``(N, M, 2)`` mm (marker 1 at
    the origin; M = 30 for DSE, 1 for TPE) and their per-coordinate MC-dropout sigma in mm.

    Attributes:
        config: the :class:`TrainConfig` it was trained with.
        feature_names: the F input columns, in order.
        markers: ``(M,)`` 1-based marker indices of the outputs.
        omega: pooled split-conformal multiplier (float) over all markers; a marker is inside
            ``u = omega * sigma`` when ``(ex/ux)^2 + (ey/uy)^2 <= 1``.
        omega_markers: ``(M,)`` per-marker conformal multipliers; :meth:`interval` uses them
            when ``config.interval_mode == "per_marker"`` (the default).
        sigma_threshold_mm: warn when :meth:`sample_sigma` exceeds this (mm).
        fbg_processor: the table's FbgProcessor dict (or None), to rebuild the live features.
        history: training history (per-epoch losses, split info, calibration numbers).
    """

    def __init__(
        self,
        *,
        config: TrainConfig,
        state_dict: dict[str, Any],
        feature_names: list[str],
        markers: list[int],
        x_min: np.ndarray,
        x_range: np.ndarray,
        y_offset: np.ndarray,
        y_scale: np.ndarray,
        omega: float = float("nan"),
        omega_markers: Any = None,
        sigma_threshold_mm: float = float("nan"),
        fbg_processor: dict[str, Any] | None = None,
        history: dict[str, Any] | None = None,
        members: list[dict[str, Any]] | None = None,
        knn_ref: Any = None,
        warn_thresholds: dict[str, float] | None = None,
    ) -> None:
        import torch

        self.config = config
        self.feature_names = list(feature_names)
        self.markers = np.asarray(markers, dtype=np.int64)
        self.x_min = np.asarray(x_min, dtype=np.float64)
        self.x_range = np.asarray(x_range, dtype=np.float64)
        self.y_offset = np.asarray(y_offset, dtype=np.float64)
        self.y_scale = np.asarray(y_scale, dtype=np.float64)
        self.omega = float(omega)
        self.omega_markers = (
            np.full(len(markers), self.omega)
            if omega_markers is None
            else np.asarray(omega_markers, dtype=np.float64)
        )
        self.sigma_threshold_mm = float(sigma_threshold_mm)
        self.fbg_processor = fbg_processor
        self.history = history or {}
        self.warn_thresholds = dict(warn_thresholds or {})
        n_out = 2 * len(self.markers)
        self.nets = []
        for sd in [state_dict, *(members or [])]:
            net = _build_mlp(len(self.feature_names), tuple(config.hidden), n_out, config.dropout)
            net.load_state_dict(sd)
            net.eval()
            self.nets.append(net)
        self.net = self.nets[0]
        self._weights_np_all = [_linear_weights(n) for n in self.nets]
        self._weights_np = self._weights_np_all[0]
        self._weights_t_all = [
            [(torch.from_numpy(w), torch.from_numpy(b)) for w, b in wn]
            for wn in self._weights_np_all
        ]
        self._weights_t = self._weights_t_all[0]
        self._kernels: list[Any] = [None] * len(self.nets)
        self._plain_kernels: list[Any] = [None] * len(self.nets)
        self._calls = 0
        self.knn_ref = (
            None
            if knn_ref is None
            else np.asarray(knn_ref, dtype=np.float64).reshape(-1, len(self.feature_names))
        )
        self._tree: Any = None
        self.timing: dict[str, Any] = {}  # wall-clock seconds of train(), not saved

    # ---- shapes and normalisation

    @property
    def variant(self) -> str:
        """``"dse"`` or ``"tpe"``."""
        return self.config.variant

    @property
    def n_markers(self) -> int:
        """Number of output markers M."""
        return int(len(self.markers))

    @property
    def n_members(self) -> int:
        """Networks in the ensemble (1 = a single network)."""
        return len(self.nets)

    def _normalise(self, features: np.ndarray) -> np.ndarray:
        return ((features - self.x_min) / self.x_range).astype(np.float32)

    def _check_features(self, features: Any) -> tuple[np.ndarray, bool]:
        f = np.asarray(features, dtype=np.float64)
        single = f.ndim == 1
        if single:
            f = f[None, :]
        if f.ndim != 2 or f.shape[1] != len(self.feature_names):
            raise InputError(
                f"features must be (N, {len(self.feature_names)}) or ({len(self.feature_names)},) nm, "
                f"got shape {np.shape(features)}"
            )
        return f, single

    def _to_shape(self, y: np.ndarray, std: bool) -> np.ndarray:
        """Normalised network outputs ``(N, 2M)`` -> ``(N, M, 2)`` mm (x block, then y block)."""
        y = y.astype(np.float64) * self.y_scale + (0.0 if std else self.y_offset)
        m = self.n_markers
        return np.stack([y[:, :m], y[:, m:]], axis=-1)

    # ---- inference

    def predict(
        self,
        features: Any,
        k: int | None = None,
        mc: bool = True,
        seed: int | None = None,
        *,
        backend: str = "auto",
        num_threads: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Estimate the shape and its MC-dropout uncertainty.

        Args:
            features: ``(N, F)`` or ``(F,)`` float nm, mode-corrected shifts in
                :attr:`feature_names` order.
            k: Monte-Carlo passes K (default ``config.mc_samples``, 100).
            mc: False gives the deterministic network (dropout off) and sigma = 0.
            seed: seeds the dropout masks; None draws a fresh, reproducible seed from the
                estimator's own stream (config seed + call count).
            backend: ``"rust"`` (the compiled kernel, fastest), ``"torch"`` or ``"auto"`` (rust
                when compiled in). The two give statistically identical, not bitwise equal, draws.
            num_threads: threads for a batch (None: 1 for a single sample, else all cores).

        Returns:
            ``(shape, sigma)``: ``(N, M, 2)`` float64 mm each (``(M, 2)`` for a single sample);
            shape is the MC mean (Eq. 3), sigma the per-coordinate standard deviation (Eq. 4).
        """
        f, single = self._check_features(features)
        xn = self._normalise(f)
        k = int(self.config.mc_samples if k is None else k)
        if k < 1:
            raise ConfigError(f"k must be >= 1, got {k}")
        if seed is None:
            seed = (self.config.seed * 1_000_003 + self._calls) % (2**63)
            self._calls += 1
        mean, std = self._members_forward(xn, k, mc, int(seed), backend, num_threads)
        if mc and self.history.get("point_estimate") == "deterministic":
            mean = deterministic_mean(self, xn)
        shape, sigma = self._to_shape(mean, False), self._to_shape(std, True)
        if single:
            return shape[0], sigma[0]
        return shape, sigma

    def _members_forward(
        self,
        xn: np.ndarray,
        k: int,
        mc: bool,
        seed: int,
        backend: str,
        num_threads: int | None,
        members: list[int] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std ``(N, 2M)`` (normalised units) over the given members (default all).

        Each of M members gets ``ceil(K / M)`` MC passes, so an ensemble costs about what one
        network's K passes cost; the predictive variance is the law of total variance, the mean
        of the members' MC variances plus the variance of their means.
        """
        use = list(range(self.n_members)) if members is None else list(members)
        k_m = max(1, math.ceil(k / len(use)))
        means, vars_ = [], []
        for j, i in enumerate(use):
            if not mc or self.config.dropout == 0.0:
                m_i = self._forward_plain(xn, i)
                v_i = np.zeros_like(m_i)
            else:
                m_i, s_i = self._forward_mc(xn, k_m, seed + 7919 * j, backend, num_threads, i)
                v_i = s_i.astype(np.float64) ** 2
            means.append(m_i.astype(np.float64))
            vars_.append(v_i)
        if len(use) == 1:
            return means[0], np.sqrt(vars_[0])
        mu = np.mean(means, axis=0)
        var = np.mean(vars_, axis=0) + np.var(means, axis=0)
        return mu, np.sqrt(var)

    def _forward_plain(self, xn: np.ndarray, member: int = 0) -> np.ndarray:
        import torch

        kernel_cls = _rust_kernel() if len(xn) <= 16 else None
        if kernel_cls is not None:
            # a live-size call: the compiled kernel with p = 0 skips torch's per-call overhead,
            # which is most of a one-sample forward (and five of them for an ensemble)
            if self._plain_kernels[member] is None:
                wn = self._weights_np_all[member]
                self._plain_kernels[member] = kernel_cls(
                    [w for w, _ in wn], [b for _, b in wn], 0.0
                )
            mean, _ = self._plain_kernels[member].run(np.ascontiguousarray(xn), 1, 0, 1)
            return np.asarray(mean)
        with torch.inference_mode():
            return self.nets[member](torch.from_numpy(xn)).numpy()

    def _forward_mc(
        self,
        xn: np.ndarray,
        k: int,
        seed: int,
        backend: str,
        num_threads: int | None,
        member: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        if backend not in ("auto", "rust", "torch"):
            raise ConfigError(f"backend must be auto|rust|torch, got {backend!r}")
        kernel_cls = _rust_kernel() if backend in ("auto", "rust") else None
        if backend == "rust" and kernel_cls is None:
            raise ConfigError("backend='rust' but gtkit._gtkit has no McDropoutMlp (rebuild gtkit)")
        if kernel_cls is not None:
            if self._kernels[member] is None:
                wn = self._weights_np_all[member]
                self._kernels[member] = kernel_cls(
                    [w for w, _ in wn], [b for _, b in wn], float(self.config.dropout)
                )
            threads = num_threads if num_threads is not None else (1 if len(xn) == 1 else 0)
            mean, std = self._kernels[member].run(np.ascontiguousarray(xn), k, seed, threads)
            return np.asarray(mean), np.asarray(std)
        import torch

        gen = torch.Generator().manual_seed(seed)
        old = torch.get_num_threads()
        if num_threads:
            torch.set_num_threads(num_threads)
        try:
            mean, std = mc_forward_torch(
                self._weights_t_all[member],
                torch.from_numpy(xn),
                k,
                float(self.config.dropout),
                gen,
            )
        finally:
            torch.set_num_threads(old)
        return mean.numpy(), std.numpy()

    # ---- uncertainty scores and the warning

    def distance(self, features: Any, k: int | None = None) -> np.ndarray:
        """k-NN distance score: mean Euclidean distance of the standardised inputs to their
        ``k`` nearest fit rows (z-scored with the reference's own mean and std).

        ``features``: ``(N, F)`` or ``(F,)`` nm. Returns ``(N,)`` (or a float), unitless (in
        reference standard deviations). Large far from the training data, whatever the
        network does there, which MC dropout alone cannot promise.
        """
        if self.knn_ref is None:
            raise ConfigError("this model has no k-NN reference (trained by an older gtkit)")
        f, single = self._check_features(features)
        if self._tree is None:
            self._tree = DistanceScore(self.knn_ref, self.config.knn_k)
        d = self._tree(f, k)
        return float(d[0]) if single else d

    def _combined(self, u: dict[str, Any]) -> np.ndarray:
        """Largest of the sample sigma and distance scores, each over its threshold."""
        return combined_score(u, self.warn_thresholds)

    def uncertainty(
        self,
        features: Any,
        k: int | None = None,
        seed: int | None = None,
        *,
        backend: str = "auto",
        num_threads: int | None = None,
    ) -> dict[str, Any]:
        """Every uncertainty score gtkit offers, side by side, for ``(N, F)`` nm features.

        Returns a dict: ``shape``, ``sigma`` ``(N, M, 2)`` mm (as :meth:`predict`) and
        ``scores``, per-sample scores ``(N,)``: ``sigma`` (largest radial marker sigma of the predictive sigma, mm),
        ``mc`` (the same for MC dropout of the first network alone, the paper's method, mm),
        ``ensemble`` (spread of the members' deterministic outputs, mm; ensembles only),
        ``distance`` (:meth:`distance`) and ``combined`` (largest of sigma and distance over
        their thresholds; > 1 warns when ``warn_method = "combined"``).
        """
        f, _ = self._check_features(features)
        kk = int(self.config.mc_samples if k is None else k)
        if seed is None:
            seed = (self.config.seed * 1_000_003 + self._calls) % (2**63)
            self._calls += 1
        shape, sigma = self.predict(f, k=kk, seed=seed, backend=backend, num_threads=num_threads)
        xn = self._normalise(f)
        scores: dict[str, Any] = {"sigma": self.sample_sigma(sigma)}
        if self.n_members > 1:
            _, s0 = self._members_forward(xn, kk, True, int(seed) + 1, backend, num_threads, [0])
            scores["mc"] = self.sample_sigma(self._to_shape(s0, True))
            means = np.stack([self._forward_plain(xn, i) for i in range(self.n_members)])
            spread = self._to_shape(means.std(axis=0).astype(np.float64), True)
            scores["ensemble"] = self.sample_sigma(spread)
        else:
            scores["mc"] = scores["sigma"]
        if self.knn_ref is not None:
            scores["distance"] = np.atleast_1d(self.distance(f))
        if self.warn_thresholds:
            scores["combined"] = self._combined(scores)
        return {"shape": shape, "sigma": sigma, "scores": scores}

    def warning(self, features: Any, sigma: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: do not trust these estimates, by ``config.warn_method``.

        ``features``: ``(N, F)`` nm, the inputs of a :meth:`predict` call; ``sigma``: its
        ``(N, M, 2)`` mm output. Thresholds come from the calibration bends
        (:func:`calibrate`); a model without them falls back to :attr:`sigma_threshold_mm`.
        """
        sig = self.sample_sigma(np.asarray(sigma).reshape(-1, self.n_markers, 2))
        needs_distance = self.warn_thresholds and self.config.warn_method != "sigma"
        dist = self.distance(features) if needs_distance and self.knn_ref is not None else None
        return warning_flags(
            sig, dist, self.config.warn_method, self.warn_thresholds, self.sigma_threshold_mm
        )

    def warn(self, sigma: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the sample's sigma is above :attr:`sigma_threshold_mm` (do not trust)."""
        return self.sample_sigma(sigma) > self.sigma_threshold_mm

    def interval(self, sigma: np.ndarray, features: Any = None) -> np.ndarray:
        """The conformal interval half-widths ``u = omega * scale``, same shape as sigma
        ``(..., M, 2)`` mm (per-marker omega unless ``interval_mode == "pooled"``); the scale
        is the learned spread of :mod:`gtkit.uncertainty_scores` when ``features`` ``(N, F)``
        nm are given and the model has one, else sigma."""
        return self.interval_omega()[:, None] * interval_scale(self, sigma, features)

    def interval_omega(self) -> np.ndarray:
        """The multiplier applied to each marker's sigma, ``(M,)``."""
        if self.config.interval_mode == "pooled":
            return np.full(self.n_markers, self.omega)
        return self.omega_markers

    # ---- persistence

    def to_dict(self) -> dict[str, Any]:
        """Everything :meth:`save` writes (tensors and plain Python values)."""
        import torch

        return {
            "format": MODEL_FORMAT,
            "version": MODEL_FORMAT_VERSION,
            "config": self.config.to_dict(),
            "state_dict": {k: v.detach().clone() for k, v in self.net.state_dict().items()},
            "feature_names": list(self.feature_names),
            "markers": [int(m) for m in self.markers],
            "normalisation": {
                "x_min": torch.from_numpy(self.x_min.copy()),
                "x_range": torch.from_numpy(self.x_range.copy()),
                "y_offset": torch.from_numpy(self.y_offset.copy()),
                "y_scale": torch.from_numpy(self.y_scale.copy()),
            },
            "omega": self.omega,
            "omega_markers": [float(v) for v in self.omega_markers],
            "sigma_threshold_mm": self.sigma_threshold_mm,
            "warn_thresholds": {k: float(v) for k, v in sorted(self.warn_thresholds.items())},
            "members": [
                {k: v.detach().clone() for k, v in n.state_dict().items()} for n in self.nets[1:]
            ],
            "knn_ref": torch.from_numpy(self.knn_ref.astype(np.float32))
            if self.knn_ref is not None
            else None,
            "fbg_processor": json.dumps(self.fbg_processor, sort_keys=True)
            if self.fbg_processor is not None
            else "",
            "history": json.dumps(self.history, sort_keys=True),
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the model as one ``torch.save`` file (atomically); returns the path."""
        import torch

        p = Path(path)
        # through a buffer: torch.save names the archive's root folder after the file, and the
        # temporary name of an atomic write would make the bytes differ from run to run
        buf = io.BytesIO()
        torch.save(self.to_dict(), buf)
        write_bytes_atomic(p, buf.getvalue())
        return p

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ShapeEstimator:
        """Read a model written by :meth:`save`; raises :class:`InputError` naming the file."""
        import pickle
        import zipfile

        import torch

        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: model file not found")
        try:
            d = torch.load(p, map_location="cpu", weights_only=True)
        except (
            RuntimeError,
            pickle.UnpicklingError,
            zipfile.BadZipFile,
            EOFError,
            OSError,  # a truncated zip: torch's reader seeks past the end
            ValueError,
        ) as exc:
            raise InputError(f"{p}: not a gtkit model file ({exc.__class__.__name__})") from None
        if not isinstance(d, dict) or d.get("format") != MODEL_FORMAT:
            raise InputError(f"{p}: not a gtkit model file (format tag missing)")
        if d.get("version") not in _READABLE_VERSIONS:
            raise InputError(f"{p}: model format version {d.get('version')} is not supported")
        norm = d["normalisation"]
        fbg = d.get("fbg_processor") or ""
        return cls(
            config=TrainConfig.from_dict(d["config"], source=str(p)),
            state_dict=d["state_dict"],
            feature_names=d["feature_names"],
            markers=d["markers"],
            x_min=norm["x_min"].numpy(),
            x_range=norm["x_range"].numpy(),
            y_offset=norm["y_offset"].numpy(),
            y_scale=norm["y_scale"].numpy(),
            omega=d["omega"],
            omega_markers=d.get("omega_markers"),
            sigma_threshold_mm=d["sigma_threshold_mm"],
            fbg_processor=json.loads(fbg) if fbg else None,
            history=json.loads(d["history"]),
            members=d.get("members") or [],
            knn_ref=d["knn_ref"].numpy() if d.get("knn_ref") is not None else None,
            warn_thresholds=d.get("warn_thresholds") or {},
        )

    def export_torchscript(self, path: str | os.PathLike[str]) -> Path:
        """Export for deployment outside Python (TorchScript, loadable from LibTorch/C++).

        The exported module's ``forward(features (N, F) float32 nm, k: int, mc: bool)`` returns
        ``(shape (N, M, 2), sigma (N, M, 2))`` float32 mm, normalisation included; with ``mc``
        the K passes run with dropout on (seed with ``torch.manual_seed`` in the host). Its
        attributes ``omega``, ``omega_markers`` (list, per marker) and ``sigma_threshold_mm``
        carry the calibration.
        """
        import torch

        module = _ExportedEstimator(self)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            scripted = torch.jit.script(module)
            p = Path(path)
            with atomic_path(p) as tmp:
                scripted.save(str(tmp))
        return p


def load_torchscript(path: str | os.PathLike[str]) -> Any:
    """Load a module written by :meth:`ShapeEstimator.export_torchscript` (for tests/tools)."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: exported model not found")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return torch.jit.load(str(p), map_location="cpu")


def _exported_module_class() -> type:
    import torch
    import torch.nn as nn

    class ExportedEstimator(nn.Module):
        """TorchScript-able MC-dropout estimator (see ShapeEstimator.export_torchscript)."""

        def __init__(self, est: ShapeEstimator) -> None:
            super().__init__()
            # a frozen copy: the deployed module never needs gradients
            self.layers = nn.ModuleList(
                [
                    copy.deepcopy(m).requires_grad_(False)
                    for m in est.net
                    if isinstance(m, nn.Linear)
                ]
            )
            self.register_buffer("x_min", torch.tensor(est.x_min, dtype=torch.float32))
            self.register_buffer("x_range", torch.tensor(est.x_range, dtype=torch.float32))
            self.register_buffer("y_offset", torch.tensor(est.y_offset, dtype=torch.float32))
            self.register_buffer("y_scale", torch.tensor(est.y_scale, dtype=torch.float32))
            self.omega = float(est.omega)
            self.omega_markers = [float(v) for v in est.interval_omega()]
            self.sigma_threshold_mm = float(est.sigma_threshold_mm)
            self.p = float(est.config.dropout)
            self.n_markers = est.n_markers

        def forward(
            self, features: torch.Tensor, k: int = 100, mc: bool = True
        ) -> tuple[torch.Tensor, torch.Tensor]:
            x = (features.to(torch.float32) - self.x_min) / self.x_range
            n = x.shape[0]
            reps = k if mc else 1
            h = x
            last = len(self.layers) - 1
            for i, layer in enumerate(self.layers):
                h = layer(h)
                if i == 0:
                    h = h.unsqueeze(1).expand(n, reps, h.shape[1]).reshape(n * reps, h.shape[1])
                if i < last:
                    h = torch.nn.functional.dropout(torch.relu(h), self.p, mc)
            y = h.reshape(n, reps, -1)
            mean = y.mean(1) * self.y_scale + self.y_offset
            std = y.std(1, correction=0) * self.y_scale
            m = self.n_markers
            shape = torch.stack([mean[:, :m], mean[:, m:]], dim=-1)
            sigma = torch.stack([std[:, :m], std[:, m:]], dim=-1)
            return shape, sigma

    return ExportedEstimator


def _ExportedEstimator(est: ShapeEstimator) -> Any:  # noqa: N802 - reads as a class at call sites
    return _exported_module_class()(est)


# --------------------------------------------------------------------------------------------
# training


def _target_normalisation(y: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Offset and scale ``(2M,)`` so that ``(y - offset) / scale`` is O(1)."""
    lo, hi = y.min(axis=0), y.max(axis=0)
    mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    if mode == "none":
        return np.zeros_like(mid), np.ones_like(mid)
    if mode == "global":
        s = max(float(half.max()), _RANGE_FLOOR)
        return mid, np.full_like(mid, s)
    if mode == "standard":
        sd = y.std(axis=0)
        return y.mean(axis=0), np.where(sd > _RANGE_FLOOR, sd, 1.0)
    return mid, np.where(half > _RANGE_FLOOR, half, 1.0)


def conformal_quantile(scores: np.ndarray, coverage: float) -> float:
    """Split-conformal quantile: the ``ceil((n + 1) coverage) / n`` empirical quantile.

    With n exchangeable calibration scores this bounds the miss rate of a new score at
    ``1 - coverage`` (Lei et al. 2018, Lemma 1). ``scores``: any shape, finite values used.
    """
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    s = s[np.isfinite(s)]
    n = len(s)
    if n == 0:
        return float("nan")
    rank = math.ceil((n + 1) * coverage)
    return float(s[min(rank, n) - 1])


def conformal_scores(err: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Nonconformity per marker: the elliptical radius ``sqrt((ex/sx)^2 + (ey/sy)^2)``.

    ``err``, ``sigma``: ``(N, M, 2)`` mm (error = estimate - truth). Returns ``(N, M)``; a marker
    is inside the interval ``u = omega * sigma`` exactly when its score is <= omega.
    """
    s = np.maximum(np.asarray(sigma, dtype=np.float64), 1e-12)
    return np.sqrt(np.sum(np.square(np.asarray(err) / s), axis=-1))


def _rows_with_bad_values(data: TableData) -> np.ndarray:
    return ~(np.isfinite(data.features).all(axis=1) & np.isfinite(data.shapes).all(axis=(1, 2)))


@dataclass
class _Fitted:
    """One trained network: best weights, per-epoch history, validation scores."""

    state: dict[str, Any]
    history: dict[str, Any]
    val_median_mm: float
    val_rmse_mm: float
    seconds: float
    stopped_by_budget: bool


def _fit_network(
    cfg: TrainConfig,
    xf: Any,
    yf: Any,
    xv: Any,
    yv: Any,
    y_scale: np.ndarray,
    seed: int,
    time_limit_s: float | None,
    desc: str,
    progress: bool,
    min_epochs: int = 1,
) -> _Fitted:
    """Adam on the MSE of normalised outputs with early stopping on the validation bends.

    ``xf (n, F)``, ``yf (n, 2M)``, ``xv``, ``yv``: float32 tensors, normalised. Returns the
    weights of the epoch with the lowest validation MSE (deterministic net, dropout off).
    ``time_limit_s`` stops training only after ``min_epochs`` epochs.
    """
    import time

    import torch

    from .progress import tqdm

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = _build_mlp(xf.shape[1], tuple(cfg.hidden), yf.shape[1], cfg.dropout)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = (
        torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, factor=0.5, patience=cfg.lr_patience, min_lr=cfg.min_lr
        )
        if cfg.lr_patience > 0 and cfg.lr_schedule == "plateau"
        else None
    )
    loss_fn = torch.nn.MSELoss()
    scale = torch.from_numpy(y_scale.astype(np.float32))
    best_val, best_epoch, best_state = float("inf"), -1, None
    best_med, best_rmse = float("nan"), float("nan")
    hist: dict[str, list[float]] = {
        "train_loss": [],
        "val_loss": [],
        "val_rmse_mm": [],
        "val_median_mm": [],
        "lr": [],
    }
    n_fit = xf.shape[0]
    m = yf.shape[1] // 2
    # A small table (a short recording) would get one or two Adam steps per epoch at the
    # paper-scale batch size, so early stopping would end training before it converged: keep at
    # least min_steps_per_epoch steps (the batch never drops below 32 samples).
    batch_size = int(min(cfg.batch_size, max(32, n_fit // max(1, cfg.min_steps_per_epoch))))
    n_epochs = (
        planned_epochs(n_fit, cfg.train_samples, cfg.max_epochs)
        if cfg.lr_schedule == "cosine"
        else cfg.max_epochs
    )
    bar = tqdm(
        range(n_epochs),
        desc=desc,
        unit="epoch",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    by_budget = False
    try:
        for epoch in bar:
            if cfg.lr_schedule == "cosine":
                # progress by epochs (reproducible); by elapsed time only once the epochs so
                # far project past the wall-clock cap, so a cut run still ends annealed
                done = epoch / n_epochs
                el = time.perf_counter() - t0
                if time_limit_s is not None and epoch > 0 and el / epoch * n_epochs > time_limit_s:
                    done = max(done, el / time_limit_s)
                for g in opt.param_groups:
                    g["lr"] = cfg.lr * lr_factor("cosine", done, cfg.lr, cfg.min_lr)
            net.train()
            perm = torch.randperm(n_fit, generator=gen)
            total = 0.0
            for i0 in range(0, n_fit, batch_size):
                b = perm[i0 : i0 + batch_size]
                opt.zero_grad(set_to_none=True)
                loss = loss_fn(net(xf[b]), yf[b])
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(b)
            net.eval()
            with torch.inference_mode():
                err = net(xv) - yv
                vloss = float(torch.mean(err**2))
                e_mm = err * scale
                vrmse = float(torch.sqrt(torch.mean(e_mm**2)))
            hist["train_loss"].append(total / n_fit)
            hist["val_loss"].append(vloss)
            hist["val_rmse_mm"].append(vrmse)
            with torch.inference_mode():
                med = float(torch.median(torch.sqrt(e_mm[:, :m] ** 2 + e_mm[:, m:] ** 2)))
            hist["val_median_mm"].append(med)
            hist["lr"].append(opt.param_groups[0]["lr"])
            if sched is not None:
                sched.step(vloss)
            # relative improvement threshold: float noise must not reset the patience counter
            if vloss < best_val * (1.0 - 1e-4):
                best_val, best_epoch, best_rmse = vloss, epoch, vrmse
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
                with torch.inference_mode():
                    e2 = torch.sqrt(e_mm[:, :m] ** 2 + e_mm[:, m:] ** 2)
                    best_med = float(torch.median(e2))
            bar.set_postfix(loss=f"{total / n_fit:.2e}", val_mm=f"{vrmse:.4f}", best=best_epoch)
            if epoch - best_epoch >= cfg.patience:
                break
            if (
                time_limit_s is not None
                and epoch + 1 >= min_epochs
                and time.perf_counter() - t0 > time_limit_s
            ):
                by_budget = True
                break
    finally:
        bar.close()
    assert best_state is not None
    history: dict[str, Any] = {
        **hist,
        "best_epoch": best_epoch,
        "epochs_run": len(hist["train_loss"]),
        "best_val_loss": best_val,
        "batch_size_used": batch_size,
        "epochs_planned": n_epochs,
        "lr_schedule": cfg.lr_schedule,
    }
    return _Fitted(best_state, history, best_med, best_rmse, time.perf_counter() - t0, by_budget)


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
    last rung wins; ``config.ensemble`` networks of the
    winning recipe are then trained on all fit rows from their own seeds within
    ``max_train_s``, early-stopped on the val bends; the k-NN reference of the distance score is taken from the fit rows; finally
    :func:`calibrate` sets the conformal omegas and the warning thresholds on the calib bends.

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
    data = load_table(table)
    bad = _rows_with_bad_values(data)
    dropped = {"non_finite_values": int(bad[data.split == "train"].sum())}
    data = data.subset(~bad)
    role, split_info = split_roles(data, config)
    m_all = data.n_markers
    markers = list(range(1, m_all + 1)) if config.variant == "dse" else [m_all]
    idx = np.asarray(markers) - 1

    def targets(d: TableData, mask: np.ndarray) -> np.ndarray:
        s = d.shapes[mask][:, idx, :]
        return np.concatenate([s[..., 0], s[..., 1]], axis=1)  # x block, y block

    fit, val, cal = (role == "fit"), (role == "val"), (role == "calib")
    x_fit = data.features[fit]
    x_min = x_fit.min(axis=0)
    x_range = x_fit.max(axis=0) - x_min
    x_range = np.where(x_range > _RANGE_FLOOR, x_range, 1.0)
    y_fit = targets(data, fit)

    def tens(x: np.ndarray) -> Any:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))

    xf = tens((x_fit - x_min) / x_range)
    xv = tens((data.features[val] - x_min) / x_range)
    y_val = targets(data, val)

    old_threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads)
    search: list[dict[str, Any]] = []
    # wall-clock times stay out of the saved model, whose bytes must not depend on them
    timing: dict[str, float] = {}
    # nested seeded subsamples: every rung's rows contain the smaller rung's
    order_s = np.random.default_rng([config.seed, 0x5EA2C4]).permutation(len(x_fit))
    try:
        chosen, cfg = "as_configured", config
        if len(config.search) > 1:
            rungs = rung_sizes(
                len(x_fit), config.search_rows, max(1, math.ceil(math.log2(len(config.search))))
            )
            # the race's trainings share its budget in proportion to their rows
            alive, planned = len(config.search), 0
            for r in rungs:
                planned += alive * r
                alive = max(1, math.ceil(alive / 2))

            def race_fit(name: str, rows: int) -> dict[str, Any]:
                c = config.replace(**RECIPES[name])
                # the race's epochs are fixed (search_epochs), whatever the sample budget
                c_search = c.replace(
                    max_epochs=min(c.max_epochs, config.search_epochs), train_samples=1e18
                )
                sub = np.sort(order_s[:rows])
                y_off, y_sc = _target_normalisation(y_fit[sub], c.target_norm)
                f = _fit_network(
                    c_search,
                    xf[sub],
                    tens((y_fit[sub] - y_off) / y_sc),
                    xv,
                    tens((y_val - y_off) / y_sc),
                    y_sc,
                    config.seed,
                    config.search_budget_s * rows / planned,
                    f"search {config.variant} [{name}, {rows} rows]",
                    progress,
                    # on a loaded box the first fit's first epoch alone overran its share
                    # and lost the race after 1 epoch: every candidate gets half its epochs
                    min_epochs=math.ceil(config.search_epochs / 2),
                )
                key = f"search_{name}_{rows}_s"
                timing[key] = round(f.seconds, 2)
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
            search.extend(records)
            cfg = config.replace(**RECIPES[chosen])
        elif len(config.search) == 1:
            chosen, cfg = config.search[0], config.replace(**RECIPES[config.search[0]])
        y_offset, y_scale = _target_normalisation(y_fit, cfg.target_norm)
        yf = tens((y_fit - y_offset) / y_scale)
        yv = tens((y_val - y_offset) / y_scale)
        members = []
        for j in range(config.ensemble):
            members.append(
                _fit_network(
                    cfg,
                    xf,
                    yf,
                    xv,
                    yv,
                    y_scale,
                    config.seed + 7919 * j,
                    config.max_train_s / config.ensemble,
                    f"train {config.variant} [{chosen}, {j + 1}/{config.ensemble}]",
                    progress,
                )
            )
    finally:
        torch.set_num_threads(old_threads)
    first = members[0]
    # the distance score's reference: standardised fit inputs, a seeded subsample when large
    rng = np.random.default_rng(config.seed)
    keep = np.arange(len(x_fit))
    if len(keep) > config.knn_max_ref:
        keep = np.sort(rng.choice(len(keep), config.knn_max_ref, replace=False))
    history: dict[str, Any] = {
        **first.history,
        "split": split_info,
        "dropped_rows": dropped,
        "table": data.source,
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
    # the stored config is the chosen recipe (the search list kept for the record)
    est = ShapeEstimator(
        config=cfg,
        state_dict=first.state,
        members=[f.state for f in members[1:]],
        feature_names=data.feature_names,
        markers=markers,
        x_min=x_min,
        x_range=x_range,
        y_offset=y_offset,
        y_scale=y_scale,
        knn_ref=x_fit[keep],
        fbg_processor=data.fbg_processor(),
        history=history,
    )
    if val.any():
        est.history["point_estimate"] = choose_point_estimate(
            est, data.features[val], data.shapes[val][:, idx, :], cfg.point_estimate
        )
    if cfg.interval_scale == "spread" and est.knn_ref is not None and val.any():
        # learned on the val bends, so the calib bends stay exchangeable with the test
        fit_interval_spread(est, data.features[val], data.shapes[val][:, idx, :])
    calibrate(est, data.features[cal], data.shapes[cal][:, idx, :], data.experiment[cal])
    timing["members_s"] = [round(f.seconds, 2) for f in members]  # type: ignore[assignment]
    timing["total_s"] = round(time.perf_counter() - t_start, 2)
    est.timing = timing
    if out is not None:
        est.save(out)
    return est


def calibrate(
    est: ShapeEstimator,
    features: np.ndarray,
    shapes: np.ndarray,
    experiment: np.ndarray | None = None,
) -> dict[str, Any]:
    """Set the conformal multipliers and the warning thresholds from held-out calibration
    bends (split conformal, Lei et al. 2018).

    Sets ``est.omega`` (pooled), ``est.omega_markers`` (per marker), ``est.sigma_threshold_mm``
    (MC sigma at ``sigma_quantile``) and ``est.warn_thresholds`` (every score of
    :meth:`ShapeEstimator.uncertainty` at ``warn_quantile``; the combined score's threshold
    last, since it divides the others by theirs).

    Args:
        est: the estimator (modified in place).
        features: ``(N, F)`` nm, calibration inputs.
        shapes: ``(N, M, 2)`` mm, their true marker positions (the estimator's markers).
        experiment: ``(N,)`` experiment labels (for the per-experiment calib coverage).

    Returns:
        The calibration numbers (also stored in ``est.history["calibration"]``).
    """
    cfg = est.config
    if len(features) == 0:
        raise ConfigError("calibration split is empty: raise calib_fraction")
    est.warn_thresholds = {}
    res = est.uncertainty(features, k=cfg.mc_samples, seed=cfg.seed + 1)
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
    est.warn_thresholds = thr
    # the combined score (max of the normalised ones) gets its own quantile, so its false-alarm
    # rate on the calibration bends is 1 - warn_quantile like the single scores'
    comb = est._combined(u)
    thr["combined"] = float(np.quantile(comb, cfg.warn_quantile))
    est.warn_thresholds = thr
    inside = scores <= est.interval_omega()[None, :]
    info: dict[str, Any] = {
        "n_samples": int(len(features)),
        "omega": est.omega,
        "sigma_threshold_mm": est.sigma_threshold_mm,
        "warn_method": cfg.warn_method,
        "warn_thresholds": dict(thr),
        "warn_quantile": cfg.warn_quantile,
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


# --------------------------------------------------------------------------------------------
# a synthetic table, for tests and benchmarks


SYNTHETIC_EXPERIMENTS = (
    "freespace",
    "base_left",
    "base_right",
    "centre_left",
    "centre_right",
    "tip_left",
    "tip_right",
)


def make_synthetic_table(
    *,
    n_markers: int = 30,
    runs_per_experiment: int = 2,
    bends_per_run: int = 2,
    bend_s: float = 12.0,
    fps: float = 15.0,
    noise_nm: float = 0.002,
    ood: tuple[str, ...] = ("base_left", "centre_left"),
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
