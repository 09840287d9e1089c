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

Modules: :mod:`.recipes` (:class:`TrainConfig`, the recipes), :mod:`.splits` (fit/val/calib
groups), :mod:`.mlp` (the torch network and its fitting loop), :mod:`.estimator`
(:class:`ShapeEstimator`, its file, TorchScript), :mod:`.uncertainty` (scores, warnings,
conformal omega) and :mod:`.training` (:func:`train`, :func:`conformal_calibrate`); the table as arrays is
:mod:`gtkit.formats.table`.
This module re-exports their public names, so ``gtkit.shape.network`` reads as before the split.
"""

from __future__ import annotations

# The table reader lives in gtkit.formats.table and the synthetic tables with the simulator;
# both stay importable here for the old layout's callers (``load_table`` is ``read_table``).
from ..formats.table import TableData, feature_columns, read_table, target_columns
from ..sim.tables import SYNTHETIC_EXPERIMENTS, make_synthetic_table
from .estimator import MODEL_FORMAT, MODEL_FORMAT_VERSION, ShapeEstimator, load_torchscript
from .mlp import mc_forward_torch
from .recipes import RECIPES, VARIANTS, WARN_METHODS, TrainConfig
from .splits import bend_labels, holdout_groups, split_roles
from .training import conformal_calibrate, train
from .uncertainty import (
    DistanceScore,
    SigmaSummary,
    combined_score,
    conformal_quantile,
    conformal_scores,
    warning_flags,
)

load_table = read_table

__all__ = [
    "DistanceScore",
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "RECIPES",
    "SYNTHETIC_EXPERIMENTS",
    "ShapeEstimator",
    "SigmaSummary",
    "TableData",
    "TrainConfig",
    "VARIANTS",
    "WARN_METHODS",
    "bend_labels",
    "conformal_calibrate",
    "combined_score",
    "conformal_quantile",
    "conformal_scores",
    "feature_columns",
    "holdout_groups",
    "load_table",
    "read_table",
    "load_torchscript",
    "make_synthetic_table",
    "mc_forward_torch",
    "split_roles",
    "target_columns",
    "train",
    "warning_flags",
]
