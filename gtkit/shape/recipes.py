"""The network's configuration: :class:`TrainConfig` and the recipes ``train`` races."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

from ..config import from_file as config_from_file
from ..config import from_mapping
from ..errors import ConfigError
from .race import SCHEDULES
from .scores import POINT_ESTIMATES

VARIANTS = ("dse", "tpe")


_RANGE_FLOOR = 1e-9  # a feature or coordinate with a smaller training range is treated as constant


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
WARN_METHODS = ("sigma", "distance", "combined", "distance_held", "knn_disagreement")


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
        patience: stop after this many epochs without a better validation loss (the
            ``plateau`` and ``constant`` schedules; a ``cosine`` run trains its planned epochs
            and keeps its best: stopped by patience at epoch 72 of 167, while its rate was still
            high, validation rig 101's shape median was 0.032 mm against 0.023 mm at the end).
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
            rows), ``"combined"`` (the larger of the two, each divided by its calibration
            threshold), ``"knn_disagreement"`` (mm: the estimate's largest marker distance
            from the mean true shape of the k-NN reference rows,
            :meth:`gtkit.shape.uncertainty.DistanceScore.disagreement`) or
            ``"distance_held"`` (the distance over its threshold, now or held:
            a stream warns while its input is novel and for ``warn_hold_s`` seconds after it
            was over the opening threshold for at least ``warn_open_s``;
            :class:`gtkit.shape.uncertainty.HeldWarning`,
            applied by ``gtkit live`` and ``gtkit evaluate``; a :meth:`ShapeEstimator.warning`
            call alone has no time and gives the per-frame distance flags). Default
            ``"knn_disagreement"`` (why: below).
        error_threshold_mm: the marker error (mm) the warning exists to flag (issue 15: a sample
            whose largest marker error exceeds 1 mm), the same term as ``gtkit evaluate``'s
            ``error_threshold_mm``, which grades the warning against it.
        warn_knn_fraction: the ``knn_disagreement`` threshold is this fraction of
            ``error_threshold_mm`` (or the calibration bends' ``warn_quantile`` quantile of the
            score times ``warn_margin``, where that is larger: a table too sparse for its
            neighbours to agree with in-distribution estimates). 0.8, chosen on the blind
            physics validation seeds 501 / 503 / 505: 0.7-1.0 all kept recall of errors over
            1 mm >= 0.86 at <= 5.2 % false positives on the three; 0.8 the lowest with
            <= 5 % on all (0.990 / 0.933 / 0.963 at 1.9 / 1.7 / 4.7 %).
        warn_far_margin: the ``knn_disagreement`` warning also warns where the k-NN distance
            exceeds this multiple of its calibration quantile (``warn_thresholds
            ["distance_far"]``): inputs so far from the training rows that the network copies
            their nearest ones and both are wrong (validation rig 101: its errors over 1 mm sat
            at 60-120x, with a k-NN disagreement of 0.5-0.8 mm; recall 0.57 without it, 1.00
            with it). 15, the middle of 8-30, which all kept recall and false positives on the
            validation seeds 501 / 503 / 505 and rig 101 (503's in-distribution test runs, with
            re-placed pegs, reach 17x; 3x made 5.2 % false positives there).
        warn_quantile: each warning threshold is this quantile of its score on the calibration
            bends, so about ``1 - warn_quantile`` of in-distribution samples warn.
        warn_margin: the per-frame distance threshold is this multiple of its calibration
            quantile: bends of a new run (a new reference state, re-placed obstacles) sit
            farther from the fit rows than held-out bends of the training runs. 1.25, chosen on
            the validation data (family rigs 101-103 and the blind physics seed 501 of
            ``benchmarks/shape_blind.py``) as the middle of the margins 1.0-1.4 whose
            held warning caught >= 80 % of the errors over 1 mm on seed 501 (margin 1.25:
            0.91 at 0.75 % false alarms; 2.0, the previous default: 0.59 at 0.05 %); on the
            family rigs 0-0.7 % false alarms at every margin from 1.2 to 2.
        warn_open_s: how long (s) a novelty must last to be held by ``"distance_held"``: on
            validation rig 103 every test run crossed the threshold for 4-6 frames (0.3-0.4 s)
            at the same moment of its bend, which a 15 s hold of every crossing turned into
            10 % false alarms; opened over 0.4-1.0 s they stay per-frame alarms (0.2 %).
        warn_hold_s: hold window of ``"distance_held"`` (s): the rows after an unseen contact
            ends are shapes the training bends took; holding the novelty over the seconds
            between release and rest flags them. 20 s, chosen on the validation data among
            10, 15, 20 and 30 s: on seed 501 AUROC OOD-vs-test 0.76 / 0.82 / 0.88 / 0.89 and
            recall 0.89 / 0.89 / 0.91 / 0.91 at margin 1.25 with the same false alarms (the
            opening threshold absorbs the longer hold); on rigs 101-103 15 and 20 s tie.
        The held warning has its own opening threshold (``warn_thresholds["distance_open"]``,
        set by :func:`gtkit.shape.training.conformal_calibrate`): the smallest value, at least
        the per-frame threshold, at which the calibration bends, held in time order as
        ``gtkit live`` holds them, warn on at most ``1 - warn_quantile`` of their frames. Held at
        the per-frame threshold (the behaviour before it, and of model files without the key),
        seed 501 warned on 20 % of the in-distribution test frames at margin 1.25; calibrated,
        on 0.75 %, at the same recall.
        The default warning is the per-frame ``"distance"``, chosen on all the validation data
        (family rigs 101-103, blind physics seeds 501 / 503 / 505 of
        ``benchmarks/shape_blind.py``; ``benchmarks/warning_candidates.py``, each candidate at
        its calibrated threshold): recall of errors over 1 mm >= 0.8 at <= 5 % false positives
        on 5 of the 6 (seed 503: 12.6 % false positives), the held distance on 4 (503: 61 %,
        505: 21.6 %: a new run's re-placed pegs are sustained novelty that the network handles,
        and holding it multiplies the false alarms), the combined score on 5 with more false
        positives everywhere, MC sigma on 3 (it misses the errors of 101, 501 and 505: recall
        0.05-0.23). The held distance's score still separates OOD rows
        best (AUROC 0.84-0.90 on 101-103, 501, 505).
        ensemble: members of the deep ensemble (Lakshminarayanan et al., NeurIPS 2017), each
            trained from its own seed and batch order; 1 = a single network.
        knn_k: neighbours of the distance score.
        knn_max_ref: at most this many fit rows (seeded subsample) are kept as its reference.
        search: recipes from :data:`RECIPES` raced on the held-out validation bends by
            successive halving (:func:`gtkit.shape.race.successive_halving`: all on half of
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
            k-NN distance; :class:`gtkit.shape.scores.SpreadModel`), ``"local"`` (the same
            direction, the size the geometric mean of that spread and the RMS error of the
            100 validation rows nearest in input space, :class:`gtkit.shape.scores.LocalError`)
            or ``"sigma"`` (the MC sigma). ``"local"`` is the default: on validation rigs
            101-103 it put 13 of the 15 in-distribution test experiments within +-2 points of
            the target coverage, against 10 for ``"spread"`` and 11 for ``"sigma"``; the
            validation rows are never the calibration ones, so the guarantee stands. With
            fewer than 1000 validation rows (the sample) the 100 neighbours are not local and
            the spread is used alone.
        point_estimate: the shape :meth:`ShapeEstimator.predict` returns with ``mc=True``:
            ``"mc_mean"`` (the mean of the K passes, the paper's Eq. 3), ``"deterministic"``
            (the network with dropout off, averaged over ensemble members: the net that early
            stopping selected; sigma stays the MC one) or ``"auto"`` (the one with the lower
            median marker error on the validation bends, stored in
            ``history["point_estimate"]``).
        train_samples: the final training's budget in sample passes (epochs x fit rows): the
            planned epochs are ``train_samples / fit rows`` within ``[5, max_epochs]``, so a
            table trains the same way whatever the load (60 k training rows: 36 epochs).
        k: default K of Monte-Carlo dropout passes (paper: 100; the CLI's ``--k``); with an
            ensemble the K passes are shared among the members. Files may still say
            ``mc_samples`` (its old name).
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
    warn_method: str = "knn_disagreement"
    error_threshold_mm: float = 1.0
    warn_knn_fraction: float = 0.8
    warn_far_margin: float = 15.0
    warn_quantile: float = 0.98
    warn_margin: float = 1.25
    warn_open_s: float = 0.6
    warn_hold_s: float = 20.0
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
    interval_scale: str = "local"
    point_estimate: str = "auto"
    k: int = 100
    seed: int = 0
    num_threads: int = 1

    CONFIG_ALIASES = {"mc_samples": "k"}  # the old key, still read from files and model files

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
        if self.warn_open_s < 0 or self.warn_hold_s < 0:
            raise ConfigError("warn_open_s and warn_hold_s must be >= 0")
        if not (self.error_threshold_mm > 0 and self.warn_knn_fraction > 0):
            raise ConfigError(
                "error_threshold_mm and warn_knn_fraction must be > 0, got "
                f"{self.error_threshold_mm} and {self.warn_knn_fraction}"
            )
        if self.warn_far_margin < 1.0:
            raise ConfigError(f"warn_far_margin must be >= 1, got {self.warn_far_margin}")
        if self.warn_margin < 1.0:
            raise ConfigError(f"warn_margin must be >= 1, got {self.warn_margin}")
        if not 0.5 <= self.warn_quantile < 1.0:
            raise ConfigError(f"warn_quantile must be in [0.5, 1), got {self.warn_quantile}")
        for name in ("batch_size", "max_epochs", "k", "num_threads", "ensemble", "knn_k"):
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
        if self.interval_scale not in ("spread", "local", "sigma"):
            raise ConfigError(
                f"interval_scale must be spread|local|sigma, got {self.interval_scale!r}"
            )
        if not self.train_samples > 0:
            raise ConfigError(f"train_samples must be > 0, got {self.train_samples}")

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        """Build from a dict (e.g. the ``[train]`` table of a TOML file); unknown keys raise."""
        return from_mapping(cls, dict(data), source)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> TrainConfig:
        """Read a config file: its ``[train]`` table, else its top-level keys (the other stage
        tables of a ``gtkit run`` file are ignored); errors name file, section and key."""
        return config_from_file(cls, path, "train")

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (tuples as lists) for saving."""
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["search"] = list(self.search)
        return d
