"""`gtkit live` (argument definitions only; the work is in gtkit.live.stream)."""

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
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after this many seconds of wall-clock time, whatever the source does",
    )
    p.add_argument(
        "--watchdog",
        type=float,
        default=5.0,
        metavar="S",
        help="fail (exit 1) when no valid sample arrived for this many seconds (default 5; 0 = never)",
    )
    p.add_argument(
        "--reconnect-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="sm130: give up when a dropped link is not back within this many seconds (default 5)",
    )
    p.add_argument(
        "--udp",
        default=None,
        metavar="HOST:PORT",
        help="also send each JSON object as a UDP datagram",
    )
    p.add_argument("--no-json", action="store_true", help="no JSON on stdout (stats only)")
    # the old spelling: live has no progress bar, so --quiet keeps its meaning here
    p.add_argument("--quiet", dest="no_json", action="store_true", help=argparse.SUPPRESS)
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
    import signal
    import sys

    from gtkit.cli import live_extras
    from gtkit.errors import InputError
    from gtkit.io import write_json_atomic
    from gtkit.live.stream import LiveStats, ReplaySource, Sm130Source, processor_of, run_live

    def log(msg: str) -> None:
        print(f"gtkit live: {msg}", file=sys.stderr, flush=True)

    stats = LiveStats()
    source = sink = None

    def terminated(signum: int, frame: object) -> None:
        stats.exit = "terminated"
        raise SystemExit(128 + signum)

    try:
        old_term = signal.signal(signal.SIGTERM, terminated)
    except ValueError:  # not the main thread (an embedding application): leave its handler
        old_term = None
    try:
        est = live_extras.load_model(args)
        layout = processor_of(est).layout
        if args.source.startswith("sm130://"):
            hostport = args.source[len("sm130://") :]
            host, _, port = hostport.partition(":")
            if port and not port.isdigit():
                raise InputError(f"--source {args.source}: port {port!r} is not a number")
            source = Sm130Source(
                host or "127.0.0.1",
                int(port or 1852),
                fibres=layout.fibres,
                gratings=layout.gratings,
                reconnect_timeout_s=args.reconnect_timeout,
                log=log,
                **live_extras.sm130_kwargs(args),
            )
            source = live_extras.wrap_sm130(source)
        else:
            source = ReplaySource(args.source, speed=args.speed, layout=layout)
        sink = live_extras.open_sink(args)
        run_live(
            est,
            source,
            reference_s=args.reference_s,
            k=args.k,
            out=None if args.no_json else sys.stdout,
            udp=args.udp,
            duration_s=args.duration,
            watchdog_s=args.watchdog if args.watchdog and args.watchdog > 0 else None,
            stats=stats,
            on_result=sink,
        )
    except KeyboardInterrupt:
        stats.exit = "interrupted"
        raise
    except Exception as exc:
        if stats.exit == "running":
            stats.exit, stats.error = "error", str(exc)
        raise
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        summary = stats.summary()
        live_extras.close_sink(sink, summary, source)
        # Stats on every exit path: normal end, --duration, an error, Ctrl-C, SIGTERM.
        if args.stats:
            write_json_atomic(args.stats, summary)
    # On a failure stderr keeps to the one-line error; the summary is for a session that ran.
    print(json.dumps({"summary": summary}), file=sys.stderr)
    return 0
