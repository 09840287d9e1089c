"""`gtkit extract`: stereo frame pairs -> 3-D marker positions (the ground truth).

The per-frame work (decode, colour segmentation, chain ordering base -> tip, stereo
correspondence and triangulation, constant-curvature outlier handling) runs in the Rust core
(:mod:`gtkit._gtkit`), in parallel over a chunk of pairs with the GIL released. This module
drives it: lists the frames, locates the base anchor, runs chunks under a progress bar, keeps
one Parquet part file per chunk in a hidden work folder beside the output (so an interrupted
run resumes where it stopped), then streams the parts into ``markers.parquet`` and
``markers.frames.parquet`` (one row group per chunk) and renames them into place atomically.

Outputs follow ``docs/formats.md``: markers in the left camera frame (mm), pixels in the
original images, one frame-level row per input frame with its status and rejection reason.
"""

from __future__ import annotations

import hashlib
import heapq
import json
import math
import os
import shutil
import sys
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import StereoCalib
from ..errors import ConfigError, InputError
from ..formats.markers import frames_path, frames_schema, markers_schema
from ..formats.recording import read_timestamps
from ..formats.vocab import reason_names, source_names, status_names
from ..io import atomic_path
from .inputs import Pair, _calib_dict, _check_sizes, _resolve_calib, _sample, list_pairs
from .params import ExtractParams, marker_hue

FORMAT_VERSION = 2  # bump when the part-file layout or the columns change


