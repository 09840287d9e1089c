"""The shape network as an ONNX file, and MC-dropout inference on it without torch.

:func:`export_onnx` (needs ``gtkit[train]``: torch to read the ``.pt``, ``onnx`` to build the
graph) writes a **deterministic** graph; :class:`OnnxEstimator` (needs only ``onnxruntime``,
part of the core install) runs it with the same ``predict`` interface as
:class:`gtkit.shape.network.ShapeEstimator`, so ``gtkit live --backend onnx`` works on a machine without
torch.

Why the dropout masks are graph *inputs* (and not ONNX ``Dropout`` with ``training_mode``):
ONNX's Dropout draws from the runtime's own generator, seeded by a graph attribute that is
fixed at export, so a host cannot seed a call, two runtimes (CPU, CUDA, TensorRT, web) give
different draws, and nothing can be compared with the torch path. Here the host draws the
Bernoulli masks with numpy from a seed (inverted dropout: 0 or ``1 / (1 - p)``), the graph is a
pure function of (features, masks), and the same masks give the same answer in every runtime,
in the torch model and in a numpy reference, to float32 rounding. The cost is drawing
``K * (H1 + H2)`` numbers per sample on the host (77 k for K = 100: measured in
``benchmarks/onnx_latency.py``).

Graph (opset 17; ``N`` samples, ``K`` passes, ``E`` ensemble members, usually 1):

=====================  ======================  =================================================
name                   shape, dtype            meaning
=====================  ======================  =================================================
``features``           ``(N, F)`` float32      mode-corrected FBG shifts, nm (feature_names order)
``mask_e{e}_h{l}``     ``(N, K, H_l)`` float32 dropout mask after hidden layer ``l`` of member e
``shape_mm``           ``(N, M, 2)`` float32   MC mean of the marker positions, mm (Eq. 3)
``sigma_mm``           ``(N, M, 2)`` float32   per-coordinate std over all E*K passes, mm (Eq. 4)
=====================  ======================  =================================================

Min-max input scaling and output de-normalisation are inside the graph. With one member, all
masks set to 1 and K = 1 the graph is the deterministic network (dropout off). With E members
the E*K passes are pooled (mean and std over all of them: the mixture's variance, i.e. mean
member variance plus variance of member means).

Everything inference needs is also in the file's ``metadata_props`` under the key ``gtkit``
(a JSON object, read with onnxruntime's ``get_modelmeta().custom_metadata_map``): ``format``,
``version``, ``feature_names``, ``markers``, ``n_markers``, ``hidden``, ``dropout``, ``members``,
``x_min``, ``x_range`` (nm), ``y_offset``, ``y_scale`` (mm), ``mc_samples``, ``seed``,
``sigma_threshold_mm``, ``omega``, ``omega_markers``, ``interval_mode``, ``variant`` and
``fbg_processor`` (the :class:`gtkit.fbg.processing.FbgProcessor` dict live uses for reference and mode
correction). ``docs/live.md`` documents it for users of other languages.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..extras import require
from ..formats.table import feature_rows
from ..io import write_bytes_atomic
from .uncertainty import SigmaSummary

ONNX_FORMAT = "gtkit.onnx_estimator"
ONNX_FORMAT_VERSION = 1
OPSET = 17
METADATA_KEY = "gtkit"


# --------------------------------------------------------------------------------------------
# export (torch side)


def _linear_layers(net: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(W (out, in), b (out,))]`` float32 of a Sequential's Linear layers, in order."""
    out = []
    for m in net:
        w = getattr(m, "weight", None)
        b = getattr(m, "bias", None)
        if w is not None and b is not None:
            out.append(
                (
                    w.detach().cpu().numpy().astype(np.float32),
                    b.detach().cpu().numpy().astype(np.float32),
                )
            )
    if len(out) < 2:
        raise InputError("the model's network has fewer than two Linear layers")
    return out


