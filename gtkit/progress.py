"""The one progress display of every stage: a tqdm bar on a terminal, plain lines in a log.

Redirected to a file, stacked tqdm bars write hundreds of carriage returns and cursor-up
escapes (the main job's log was 279 lines, 215 of them escapes). :func:`tqdm` has tqdm's
interface for what gtkit uses (iterate, ``update``, ``set_postfix``/``set_postfix_str``,
``close``, context manager, ``tqdm.write``) and decides once per bar: when the stream it writes
to is a terminal it is the real tqdm bar; otherwise a :class:`LineProgress` that prints one
plain line at each ~10 % of work that has run for more than :data:`QUIET_S` seconds, and
nothing for work shorter than that (the stage's own summary line says it ran).

``GTKIT_PROGRESS=bar`` or ``=lines`` overrides the choice (``lines`` is handy to see in a
terminal what a log will get; ``off`` shows neither).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any

QUIET_S = 3.0  # work shorter than this prints no progress line at all
STEP = 0.1  # a line at each 10 % of the total


def _mode(stream: IO[str]) -> str:
    forced = os.environ.get("GTKIT_PROGRESS", "").strip().lower()
    if forced in ("bar", "lines", "off"):
        return forced
    try:
        return "bar" if stream.isatty() else "lines"
    except (AttributeError, ValueError):  # closed or odd streams: no escapes
        return "lines"


class LineProgress:
    """tqdm's interface, printing ``desc: 40 % (400/1000 pair) 12 s, ETA 18 s [postfix]`` lines."""

    def __init__(
        self,
        iterable: Iterable[Any] | None = None,
        *,
        total: float | None = None,
        desc: str | None = None,
        unit: str = "it",
        disable: bool = False,
        file: IO[str] | None = None,
        **_: Any,
    ) -> None:
        self.iterable = iterable
        if total is None and iterable is not None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except TypeError:
                total = None
        self.total = total
        self.desc = desc or ""
        self.unit = unit
        self.disable = disable
        self.file = file
        self.n = 0
        self.postfix = ""
        self.start = time.perf_counter()
        self._next_step = STEP

    # -- tqdm interface ---------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Any]:
        assert self.iterable is not None
        for item in self.iterable:
            yield item
            self.update(1)

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self.total or 0)

    def update(self, n: float = 1) -> None:
        self.n += n
        if self.disable or not self.total:
            return
        frac = self.n / self.total
        if frac + 1e-9 < self._next_step:
            return
        while self._next_step <= frac + 1e-9:
            self._next_step += STEP
        elapsed = time.perf_counter() - self.start
        if elapsed < QUIET_S:
            return
        eta = elapsed * (1 - frac) / frac if 0 < frac < 1 else 0.0
        total = int(self.total) if float(self.total).is_integer() else self.total
        n = int(self.n) if float(self.n).is_integer() else self.n
        parts = f"{self.desc}: {100 * frac:3.0f} % ({n}/{total} {self.unit}) {elapsed:.0f} s"
        if frac < 1:
            parts += f", ETA {eta:.0f} s"
        if self.postfix:
            parts += f" [{self.postfix}]"
        print(parts, file=self.file or sys.stderr, flush=True)

    def set_postfix(self, ordered_dict: Any = None, refresh: bool = True, **kwargs: Any) -> None:
        items = dict(ordered_dict or {}, **kwargs)
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = str(s)

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        pass

    @staticmethod
    def write(s: str, file: IO[str] | None = None, end: str = "\n", nolock: bool = False) -> None:
        (file or sys.stderr).write(s + end)
        (file or sys.stderr).flush()


class _Factory:
    """Callable like the ``tqdm`` class (``tqdm(...)``, ``tqdm.write(...)``)."""

    def __call__(self, iterable: Iterable[Any] | None = None, *args: Any, **kwargs: Any) -> Any:
        stream = kwargs.get("file") or sys.stderr
        mode = _mode(stream)
        if mode == "off":
            kwargs["disable"] = True
            mode = "lines"
        if mode == "bar":
            from tqdm import tqdm as _tqdm

            return _tqdm(iterable, *args, **kwargs)
        return LineProgress(iterable, **kwargs)

    @staticmethod
    def write(s: str, file: IO[str] | None = None, end: str = "\n", nolock: bool = False) -> None:
        stream = file or sys.stderr
        if _mode(stream) == "bar":
            from tqdm import tqdm as _tqdm

            _tqdm.write(s, file=stream, end=end, nolock=nolock)
        else:
            LineProgress.write(s, file=stream, end=end)


tqdm = _Factory()


def draws_bars(stream: IO[str] | None = None) -> bool:
    """True when progress on ``stream`` (default stderr) is drawn as tqdm bars."""
    return _mode(stream or sys.stderr) == "bar"
