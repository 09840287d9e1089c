"""The frames ``gtkit inspect`` shows: markers as per-frame shapes, the frame selection
(``--frames``) and the frames worth a look."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, InputError
from ..formats.markers import (
    MarkerTable,
    read_frames_table,
    read_markers,
)

# --------------------------------------------------------------------------------------------
# reading the extraction output


@dataclass(frozen=True)
class FrameShape:
    """One frame of ``markers.parquet``.

    Attributes:
        frame: the frame name (file stem).
        points: ``(N, 3)`` mm, left camera frame, marker 1 first.
        markers: ``(N,)`` int, 1-based marker indices.
        substituted: ``(N,)`` bool, True where the marker was substituted.
        one_view: ``(N,)`` bool, True where it was placed from one view's ray.
        reproj_err: ``(N,)`` px (NaN where substituted or not recorded).
    """

    frame: str
    points: np.ndarray
    markers: np.ndarray
    substituted: np.ndarray
    one_view: np.ndarray
    reproj_err: np.ndarray


def read_shapes(markers_path: str | os.PathLike[str]) -> dict[str, FrameShape]:
    """Every frame of ``markers.parquet`` as a :class:`FrameShape` (:func:`shapes_of`).

    Raises:
        InputError: what :func:`gtkit.formats.markers.read_markers` raises.
    """
    return shapes_of(read_markers(markers_path, incomplete="keep"))


def shapes_of(table: MarkerTable) -> dict[str, FrameShape]:
    """The frames of a marker table as :class:`FrameShape` s, in time order (file order where a
    time is missing); a frame lacking markers keeps the ones it has."""
    marker_ids = np.arange(1, table.n_markers + 1)
    shapes: dict[str, FrameShape] = {}
    for k in table.time_order():
        have = table.present[k]
        if not have.any():
            continue
        f = str(table.frames[k])
        shapes[f] = FrameShape(
            frame=f,
            points=table.points[k][have],
            markers=marker_ids[have],
            substituted=table.substituted[k][have],
            one_view=table.one_view[k][have],
            reproj_err=table.reproj_err[k][have],
        )
    return shapes


def worth_inspecting(
    frames_path: str | os.PathLike[str],
    *,
    top: int = 5,
    frames: slice | Sequence[str | int] | None = None,
) -> dict[str, list[str]]:
    """The frames a person should look at first, from ``markers.frames.parquet``.

    Args:
        frames: only among these (a ``--frames`` selection, see :func:`select_frames`).

    Returns:
        ``{"rejected": [...], "substituted": [...], "highest_reproj_err": [...]}``: every
        rejected and substituted frame (file order) and the ``top`` non-rejected frames with
        the largest ``max_reproj_err`` (px), largest first.
    """
    info = read_frames_table(frames_path)
    if frames is not None:
        chosen = set(select_frames([i.frame for i in info], frames))
        info = [i for i in info if i.frame in chosen]
    scored = [(i.max_reproj_err, k) for k, i in enumerate(info) if i.status != "rejected"]
    scored = [(e, k) for e, k in scored if np.isfinite(e)]
    scored.sort(key=lambda ek: (-ek[0], ek[1]))
    return {
        "rejected": [i.frame for i in info if i.status == "rejected"],
        "substituted": [i.frame for i in info if i.status == "substituted"],
        "highest_reproj_err": [info[k].frame for _, k in scored[:top]],
    }


# --------------------------------------------------------------------------------------------
# frame selection


def parse_frame_selection(text: str) -> slice | list[str]:
    """Parse a ``--frames`` value: ``100:200``, ``100:``, ``:50``, ``0:300:10`` -> slice;
    ``000123,000150`` or ``150`` -> list of frame names.

    Raises:
        ConfigError: a slice bound is not an integer.
    """
    text = text.strip()
    if ":" in text:
        parts = text.split(":")
        if len(parts) > 3:
            raise ConfigError(f"--frames {text!r}: expected START:STOP[:STEP]")
        try:
            bounds = [int(v) if v.strip() else None for v in parts]
        except ValueError:
            raise ConfigError(f"--frames {text!r}: slice bounds must be integers") from None
        return slice(*bounds)
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise ConfigError("--frames: empty selection")
    return names


def select_frames(order: Sequence[str], frames: slice | Sequence[str | int] | None) -> list[str]:
    """Apply a selection to the recording's frame order.

    A slice selects by **frame number** when every frame name is an integer (``000150`` is
    frame 150; ``100:200`` is frames 100 to 199), otherwise by position in the frame order.
    A list names frames; an entry matches a name exactly or, for integer names, by value.

    Raises:
        InputError: a listed frame does not exist, or the selection is empty.
    """
    order = list(order)
    if frames is None:
        chosen = order
    elif isinstance(frames, slice):
        if frames.step is not None and frames.step <= 0:
            raise InputError(f"frame selection {frames}: step must be positive")
        if order and all(f.isdigit() for f in order):
            start = -np.inf if frames.start is None else frames.start
            stop = np.inf if frames.stop is None else frames.stop
            step = frames.step or 1
            base = 0 if frames.start is None else frames.start
            chosen = [f for f in order if start <= int(f) < stop and (int(f) - base) % step == 0]
        else:
            chosen = order[frames]
    else:
        by_value: dict[int, str] = {}
        for f in order:
            if f.isdigit():
                by_value.setdefault(int(f), f)
        known = set(order)
        chosen = []
        for want in frames:
            w = str(want)
            if w in known:
                chosen.append(w)
            elif w.isdigit() and int(w) in by_value:
                chosen.append(by_value[int(w)])
            else:
                raise InputError(f"frame {w!r} is not in the recording")
    if not chosen:
        raise InputError(f"frame selection {frames!r} matches no frame")
    return chosen


def _thin(frames: list[str], most: int) -> list[str]:
    """Evenly spaced subset of at most ``most`` frames, first and last kept."""
    if len(frames) <= most:
        return frames
    idx = np.unique(np.round(np.linspace(0, len(frames) - 1, most)).astype(int))
    return [frames[i] for i in idx]
