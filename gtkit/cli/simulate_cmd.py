"""`gtkit simulate` (argument definitions only; the work is in gtkit.sim.recording)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .flags import add_quiet


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "simulate",
        help="write a simulated recording of the rig (frames, FBG log, ground truth)",
        description="Simulate the CDM test bench and write a recording folder in the layout of "
        "docs/formats.md, with ground truth under OUT/truth.",
    )
    p.add_argument("out", metavar="OUT", help="recording folder to write (new or empty)")
    p.add_argument(
        "--preset",
        choices=("sample", "paper"),
        default="sample",
        help="protocol size: 'sample' (small, shippable) or 'paper' (~100 k samples)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of every random process (default 0)")
    p.add_argument(
        "--render",
        default=None,
        metavar="N|all|none",
        help="frames to render: the first N frames of the preset's designated runs, "
        "'all', or 'none' (default: sample -> its clip, paper -> none)",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="TOML",
        help="parameter overrides ([mechanics], [fbg], [timing], [protocol], ...)",
    )
    add_quiet(p)
    return p


def summary_line(out: Path, seconds: float) -> str:
    """What a simulated recording holds: runs, frames (rendered), FBG samples, calibration
    pairs, size on disk (MB) and the time it took (s)."""
    import json

    rec = json.loads((out / "truth" / "recording.json").read_text(encoding="utf-8"))
    runs = rec.get("runs", [])
    frames = sum(int(r.get("n_frames", 0)) for r in runs)
    rendered = sum(int(r.get("frames_rendered", 0)) for r in runs)
    samples = sum(int(r.get("n_fbg", 0)) for r in runs)
    calib = out / "calib" / "left"
    n_calib = sum(1 for _ in calib.iterdir()) if calib.is_dir() else 0
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return (
        f"wrote {out}: {len(runs)} runs, {frames} camera frames ({rendered} rendered as images), "
        f"{samples} FBG samples, {n_calib} calibration pairs, {size / 1e6:.1f} MB "
        f"in {seconds:.1f} s"
    )


def run(args: argparse.Namespace) -> int:
    import time

    from gtkit.sim.recording import simulate

    t0 = time.perf_counter()
    out = simulate(
        args.out,
        preset=args.preset,
        seed=args.seed,
        render=args.render,
        config=args.config,
        progress=not args.quiet,
    )
    print(summary_line(Path(out), time.perf_counter() - t0))
    return 0
