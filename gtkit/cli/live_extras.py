"""The options of ``gtkit live`` that reach other tools and instruments: ``--backend``,
``--igtl``, ``--interrogator-clock`` (definitions and the hooks ``live_cmd`` calls; kept apart
so the command's core stays small)."""

from __future__ import annotations

import argparse
from typing import Any


def add(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--backend",
        choices=("auto", "rust", "torch", "onnx"),
        default="auto",
        help="MC-dropout engine: auto (onnx for a .onnx model, else the Rust kernel), rust, "
        "torch, or onnx (onnxruntime, no torch import; needs a model from gtkit export)",
    )
    p.add_argument(
        "--igtl",
        default=None,
        metavar="HOST:PORT",
        help="send each estimate over OpenIGTLink (shape POLYDATA, tip TRANSFORM, sigma/warning "
        "STRING) for 3D Slicer; serves on HOST:PORT (default port 18944) unless --igtl-mode client",
    )
    p.add_argument(
        "--igtl-mode",
        choices=("server", "client"),
        default="server",
        help="server: Slicer connects to gtkit (default); client: gtkit connects to Slicer",
    )
    p.add_argument(
        "--igtl-shape",
        choices=("polydata", "point"),
        default="polydata",
        help="the shape as a POLYDATA model (default) or a POINT list",
    )
    p.add_argument(
        "--igtl-wait",
        type=float,
        default=0.0,
        metavar="S",
        help="wait up to S seconds for the OpenIGTLink peer before starting",
    )
    p.add_argument(
        "--interrogator-clock",
        choices=("local", "remote"),
        default="local",
        help="local: the sm130's time stamps share this machine's clock (NTP/PTP, or the "
        "emulator), latency counts from acquisition; remote: its own clock, latency counts "
        "from arrival (gap counting uses its stamps either way, at the rate measured from them)",
    )


def load_model(args: argparse.Namespace) -> Any:
    from gtkit.shape.onnx_model import load_estimator

    return load_estimator(args.model, backend=args.backend)


def sm130_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Extra keyword arguments for :class:`gtkit.live.stream.Sm130Source`."""
    return {"clock_synced": args.interrogator_clock == "local"}


def wrap_sm130(source: Any) -> Any:
    """The sm130 source with its sample period measured from its own time stamps."""
    from gtkit.live.sources import MeasuredRate

    return MeasuredRate(source)


def open_sink(args: argparse.Namespace) -> Any:
    """The OpenIGTLink sink (an ``on_result`` callback) or None."""
    if not args.igtl:
        return None
    import sys

    from gtkit.live.igtl import IgtlSink

    sink = IgtlSink(args.igtl, mode=args.igtl_mode, shape=args.igtl_shape)
    print(f"gtkit live: OpenIGTLink {args.igtl_mode} on {sink.host}:{sink.port}", file=sys.stderr)
    if args.igtl_wait > 0 and not sink.wait_connected(args.igtl_wait):
        print(f"gtkit live: no OpenIGTLink peer after {args.igtl_wait:g} s", file=sys.stderr)
    return sink


def close_sink(sink: Any, summary: dict[str, Any], source: Any = None) -> None:
    """Close the sink and add what it and the source learned to the session summary."""
    rate = getattr(source, "rate_hz", None)
    if rate is not None and getattr(source, "measured", False):
        summary["interrogator_rate_hz"] = round(float(rate), 3)
    if sink is None:
        return
    sink.close()
    summary["igtl"] = {"estimates": sink.stats.estimates, "messages": sink.stats.messages}
