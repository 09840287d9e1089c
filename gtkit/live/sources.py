"""Source helpers for ``gtkit live`` that are not tied to one instrument.

:class:`MeasuredRate` wraps a live source and sets its ``expected_period_s`` from the time stamps
the instrument itself reports (the median interval of the first samples), so gap and loss
counting follow the interrogator's real rate: sm130 units stream at 100 Hz up to 1 kHz (and
``#SET_NUM_AVERAGES`` or a decimating setting divides that), and nothing on the client side
knows which without asking the data.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np


class MeasuredRate:
    """Pass samples through unchanged; learn the sample period from their ``t`` stamps.

    Args:
        source: an iterable of :class:`gtkit.live.stream.LiveSample` with ``stats``,
            ``wall_clock_stamps`` and ``expected_period_s`` attributes (e.g. ``Sm130Source``).
        window: number of intervals whose median fixes the period. The median ignores the
            long intervals of a few lost samples; until ``window`` intervals have arrived the
            running median is used (from the second sample on).

    Attributes:
        expected_period_s: the period, s (the wrapped source's own guess until measured).
        measured: True once the period comes from the data.
    """

    def __init__(self, source: Any, window: int = 32) -> None:
        self.source = source
        self.window = max(2, int(window))
        self.expected_period_s = float(getattr(source, "expected_period_s", 0.01))
        self.measured = False
        self._dts: list[float] = []

    def __getattr__(self, name: str) -> Any:
        # stats, wall_clock_stamps, host, port... stay the wrapped source's
        return getattr(self.source, name)

    def __iter__(self) -> Iterator[Any]:
        last: float | None = None
        for s in self.source:
            if last is not None and len(self._dts) < self.window:
                dt = s.t - last
                if dt > 0:
                    self._dts.append(dt)
                    self.expected_period_s = float(np.median(self._dts))
                    self.measured = True
            last = s.t
            yield s

    @property
    def rate_hz(self) -> float:
        """The measured (or assumed) sample rate, Hz."""
        return 1.0 / self.expected_period_s if self.expected_period_s > 0 else 0.0
