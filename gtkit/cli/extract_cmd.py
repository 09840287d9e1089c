"""`gtkit extract` (argument definitions only; the work is in :mod:`gtkit.extraction.pipeline`)."""

from __future__ import annotations

import argparse

from .flags import add_config, add_num_threads, add_quiet


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "extract",
        help="stereo frame pairs -> 3-D marker positions (markers.parquet)",
        description="Segment the red markers in every stereo pair of FRAMES (left/ and right/ with "
        "identical names), order them base -> tip, triangulate them in the left camera frame (mm) "
        "and handle outliers; writes markers.parquet and markers.frames.parquet beside it.",
    )
    p.add_argument(
        "frames",
        metavar="FRAMES",
        help="folder with left/ and right/ (and optional timestamps.csv)",
    )
    p.add_argument(
        "--calib",
        default=None,
        help="stereo.yaml (OpenCV FileStorage) from gtkit calibrate; default: the first of "
        "./stereo.yaml, FRAMES/../stereo.yaml, FRAMES/../../stereo.yaml, "
        "FRAMES/../../calib/stereo.yaml, FRAMES/../../results/calib/stereo.yaml, "
        "./results/calib/stereo.yaml",
    )
    p.add_argument(
        "--out", default="markers.parquet", help="output markers table (default: %(default)s)"
    )
    p.add_argument(
        "--markers", type=int, default=None, help="number of markers, base to tip (default 30)"
    )
    add_config(
        p,
        "extraction parameters: TOML (top level or [extract]; the gtkit run file works) or YAML",
        aliases=("--params",),
    )
    add_num_threads(p, "worker threads (default: all usable cores)")
    p.add_argument(
        "--no-resume", action="store_true", help="ignore part files of an interrupted run"
    )
    add_quiet(p)
    return p


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from gtkit.extraction.inputs import find_calibration
    from gtkit.extraction.params import ExtractParams
    from gtkit.extraction.pipeline import extract

    params = ExtractParams.from_file(args.config) if args.config else ExtractParams()
    if args.markers is not None:
        params = dataclasses.replace(params, n_markers=args.markers)
    calib = args.calib
    if calib is None:
        calib = find_calibration(args.frames)
        print(f"calibration: {calib} (found; --calib not given)", flush=True)
    summary = extract(
        args.frames,
        args.out,
        calib=calib,
        params=params,
        num_threads=args.num_threads,
        resume=not args.no_resume,
        progress=not args.quiet,
    )
    print(summary.format())
    return 0
