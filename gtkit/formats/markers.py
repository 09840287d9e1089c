"""``markers.parquet`` and its frame table ``markers.frames.parquet`` (``docs/formats.md``).

The only place that spells out their columns, the rule that puts the frame table beside the
markers, and the one reader of each:

* :func:`markers_schema` / :func:`frames_schema` — the Arrow schemas the extraction writes (the
  simulator writes a subset of the columns, :func:`schema_subset`).
* :func:`frames_path` — ``markers.parquet`` -> ``markers.frames.parquet``; ``m.pq`` -> ``m.frames.pq``.
* :func:`read_markers` -> :class:`MarkerTable` — one frame per row, ``(N, K, 3)`` mm, with an
  explicit choice (``incomplete=``) of what happens to a frame that lacks a marker.
* :func:`read_frames_table` -> ``list[FrameInfo]``.
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..errors import ConfigError, InputError
from .vocab import FRAME_STATUSES, MARKER_STATUSES

#: Columns every markers file must have (``t`` may be absent: the frame times then come from
#: ``timestamps.csv`` or stay NaN).
MARKER_REQUIRED = ("frame", "marker", "x", "y", "z", "status")

#: Columns every frame table must have (``reason`` and ``max_reproj_err`` are optional).
FRAMES_REQUIRED = ("frame", "status")

Incomplete = Literal["drop", "keep", "raise"]


def markers_schema() -> Any:
    """Arrow schema of ``markers.parquet``: one row per (frame, marker), marker 1 = base.

    ``x, y, z`` mm in the left camera frame; ``u_*, v_*`` px (distorted image); ``reproj_err``
    px; ``status`` in :data:`~gtkit.formats.vocab.MARKER_STATUSES`; ``source`` how the marker was
    found (:func:`~gtkit.formats.vocab.source_names`).
    """
    import pyarrow as pa

    f64 = pa.float64()
    return pa.schema(
        [
            ("frame", pa.string()),
            ("t", f64),
            ("marker", pa.int32()),
            ("x", f64),
            ("y", f64),
            ("z", f64),
            ("u_left", f64),
            ("v_left", f64),
            ("u_right", f64),
            ("v_right", f64),
            ("reproj_err", f64),
            ("status", pa.string()),
            ("source", pa.string()),
        ]
    )


def frames_schema() -> Any:
    """Arrow schema of ``markers.frames.parquet``: one row per input frame, rejected ones too.

    ``status`` in :data:`~gtkit.formats.vocab.FRAME_STATUSES`; ``reason`` the rejection reason
    (``""`` otherwise); blob counts per image; ``max_reproj_err`` px.
    """
    import pyarrow as pa

    return pa.schema(
        [
            ("frame", pa.string()),
            ("t", pa.float64()),
            ("status", pa.string()),
            ("reason", pa.string()),
            ("n_left", pa.int32()),
            ("n_right", pa.int32()),
            ("n_outliers", pa.int32()),
            ("max_reproj_err", pa.float64()),
            ("n_searched", pa.int32()),
            ("n_split", pa.int32()),
            ("n_tracked", pa.int32()),
            ("n_one_view", pa.int32()),
            ("realigned", pa.bool_()),
        ]
    )


def schema_subset(schema: Any, names: list[str]) -> Any:
    """The fields ``names`` of ``schema``, in the given order (a writer of fewer columns).

    Raises:
        ConfigError: a name the schema does not have (a typo in a writer, not bad input).
    """
    import pyarrow as pa

    unknown = [n for n in names if schema.get_field_index(n) < 0]
    if unknown:
        raise ConfigError(f"column(s) {', '.join(unknown)} are not in the schema")
    return pa.schema([schema.field(n) for n in names])


def frames_path(markers_path: str | os.PathLike[str]) -> Path:
    """The frame table beside a markers file: ``markers.parquet`` -> ``markers.frames.parquet``.

    The suffix is kept (``m.pq`` -> ``m.frames.pq``); a name without one gets ``.parquet``.
    """
    p = Path(markers_path)
    return p.with_name(p.stem + ".frames" + (p.suffix or ".parquet"))


@dataclass(frozen=True)
class FrameInfo:
    """One row of ``markers.frames.parquet``: ``status`` is ok / substituted / rejected, ``t`` s
    (NaN where unknown), ``max_reproj_err`` px."""

    frame: str
    status: str
    reason: str = ""
    max_reproj_err: float = float("nan")
    t: float = float("nan")


def _read_parquet(p: Path, what: str, columns: list[str] | None = None) -> Any:
    import pyarrow.parquet as pq

    if not p.is_file():
        raise InputError(f"{p}: {what} not found")
    try:
        return pq.read_table(p, columns=columns)
    except Exception as exc:  # pyarrow raises several types for a corrupt or foreign file
        raise InputError(f"{p}: not a Parquet file ({first_line(exc)})") from None


def first_line(exc: BaseException) -> str:
    """pyarrow's message, first line, without its repeat of the path."""
    lines = str(exc).strip().splitlines()
    line = lines[0] if lines else type(exc).__name__
    return re.sub(r"Could not open Parquet input source '.*?': ", "", line)


