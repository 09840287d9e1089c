"""The flag vocabulary every sub-command shares (stdlib only: ``gtkit --help`` stays instant).

One spelling per idea: ``--config FILE`` (a stage's parameters, or the whole ``gtkit run`` file:
each command reads its own table), ``--quiet`` (no progress bars), ``--num-threads N``. The
spellings of earlier versions still parse, hidden from ``--help`` (``--params``,
``--extract-params``, ``--no-progress``, ``--threads``), so scripts written for them keep working.
"""

from __future__ import annotations

import argparse


def _alias(p: argparse.ArgumentParser, old: str, dest: str, **kwargs) -> None:
    p.add_argument(old, dest=dest, help=argparse.SUPPRESS, **kwargs)


def add_config(
    p: argparse.ArgumentParser, help: str, *, aliases: tuple[str, ...] = (), **kwargs
) -> None:
    """``--config FILE`` (plus hidden old spellings ``aliases``)."""
    p.add_argument("--config", metavar="FILE", help=help, **kwargs)
    for old in aliases:
        _alias(p, old, "config", metavar="FILE", **kwargs)


def add_quiet(p: argparse.ArgumentParser, help: str = "no progress bars") -> None:
    """``--quiet`` (``--no-progress`` hidden): the one progress switch."""
    p.add_argument("--quiet", action="store_true", help=help)
    _alias(p, "--no-progress", "quiet", action="store_true")


def add_num_threads(p: argparse.ArgumentParser, help: str) -> None:
    """``--num-threads N`` (``--threads`` hidden)."""
    p.add_argument("--num-threads", type=int, metavar="N", dest="num_threads", help=help)
    _alias(p, "--threads", "num_threads", type=int, metavar="N")
