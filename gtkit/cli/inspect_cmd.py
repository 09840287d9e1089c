"""`gtkit inspect`: look at extracted ground truth (argument definitions; the work is in
:mod:`gtkit.inspection.inspector`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .flags import add_config


# Long (84 lines) on purpose: the argparse definition: a flat list of flags, one block each.
def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "inspect",
        help="look at extracted markers in 3-D, or overlay one frame pair",
        description=(
            "Without --frame: draw the triangulated centrelines of the chosen frames in 3-D "
            "(cameras as frusta, substituted markers and rejected frames marked, the fitted "
            "bending plane) and write points.ply, lines.ply, plane.ply, view.png and "
            "summary.json; an open3d window opens where a display exists. With --frame: "
            "draw one stereo pair with detected blobs, order numbers, epipolar curves and "
            "reprojected 3-D points (overlay_<frame>.png)."
        ),
    )
    p.add_argument(
        "markers",
        type=Path,
        help="markers.parquet written by gtkit extract (with --rerun also a gtkit run RESULTS folder)",
    )
    p.add_argument(
        "--frames",
        metavar="SEL",
        help="frames to draw: START:STOP[:STEP] (frame numbers, stop excluded) or NAME,NAME,...",
    )
    p.add_argument("--calib", type=Path, metavar="YAML", help="stereo.yaml (draws the cameras)")
    p.add_argument(
        "--out", type=Path, metavar="DIR", help="output folder (default: inspect/ beside MARKERS)"
    )
    p.add_argument("--frame", metavar="ID", help="overlay this frame pair instead (needs --calib)")
    p.add_argument(
        "--frames-dir",
        type=Path,
        metavar="DIR",
        help="folder with left/ and right/ images (default: frames/ beside MARKERS)",
    )
    add_config(
        p,
        "TOML: drawing parameters (top level or [inspect]) and, for --frame, the extraction's "
        "[extract] table (the gtkit run file works)",
        type=Path,
    )
    # the old, separate file of extraction parameters for --frame (hidden; --config covers it)
    p.add_argument("--extract-params", type=Path, metavar="FILE", help=argparse.SUPPRESS)
    p.add_argument(
        "--renderer",
        choices=("matplotlib", "open3d"),
        help="how view.png is rendered without a display (default: matplotlib)",
    )
    p.add_argument(
        "--show",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="open an interactive open3d window (default: when $DISPLAY/$WAYLAND_DISPLAY is set)",
    )
    r = p.add_argument_group("Rerun recording (gtkit[rerun]; entities in docs/inspect.md)")
    r.add_argument(
        "--rerun",
        type=Path,
        metavar="OUT.rrd",
        help="write the run as one Rerun recording on the rig clock instead of the 3-D files",
    )
    r.add_argument(
        "--rerun-spawn", action="store_true", help="also stream it to a spawned Rerun viewer"
    )
    r.add_argument(
        "--recording",
        type=Path,
        metavar="REC",
        help="the recording folder (images, fbg.csv under REC/<run>/); default: beside MARKERS",
    )
    r.add_argument("--run", metavar="NAME", help="which run of a RESULTS folder (default: first)")
    r.add_argument(
        "--model",
        type=Path,
        metavar="MODEL",
        help="model (.pt or .onnx) for the estimate; default RESULTS/model/dse.onnx|.pt",
    )
    r.add_argument(
        "--image-step",
        type=int,
        default=1,
        metavar="N",
        help="log the images of every N-th frame (0: none; default 1)",
    )
    return p


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from gtkit.errors import GtkitError
    from gtkit.formats.markers import frames_path
    from gtkit.inspection import inspector as gi

    if args.rerun is not None or args.rerun_spawn:
        return _run_rerun(args)
    params = gi.InspectParams.from_file(args.config) if args.config else gi.InspectParams()
    if args.renderer:
        params = dataclasses.replace(params, png_renderer=args.renderer)
    out = args.out if args.out is not None else args.markers.parent / "inspect"

    if args.frame is not None:
        if args.calib is None:
            raise GtkitError("--frame needs --calib stereo.yaml")
        frames_dir = (
            args.frames_dir if args.frames_dir is not None else args.markers.parent / "frames"
        )
        extract_params = None
        if args.extract_params is not None or args.config is not None:
            from gtkit.config import from_mapping, load_config_file
            from gtkit.extraction.params import ExtractParams

            if args.extract_params is not None:  # the old flag: a file of extraction parameters
                extract_params = ExtractParams.from_file(args.extract_params)
            else:  # --config: its [extract] table (its top level is the drawing parameters)
                doc = load_config_file(args.config)
                if isinstance(doc.get("extract"), dict):
                    where = f"{args.config} [extract]"
                    extract_params = from_mapping(ExtractParams, doc["extract"], where)
        png = gi.overlay_frame(
            frames_dir,
            args.frame,
            calib=args.calib,
            markers_path=args.markers if args.markers.is_file() else None,
            out_png=out / f"overlay_{args.frame}.png",
            params=extract_params,
            inspect_params=params,
        )
        print(png)
        return 0

    frames = gi.parse_frame_selection(args.frames) if args.frames else None
    result = gi.inspect_markers(
        args.markers, frames=frames, calib=args.calib, out_dir=out, show=args.show, params=params
    )
    for path in (result.png, result.points_ply, result.lines_ply, result.plane_ply, result.summary):
        if path is not None:
            print(path)
    if result.plane is not None:
        print(
            f"bending plane: out-of-plane RMS {result.plane.rms_mm:.3f} mm, "
            f"max {result.plane.max_mm:.3f} mm",
            file=sys.stderr,
        )
    ft = frames_path(args.markers)
    if ft.is_file():
        worth = gi.worth_inspecting(ft, frames=frames)
        for key, names in worth.items():
            if names:
                shown = ", ".join(names[:8]) + (f" (+{len(names) - 8})" if len(names) > 8 else "")
                print(f"worth a look ({key}): {shown}", file=sys.stderr)
    return 0


def _run_rerun(args: argparse.Namespace) -> int:
    from gtkit.inspection import rerun_log

    out = args.rerun if args.rerun is not None else Path("inspect.rrd")
    inputs = rerun_log.resolve_inputs(
        args.markers,
        recording=args.recording,
        run=args.run,
        calib=args.calib,
        model=args.model,
        frames_dir=args.frames_dir,
    )
    res = rerun_log.log_run(inputs, out, image_step=args.image_step, spawn=args.rerun_spawn)
    print(res.path)
    print(
        f"rerun: run {res.run}: {res.frames} frames, {res.images} images, {res.fbg_samples} FBG "
        f"samples, {res.estimates} estimates ({res.warnings} warnings), {len(res.entities)} entities",
        file=sys.stderr,
    )
    return 0
