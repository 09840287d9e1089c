"""A recording folder (``docs/formats.md``): its runs, their ``run.json`` and ``timestamps.csv``.

::

    REC/
      calib/{left,right}/*.png       calibration pairs (optional board.json)
      <run>/run.json                 {"experiment": ..., "split": "train"|"test", ...}
      <run>/fbg.csv                  the interrogator log
      <run>/frames/{left,right}/*    camera frames, timestamps.csv (frame,t)
      <run>/markers.parquet          markers, where no frames were recorded
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any

from ..errors import InputError, text_of_file, visible
from .vocab import SPLITS

RUN_JSON = "run.json"
TIMESTAMPS_CSV = "timestamps.csv"


def discover_runs(recording: str | os.PathLike[str]) -> list[Path]:
    """Run folders of a recording: its sub-folders holding a ``run.json``, sorted by name.

    Raises:
        InputError: the folder does not exist, or holds no run folder.
    """
    rec = Path(recording)
    if not rec.is_dir():
        raise InputError(f"{rec}: recording folder not found")
    runs = sorted(p for p in rec.iterdir() if p.is_dir() and (p / RUN_JSON).is_file())
    if not runs:
        raise InputError(f"{rec}: no run folders (expected <run>/run.json, see docs/formats.md)")
    return runs


def read_run_json(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check one ``run.json`` (a JSON object with ``experiment`` and ``split``).

    Raises:
        InputError: naming the file: unreadable, invalid JSON, not an object, a missing key,
            a ``split`` other than ``train``/``test``.
    """
    p = Path(path)
    text = text_of_file(p, RUN_JSON)
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: invalid JSON ({exc})") from None
    except RecursionError:
        raise InputError(f"{p}: invalid JSON (nested too deeply)") from None
    if not isinstance(meta, dict):
        raise InputError(f"{p}: expected a JSON object, got {type(meta).__name__}")
    for key in ("experiment", "split"):
        if key not in meta:
            raise InputError(f"{p}: missing key {key!r}")
    if meta["split"] not in SPLITS:
        raise InputError(f"{p}: split must be 'train' or 'test', got {meta['split']!r}")
    return meta


def read_timestamps(path: str | os.PathLike[str]) -> dict[str, float]:
    """``frame -> t`` (s) from a ``frame,t`` CSV (UTF-8, a byte-order mark allowed).

    Raises:
        InputError: naming the file (and line): unreadable, binary or not UTF-8, a wrong
            header, a row without a time, a time that is not a finite number.
    """
    p = Path(path)
    out: dict[str, float] = {}
    text = text_of_file(p, "timestamps file")
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None or [h.strip() for h in header[:2]] != ["frame", "t"]:
        raise InputError(f"{p}: expected the header 'frame,t', got {visible(header)}")
    for lineno, row in enumerate(reader, 2):
        if not row or not "".join(row).strip():
            continue
        if len(row) < 2:
            raise InputError(f"{p}:{lineno}: expected 'frame,t'")
        try:
            t = float(row[1])
        except ValueError:
            raise InputError(f"{p}:{lineno}: bad time {visible(row[1])}") from None
        if not math.isfinite(t):
            raise InputError(f"{p}:{lineno}: time {row[1].strip()!r} is not a finite number")
        out[row[0].strip()] = t
    return out


def write_timestamps(path: str | os.PathLike[str], frames: list[str], t: list[float]) -> Path:
    """Write ``frame,t`` (s, 6 decimals) atomically; the inverse of :func:`read_timestamps`."""
    from ..io import write_text_atomic

    lines = ["frame,t", *(f"{f},{v:.6f}" for f, v in zip(frames, t, strict=True))]
    p = Path(path)
    write_text_atomic(p, "\n".join(lines) + "\n")
    return p
