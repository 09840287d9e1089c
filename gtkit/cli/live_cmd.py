"""`gtkit live` (argument definitions only; the work is in the Python API)."""

from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("live", help="(not yet available)")
    return p


def run(args: argparse.Namespace) -> int:
    from gtkit.errors import GtkitError

    raise GtkitError("this command is not built yet")
