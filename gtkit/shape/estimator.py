"""The trained estimator :class:`ShapeEstimator` (predict, uncertainty, warning), its file
format, and the TorchScript export.
"""

from __future__ import annotations

import copy
import io
import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..formats.table import feature_rows
from ..io import atomic_path, write_bytes_atomic
from .mlp import _build_mlp, _linear_weights, _rust_kernel, mc_forward_torch
from .recipes import TrainConfig
from .scores import deterministic_mean, interval_scale
from .uncertainty import (
    DistanceScore,
    SigmaSummary,
    combined_score,
    estimator_warning,
    knn_warning_score,
)

MODEL_FORMAT = "gtkit.shape_estimator"
MODEL_FORMAT_VERSION = 2
_READABLE_VERSIONS = (1, 2)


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
        knn_ref_shapes: Any = None,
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
        # the reference rows' true shapes at the output markers (the k-NN disagreement)
        self.knn_ref_shapes = (
            None
            if knn_ref_shapes is None or self.knn_ref is None
            else np.asarray(knn_ref_shapes, dtype=np.float64).reshape(
                len(self.knn_ref), len(self.markers), 2
            )
        )
        self._tree: Any = None
        self._local_error: Any = None  # the LocalError of history["interval_local"], built once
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
            k: Monte-Carlo passes K (default ``config.k``, 100).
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
        f, single = feature_rows(features, self.feature_names)
        xn = self._normalise(f)
        k = int(self.config.k if k is None else k)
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
        f, single = feature_rows(features, self.feature_names)
        d = self._distance_score()(f, k)
        return float(d[0]) if single else d

    def knn_scores(self, features: Any, shape: np.ndarray) -> dict[str, np.ndarray]:
        """``{"distance": (N,), "knn_disagreement": (N,) mm}`` from one neighbour query of
        ``(N, F)`` nm features; ``shape`` ``(N, M, 2)`` mm is the estimate to check (the
        disagreement is left out for a model without reference shapes; see
        :meth:`gtkit.shape.uncertainty.DistanceScore.disagreement`)."""
        f, _ = feature_rows(features, self.feature_names)
        return self._distance_score().scores(f, shape)

    def _distance_score(self) -> DistanceScore:
        """The k-NN reference's :class:`DistanceScore`, built once."""
        if self.knn_ref is None:
            raise ConfigError("this model has no k-NN reference (trained by an older gtkit)")
        if self._tree is None:
            self._tree = DistanceScore(self.knn_ref, self.config.knn_k, self.knn_ref_shapes)
        return self._tree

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
        ``distance`` (:meth:`distance`), ``knn_disagreement`` (mm, :meth:`knn_scores`; models
        with reference shapes), ``knn_warning`` (the ``knn_disagreement`` warning's score, > 1
        warns: :func:`gtkit.shape.uncertainty.knn_warning_score`) and ``combined`` (largest of sigma and distance over
        their thresholds; > 1 warns when ``warn_method = "combined"``).
        """
        f, _ = feature_rows(features, self.feature_names)
        kk = int(self.config.k if k is None else k)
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
            scores.update(self.knn_scores(f, shape))
        if self.warn_thresholds:
            scores["combined"] = self._combined(scores)
            if "knn_disagreement" in scores and "knn_disagreement" in self.warn_thresholds:
                scores["knn_warning"] = knn_warning_score(
                    scores["knn_disagreement"], scores.get("distance"), self.warn_thresholds
                )
        return {"shape": shape, "sigma": sigma, "scores": scores}

    def warning(self, features: Any, sigma: np.ndarray, shape: Any = None) -> np.ndarray:
        """``(N,)`` bool: do not trust these estimates, by ``config.warn_method``.

        ``features``: ``(N, F)`` nm, the inputs of a :meth:`predict` call; ``sigma``, ``shape``:
        its ``(N, M, 2)`` mm outputs (``shape`` is needed by the ``knn_disagreement``
        warning). Thresholds come from the calibration bends
        (:func:`gtkit.shape.training.conformal_calibrate`); a model without them falls back to :attr:`sigma_threshold_mm`.
        """
        return estimator_warning(self, self.config.warn_method, features, sigma, shape)

    def warn(self, sigma: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the sample's sigma is above :attr:`sigma_threshold_mm` (do not trust)."""
        return self.sample_sigma(sigma) > self.sigma_threshold_mm

    def interval(self, sigma: np.ndarray, features: Any = None) -> np.ndarray:
        """The conformal interval half-widths ``u = omega * scale``, same shape as sigma
        ``(..., M, 2)`` mm (per-marker omega unless ``interval_mode == "pooled"``); the scale
        is the learned spread of :mod:`gtkit.shape.scores` when ``features`` ``(N, F)``
        nm are given and the model has one, else sigma."""
        return self.interval_omega()[:, None] * interval_scale(self, sigma, features)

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
            "knn_ref_shapes": torch.from_numpy(self.knn_ref_shapes.astype(np.float32))
            if self.knn_ref_shapes is not None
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
            knn_ref_shapes=d["knn_ref_shapes"].numpy()
            if d.get("knn_ref_shapes") is not None
            else None,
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

        _require_torchscript(torch)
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
    _require_torchscript(torch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return torch.jit.load(str(p), map_location="cpu")


def _require_torchscript(torch: Any) -> None:
    """One-line error where the installed torch has no TorchScript (removed in torch 2.16)."""
    if not (hasattr(torch.jit, "script") and hasattr(torch.jit, "load")):
        raise ConfigError(
            f"torch {torch.__version__} has no TorchScript (removed in torch 2.16): export to "
            "ONNX instead (gtkit export model.pt model.onnx) or install 'torch<2.16'"
        )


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
