"""The ``gtkit`` command line: a thin layer over the Python API.

Each sub-command lives in its own module here with two functions, ``add(subparsers)`` (the
argparse definition: stdlib only, so ``gtkit --help`` stays instant) and ``run(args) -> int``
(imports the stage's API and calls it). Known errors (:class:`gtkit.errors.GtkitError`) print one
line and exit 1; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Order is the pipeline order shown in --help.
COMMANDS = (
    "simulate",
    "calibrate",
    "extract",
    "pair",
    "train",
    "evaluate",
    "run",
    "live",
    "inspect",
    "export",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gtkit",
        description="Ground truth and uncertainty-aware FBG shape estimation for continuum manipulators.",
    )
    parser.add_argument("--version", action="version", version=f"gtkit {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"gtkit.cli.{name}_cmd")
        p = module.add(sub)
        p.set_defaults(_handler=module.run)
    return parser


def _version() -> str:
    # the package's own constant: importlib.metadata alone costs ~40 ms of every --help
    from gtkit import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gtkit`` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_handler", None) is None:
        parser.print_help()
        return 2
    from gtkit.errors import GtkitError

    try:
        return int(args._handler(args) or 0)
    except GtkitError as exc:
        print(f"gtkit {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"gtkit {args.command}: interrupted", file=sys.stderr)
        return 130
    except ModuleNotFoundError as exc:
        # An optional dependency (torch, open3d, rerun-sdk, pyigtl...) that a lean install
        # lacks: one line naming the extra; any other missing module is a bug.
        from gtkit.extras import missing_extra_message

        msg = missing_extra_message(exc.name or "")
        if msg is None:
            raise
        print(f"gtkit {args.command}: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
