"""`gtkit pair`: FBG logs + markers of a recording -> the training table (Parquet)."""

from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "pair",
        help="pair camera frames with FBG samples and build the training table",
        description=(
            "For every run of RECORDING: validate fbg.csv, take the reference state at the quiet "
            "start, mode-correct, pair each frame of markers.parquet with the FBG log and write one "
            "Parquet table (features dl_ch*_p*, shapes x_k/y_k relative to marker 1, splits)."
        ),
    )
    p.add_argument(
        "recording", help="recording folder (REC/<run>/run.json, fbg.csv, markers.parquet)"
    )
    p.add_argument("--out", required=True, help="output table, e.g. dataset.parquet")
    p.add_argument(
        "--markers-dir",
        help="extraction output: DIR/<run>/markers.parquet (else the recording's own)",
    )
    p.add_argument(
        "--config", help="TOML: [layout], [reference], [features], [pairing], [offset], [splits]..."
    )
    p.add_argument(
        "--interpolate",
        action="store_true",
        help="interpolate between the two neighbouring samples",
    )
    p.add_argument(
        "--tolerance-ms", type=float, help="nearest: max |dt| to the FBG sample (default 10 ms)"
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--clock-offset-ms", type=float, help="FBG clock minus camera clock, ms")
    g.add_argument(
        "--estimate-offset",
        action="store_true",
        help='estimate the clock offset from the tip angle (one pooled over runs; [offset] scope = "run" for per run)',
    )
    p.add_argument("--plane", action="store_true", help="shapes in each run's fitted bending plane")
    p.add_argument(
        "--plot", metavar="DIR", help="write a quick-look PNG per run (signals + tip angle)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    return p


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from gtkit.dataset.builder import DatasetConfig, build_dataset

    cfg = DatasetConfig.from_file(args.config) if args.config else DatasetConfig()
    pairing = cfg.pairing
    if args.interpolate:
        pairing = dataclasses.replace(pairing, method="interpolate")
    if args.tolerance_ms is not None:
        pairing = dataclasses.replace(pairing, tolerance_s=args.tolerance_ms / 1e3)
    if args.clock_offset_ms is not None:
        pairing = dataclasses.replace(pairing, clock_offset_s=args.clock_offset_ms / 1e3)
    offset = dataclasses.replace(cfg.offset, estimate=True) if args.estimate_offset else cfg.offset
    cfg = dataclasses.replace(cfg, pairing=pairing, offset=offset, plane=cfg.plane or args.plane)
    res = build_dataset(
        args.recording,
        args.out,
        config=cfg,
        markers_dir=args.markers_dir,
        plot_dir=args.plot,
        progress=not args.quiet,
    )
    if not args.quiet:
        print(res.summary.format())
        print(f"wrote {args.out} ({res.table.num_rows} rows, {res.table.num_columns} columns)")
    return 0
