"""gtkit: ground truth and uncertainty-aware FBG shape estimation for continuum manipulators.

The public API is loaded lazily (``gtkit.extract`` pulls in the Rust core, ``gtkit.train``
pulls in torch) so that importing gtkit, and ``gtkit --help``, stay fast.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> "module:attribute"
_API = {
    "StereoCalib": "gtkit.camera:StereoCalib",
    "load_stereo": "gtkit.camera:load_stereo",
    "save_stereo": "gtkit.camera:save_stereo",
    "GtkitError": "gtkit.errors:GtkitError",
    "inspect_markers": "gtkit.inspect:inspect_markers",
    "overlay_frame": "gtkit.inspect:overlay_frame",
    "InspectParams": "gtkit.inspect:InspectParams",
    "InspectResult": "gtkit.inspect:InspectResult",
    "CalibrateOptions": "gtkit.calibrate:CalibrateOptions",
    "CalibrationResult": "gtkit.calibrate:CalibrationResult",
    "ChessboardSpec": "gtkit.calibrate:ChessboardSpec",
    "CharucoSpec": "gtkit.calibrate:CharucoSpec",
    "FbgLayout": "gtkit.fbg:FbgLayout",
    "FbgOptions": "gtkit.fbg:FbgOptions",
    "FbgProcessor": "gtkit.fbg:FbgProcessor",
    "read_fbg_csv": "gtkit.fbg:read_fbg_csv",
    "reference_state": "gtkit.fbg:reference_state",
    "mode_correct": "gtkit.fbg:mode_correct",
    "PairingParams": "gtkit.pairing:PairingParams",
    "pair_times": "gtkit.pairing:pair_times",
    "estimate_clock_offset": "gtkit.pairing:estimate_clock_offset",
    "DatasetConfig": "gtkit.dataset:DatasetConfig",
    "build_dataset": "gtkit.dataset:build_dataset",
    "read_dataset": "gtkit.dataset:read_dataset",
    "simulate": "gtkit.sim.recording:simulate",
    "SimConfig": "gtkit.sim.recording:SimConfig",
    "Scene": "gtkit.sim.render:Scene",
    "RenderStyle": "gtkit.sim.render:RenderStyle",
    "BoardSpec": "gtkit.sim.render:BoardSpec",
    "render_pair": "gtkit.sim.render:render_pair",
    "render_calibration_set": "gtkit.sim.render:render_calibration_set",
    "ShapeEstimator": "gtkit.model:ShapeEstimator",
    "TrainConfig": "gtkit.model:TrainConfig",
    "train": "gtkit.model:train",
    "RegressionBaseline": "gtkit.baselines:RegressionBaseline",
    "fit_baselines": "gtkit.baselines:fit_baselines",
    "load_baselines": "gtkit.baselines:load_baselines",
    "EvalConfig": "gtkit.evaluate:EvalConfig",
    "ExtractParams": "gtkit.extract:ExtractParams",
    "ExtractSummary": "gtkit.extract:ExtractSummary",
    "PairAnalysis": "gtkit.extract:PairAnalysis",
    "analyze_pair": "gtkit.extract:analyze_pair",
    "OnnxEstimator": "gtkit.onnx_model:OnnxEstimator",
    "export_onnx": "gtkit.onnx_model:export_onnx",
    "load_estimator": "gtkit.onnx_model:load_estimator",
    "IgtlSink": "gtkit.igtl:IgtlSink",
    "log_run": "gtkit.rerun_log:log_run",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    target = _API.get(name)
    if target is None:
        raise AttributeError(f"module 'gtkit' has no attribute {name!r}")
    module_name, attr = target.split(":")
    value = getattr(importlib.import_module(module_name), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
