"""Timing helper shared by the latency benchmarks (imported as ``_timing``: the scripts run
as ``python benchmarks/NAME.py``, so this folder is on ``sys.path``)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def rate(fn: Callable[[], object], repeat: int, rounds: int = 5) -> float:
    """Calls per second of ``fn`` (median over ``rounds`` of ``repeat`` calls each, after a
    warm-up of ``max(10, repeat // 10)`` calls)."""
    for _ in range(max(10, repeat // 10)):
        fn()
    per = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        per.append((time.perf_counter() - t0) / repeat)
    return 1.0 / statistics.median(per)