def member_weights(est: Any) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """The Linear weights of each ensemble member (one member for a plain model).

    An estimator with a ``members`` attribute (a list of estimators with ``.net``, or of
    ``nn.Sequential``) is an ensemble; otherwise its own ``.net`` is the only member.
    """
    members = getattr(est, "members", None)
    nets = [getattr(m, "net", m) for m in members] if members else [est.net]
    weights = [_linear_layers(n) for n in nets]
    shapes = [[w.shape for w, _ in ws] for ws in weights]
    if any(s != shapes[0] for s in shapes):
        raise InputError("ensemble members have different layer sizes")
    return weights


def onnx_metadata(est: Any, n_members: int) -> dict[str, Any]:
    """The ``gtkit`` metadata object stored in the ONNX file (see the module docstring)."""
    cfg = est.config
    omega = getattr(est, "interval_omega", None)
    return {
        "format": ONNX_FORMAT,
        "version": ONNX_FORMAT_VERSION,
        "variant": str(cfg.variant),
        "feature_names": list(est.feature_names),
        "markers": [int(m) for m in est.markers],
        "n_markers": int(est.n_markers),
        "hidden": [int(h) for h in cfg.hidden],
        "dropout": float(cfg.dropout),
        "members": int(n_members),
        "mc_samples": int(cfg.k),
        "seed": int(cfg.seed),
        "x_min": [float(v) for v in est.x_min],
        "x_range": [float(v) for v in est.x_range],
        "y_offset": [float(v) for v in est.y_offset],
        "y_scale": [float(v) for v in est.y_scale],
        "sigma_threshold_mm": float(est.sigma_threshold_mm),
        "omega": float(est.omega),
        "omega_markers": [float(v) for v in (omega() if callable(omega) else est.omega_markers)],
        "interval_mode": str(getattr(cfg, "interval_mode", "per_marker")),
        # the point estimate chosen on the validation bends (gtkit.shape.scores)
        "point_estimate": str(
            (getattr(est, "history", None) or {}).get("point_estimate", "mc_mean")
        ),
        "interval_spread": (getattr(est, "history", None) or {}).get("interval_spread"),
        "interval_local": (getattr(est, "history", None) or {}).get("interval_local"),
        "interval_scale": str(getattr(est.config, "interval_scale", "spread")),
        "fbg_processor": est.fbg_processor,
        "units": {"features": "nm", "shape_mm": "mm", "sigma_mm": "mm"},
        **_warning_metadata(est),
    }


def _warning_metadata(est: Any) -> dict[str, Any]:
    """The model's warning (method, calibrated thresholds, the k-NN reference of its distance
    score as base64 little-endian float32 ``(R, F)`` nm), so ONNX warns as the torch path."""
    out: dict[str, Any] = {
        "warn_method": str(getattr(est.config, "warn_method", "sigma")),
        "warn_open_s": float(getattr(est.config, "warn_open_s", 0.0)),
        "warn_hold_s": float(getattr(est.config, "warn_hold_s", 0.0)),
        "warn_thresholds": {
            k: float(v) for k, v in sorted(getattr(est, "warn_thresholds", {}).items())
        },
    }
    ref = getattr(est, "knn_ref", None)
    if ref is not None:
        ref = np.ascontiguousarray(np.asarray(ref, dtype="<f4"))
        out["knn_k"] = int(est.config.knn_k)
        out["knn_ref_shape"] = [int(n) for n in ref.shape]
        out["knn_ref_b64"] = base64.b64encode(ref.tobytes()).decode("ascii")
        shapes = getattr(est, "knn_ref_shapes", None)
        if shapes is not None:
            shapes = np.ascontiguousarray(np.asarray(shapes, dtype="<f4"))
            out["knn_ref_shapes_shape"] = [int(n) for n in shapes.shape]
            out["knn_ref_shapes_b64"] = base64.b64encode(shapes.tobytes()).decode("ascii")
    return out