@dataclass
class ExtractSummary:
    """What an extraction did.

    Attributes:
        markers_path, frames_path: the two Parquet files written.
        n_frames: input frames (every one has a row in the frame table).
        n_ok, n_substituted, n_rejected: frames by status.
        rejected_by_reason: reason -> count.
        elapsed_s: wall time of the run, s; pairs_per_s: frames per second of wall time.
        chunks_total, chunks_reused: chunks in the run and those taken from an earlier,
            interrupted run.
        anchors: ``{"left": (u, v), "right": (u, v)}`` px of marker 1 used for every frame.
        anchor_source: "params", "estimated" or "none" (no chain in the sampled frames).
        anchor_ambiguous: the estimated base could not be told from the tip (no motion).
        worth_looking: ``(frame, why)`` frames to inspect: rejected, substituted, with
            searched markers, highest reprojection error.
        colour_model: the learned per-camera colour model and its statistics (see
            ``gtkit.colour_model`` in docs/formats.md), or None (fixed thresholds).
        recovered: frames kept thanks to a recovery, by cause: ``searched`` (a marker found
            by the targeted search), ``split`` (a marker from a split merged blob),
            ``tracked`` (a frame ordered by its solved neighbours' markers),
            ``one_view`` (a marker seen whole in one view only, placed on its ray),
            ``substituted`` (a marker placed on the arc), ``realigned`` (the two views'
            chains re-aligned, one having been off by a slot); markers by cause in
            ``recovered_markers`` (not for ``realigned``, a whole-frame recovery).
        calib_path: the calibration used (a path; ``<StereoCalib>`` when given as an object).
    """

    markers_path: Path
    frames_path: Path
    n_frames: int
    n_ok: int
    n_substituted: int
    n_rejected: int
    rejected_by_reason: dict[str, int]
    elapsed_s: float
    pairs_per_s: float
    chunks_total: int
    chunks_reused: int
    anchors: dict[str, tuple[float, float]]
    anchor_source: str
    anchor_ambiguous: bool
    worth_looking: list[tuple[str, str]] = field(default_factory=list)
    calib_path: str = ""
    colour_model: dict[str, Any] | None = None
    recovered: dict[str, int] = field(default_factory=dict)
    recovered_markers: dict[str, int] = field(default_factory=dict)

    def format(self) -> str:
        """Human-readable multi-line summary."""
        pct = (lambda n: 100.0 * n / self.n_frames) if self.n_frames else (lambda n: 0.0)
        lines = [
            f"frames: {self.n_frames}  ok: {self.n_ok} ({pct(self.n_ok):.1f} %)  "
            f"substituted: {self.n_substituted} ({pct(self.n_substituted):.1f} %)  "
            f"rejected: {self.n_rejected} ({pct(self.n_rejected):.1f} %)",
        ]
        for reason, n in sorted(self.rejected_by_reason.items(), key=lambda kv: (-kv[1], kv[0])):
            lines.append(f"  rejected {reason}: {n}")
        for cause, n in sorted(self.recovered.items()):
            if n:
                if cause in self.recovered_markers:
                    m = self.recovered_markers[cause]
                    lines.append(f"  recovered ({cause}): {n} frames, {m} markers")
                else:
                    lines.append(f"  recovered ({cause}): {n} frames")
        if self.colour_model:
            for side in ("left", "right"):
                c = self.colour_model[side]
                st = c["stats"]
                g = ", ".join(f"{x:.3f}" for x in c["gains"])
                lines.append(
                    f"colour model {side}: hue {c['hue_centre']:.1f} +- {c['hue_tol']:.1f}, "
                    f"chroma >= {c['chroma_min']:.1f} (seed {c['seed_chroma']:.1f}), "
                    f"sat >= {c['sat_min']:.2f}, gains rgb ({g}); from {st['markers_used']} "
                    f"markers in {st['frames_used']} frames, marker peak chroma p2 "
                    f"{st['peak_chroma_p02']:.0f}, background p99.9 {st['background_chroma_p999']:.0f}"
                    + (
                        f", marker area {c['marker_area_px']:.0f} px"
                        if c.get("marker_area_px", 0.0) > 0
                        else ""
                    )
                )
                if st["markers_used"] > 0 and st["peak_chroma_p02"] < c["seed_chroma"]:
                    # The dimmest markers cannot seed a blob: a view that loses them loses its
                    # chain (seen on dim hand-painted markers beside bright ones).
                    lines.append(
                        f"  note ({side}): the dimmest markers peak at chroma "
                        f"{st['peak_chroma_p02']:.0f}, below the seed level "
                        f"{c['seed_chroma']:.0f}, which is held above the chroma bleeding between "
                        f"bright neighbours ({st['saddle_chroma_p90']:.0f}): such markers may go "
                        "unsegmented, and frames that lose them depend on the targeted search"
                    )
        else:
            lines.append("colour model: fixed thresholds")
        lines.append(
            f"speed: {self.pairs_per_s:.1f} pairs/s ({self.elapsed_s:.1f} s"
            + (
                f", {self.chunks_reused}/{self.chunks_total} chunks resumed"
                if self.chunks_reused
                else ""
            )
            + ")"
        )
        if self.anchors:
            lu, lv = self.anchors["left"]
            ru, rv = self.anchors["right"]
            note = (
                " (ambiguous: base and tip equally stable; give base_left/base_right)"
                if self.anchor_ambiguous
                else ""
            )
            lines.append(
                f"base anchor ({self.anchor_source}): left ({lu:.1f}, {lv:.1f}) px, right ({ru:.1f}, {rv:.1f}) px{note}"
            )
        else:
            lines.append("base anchor: not found (no marker chain in the sampled frames)")
        if self.worth_looking:
            lines.append("worth looking at:")
            lines.extend(f"  {frame}: {why}" for frame, why in self.worth_looking)
        lines.append(f"wrote {self.markers_path} and {self.frames_path}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.format()


@dataclass
class PairAnalysis:
    """Everything the engine found in one pair (for inspection).

    Attributes:
        frame: the frame name (file stem).
        status: "ok" | "substituted" | "rejected"; reason: "" or the rejection reason;
            detail: free text for a rejection.
        blobs_left, blobs_right: ``(B, 2)`` px blob centroids, original images.
        chain_left, chain_right: ``(N,)`` int index into the blobs per marker, -1 = not found
            (empty when no chain was built).
        markers: marker columns of ``markers.parquet`` for this frame (arrays of length N:
            marker, x, y, z mm, u_left, v_left, u_right, v_right px, reproj_err px, status),
            or None when rejected.
        outliers: 1-based markers judged outliers.
        anchors: the base anchors used, ``{"left": (u, v), "right": (u, v)}`` px.
    """

    frame: str
    status: str
    reason: str
    detail: str
    blobs_left: np.ndarray
    blobs_right: np.ndarray
    chain_left: np.ndarray
    chain_right: np.ndarray
    markers: dict[str, np.ndarray] | None
    outliers: list[int]
    anchors: dict[str, tuple[float, float]]
    colour_model: dict[str, Any] | None = None


COLOUR_FRAMES = 12  # sampled pairs the colour model is fitted on


def _colour_model(pairs: list[Pair], params: ExtractParams, threads: int) -> dict[str, Any] | None:
    """The recording's learned colour model (Rust core, ``colour.rs``), or None."""
    if str(params.marker_colour).strip().lower() == "fixed":
        return None
    from .. import _gtkit

    sample = _sample(pairs, min(COLOUR_FRAMES, params.anchor_frames))
    if not sample:
        return None
    return _gtkit.fit_colour(
        [str(s[1]) for s in sample],
        [str(s[2]) for s in sample],
        params.core_dict(),
        marker_hue(params.marker_colour),
        threads,
    )


def _anchors(
    pairs: list[Pair],
    calib_d: dict[str, Any],
    params: ExtractParams,
    threads: int,
    colour: dict[str, Any] | None = None,
) -> tuple[dict[str, tuple[float, float]], str, bool]:
    if params.base_left is not None and params.base_right is not None:
        return {"left": params.base_left, "right": params.base_right}, "params", False
    from .. import _gtkit

    sample = _sample(pairs, params.anchor_frames)
    if not sample:
        return {}, "none", False
    est = _gtkit.estimate_anchors(
        [str(s[1]) for s in sample],
        [str(s[2]) for s in sample],
        calib_d,
        params.core_dict(),
        threads,
        colour,
    )
    if est is None:
        return {}, "none", False
    return (
        {"left": tuple(est["left"]), "right": tuple(est["right"])},
        "estimated",
        bool(est["ambiguous"]),
    )


def _anchor_tuple(anchors: dict[str, tuple[float, float]]) -> tuple[float, float, float, float]:
    if not anchors:
        return (math.nan, math.nan, math.nan, math.nan)
    return (*anchors["left"], *anchors["right"])


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------


def _names(codes: np.ndarray, names: list[str]) -> Any:
    import pyarrow as pa

    return pa.DictionaryArray.from_arrays(pa.array(codes.astype(np.int32)), pa.array(names)).cast(
        pa.string()
    )


def _chunk_tables(
    cols: dict[str, Any], frames: list[str], times: list[float | None]
) -> tuple[Any, Any]:
    import pyarrow as pa

    fi = cols["frame_index"]
    tarr = pa.array(times, type=pa.float64())
    frame_arr = pa.array(frames, type=pa.string())
    markers = pa.Table.from_arrays(
        [
            frame_arr.take(pa.array(fi)),
            tarr.take(pa.array(fi)),
            pa.array(cols["marker"], pa.int32()),
            *(
                pa.array(cols[c], pa.float64())
                for c in ("x", "y", "z", "u_left", "v_left", "u_right", "v_right", "reproj_err")
            ),
            _names(cols["marker_status"], ["ok", "substituted"]),
            _names(cols["marker_source"], source_names()),
        ],
        schema=markers_schema(),
    )
    frames_t = pa.Table.from_arrays(
        [
            frame_arr,
            tarr,
            _names(cols["status"], status_names()),
            _names(cols["reason"], reason_names()),
            pa.array(cols["n_left"], pa.int32()),
            pa.array(cols["n_right"], pa.int32()),
            pa.array(cols["n_outliers"], pa.int32()),
            pa.array(cols["max_reproj_err"], pa.float64()),
            pa.array(cols["n_searched"], pa.int32()),
            pa.array(cols["n_split"], pa.int32()),
            pa.array(cols["n_tracked"], pa.int32()),
            pa.array(cols["n_one_view"], pa.int32()),
            pa.array(np.asarray(cols["realigned"], dtype=bool), pa.bool_()),
        ],
        schema=frames_schema(),
    )
    return markers, frames_t


def _fingerprint(base: dict[str, Any], chunk: list[Pair]) -> str:
    h = hashlib.sha256(json.dumps(base, sort_keys=True).encode())
    for name, lp, rp in chunk:
        # os.fsencode: a file name that is not UTF-8 arrives with lone surrogates.
        h.update(os.fsencode(name) + b"\0")
        for p in (lp, rp):
            if p is None:
                h.update(b"-\0")
            else:
                try:
                    st = os.stat(p)
                    h.update(os.fsencode(p) + f"|{st.st_size}|{st.st_mtime_ns}\0".encode())
                except OSError:
                    h.update(os.fsencode(p) + b"|unreadable\0")
    return h.hexdigest()[:20]


def _write_part(path: Path, table: Any) -> None:
    import pyarrow.parquet as pq

    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


class _FrameTally:
    """Frame counts by status and reason, and the frames worth a look, gathered chunk by chunk
    from the frame tables so that memory stays flat in the number of frames."""

    def __init__(self, limit: int = 5, top: int = 3) -> None:
        self.limit, self.top = limit, top
        self.status: Counter[str] = Counter()
        self.reasons: Counter[str] = Counter()
        self.rejected: list[tuple[str, str]] = []
        self.substituted: list[tuple[str, str]] = []
        self.worst: list[tuple[float, int, str]] = []  # (-max reprojection error, order, frame)
        self.searched: list[tuple[str, str]] = []
        self.realigned: list[tuple[str, str]] = []
        self.recovered: Counter[str] = Counter()
        self.recovered_markers: Counter[str] = Counter()
        self.seen = 0

    def add(self, ft: Any) -> None:
        """Count one chunk's frame table (columns frame, status, reason, n_outliers,
        max_reproj_err)."""
        frame = ft.column("frame").to_pylist()
        status = ft.column("status").to_pylist()
        reason = ft.column("reason").to_pylist()
        nout = ft.column("n_outliers").to_numpy()
        err = ft.column("max_reproj_err").to_numpy(zero_copy_only=False)
        nsearch = ft.column("n_searched").to_numpy()
        nsplit = ft.column("n_split").to_numpy()
        ntrack = ft.column("n_tracked").to_numpy()
        n_one_view = ft.column("n_one_view").to_numpy()
        realigned = np.asarray(ft.column("realigned").to_numpy(zero_copy_only=False), dtype=bool)
        kept = np.array([st != "rejected" for st in status], dtype=bool)
        # A realigned frame is recovered as a whole (its markers count under their sources).
        self.recovered["realigned"] += int((realigned & kept).sum())
        for cause, counts in (
            ("searched", nsearch),
            ("split", nsplit),
            ("tracked", ntrack),
            ("one_view", n_one_view),
            ("substituted", nout),
        ):
            self.recovered[cause] += int(((counts > 0) & kept).sum())
            self.recovered_markers[cause] += int(counts[kept].sum())
        for i in np.flatnonzero(realigned & kept)[: max(0, self.limit - len(self.realigned))]:
            self.realigned.append((frame[i], "kept after re-aligning the two views' chains"))
        for i in np.flatnonzero((nsearch > 0) & kept)[: max(0, self.limit - len(self.searched))]:
            self.searched.append((frame[i], f"{nsearch[i]} marker(s) found by the targeted search"))
        self.status.update(status)
        self.reasons.update(r for r in reason if r)
        for i, st in enumerate(status):
            if st == "rejected" and len(self.rejected) < self.limit:
                self.rejected.append((frame[i], f"rejected: {reason[i]}"))
            elif st == "substituted" and len(self.substituted) < self.limit:
                self.substituted.append((frame[i], f"substituted ({nout[i]} outlier)"))
        cand = [(-float(e), self.seen + i, frame[i]) for i, e in enumerate(err) if np.isfinite(e)]
        self.worst = heapq.nsmallest(self.top, self.worst + cand)
        self.seen += len(frame)

    def worth_looking(self) -> list[tuple[str, str]]:
        """``(frame, why)``: the first rejected and substituted frames (with how many more),
        then the highest reprojection errors."""
        out = list(self.rejected)
        if self.status["rejected"] > self.limit:
            out.append(("...", f"{self.status['rejected'] - self.limit} more rejected frames"))
        out += self.substituted
        if self.status["substituted"] > self.limit:
            n = self.status["substituted"] - self.limit
            out.append(("...", f"{n} more substituted frames"))
        out += self.realigned
        out += self.searched
        out += [(f, f"max reprojection error {-e:.3f} px") for e, _, f in self.worst]
        return out


# ---------------------------------------------------------------------------------------------
# API
# ---------------------------------------------------------------------------------------------


def _threads(num_threads: int | None) -> int:
    if num_threads is None:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # not Linux
            return max(1, os.cpu_count() or 1)
    if num_threads < 1:
        raise ConfigError(f"num_threads must be >= 1, got {num_threads}")
    return int(num_threads)


def _params(
    params: ExtractParams | dict[str, Any] | str | os.PathLike[str] | None,
) -> ExtractParams:
    if params is None:
        return ExtractParams()
    if isinstance(params, ExtractParams):
        return params
    if isinstance(params, dict):
        return ExtractParams.from_dict(params)
    return ExtractParams.from_file(params)


# Long (167 lines) on purpose: the chunk loop (resume, Rust call, Parquet parts, progress, Ctrl-C) shares its state; the per-chunk work is in helpers.
def extract(
    frames_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    calib: StereoCalib | str | os.PathLike[str] | None = None,
    params: ExtractParams | dict[str, Any] | str | os.PathLike[str] | None = None,
    num_threads: int | None = None,
    resume: bool = True,
    progress: bool = True,
) -> ExtractSummary:
    """Extract 3-D marker positions from every stereo pair of ``frames_dir``.

    Args:
        frames_dir: folder with ``left/`` and ``right/`` (identical PNG/JPEG names) and
            optionally ``timestamps.csv`` (``frame,t``, s).
        out: ``markers.parquet`` path; the frame table goes beside it
            (:func:`gtkit.formats.markers.frames_path`).
        calib: a :class:`~gtkit.camera.StereoCalib` or a ``stereo.yaml`` path; None looks for
            one (:func:`gtkit.extraction.inputs.find_calibration`: ``./stereo.yaml``, then the recording's own); the
            file used is ``summary.calib_path``.
        params: :class:`ExtractParams`, a dict of overrides, or a TOML/YAML file.
        num_threads: worker threads of the Rust core (default: the usable CPU cores).
        resume: reuse the part files of an interrupted run whose inputs and parameters match.
        progress: show a tqdm bar (pairs/s, ETA) on stderr.
    Returns:
        An :class:`ExtractSummary` (also worth printing).
    Raises:
        InputError: missing folders, no frames, a bad timestamps file, images whose size does
            not match the calibration. CalibrationError: unreadable calibration.
            ConfigError: bad parameters.
    """
    import pyarrow.parquet as pq

    from .. import __version__, _gtkit
    from ..progress import tqdm

    t0 = time.perf_counter()
    p = _params(params)
    threads = _threads(num_threads)
    cal, cal_name = _resolve_calib(calib, frames_dir)
    calib_d = _calib_dict(cal)
    root = Path(frames_dir)
    pairs = list_pairs(root)
    ts_path = root / "timestamps.csv"
    stamps = read_timestamps(ts_path) if ts_path.is_file() else {}
    _check_sizes(pairs, cal, cal_name)
    colour = _colour_model(pairs, p, threads)
    anchors, anchor_source, ambiguous = _anchors(pairs, calib_d, p, threads, colour)

    out_path = Path(out)
    frames_out = frames_path(out_path)
    work = out_path.parent / f".{out_path.name}.parts"
    base = {
        "format": FORMAT_VERSION,
        "core": _gtkit.core_version(),
        "params": p.to_dict(),
        "anchors": {k: list(v) for k, v in anchors.items()},
        "colour": colour,
        "calib": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in calib_d.items()},
        "timestamps": hashlib.sha256(json.dumps(stamps, sort_keys=True).encode()).hexdigest(),
    }
    if not resume and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)

    cs = int(p.chunk_size)
    chunks = [pairs[i : i + cs] for i in range(0, len(pairs), cs)]
    a4 = _anchor_tuple(anchors)
    core = p.core_dict()
    part_files: list[tuple[Path, Path]] = []
    reused = 0
    bar = tqdm(
        total=len(pairs),
        unit="pair",
        desc="extract",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
        smoothing=0.1,
    )

    def run_chunk(chunk: list[Pair]) -> dict[str, Any]:
        return _gtkit.extract_chunk(
            [None if lp is None else str(lp) for _, lp, _ in chunk],
            [None if rp is None else str(rp) for _, _, rp in chunk],
            calib_d,
            core,
            a4,
            threads,
            colour,
        )

    todo = []
    for ci, chunk in enumerate(chunks):
        fp = _fingerprint(base, chunk)
        mpath = work / f"chunk_{ci:06d}.{fp}.markers.parquet"
        fpath = work / f"chunk_{ci:06d}.{fp}.frames.parquet"
        part_files.append((mpath, fpath))
        if resume and mpath.is_file() and fpath.is_file():
            reused += 1
            bar.update(len(chunk))
        else:
            todo.append((chunk, mpath, fpath))
    # The next chunk runs in the Rust core (GIL released) while this thread turns the previous
    # one into Parquet parts, so the cores do not idle between chunks. Parts are still written
    # in order, each complete before the next, so a crash leaves only whole parts behind.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="gtkit-extract") as ex:
        try:
            pending = ex.submit(run_chunk, todo[0][0]) if todo else None
            for i, (chunk, mpath, fpath) in enumerate(todo):
                cols = pending.result()
                pending = ex.submit(run_chunk, todo[i + 1][0]) if i + 1 < len(todo) else None
                names = [n for n, _, _ in chunk]
                m_t, f_t = _chunk_tables(cols, names, [stamps.get(n) for n in names])
                _write_part(mpath, m_t)
                _write_part(fpath, f_t)  # written last: its presence marks a complete chunk
                bar.update(len(chunk))
        finally:
            bar.close()

    meta = {
        b"gtkit.version": __version__.encode(),
        b"gtkit.extract_params": json.dumps(p.to_dict(), sort_keys=True).encode(),
        b"gtkit.anchors": json.dumps(
            {k: list(v) for k, v in anchors.items()}, sort_keys=True
        ).encode(),
        b"gtkit.colour_model": json.dumps(colour, sort_keys=True).encode(),
    }
    tally = _FrameTally()
    with atomic_path(out_path) as tmp_m, atomic_path(frames_out) as tmp_f:
        mw = pq.ParquetWriter(tmp_m, markers_schema().with_metadata(meta), compression="zstd")
        fw = pq.ParquetWriter(tmp_f, frames_schema().with_metadata(meta), compression="zstd")
        try:
            for mpath, fpath in part_files:
                # One row group per chunk: memory stays flat in the number of frames.
                mw.write_table(pq.read_table(mpath).replace_schema_metadata(meta))
                ft = pq.read_table(fpath).replace_schema_metadata(meta)
                fw.write_table(ft)
                tally.add(ft)
        finally:
            mw.close()
            fw.close()
    shutil.rmtree(work, ignore_errors=True)

    status, reasons = tally.status, tally.reasons
    elapsed = time.perf_counter() - t0
    return ExtractSummary(
        markers_path=out_path,
        frames_path=frames_out,
        n_frames=len(pairs),
        n_ok=status.get("ok", 0),
        n_substituted=status.get("substituted", 0),
        n_rejected=status.get("rejected", 0),
        rejected_by_reason=dict(sorted(reasons.items())),
        elapsed_s=elapsed,
        pairs_per_s=len(pairs) / elapsed if elapsed > 0 else math.inf,
        chunks_total=len(chunks),
        chunks_reused=reused,
        anchors=anchors,
        anchor_source=anchor_source,
        anchor_ambiguous=ambiguous,
        worth_looking=tally.worth_looking(),
        calib_path=cal_name,
        colour_model=colour,
        recovered=dict(tally.recovered),
        recovered_markers=dict(tally.recovered_markers),
    )


