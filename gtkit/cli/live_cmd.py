"""`gtkit live` (argument definitions only; the work is in gtkit.live)."""

from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "live",
        help="real-time shape and uncertainty from an FBG stream (JSON Lines out)",
        description="Estimate shape and sigma for every FBG sample of a live sm130 stream or a "
        "replayed fbg.csv; one JSON object per sample on stdout (and optionally UDP).",
    )
    p.add_argument("model", help="trained model file (gtkit train)")
    p.add_argument(
        "--source",
        required=True,
        help="sm130://HOST[:PORT] for an interrogator (default port 1852), or an fbg.csv to replay",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="replay speed: 1 = the log's own rate, 0 = as fast as possible",
    )
    p.add_argument(
        "--k", type=int, default=100, help="Monte-Carlo dropout passes per sample (default 100)"
    )
    p.add_argument(
        "--reference-s",
        type=float,
        default=2.0,
        help="seconds at the start of the stream (CDM straight, at rest) averaged as the reference state",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument(
        "--udp",
        default=None,
        metavar="HOST:PORT",
        help="also send each JSON object as a UDP datagram",
    )
    p.add_argument("--quiet", action="store_true", help="no JSON on stdout (stats only)")
    from gtkit.cli import live_extras

    live_extras.add(p)
    p.add_argument(
        "--stats",
        default=None,
        help="write the session's stats (latency percentiles...) to this JSON file",
    )
    return p


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from gtkit.cli import live_extras
    from gtkit.io import write_json_atomic
    from gtkit.live import ReplaySource, Sm130Source, processor_of, run_live

    est = live_extras.load_model(args)
    layout = processor_of(est).layout
    if args.source.startswith("sm130://"):
        hostport = args.source[len("sm130://") :]
        host, _, port = hostport.partition(":")
        source = Sm130Source(
            host or "127.0.0.1",
            int(port or 1852),
            fibres=layout.fibres,
            gratings=layout.gratings,
            **live_extras.sm130_kwargs(args),
        )
        source = live_extras.wrap_sm130(source)
    else:
        source = ReplaySource(args.source, layout.fibres, layout.gratings, speed=args.speed)
    sink = live_extras.open_sink(args)
    stats = run_live(
        est,
        source,
        reference_s=args.reference_s,
        k=args.k,
        out=None if args.quiet else sys.stdout,
        udp=args.udp,
        duration_s=args.duration,
        on_result=sink,
    )
    summary = stats.summary()
    live_extras.close_sink(sink, summary, source)
    print(json.dumps({"summary": summary}), file=sys.stderr)
    if args.stats:
        write_json_atomic(args.stats, summary)
    return 0