def build_onnx_graph(
    weights: list[list[tuple[np.ndarray, np.ndarray]]],
    *,
    x_min: np.ndarray,
    x_range: np.ndarray,
    y_offset: np.ndarray,
    y_scale: np.ndarray,
    n_markers: int,
    metadata: dict[str, Any] | None = None,
) -> Any:
    """Build the MC-dropout graph (an ``onnx.ModelProto``) from per-member Linear weights.

    Args:
        weights: ``E`` members, each ``[(W (out, in), b (out,))]`` float32, the last pair the
            output layer of ``2 * n_markers`` units (x block, then y block).
        x_min, x_range: ``(F,)`` nm, the input min-max scaling ``(x - x_min) / x_range``.
        y_offset, y_scale: ``(2M,)`` mm, the output de-normalisation ``y * scale + offset``.
    """
    onnx = require("onnx", "ONNX export")
    from onnx import TensorProto, helper, numpy_helper

    n_in = weights[0][0][0].shape[1]
    n_out = weights[0][-1][0].shape[0]
    if n_out != 2 * n_markers:
        raise InputError(f"output layer has {n_out} units, expected 2 x {n_markers} markers")
    f32 = np.float32
    inits = [
        numpy_helper.from_array(np.asarray(x_min, f32), "x_min"),
        numpy_helper.from_array(np.asarray(x_range, f32), "x_range"),
        numpy_helper.from_array(np.asarray(y_offset, f32), "y_offset"),
        numpy_helper.from_array(np.asarray(y_scale, f32), "y_scale"),
        numpy_helper.from_array(np.array([0, 2, n_markers], np.int64), "out_shape"),
        numpy_helper.from_array(np.array([1], np.int64), "axis1"),
    ]
    nodes = [
        helper.make_node("Sub", ["features", "x_min"], ["xc"]),
        helper.make_node("Div", ["xc", "x_range"], ["xn"]),
    ]
    inputs = [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", n_in])]
    ys = []
    for e, layers in enumerate(weights):
        e_inits, e_nodes, e_inputs, y = _member_graph(e, layers)
        inits += e_inits
        nodes += e_nodes
        inputs += e_inputs
        ys.append(y)
    nodes += _summary_nodes(ys)
    outputs = [
        helper.make_tensor_value_info("shape_mm", TensorProto.FLOAT, ["N", n_markers, 2]),
        helper.make_tensor_value_info("sigma_mm", TensorProto.FLOAT, ["N", n_markers, 2]),
    ]
    graph = helper.make_graph(nodes, "gtkit_mc_dropout", inputs, outputs, initializer=inits)
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="gtkit",
        producer_version="1",
    )
    # onnxruntime 1.x reads IR version 10 at most; opset 17 needs only 8.
    model.ir_version = 8
    if metadata is not None:
        helper.set_model_props(model, {METADATA_KEY: json.dumps(metadata, sort_keys=True)})
    onnx.checker.check_model(model)
    return model


def _member_graph(
    e: int, layers: list[tuple[np.ndarray, np.ndarray]]
) -> tuple[list, list, list, str]:
    """Initialisers, nodes and mask inputs of ensemble member ``e``'s MLP on ``xn``, and the
    name of its ``(N, K, 2M)`` output."""
    from onnx import TensorProto, helper, numpy_helper

    f32 = np.float32
    inits: list[Any] = []
    inputs: list[Any] = []
    p = f"e{e}_"
    for i, (w, b) in enumerate(layers):
        # MatMul against W^T: a (.., in) x (in, out) product works for both the (N, F)
        # first layer and the (N, K, H) later ones.
        inits.append(numpy_helper.from_array(np.ascontiguousarray(w.T, f32), f"{p}W{i}"))
        inits.append(numpy_helper.from_array(np.asarray(b, f32), f"{p}b{i}"))
    nodes = [
        helper.make_node("MatMul", ["xn", f"{p}W0"], [f"{p}z0"]),
        helper.make_node("Add", [f"{p}z0", f"{p}b0"], [f"{p}a0"]),
        helper.make_node("Relu", [f"{p}a0"], [f"{p}r0"]),
        # (N, H1) -> (N, 1, H1): the first layer does not depend on the masks, so it is
        # computed once per sample and broadcast against the (N, K, H1) mask.
        helper.make_node("Unsqueeze", [f"{p}r0", "axis1"], [f"{p}h0"]),
    ]
    h = f"{p}h0"
    for i in range(1, len(layers)):
        w_prev = layers[i - 1][0]
        mask = f"mask_e{e}_h{i}"
        inputs.append(
            helper.make_tensor_value_info(mask, TensorProto.FLOAT, ["N", "K", int(w_prev.shape[0])])
        )
        nodes += [
            helper.make_node("Mul", [h, mask], [f"{p}d{i}"]),
            helper.make_node("MatMul", [f"{p}d{i}", f"{p}W{i}"], [f"{p}z{i}"]),
            helper.make_node("Add", [f"{p}z{i}", f"{p}b{i}"], [f"{p}a{i}"]),
        ]
        if i < len(layers) - 1:
            nodes.append(helper.make_node("Relu", [f"{p}a{i}"], [f"{p}r{i}"]))
            h = f"{p}r{i}"
        else:
            h = f"{p}a{i}"
    return inits, nodes, inputs, h