def analyze_pair(
    left_path: str | os.PathLike[str] | None,
    right_path: str | os.PathLike[str] | None,
    calib: StereoCalib | str | os.PathLike[str],
    params: ExtractParams | dict[str, Any] | str | os.PathLike[str] | None = None,
) -> PairAnalysis:
    """Run the engine on one pair and return every intermediate result.

    The base anchor comes from ``params`` (``base_left``/``base_right``) or, when the pair
    sits in a frames folder (``.../left/NAME``, ``.../right/NAME``), is located from that
    folder's frames exactly as :func:`extract` does; otherwise from this pair alone.
    A missing path (None or not a file) gives a ``missing_*_image`` rejection.
    """
    from .. import _gtkit

    p = _params(params)
    cal, _ = _resolve_calib(calib)
    calib_d = _calib_dict(cal)
    lp = Path(left_path) if left_path is not None else None
    rp = Path(right_path) if right_path is not None else None
    frame = (lp or rp).stem if (lp or rp) else ""
    folder = lp.parent.parent if lp is not None else None
    in_folder = folder is not None and (folder / "left").is_dir() and (folder / "right").is_dir()
    pair_ok = lp is not None and rp is not None and lp.is_file() and rp.is_file()
    # The colour model and the anchors are those extract() would find for the whole folder.
    folder_pairs: list[Pair] = []
    if in_folder:
        try:
            folder_pairs = list_pairs(folder)
        except InputError:
            folder_pairs = []
    if not folder_pairs and pair_ok:
        folder_pairs = [(frame, str(lp), str(rp))]
    colour = _colour_model(folder_pairs, p, _threads(None)) if folder_pairs else None
    if p.base_left is not None and p.base_right is not None:
        anchors = {"left": p.base_left, "right": p.base_right}
    else:
        anchors = {}
        if folder_pairs:
            anchors, _, _ = _anchors(folder_pairs, calib_d, p, _threads(None), colour)
    lb = lp.read_bytes() if lp is not None and lp.is_file() else None
    rb = rp.read_bytes() if rp is not None and rp.is_file() else None
    res = _gtkit.analyze_pair_bytes(lb, rb, calib_d, p.core_dict(), _anchor_tuple(anchors), colour)
    status = status_names()[int(res["status"][0])]
    markers = None
    if status != "rejected":
        markers = {
            c: np.asarray(res[c])
            for c in (
                "marker",
                "x",
                "y",
                "z",
                "u_left",
                "v_left",
                "u_right",
                "v_right",
                "reproj_err",
            )
        }
        markers["status"] = np.where(np.asarray(res["marker_status"]) == 1, "substituted", "ok")
        markers["source"] = np.asarray(source_names())[np.asarray(res["marker_source"])]
    return PairAnalysis(
        frame=frame,
        status=status,
        reason=reason_names()[int(res["reason"][0])],
        detail=str(res["detail"][0]),
        blobs_left=np.asarray(res["blobs_left"]).reshape(-1, 2),
        blobs_right=np.asarray(res["blobs_right"]).reshape(-1, 2),
        chain_left=np.asarray(res["chain_left"], dtype=np.int64),
        chain_right=np.asarray(res["chain_right"], dtype=np.int64),
        markers=markers,
        outliers=[int(k) for k in res["outliers"]],
        anchors=anchors,
        colour_model=colour,
    )