def read_frames_table(path: str | os.PathLike[str]) -> list[FrameInfo]:
    """Read ``markers.frames.parquet``: one :class:`FrameInfo` per input frame, file order.

    Raises:
        InputError: missing or not Parquet, a required column missing, an unknown status.
    """
    p = Path(path)
    table = _read_parquet(p, "frame table")
    missing = [c for c in FRAMES_REQUIRED if c not in table.column_names]
    if missing:
        raise InputError(f"{p}: missing column(s) {', '.join(missing)}")
    n = table.num_rows
    reason = table.column("reason").to_pylist() if "reason" in table.column_names else [""] * n

    def floats(name: str) -> np.ndarray:
        if name not in table.column_names:
            return np.full(n, np.nan)
        return table.column(name).cast("float64").fill_null(np.nan).to_numpy()

    out = []
    for f, s, r, e, t in zip(
        table.column("frame").to_pylist(),
        table.column("status").to_pylist(),
        reason,
        floats("max_reproj_err"),
        floats("t"),
        strict=True,
    ):
        if s not in FRAME_STATUSES:
            raise InputError(f"{p}: frame {f} has unknown status {s!r}")
        out.append(
            FrameInfo(frame=str(f), status=str(s), reason=str(r or ""), max_reproj_err=e, t=t)
        )
    return out


@dataclass(frozen=True, eq=False)
class MarkerTable:
    """A markers file pivoted to one row per frame.

    Attributes:
        source: the markers file.
        frames: ``(N,)`` str frame names, in order of first appearance in the file.
        t: ``(N,)`` float64 s camera time (NaN where unknown).
        points: ``(N, K, 3)`` float64 mm, left camera frame, marker 1 first; NaN where a marker is
            missing (only with ``incomplete="keep"``).
        present: ``(N, K)`` bool, the marker has a finite position.
        substituted: ``(N, K)`` bool, the extraction substituted the marker.
        one_view: ``(N, K)`` bool, the marker was placed from one view's ray (``source`` is
            ``one_view``; all False for a file without the column).
        reproj_err: ``(N, K)`` float64 px (NaN where substituted or not recorded).
        uv_left, uv_right: ``(N, K, 2)`` float64 px, the marker's centroid in each distorted
            image (NaN where substituted or the file lacks the columns).
        rejected: ``(N,)`` bool, the frame table marks the frame rejected.
        n_incomplete: frames of the file with a missing or non-finite marker.
        n_rejected: frames the frame table marks rejected (0 without a frame table).
        rejected_reasons: reason -> count over those frames.
    """

    source: Path
    frames: np.ndarray
    t: np.ndarray
    points: np.ndarray
    present: np.ndarray
    substituted: np.ndarray
    one_view: np.ndarray
    reproj_err: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    rejected: np.ndarray
    n_incomplete: int
    n_rejected: int
    rejected_reasons: dict[str, int]

    @property
    def n_markers(self) -> int:
        """K, the markers per frame (the largest marker index of the file)."""
        return int(self.points.shape[1])

    def select(self, mask: np.ndarray) -> MarkerTable:
        """The frames where the boolean ``mask`` (N,) is true (counts are kept)."""
        m = np.asarray(mask, dtype=bool)
        return dataclasses.replace(
            self,
            frames=self.frames[m],
            t=self.t[m],
            points=self.points[m],
            present=self.present[m],
            substituted=self.substituted[m],
            one_view=self.one_view[m],
            reproj_err=self.reproj_err[m],
            uv_left=self.uv_left[m],
            uv_right=self.uv_right[m],
            rejected=self.rejected[m],
        )

    def time_order(self) -> np.ndarray:
        """Indices ``(N,)`` of the frames by time (ties and a table with unknown times: file
        order)."""
        if self.t.size and np.isfinite(self.t).all():
            return np.argsort(self.t, kind="stable")
        return np.arange(len(self.frames))


