"""The paper's baselines: linear and 2nd-order polynomial regression from FBG shifts to shape.

Both regress every output coordinate on the same features as the network (mode-corrected
wavelength shifts, min-max normalised to [-1, 1] on the training rows for conditioning) by
least squares. With two fibres the mode-corrected inputs are antisymmetric (fibre 2 = -fibre 1),
so the design matrix is rank-deficient: the solve is a minimum-norm least-squares solution
(SVD pseudo-inverse, ``numpy.linalg.lstsq``), optionally with a small ridge (Tikhonov) term on
the non-constant columns, which also tames near-duplicates when fibre noise breaks the exact
antisymmetry. Least squares is separable per output, so one fit of the whole shape gives the
same tip prediction as a tip-only (TPE) fit.

Interface as :class:`gtkit.shape.network.ShapeEstimator`: ``predict(features) -> (shape (N, M, 2) mm,
sigma (N, M, 2) mm)`` where sigma is zero (a point estimate). Saved as one JSON file per model
set (floats written with ``repr``, so a load reproduces predictions exactly), by default beside
the network: ``model.pt`` -> ``model.baselines.json``. The file also holds the model-based
reconstruction (:mod:`gtkit.shape.model_based`, key ``"model"``), fitted by
:func:`fit_table_baselines` because it needs the table's FBG layout.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..formats.table import feature_rows
from ..io import write_json_atomic

BASELINES_FORMAT = "gtkit.baselines"  # a file-format id, not a module path: never rename
KINDS = ("linear", "poly2")


@dataclass(frozen=True)
class BaselineConfig:
    """Baseline fitting parameters.

    Attributes:
        ridge: Tikhonov weight relative to the mean squared column norm of the design
            (0 = pure minimum-norm least squares). Small: it only has to break ties between
            duplicated (antisymmetric) inputs.
        rcond: relative singular-value cut-off of the pseudo-inverse.
    """

    ridge: float = 1e-8
    rcond: float = 1e-10

    def __post_init__(self) -> None:
        if self.ridge < 0 or self.rcond < 0:
            raise ConfigError("ridge and rcond must be >= 0")


def design_matrix(xn: np.ndarray, kind: str) -> np.ndarray:
    """Regressors of normalised features ``xn`` (N, F): ``(N, P)`` float64.

    ``linear``: ``[1, x_1..x_F]`` (P = F + 1); ``poly2``: additionally every product
    ``x_i x_j`` with ``i <= j`` (P = 1 + F + F(F+1)/2).
    """
    n, f = xn.shape
    cols = [np.ones((n, 1)), xn]
    if kind == "poly2":
        iu, ju = np.triu_indices(f)
        cols.append(xn[:, iu] * xn[:, ju])
    elif kind != "linear":
        raise ConfigError(f"baseline kind must be one of {KINDS}, got {kind!r}")
    return np.concatenate(cols, axis=1)


class RegressionBaseline:
    """A fitted linear or quadratic regression from features (nm) to marker positions (mm).

    Attributes:
        kind: ``"linear"`` or ``"poly2"``.
        feature_names: the F input columns, in order.
        markers: ``(M,)`` 1-based marker indices of the outputs.
        x_mid, x_half: ``(F,)`` nm, the normalisation ``(x - x_mid) / x_half``.
        coef: ``(P, 2M)`` regression coefficients (outputs: x block then y block, mm).
    """

    def __init__(
        self,
        kind: str,
        feature_names: list[str],
        markers: list[int],
        x_mid: np.ndarray,
        x_half: np.ndarray,
        coef: np.ndarray,
    ) -> None:
        self.kind = kind
        self.feature_names = list(feature_names)
        self.markers = np.asarray(markers, dtype=np.int64)
        self.x_mid = np.asarray(x_mid, dtype=np.float64)
        self.x_half = np.asarray(x_half, dtype=np.float64)
        self.coef = np.asarray(coef, dtype=np.float64)

    @property
    def n_markers(self) -> int:
        """Number of output markers M."""
        return int(len(self.markers))

    @classmethod
    def fit(
        cls,
        kind: str,
        features: np.ndarray,
        shapes: np.ndarray,
        *,
        feature_names: list[str] | None = None,
        markers: list[int] | None = None,
        config: BaselineConfig = BaselineConfig(),
    ) -> RegressionBaseline:
        """Least-squares fit.

        Args:
            kind: ``"linear"`` or ``"poly2"``.
            features: ``(N, F)`` nm.
            shapes: ``(N, M, 2)`` mm, the targets.
            feature_names: names of the F columns (default ``f1..fF``).
            markers: 1-based marker indices of the M targets (default 1..M).
            config: ridge and cut-off.
        """
        x = np.asarray(features, dtype=np.float64)
        y3 = np.asarray(shapes, dtype=np.float64)
        if x.ndim != 2 or y3.ndim != 3 or y3.shape[2] != 2 or len(x) != len(y3):
            raise InputError(
                f"fit: features must be (N, F) and shapes (N, M, 2), got {x.shape} and {y3.shape}"
            )
        if len(x) == 0:
            raise InputError("fit: no training samples")
        m = y3.shape[1]
        y = np.concatenate([y3[..., 0], y3[..., 1]], axis=1)
        lo, hi = x.min(axis=0), x.max(axis=0)
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        half = np.where(half > 1e-12, half, 1.0)
        phi = design_matrix((x - mid) / half, kind)
        p = phi.shape[1]
        if config.ridge > 0:
            # augmented least squares [phi; sqrt(lam) D] b = [y; 0] is the ridge solution
            # without forming phi^T phi (which would square the condition number)
            lam = config.ridge * float(np.mean(np.sum(phi**2, axis=0)))
            d = np.sqrt(lam) * np.eye(p)[1:]  # the intercept is not penalised
            phi = np.vstack([phi, d])
            y = np.vstack([y, np.zeros((p - 1, y.shape[1]))])
        coef, *_ = np.linalg.lstsq(phi, y, rcond=config.rcond)
        return cls(
            kind,
            feature_names or [f"f{i + 1}" for i in range(x.shape[1])],
            markers or list(range(1, m + 1)),
            mid,
            half,
            coef,
        )

    def predict(self, features: Any, *_: Any, **__: Any) -> tuple[np.ndarray, np.ndarray]:
        """Point estimate: ``features (N, F) or (F,)`` nm -> ``(shape, sigma)``, each
        ``(N, M, 2)`` (or ``(M, 2)``) mm; sigma is all zero. Extra arguments (k, mc, seed) are
        accepted and ignored so the call matches :meth:`ShapeEstimator.predict`."""
        f, single = feature_rows(features, self.feature_names)
        y = design_matrix((f - self.x_mid) / self.x_half, self.kind) @ self.coef
        m = self.n_markers
        shape = np.stack([y[:, :m], y[:, m:]], axis=-1)
        if single:
            shape = shape[0]
        return shape, np.zeros_like(shape)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (exact float round trip)."""
        return {
            "kind": self.kind,
            "feature_names": self.feature_names,
            "markers": [int(v) for v in self.markers],
            "x_mid": self.x_mid.tolist(),
            "x_half": self.x_half.tolist(),
            "coef": self.coef.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RegressionBaseline:
        """Inverse of :meth:`to_dict`."""
        return cls(
            d["kind"],
            d["feature_names"],
            d["markers"],
            np.array(d["x_mid"]),
            np.array(d["x_half"]),
            np.array(d["coef"]),
        )


def baselines_path(model_path: str | os.PathLike[str]) -> Path:
    """Where ``gtkit train`` puts the baselines for a model file: ``X.pt`` -> ``X.baselines.json``."""
    p = Path(model_path)
    return p.with_name(p.stem + ".baselines.json")


def fit_baselines(
    features: np.ndarray,
    shapes: np.ndarray,
    *,
    feature_names: list[str] | None = None,
    config: BaselineConfig = BaselineConfig(),
) -> dict[str, RegressionBaseline]:
    """Fit both baselines (``"linear"``, ``"poly2"``) on ``features (N, F)`` nm and
    ``shapes (N, M, 2)`` mm; returns ``{kind: model}``."""
    return {
        kind: RegressionBaseline.fit(
            kind, features, shapes, feature_names=feature_names, config=config
        )
        for kind in KINDS
    }


def fit_table_baselines(
    table: Any,
    config: BaselineConfig = BaselineConfig(),
    model_config: Any = None,
) -> dict[str, Any]:
    """Fit both baselines and the model-based reconstruction (key ``"model"``, a
    :class:`gtkit.shape.model_based.ModelBasedEstimator` with ``model_config`` or its defaults) on the
    ``train`` rows of a training table (path, ``pyarrow.Table`` or ``TableData``), the same rows
    the network trains on; rows with a missing feature or marker are left out."""
    from ..formats.table import read_table
    from .model_based import ModelBasedConfig, ModelBasedEstimator

    data = read_table(table)
    tr = data.subset(data.split == "train")
    ok = np.isfinite(tr.features).all(axis=1) & np.isfinite(tr.shapes).all(axis=(1, 2))
    tr = tr.subset(ok)
    models: dict[str, Any] = dict(
        fit_baselines(tr.features, tr.shapes, feature_names=tr.feature_names, config=config)
    )
    models["model"] = ModelBasedEstimator.fit(data, model_config or ModelBasedConfig())
    return models


def save_baselines(path: str | os.PathLike[str], models: dict[str, Any]) -> Path:
    """Write ``{kind: model}`` (regression baselines and/or the model-based estimator) as one
    JSON file (atomically)."""
    write_json_atomic(
        path,
        {
            "format": BASELINES_FORMAT,
            "version": 1,
            "models": {k: m.to_dict() for k, m in models.items()},
        },
    )
    return Path(path)


def load_baselines(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a file written by :func:`save_baselines`; :class:`InputError` names the file."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise InputError(f"{p}: baselines file not found") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not a JSON baselines file ({exc})") from exc
    if not isinstance(d, dict) or d.get("format") != BASELINES_FORMAT:
        raise InputError(f"{p}: not a gtkit baselines file (format tag missing)")
    from .model_based import KIND as MODEL_KIND
    from .model_based import ModelBasedEstimator

    try:
        return {
            k: (
                ModelBasedEstimator.from_dict(v)
                if v.get("kind") == MODEL_KIND
                else RegressionBaseline.from_dict(v)
            )
            for k, v in d["models"].items()
        }
    except (KeyError, TypeError, ValueError, AttributeError, ConfigError) as exc:
        raise InputError(f"{p}: malformed baselines entry ({exc})") from exc