def _summary_nodes(ys: list[str]) -> list[Any]:
    """Nodes from the members' ``(N, K, 2M)`` outputs to ``shape_mm`` and ``sigma_mm``
    ``(N, M, 2)`` mm: the mean and standard deviation over all passes, de-normalised."""
    from onnx import helper

    if len(ys) > 1:
        nodes = [helper.make_node("Concat", ys, ["y"], axis=1)]
    else:
        nodes = [helper.make_node("Identity", ys, ["y"])]
    return nodes + [
        # Two-pass variance (mean first), as torch's std: no cancellation of E[y^2] - E[y]^2.
        helper.make_node("ReduceMean", ["y"], ["mean_k"], axes=[1], keepdims=1),
        helper.make_node("Sub", ["y", "mean_k"], ["dev"]),
        helper.make_node("Mul", ["dev", "dev"], ["dev2"]),
        helper.make_node("ReduceMean", ["dev2"], ["var"], axes=[1], keepdims=0),
        helper.make_node("Sqrt", ["var"], ["std_n"]),
        helper.make_node("Squeeze", ["mean_k", "axis1"], ["mean_n"]),
        helper.make_node("Mul", ["mean_n", "y_scale"], ["mean_s"]),
        helper.make_node("Add", ["mean_s", "y_offset"], ["mean_mm"]),
        helper.make_node("Mul", ["std_n", "y_scale"], ["std_mm"]),
        # (N, 2M) with the x block first -> (N, 2, M) -> (N, M, 2)
        helper.make_node("Reshape", ["mean_mm", "out_shape"], ["mean_r"]),
        helper.make_node("Transpose", ["mean_r"], ["shape_mm"], perm=[0, 2, 1]),
        helper.make_node("Reshape", ["std_mm", "out_shape"], ["std_r"]),
        helper.make_node("Transpose", ["std_r"], ["sigma_mm"], perm=[0, 2, 1]),
    ]


def export_onnx(est: Any, path: str | os.PathLike[str]) -> Path:
    """Write ``est`` (a :class:`gtkit.shape.network.ShapeEstimator`) as an ONNX file, atomically.

    Same model, same bytes (no time stamps; initialisers in a fixed order).
    """
    weights = member_weights(est)
    meta = onnx_metadata(est, len(weights))
    model = build_onnx_graph(
        weights,
        x_min=est.x_min,
        x_range=est.x_range,
        y_offset=est.y_offset,
        y_scale=est.y_scale,
        n_markers=est.n_markers,
        metadata=meta,
    )
    p = Path(path)
    write_bytes_atomic(p, model.SerializeToString())
    return p


# --------------------------------------------------------------------------------------------
# inference (no torch)


