"""`gtkit export`: a trained model file to ONNX (argument definitions; the work is in
:mod:`gtkit.shape.onnx_model`)."""

from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "export",
        help="export a trained model to ONNX (or TorchScript) for torch-free inference",
        description=(
            "Write MODEL (a .pt from gtkit train) as OUT: an .onnx file runs with "
            "onnxruntime (gtkit live --backend onnx) and carries its normalisation, marker "
            "count and warning threshold in its metadata (docs/live.md); any other suffix "
            "writes a TorchScript module."
        ),
    )
    p.add_argument("model", help="trained model file (gtkit train)")
    p.add_argument("out", help="file to write: model.onnx (ONNX) or model.ts (TorchScript)")
    return p


def run(args: argparse.Namespace) -> int:
    import sys

    from gtkit.shape.network import ShapeEstimator

    est = ShapeEstimator.load(args.model)
    print(export_model(est, args.out), file=sys.stderr)
    return 0


def export_model(est, out) -> str:
    """Export by suffix (.onnx: ONNX; else TorchScript); returns a one-line description."""
    if str(out).lower().endswith(".onnx"):
        from gtkit.shape.onnx_model import export_onnx

        export_onnx(est, out)
        return f"ONNX -> {out}"
    est.export_torchscript(out)
    return f"TorchScript -> {out}"
