"""gtkit: ground truth and uncertainty-aware FBG shape estimation for continuum manipulators.

The public API is loaded lazily (``gtkit.extract`` pulls in the Rust core, ``gtkit.train``
pulls in torch) so that importing gtkit, and ``gtkit --help``, stay fast.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> "module:attribute"
_API = {
    # the stages, as verbs (the packages that hold them are nouns, so the names never collide)
    "simulate": "gtkit.sim.recording:simulate",
    "calibrate": "gtkit.calibration.pipeline:calibrate",
    "extract": "gtkit.extraction.pipeline:extract",
    "build_dataset": "gtkit.dataset.builder:build_dataset",
    "train": "gtkit.shape.network:train",
    "evaluate": "gtkit.evaluation.metrics:evaluate",
    "run": "gtkit.workflow:run",
    "StereoCalib": "gtkit.camera:StereoCalib",
    "load_stereo": "gtkit.camera:load_stereo",
    "save_stereo": "gtkit.camera:save_stereo",
    "GtkitError": "gtkit.errors:GtkitError",
    "inspect_markers": "gtkit.inspection.inspector:inspect_markers",
    "overlay_frame": "gtkit.inspection.inspector:overlay_frame",
    "InspectParams": "gtkit.inspection.inspector:InspectParams",
    "InspectResult": "gtkit.inspection.inspector:InspectResult",
    "CalibrateOptions": "gtkit.calibration.pipeline:CalibrateOptions",
    "CalibrationResult": "gtkit.calibration.pipeline:CalibrationResult",
    "ChessboardSpec": "gtkit.calibration.pipeline:ChessboardSpec",
    "CharucoSpec": "gtkit.calibration.pipeline:CharucoSpec",
    "FbgLayout": "gtkit.fbg.processing:FbgLayout",
    "FbgOptions": "gtkit.fbg.processing:FbgOptions",
    "FbgProcessor": "gtkit.fbg.processing:FbgProcessor",
    "read_fbg_csv": "gtkit.fbg.processing:read_fbg_csv",
    "reference_state": "gtkit.fbg.processing:reference_state",
    "mode_correct": "gtkit.fbg.processing:mode_correct",
    "PairingParams": "gtkit.dataset.pairing:PairingParams",
    "pair_times": "gtkit.dataset.pairing:pair_times",
    "estimate_clock_offset": "gtkit.dataset.pairing:estimate_clock_offset",
    "DatasetConfig": "gtkit.dataset.builder:DatasetConfig",
    "read_dataset": "gtkit.formats.table:read_dataset",
    "read_table": "gtkit.formats.table:read_table",
    "TableData": "gtkit.formats.table:TableData",
    "feature_columns": "gtkit.formats.table:feature_columns",
    "target_columns": "gtkit.formats.table:target_columns",
    "read_markers": "gtkit.formats.markers:read_markers",
    "MarkerTable": "gtkit.formats.markers:MarkerTable",
    "BendingPlane": "gtkit.geometry:BendingPlane",
    "fit_bending_plane": "gtkit.geometry:fit_bending_plane",
    "SimConfig": "gtkit.sim.recording:SimConfig",
    "Scene": "gtkit.sim.render:Scene",
    "RenderStyle": "gtkit.sim.render:RenderStyle",
    "BoardSpec": "gtkit.sim.render:BoardSpec",
    "render_pair": "gtkit.sim.render:render_pair",
    "render_calibration_set": "gtkit.sim.render:render_calibration_set",
    "ShapeEstimator": "gtkit.shape.network:ShapeEstimator",
    "TrainConfig": "gtkit.shape.network:TrainConfig",
    "RegressionBaseline": "gtkit.shape.baselines:RegressionBaseline",
    "fit_baselines": "gtkit.shape.baselines:fit_baselines",
    "load_baselines": "gtkit.shape.baselines:load_baselines",
    "EvalConfig": "gtkit.evaluation.metrics:EvalConfig",
    "ExtractParams": "gtkit.extraction.params:ExtractParams",
    "ExtractSummary": "gtkit.extraction.pipeline:ExtractSummary",
    "PairAnalysis": "gtkit.extraction.pipeline:PairAnalysis",
    "analyze_pair": "gtkit.extraction.pipeline:analyze_pair",
    "OnnxEstimator": "gtkit.shape.onnx_model:OnnxEstimator",
    "export_onnx": "gtkit.shape.onnx_model:export_onnx",
    "load_estimator": "gtkit.shape.onnx_model:load_estimator",
    "IgtlSink": "gtkit.live.igtl:IgtlSink",
    "log_run": "gtkit.inspection.rerun_log:log_run",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> object:  # no `typing` import: it costs ~20 ms of --help
    target = _API.get(name)
    if target is None:
        raise AttributeError(f"module 'gtkit' has no attribute {name!r}")
    module_name, attr = target.split(":")
    value = getattr(importlib.import_module(module_name), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
