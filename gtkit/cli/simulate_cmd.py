"""`gtkit simulate` (argument definitions only; the work is in gtkit.sim.recording)."""

from __future__ import annotations

import argparse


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
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    return p


def run(args: argparse.Namespace) -> int:
    from gtkit.sim.recording import simulate

    out = simulate(
        args.out,
        preset=args.preset,
        seed=args.seed,
        render=args.render,
        config=args.config,
        progress=not args.no_progress,
    )
    print(out)
    return 0