class OnnxEstimator(SigmaSummary):
    """An exported model run with onnxruntime; the same ``predict`` as ``ShapeEstimator``.

    Attributes (from the file's metadata): ``feature_names``, ``markers`` ``(M,)``,
    ``x_min``/``x_range`` ``(F,)`` nm, ``y_offset``/``y_scale`` ``(2M,)`` mm, ``dropout``,
    ``hidden``, ``members``, ``mc_samples``, ``sigma_threshold_mm``, ``omega``,
    ``omega_markers`` ``(M,)``, ``fbg_processor`` (dict or None), ``metadata`` (the whole dict).
    """

    def __init__(self, path: str | os.PathLike[str], *, num_threads: int = 1) -> None:
        ort = require("onnxruntime", "ONNX inference")
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: ONNX model not found")
        self.path = p
        self._ort = ort
        self._sessions: dict[int, Any] = {}
        try:
            sess = self._session(num_threads)
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise InputError(
                f"{p}: not a loadable ONNX model ({str(exc).splitlines()[0]})"
            ) from None
        raw = sess.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if not raw:
            raise InputError(
                f"{p}: ONNX model without gtkit metadata (export it with gtkit export)"
            )
        meta = json.loads(raw)
        if meta.get("format") != ONNX_FORMAT or meta.get("version") != ONNX_FORMAT_VERSION:
            raise InputError(
                f"{p}: gtkit metadata format {meta.get('format')!r} v{meta.get('version')} "
                f"is not {ONNX_FORMAT!r} v{ONNX_FORMAT_VERSION}"
            )
        self.metadata = meta
        self.feature_names = list(meta["feature_names"])
        self.markers = np.asarray(meta["markers"], dtype=np.int64)
        self.x_min = np.asarray(meta["x_min"], dtype=np.float64)
        self.x_range = np.asarray(meta["x_range"], dtype=np.float64)
        self.y_offset = np.asarray(meta["y_offset"], dtype=np.float64)
        self.y_scale = np.asarray(meta["y_scale"], dtype=np.float64)
        self.hidden = [int(h) for h in meta["hidden"]]
        self.dropout = float(meta["dropout"])
        self.members = int(meta["members"])
        self.mc_samples = int(meta["mc_samples"])
        self.seed = int(meta["seed"])
        self.sigma_threshold_mm = float(meta["sigma_threshold_mm"])
        self.omega = float(meta["omega"])
        self.omega_markers = np.asarray(meta["omega_markers"], dtype=np.float64)
        self.point_estimate = str(meta.get("point_estimate", "mc_mean"))
        # read by gtkit.shape.scores.interval_scale, as on the torch estimator
        self.history = {
            "interval_spread": meta.get("interval_spread"),
            "interval_local": meta.get("interval_local"),
        }
        self.interval_scale_mode = str(meta.get("interval_scale", "spread"))
        self.fbg_processor = meta.get("fbg_processor")
        self.variant = str(meta.get("variant", "dse"))
        self.warn_method = str(meta.get("warn_method", "sigma"))
        # the hold of a "distance_held" warning (gtkit.shape.uncertainty.warning_hold; its
        # opening threshold, when calibrated, is warn_thresholds["distance_open"])
        self.warn_open_s = float(meta.get("warn_open_s", 0.0))
        self.warn_hold_s = float(meta.get("warn_hold_s", 0.0))
        self.warn_thresholds = {k: float(v) for k, v in meta.get("warn_thresholds", {}).items()}
        self._distance = None
        if "knn_ref_b64" in meta:
            from .uncertainty import DistanceScore

            ref = np.frombuffer(base64.b64decode(meta["knn_ref_b64"]), dtype="<f4")
            ref_shapes = None
            if "knn_ref_shapes_b64" in meta:
                ref_shapes = np.frombuffer(
                    base64.b64decode(meta["knn_ref_shapes_b64"]), dtype="<f4"
                ).reshape(meta["knn_ref_shapes_shape"])
            self._distance = DistanceScore(
                ref.reshape(meta["knn_ref_shape"]), meta["knn_k"], ref_shapes
            )
        self.knn_ref = None if self._distance is None else self._distance.ref
        self._mask_names = [
            (e, i, f"mask_e{e}_h{i}")
            for e in range(self.members)
            for i in range(1, len(self.hidden) + 1)
        ]
        self._calls = 0

    def _session(self, num_threads: int) -> Any:
        n = max(0, int(num_threads))
        if n not in self._sessions:
            opts = self._ort.SessionOptions()
            opts.intra_op_num_threads = n
            opts.inter_op_num_threads = 1
            self._sessions[n] = self._ort.InferenceSession(
                str(self.path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        return self._sessions[n]

    @property
    def n_markers(self) -> int:
        """Number of output markers M."""
        return int(len(self.markers))

    def masks(self, n: int, k: int, seed: int, mc: bool = True) -> dict[str, np.ndarray]:
        """The dropout masks for ``n`` samples and ``k`` passes, ``{name: (n, k, H) float32}``.

        Inverted dropout: each unit is kept with probability ``1 - p`` (to 2^-16) and scaled by
        ``1 / (1 - p)``. ``mc=False`` (or p = 0) gives all-ones masks with k = 1.
        """
        if not mc or self.dropout == 0.0:
            return {
                name: np.ones((n, 1, self.hidden[i - 1]), np.float32)
                for _, i, name in self._mask_names
            }
        keep = 1.0 - self.dropout
        # 16 random bits per unit, compared with keep * 2^16: the keep probability is exact to
        # 2^-16 (well inside MC error), and drawing raw bytes is ~2.5x faster than uniform
        # floats, which is most of a one-sample call's host cost (benchmarks/onnx_latency.py)
        threshold = int(round(keep * 65536))
        scale = np.float32(1.0 / keep)
        rng = np.random.default_rng(seed)
        out = {}
        for _, i, name in self._mask_names:
            shape = (n, k, self.hidden[i - 1])
            bits = np.frombuffer(rng.bytes(2 * n * k * shape[2]), dtype="<u2").reshape(shape)
            m = np.empty(shape, np.float32)
            np.multiply(bits < threshold, scale, out=m)
            out[name] = m
        return out

    def run(
        self, features: np.ndarray, masks: dict[str, np.ndarray], num_threads: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """One graph call: ``features (N, F)`` nm and the masks -> ``(shape, sigma)`` (N, M, 2) mm."""
        feeds = {"features": np.ascontiguousarray(features, dtype=np.float32), **masks}
        shape, sigma = self._session(num_threads).run(["shape_mm", "sigma_mm"], feeds)
        return shape, sigma

    def predict(
        self,
        features: Any,
        k: int | None = None,
        mc: bool = True,
        seed: int | None = None,
        *,
        backend: str = "onnx",
        num_threads: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Shape and MC-dropout sigma, as :meth:`gtkit.shape.network.ShapeEstimator.predict`.

        Args:
            features: ``(N, F)`` or ``(F,)`` nm, mode-corrected shifts.
            k: passes per member (default the model's ``mc_samples``).
            mc: False: the deterministic network, sigma = 0 (one member; the ensemble mean for
                several).
            seed: seeds the numpy mask draw; None continues a stream from the model's seed.
            backend: only ``"onnx"`` (accepted for interface compatibility).
            num_threads: onnxruntime intra-op threads (None: 1).

        Returns:
            ``(shape, sigma)`` float64 mm, ``(N, M, 2)`` each (``(M, 2)`` for one sample).
        """
        if backend not in ("onnx", "auto"):
            raise ConfigError(f"an ONNX model runs on backend 'onnx', not {backend!r}")
        f, single = feature_rows(features, self.feature_names)
        k = int(self.mc_samples if k is None else k)
        if k < 1:
            raise ConfigError(f"k must be >= 1, got {k}")
        if seed is None:
            seed = (self.seed * 1_000_003 + self._calls) % (2**63)
            self._calls += 1
        masks = self.masks(len(f), k, int(seed), mc)
        shape, sigma = self.run(f, masks, 1 if num_threads is None else num_threads)
        shape, sigma = shape.astype(np.float64), sigma.astype(np.float64)
        if mc and self.point_estimate == "deterministic":
            det, _ = self.run(
                f,
                self.masks(len(f), 1, int(seed), False),
                1 if num_threads is None else num_threads,
            )
            shape = det.astype(np.float64)
        if not mc:
            sigma = np.zeros_like(sigma)
        if single:
            return shape[0], sigma[0]
        return shape, sigma

    def warn(self, sigma: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: sigma above the calibrated threshold (do not trust)."""
        return self.sample_sigma(sigma) > self.sigma_threshold_mm

    def distance(self, features: np.ndarray) -> np.ndarray:
        """k-NN distance score of ``(N, F)`` nm features to the training rows, ``(N,)``
        (as :meth:`gtkit.shape.network.ShapeEstimator.distance`)."""
        if self._distance is None:
            raise ConfigError(f"{self.path}: this ONNX model carries no k-NN reference")
        return self._distance(features)

    def knn_scores(self, features: np.ndarray, shape: np.ndarray) -> dict[str, np.ndarray]:
        """``{"distance", "knn_disagreement"}`` (N,) of ``(N, F)`` nm features and their
        ``(N, M, 2)`` mm estimate (as :meth:`gtkit.shape.network.ShapeEstimator.knn_scores`)."""
        if self._distance is None:
            raise ConfigError(f"{self.path}: this ONNX model carries no k-NN reference")
        return self._distance.scores(features, shape)

    def warning(self, features: np.ndarray, sigma: np.ndarray, shape: Any = None) -> np.ndarray:
        """``(N,)`` bool: do not trust these estimates, by the model's warning method (as
        :meth:`gtkit.shape.network.ShapeEstimator.warning`; ``shape`` (N, M, 2) mm is needed
        by the ``knn_disagreement`` warning)."""
        from .uncertainty import estimator_warning

        return estimator_warning(self, self.warn_method, features, sigma, shape)

    def interval(self, sigma: np.ndarray, features: Any = None) -> np.ndarray:
        """Conformal half-widths ``omega * scale``, same shape as sigma, mm: the scale is the
        model's learned spread (:mod:`gtkit.shape.scores`) when ``features (N, F)`` nm are
        given and the model has one, else sigma (as :meth:`ShapeEstimator.interval`)."""
        from .scores import interval_scale

        return self.omega_markers[:, None] * interval_scale(self, sigma, features)


def reference_forward(
    weights: list[tuple[np.ndarray, np.ndarray]],
    xn: np.ndarray,
    masks: list[np.ndarray],
) -> np.ndarray:
    """The MLP with given dropout masks in float64 numpy (for tests and cross-checks).

    Args:
        weights: ``[(W (out, in), b (out,))]``; xn: ``(N, F)`` normalised inputs;
        masks: one ``(N, K, H_l)`` array per hidden layer (0 or ``1/(1-p)``).

    Returns:
        ``(N, K, O)`` normalised outputs of every pass.
    """
    w0, b0 = weights[0]
    h = np.maximum(xn.astype(np.float64) @ w0.T.astype(np.float64) + b0, 0.0)[:, None, :]
    for i, (w, b) in enumerate(weights[1:], start=1):
        h = (h * masks[i - 1]) @ w.T.astype(np.float64) + b
        if i < len(weights) - 1:
            h = np.maximum(h, 0.0)
    return h


def load_estimator(path: str | os.PathLike[str], backend: str = "auto") -> Any:
    """Load a model for inference: an ``.onnx`` file (or ``backend="onnx"``) with onnxruntime,
    anything else as a torch :class:`~gtkit.shape.network.ShapeEstimator` (``backend`` rust/torch/auto
    then picks its MC kernel).

    Raises:
        ConfigError: ``backend="onnx"`` with a ``.pt`` file (export it first).
    """
    p = Path(path)
    is_onnx = p.suffix.lower() == ".onnx"
    if backend == "onnx" or (backend == "auto" and is_onnx):
        if not is_onnx and p.is_file() and p.read_bytes()[:2] == b"PK":
            raise ConfigError(
                f"{p}: a torch model file; export it for --backend onnx: gtkit export {p} MODEL.onnx"
            )
        return OnnxEstimator(p)
    if is_onnx:
        raise ConfigError(f"{p}: an ONNX model runs only with --backend onnx (or auto)")
    from .estimator import ShapeEstimator

    est = ShapeEstimator.load(p)
    return est if backend == "auto" else _WithBackend(est, backend)


class _WithBackend:
    """A ShapeEstimator whose ``predict`` always uses one MC backend (rust or torch)."""

    def __init__(self, est: Any, backend: str) -> None:
        self._est, self._backend = est, backend

    def __getattr__(self, name: str) -> Any:
        return getattr(self._est, name)

    def predict(self, *args: Any, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
        kwargs["backend"] = self._backend
        return self._est.predict(*args, **kwargs)