# Long (113 lines) on purpose: the one reader of markers.parquet: column checks, pivot to (N, K, 3) and the frame table, vectorised over all rows.
def read_markers(
    path: str | os.PathLike[str],
    *,
    incomplete: Incomplete = "drop",
    timestamps: str | os.PathLike[str] | None = None,
) -> MarkerTable:
    """Read ``markers.parquet`` (and the frame table beside it, :func:`frames_path`).

    Args:
        path: the markers file.
        incomplete: a frame with a missing or non-finite marker is ``"drop"`` ped (counted in
            ``n_incomplete``; what the training table needs), ``"keep"`` (NaN, ``present``
            False; what a viewer shows) or ``"raise"`` d as an :class:`InputError`.
        timestamps: a ``timestamps.csv`` (``frame,t``) giving the time of frames whose ``t`` is
            null (used only where it exists).

    Raises:
        InputError: naming the file: missing or not Parquet, a required column missing, null
            frame or marker values, marker indices < 1, a marker listed twice in a frame, an
            unknown status value, an incomplete frame with ``incomplete="raise"``.
    """
    import pyarrow.compute as pc

    if incomplete not in ("drop", "keep", "raise"):
        raise ConfigError(f"incomplete must be 'drop', 'keep' or 'raise', got {incomplete!r}")
    p = Path(path)
    tab = _read_parquet(p, "markers file")
    missing = [c for c in MARKER_REQUIRED if c not in tab.column_names]
    if missing:
        raise InputError(f"{p}: missing column(s) {', '.join(missing)}")
    if tab.column("frame").null_count or tab.column("marker").null_count:
        raise InputError(f"{p}: null frame or marker values")
    # Dictionary encoding numbers the frames in order of first appearance, without Python strings
    # per row (a paper-scale run has ~30 k marker rows).
    fenc = pc.dictionary_encode(tab.column("frame").cast("string")).combine_chunks()
    row = fenc.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    names = np.asarray(fenc.dictionary.to_pylist(), dtype=object).astype(str)
    nan_col = np.full(tab.num_rows, np.nan)

    def optional(name: str) -> np.ndarray:
        if name not in tab.column_names:
            return nan_col
        return tab.column(name).cast("float64").fill_null(np.nan).to_numpy()

    t = optional("t")
    marker = tab.column("marker").cast("int64").to_numpy()
    xyz = np.stack(
        [tab.column(c).cast("float64").fill_null(np.nan).to_numpy() for c in "xyz"], axis=1
    )
    err = optional("reproj_err")
    uv = {c: optional(c) for c in ("u_left", "v_left", "u_right", "v_right")}
    status_col = pc.fill_null(tab.column("status").cast("string"), "")
    bad_status = sorted(set(pc.unique(status_col).to_pylist()) - set(MARKER_STATUSES))
    if bad_status:
        raise InputError(
            f"{p}: unknown marker status value(s) {bad_status} (expected ok, substituted)"
        )
    is_sub = pc.equal(status_col, "substituted").to_numpy(zero_copy_only=False)
    is_one = (
        pc.equal(pc.fill_null(tab.column("source").cast("string"), ""), "one_view").to_numpy(
            zero_copy_only=False
        )
        if "source" in tab.column_names
        else np.zeros(tab.num_rows, dtype=bool)
    )
    rejected_names, n_rejected, reasons = _rejected(frames_path(p))

    if tab.num_rows and marker.min() < 1:
        raise InputError(f"{p}: marker indices must be 1-based, found {marker.min()}")
    K = int(marker.max()) if tab.num_rows else 0
    nF = names.size
    if tab.num_rows:
        key = row * (K + 1) + marker
        uniq, counts = np.unique(key, return_counts=True)
        if (counts > 1).any():
            dup = int(uniq[np.argmax(counts > 1)])
            raise InputError(
                f"{p}: frame {names[dup // (K + 1)]} lists marker {dup % (K + 1)} twice"
            )
    pts = np.full((nF, K, 3), np.nan)
    sub = np.zeros((nF, K), dtype=bool)
    one = np.zeros((nF, K), dtype=bool)
    rep = np.full((nF, K), np.nan)
    pts[row, marker - 1] = xyz
    sub[row, marker - 1] = is_sub
    one[row, marker - 1] = is_one
    rep[row, marker - 1] = err
    uvs = {}
    for side in ("left", "right"):
        a = np.full((nF, K, 2), np.nan)
        a[row, marker - 1] = np.c_[uv[f"u_{side}"], uv[f"v_{side}"]]
        uvs[side] = a
    tt = np.full(nF, np.nan)
    has_t = np.isfinite(t)
    tt[row[has_t]] = t[has_t]
    if timestamps is not None and np.isnan(tt).any() and Path(timestamps).is_file():
        from .recording import read_timestamps

        ts = read_timestamps(timestamps)
        fill = np.isnan(tt)
        tt[fill] = [ts.get(f, np.nan) for f in names[fill]]
    present = np.isfinite(pts).all(axis=2)
    complete = present.all(axis=1)
    table = MarkerTable(
        source=p,
        frames=names,
        t=tt,
        points=pts,
        present=present,
        substituted=sub,
        one_view=one,
        reproj_err=rep,
        uv_left=uvs["left"],
        uv_right=uvs["right"],
        rejected=np.isin(names, list(rejected_names)),
        n_incomplete=int((~complete).sum()),
        n_rejected=n_rejected,
        rejected_reasons=reasons,
    )
    if incomplete == "raise" and not complete.all():
        f = names[np.argmin(complete)]
        raise InputError(f"{p}: frame {f} has a missing or non-finite marker")
    return table.select(complete) if incomplete == "drop" else table


def _rejected(fpath: Path) -> tuple[set[str], int, dict[str, int]]:
    """Names, count and reason -> count of the frames ``fpath`` marks rejected (none if absent)."""
    if not fpath.is_file():
        return set(), 0, {}
    info = read_frames_table(fpath)
    rej = [i for i in info if i.status == "rejected"]
    r, n = np.unique(np.asarray([i.reason for i in rej], dtype=str), return_counts=True)
    return {i.frame for i in rej}, len(rej), {str(a): int(b) for a, b in zip(r, n, strict=True)}
