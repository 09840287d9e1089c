"""`gtkit calibrate` (argument definitions only; the work is in :mod:`gtkit.calibration.pipeline`)."""

from __future__ import annotations

import argparse

from .flags import add_config, add_num_threads, add_quiet


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "calibrate",
        help="stereo calibration from chessboard (or ChArUco) image pairs",
        description=(
            "Calibrate a stereo pair from DIR/left and DIR/right board images (pairs match by "
            "identical file name, else by the number in the name). Writes OpenCV FileStorage "
            "YAML plus a report (table and PNGs) next to it."
        ),
    )
    p.add_argument("dir", metavar="DIR", help="folder with left/ and right/ images")
    p.add_argument(
        "--board",
        metavar="COLSxROWS",
        help="chessboard inner corners, e.g. 9x6 (with --charuco: squares, e.g. 7x5); "
        "default: DIR/board.json, else detected from the images (needs --square)",
    )
    p.add_argument(
        "--square",
        type=float,
        metavar="MM",
        help="square side, mm (required without board.json: it sets the scale)",
    )
    p.add_argument(
        "--charuco",
        metavar="DICT",
        help="the board is ChArUco with this cv2.aruco dictionary (e.g. DICT_4X4_50); needs --marker",
    )
    p.add_argument("--marker", type=float, metavar="MM", help="ChArUco marker side, mm")
    p.add_argument(
        "--out", default="stereo.yaml", metavar="YAML", help="output file (default: %(default)s)"
    )
    p.add_argument(
        "--dist",
        choices=("k1", "k1k2", "k1k2k3", "rational"),
        help="radial distortion model (default: k1k2)",
    )
    p.add_argument("--no-tangential", action="store_true", help="fix tangential distortion at 0")
    p.add_argument(
        "--refine", action="store_true", help="joint refinement of all parameters at the end"
    )
    p.add_argument("--min-pairs", type=int, metavar="N", help="fewest usable pairs (default: 6)")
    add_num_threads(p, "detection threads (default: all cores)")
    p.add_argument(
        "--reject-k", type=float, metavar="K", help="outlier rule: median + K*MAD (default: 3)"
    )
    p.add_argument("--no-report", action="store_true", help="write only the YAML")
    add_config(p, "options: TOML, top level or a [calibrate] table (the gtkit run file works)")
    add_quiet(p)
    return p


def _parse_board(args: argparse.Namespace):  # -> BoardLike
    from gtkit.calibration.pipeline import CharucoSpec, ChessboardSpec
    from gtkit.errors import ConfigError

    if args.board is None and args.charuco is None:
        return None  # calibrate(): DIR/board.json, else the size detected (needs --square)
    if args.board is None:
        raise ConfigError(
            "--charuco needs --board SQUARESxSQUARES (ChArUco sizes are not detected)"
        )
    if args.square is None:
        raise ConfigError(
            "--board needs --square MM: the square size is required, it sets the scale (mm)"
        )
    try:
        a, b = (int(x) for x in args.board.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--board must look like 9x6, got {args.board!r}") from None
    if args.charuco is not None:
        if args.marker is None:
            raise ConfigError("--charuco needs --marker MM (the ArUco marker side)")
        return CharucoSpec(a, b, args.square, args.marker, args.charuco)
    return ChessboardSpec(a, b, args.square)


def run(args: argparse.Namespace) -> int:
    import sys
    from dataclasses import replace

    from gtkit.calibration.pipeline import CalibrateOptions, as_board, calibrate
    from gtkit.config import from_mapping, load_config_file, section_of

    opts, board_spec = CalibrateOptions(), None
    if args.config:
        # one validation path (gtkit.config): wrong types and unknown keys name file and key
        mapping, where = section_of(load_config_file(args.config), "calibrate", args.config)
        board_spec = mapping.pop("board", None)  # the board table of the gtkit run file
        opts = from_mapping(CalibrateOptions, mapping, where)
    overrides = {
        "dist": args.dist,
        "min_pairs": args.min_pairs,
        "num_threads": args.num_threads,
        "reject_k": args.reject_k,
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if args.no_tangential:
        overrides["tangential"] = False
    if args.refine:
        overrides["refine"] = True
    if args.no_report:
        overrides["report"] = False
    if args.quiet:
        overrides["progress"] = False
    opts = replace(opts, **overrides)
    board = _parse_board(args)
    if board is None and board_spec is not None and args.square is None:
        board = as_board(board_spec)
    result = calibrate(
        args.dir,
        board=board,
        square_mm=args.square if board is None else None,
        out=args.out,
        options=opts,
    )
    c = result.calib
    if result.board_estimate is not None:
        print(result.board_estimate.format())
    print(
        f"{len(result.used)} pairs used, {len(result.rejected)} rejected, {len(result.skipped)} skipped; "
        f"RMS left {result.rms_left:.3f} px, right {result.rms_right:.3f} px, "
        f"stereo {result.rms_stereo:.3f} px; baseline {c.baseline_mm:.2f} mm"
    )
    for v in result.rejected:
        print(f"  rejected {v.name}: {v.reason}")
    for s in result.skipped:
        print(f"  skipped {s.name}: {s.reason} ({', '.join(s.files)})")
    print(
        f"wrote {args.out}"
        + (f" and {len(result.report_files)} report files" if result.report_files else "")
    )
    sys.stdout.flush()
    return 0
