"""`gtkit run` (argument definitions only; the work is in gtkit.workflow)."""

from __future__ import annotations

import argparse

from .flags import add_quiet


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "run",
        help="the main job: calibrate, extract, pair, train, evaluate, report",
        description="Run every stage on a recording folder, skipping stages whose inputs and "
        "parameters are unchanged since the last run.",
    )
    p.add_argument(
        "recording",
        nargs="?",
        default="sample_data",
        help="recording folder (default: sample_data)",
    )
    p.add_argument("--out", default="results", help="results folder (default: results)")
    p.add_argument(
        "--config",
        default=None,
        help="TOML with all stage parameters (default: RECORDING/gtkit.toml)",
    )
    p.add_argument(
        "--force",
        action="append",
        default=[],
        metavar="STAGE",
        help="rerun STAGE even if up to date (repeatable: calibrate, extract, pair, train, evaluate)",
    )
    p.add_argument(
        "--calib",
        default=None,
        metavar="STEREO_YAML",
        help="use this stereo calibration instead of calibrating from RECORDING/calib/ "
        "(e.g. RECORDING/truth/stereo.yaml of a simulated recording)",
    )
    add_quiet(p)
    return p


def run(args: argparse.Namespace) -> int:
    from gtkit.workflow import run as run_pipeline

    res = run_pipeline(
        args.recording,
        args.out,
        config=args.config,
        force=tuple(args.force),
        progress=not args.quiet,
        calib=args.calib,
    )
    ran = [s.name for s in res.stages if s.status == "ran"]
    print(
        f"\ngtkit run: {len(ran)} of {len(res.stages)} stages ran ({', '.join(ran) or 'none: all up to date'}) "
        f"in {res.seconds:.1f} s"
    )
    for row in res.table_rows:
        print(row)
    if res.report is not None:
        print(f"report: {res.report}")
    return 0
