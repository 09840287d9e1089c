"""The training table: one row per paired camera frame, FBG features and the marker shape.

:func:`build_dataset` walks a recording folder (``REC/<run>/run.json`` + ``fbg.csv`` + a
``markers.parquet`` from extraction or the recording's own simulated one), and for each run:

1. reads and validates the FBG log (:mod:`gtkit.fbg.processing`), takes the run's reference state at its
   quiet start and computes the mode-corrected features with one :class:`~gtkit.fbg.processing.FbgProcessor`;
2. reads the markers; frames rejected by extraction are absent, frames missing a marker are
   dropped and counted, substituted markers are kept and flagged;
3. expresses the shape as (x, y) of each marker relative to marker 1 in the left camera frame
   (the paper's frame), or in the run's fitted bending plane;
4. optionally estimates the camera/FBG clock offset from the tip angle (:mod:`gtkit.dataset.pairing`);
5. pairs each frame with the FBG log (nearest within tolerance, or interpolated).

The table's schema is documented in ``docs/formats.md`` ("Training table"); its key/value
metadata holds the processor (``gtkit.fbg_processor``), the config (``gtkit.dataset_config``), the
per-run references (``gtkit.fbg_references``) and the summary (``gtkit.dataset_summary``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import from_file, from_mapping
from ..errors import ConfigError, InputError
from ..fbg.processing import (
    FbgCheckParams,
    FbgFlag,
    FbgLayout,
    FbgOptions,
    FbgProcessor,
    ReferenceParams,
    _asdict,
    detect_quiet_start,
    read_fbg_csv,
    reference_state,
)
from ..formats.markers import MarkerTable, read_markers
from ..formats.recording import discover_runs, read_run_json
from ..formats.table import (
    META_CONFIG,
    META_NOISE,
    META_PROCESSOR,
    META_REFERENCES,
    META_SUMMARY,
    dataset_metadata,
    feature_columns,
    read_dataset,
    target_columns,
)
from ..formats.vocab import PAPER_OOD
from ..geometry import BendingPlane, fit_bending_plane, tip_angle_deg
from ..io import write_json_atomic, write_parquet_atomic
from .pairing import OffsetParams, PairingParams, estimate_clock_offset, pair_times, pool_offsets

__all__ = [
    "SplitConfig",
    "DatasetConfig",
    "BendingPlane",
    "fit_bending_plane",
    "tip_angle_deg",
    "RunSummary",
    "DatasetSummary",
    "DatasetResult",
    "build_dataset",
    "feature_columns",
    "target_columns",
    "read_dataset",
    "dataset_metadata",
    "processor_from_table",
]

SPLITS = ("train", "test", "ood")


# ---------------------------------------------------------------------------------------------
# config


@dataclass(frozen=True)
class SplitConfig:
    """Which runs go to train / test / ood.

    Default, the paper's design: each run keeps the ``split`` of its ``run.json``, except the runs
    of the out-of-distribution experiments (``ood_experiments``): their train runs are excluded
    (never seen in training) and their test runs get split ``ood``.

    Attributes:
        ood_experiments: experiment labels held out of training (the paper names them
            inconsistently: base+centre left or centre+tip left).
        ood_train_runs: what happens to train runs of OOD experiments: ``exclude`` or ``ood``.
        run_splits: per-run override, run -> ``train`` | ``test`` | ``ood`` (wins over the rest).
        exclude_runs: runs left out entirely.
        exclude_experiments: experiments left out entirely.
    """

    ood_experiments: tuple[str, ...] = PAPER_OOD
    ood_train_runs: str = "exclude"
    run_splits: Mapping[str, str] = field(default_factory=dict)
    exclude_runs: tuple[str, ...] = ()
    exclude_experiments: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.ood_train_runs not in ("exclude", "ood"):
            raise ConfigError(
                f"splits.ood_train_runs must be 'exclude' or 'ood', got {self.ood_train_runs!r}"
            )
        bad = {r: s for r, s in dict(self.run_splits).items() if s not in SPLITS}
        if bad:
            raise ConfigError(
                f"splits.run_splits: unknown split(s) {bad} (use {', '.join(SPLITS)})"
            )

    def assign(self, run: str, experiment: str, proposed: str) -> tuple[str | None, str]:
        """``(split, why)`` for a run; split None = excluded, with the reason in ``why``."""
        if run in self.exclude_runs:
            return None, "run excluded by config"
        if experiment in self.exclude_experiments:
            return None, f"experiment {experiment} excluded by config"
        if run in self.run_splits:
            return str(self.run_splits[run]), "run_splits"
        if experiment in self.ood_experiments:
            if proposed == "train":
                if self.ood_train_runs == "exclude":
                    return None, f"train run of OOD experiment {experiment}"
                return "ood", "ood experiment"
            return "ood", "ood experiment"
        return proposed, "run.json"


@dataclass(frozen=True)
class DatasetConfig:
    """Every parameter of :func:`build_dataset`, overridable from TOML (one table per field).

    Example ``splits.toml``::

        plane = false
        [pairing]
        method = "interpolate"
        [splits]
        ood_experiments = ["centre_left", "tip_left"]
        [splits.run_splits]
        freespace_03 = "test"

    Attributes:
        layout: :class:`~gtkit.fbg.processing.FbgLayout` (fibres, gratings, column names).
        checks: :class:`~gtkit.fbg.processing.FbgCheckParams` (log validation).
        reference: :class:`~gtkit.fbg.processing.ReferenceParams` (reference state per run).
        features: :class:`~gtkit.fbg.processing.FbgOptions` (mode correction, normalisation, strain).
        pairing: :class:`~gtkit.dataset.pairing.PairingParams`.
        offset: :class:`~gtkit.dataset.pairing.OffsetParams` (clock-offset estimation).
        splits: :class:`SplitConfig`.
        plane: shapes in the run's fitted bending plane instead of the left camera's (x, y).
        tip_fit_markers: markers in the line fits of base and tip direction for the plotted tip
            angle (the estimator has its own, ``offset.fit_markers``).
    """

    layout: FbgLayout = FbgLayout()
    checks: FbgCheckParams = FbgCheckParams()
    reference: ReferenceParams = ReferenceParams()
    features: FbgOptions = FbgOptions()
    pairing: PairingParams = PairingParams()
    offset: OffsetParams = OffsetParams()
    splits: SplitConfig = SplitConfig()
    plane: bool = False
    tip_fit_markers: int = 3

    def __post_init__(self) -> None:
        if int(self.tip_fit_markers) < 2:
            raise ConfigError(f"tip_fit_markers must be >= 2, got {self.tip_fit_markers}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "dataset config") -> DatasetConfig:
        """Build from a dict; unknown keys raise :class:`ConfigError` naming ``where``."""
        return from_mapping(cls, data, where)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> DatasetConfig:
        """Read a TOML config: top-level keys, or the ``[dataset]`` (alias ``[pair]``) table of a
        whole-pipeline file such as the ``RESULTS/gtkit.toml`` that ``gtkit run`` writes."""
        return from_file(cls, path, "dataset")

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-friendly dict (round-trips through :meth:`from_dict`)."""
        d = _asdict(self)
        d["splits"]["run_splits"] = dict(sorted(dict(self.splits.run_splits).items()))
        return d


# ---------------------------------------------------------------------------------------------
# shapes


# ---------------------------------------------------------------------------------------------
# markers


# ---------------------------------------------------------------------------------------------
# summary


@dataclass
class RunSummary:
    """What happened to one run (JSON-friendly through :meth:`to_dict`).

    ``status``: ``ok``, ``excluded`` (by the split config) or ``skipped`` (no markers).
    Times in s, distances in mm.
    """

    run: str
    experiment: str
    split: str = ""
    status: str = "ok"
    reason: str = ""
    markers_source: str = ""
    n_frames: int = 0
    n_rejected: int = 0
    n_incomplete: int = 0
    n_paired: int = 0
    n_dropped: int = 0
    drop_counts: dict[str, int] = field(default_factory=dict)
    mean_abs_dt_s: float = float("nan")
    max_abs_dt_s: float = float("nan")
    clock_offset_s: float = 0.0
    offset_estimate: dict[str, Any] | None = None
    fbg: dict[str, Any] | None = None
    reference_window_s: list[float] | None = None
    plane_rms_mm: float = float("nan")
    plane_max_mm: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (NaN as null)."""
        return _nan_to_none(dataclasses.asdict(self))


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_nan_to_none(v) for v in x]
    return x


@dataclass
class DatasetSummary:
    """Per-run summaries and totals of a build.

    ``clock_offset``: with recording-scope offset estimation, ``{offset_s, stderr_s, runs,
    estimated}`` (s; the runs whose estimates were pooled), else None.
    """

    runs: list[RunSummary]
    clock_offset: dict[str, Any] | None = None

    @property
    def n_rows(self) -> int:
        """Rows of the table (paired frames)."""
        return sum(r.n_paired for r in self.runs)

    @property
    def n_dropped(self) -> int:
        """Frames dropped by pairing, over all runs."""
        return sum(r.n_dropped for r in self.runs)

    def abs_dt_stats(self) -> tuple[float, float]:
        """(mean, max) |dt| over all paired frames (s), weighting runs by their frame count."""
        ok = [r for r in self.runs if r.n_paired]
        if not ok:
            return float("nan"), float("nan")
        n = np.array([r.n_paired for r in ok], dtype=np.float64)
        mean = float(np.sum(n * np.array([r.mean_abs_dt_s for r in ok])) / n.sum())
        return mean, float(max(r.max_abs_dt_s for r in ok))

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        mean, mx = self.abs_dt_stats()
        return _nan_to_none(
            {
                "n_rows": self.n_rows,
                "n_dropped": self.n_dropped,
                "mean_abs_dt_s": mean,
                "max_abs_dt_s": mx,
                "clock_offset": self.clock_offset,
                "runs": [r.to_dict() for r in self.runs],
            }
        )

    def format(self) -> str:
        """A plain-text table, one line per run, then the totals."""
        lines = [
            f"{'run':<22} {'experiment':<13} {'split':<5} {'paired':>7} {'dropped':>7} "
            f"{'rejected':>8} {'mean|dt|':>9} {'max|dt|':>8}  notes"
        ]
        for r in self.runs:
            if r.status != "ok":
                lines.append(
                    f"{r.run:<22} {r.experiment:<13} {'-':<5} {'':>7} {'':>7} {'':>8} {'':>9} {'':>8}  {r.status}: {r.reason}"
                )
                continue
            notes = []
            if r.fbg:
                notes += [f"fbg {x}" for x in _fbg_problems(r.fbg)]
            if r.offset_estimate is not None:
                e = r.offset_estimate
                notes.append(
                    f"offset est. {e['offset_s'] * 1e3:+.1f} ± {e['stderr_s'] * 1e3:.1f} ms "
                    f"(r={e['correlation']:.4f})"
                )
            if np.isfinite(r.plane_rms_mm):
                notes.append(f"plane rms {r.plane_rms_mm:.3f} mm")
            if r.n_incomplete:
                notes.append(f"{r.n_incomplete} incomplete")
            if r.reason:
                notes.append(r.reason)
            lines.append(
                f"{r.run:<22} {r.experiment:<13} {r.split:<5} {r.n_paired:>7d} {r.n_dropped:>7d} "
                f"{r.n_rejected:>8d} {r.mean_abs_dt_s * 1e3:>7.2f}ms {r.max_abs_dt_s * 1e3:>6.2f}ms  "
                + "; ".join(notes)
            )
        mean, mx = self.abs_dt_stats()
        co = self.clock_offset
        if co is not None and co.get("estimated"):
            lines.append(
                f"clock offset (FBG - camera): {co['offset_s'] * 1e3:+.2f} ms "
                f"± {co['stderr_s'] * 1e3:.2f} ms, pooled over {len(co['runs'])} run(s)"
            )
        elif co is not None:
            lines.append("clock offset: no run gave a trusted estimate; configured offset used")
        lines.append(
            f"total: {self.n_rows} rows, {self.n_dropped} frames dropped by pairing, "
            f"mean |dt| {mean * 1e3:.2f} ms, max |dt| {mx * 1e3:.2f} ms"
        )
        return "\n".join(lines)


def _fbg_problems(rep: dict[str, Any]) -> list[str]:
    return [f"{k.lower()} {v}" for k, v in rep.get("counts", {}).items() if v and k != "GAP"] + (
        [f"gaps {rep['n_gaps']}"] if rep.get("n_gaps") else []
    )


@dataclass(frozen=True, eq=False)
class DatasetResult:
    """What :func:`build_dataset` returns: the ``pyarrow.Table`` and its :class:`DatasetSummary`."""

    table: Any
    summary: DatasetSummary


# ---------------------------------------------------------------------------------------------
# the build


# Long (141 lines) on purpose: the stage's sequence (runs, offsets, pairing, splits, metadata, write) read top to bottom; each step is a helper call.
def build_dataset(
    recording: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    *,
    config: DatasetConfig = DatasetConfig(),
    markers_dir: str | os.PathLike[str] | None = None,
    plot_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> DatasetResult:
    """Build the training table of a recording.

    Args:
        recording: the recording folder (``REC/<run>/run.json``, ``fbg.csv``...).
        out: if given, the table is written there (Parquet, atomically) and the summary beside
            it as ``<stem>.summary.json``.
        config: :class:`DatasetConfig`.
        markers_dir: extraction output, ``DIR/<run>/markers.parquet``; a run not found there
            uses the recording's own ``REC/<run>/markers.parquet`` (simulated extraction).
        plot_dir: if given, one quick-look PNG per run (``DIR/<run>.png``): corrected signals and
            the tip angle.
        progress: show a progress bar (stderr).

    Returns:
        :class:`DatasetResult` (table + summary). Runs without markers are skipped and listed.

    Raises:
        InputError: no usable run, malformed inputs, inconsistent marker counts across runs.
        ConfigError: invalid configuration.
    """
    import pyarrow as pa

    from ..progress import tqdm

    rec = Path(recording)
    run_dirs = discover_runs(rec)
    mdir = Path(markers_dir) if markers_dir is not None else None
    summaries: list[RunSummary] = []
    prepared: list[_RunData] = []
    references: dict[str, list[list[float]]] = {}
    noise: dict[str, dict[str, Any]] = {}
    n_markers: int | None = None
    proc_template: FbgProcessor | None = None

    bar = tqdm(
        run_dirs, desc="pair", unit="run", file=sys.stderr, disable=not progress, dynamic_ncols=True
    )
    for run_dir in bar:
        meta = read_run_json(run_dir / "run.json")
        name = str(meta.get("run", run_dir.name))
        experiment = str(meta["experiment"])
        summ = RunSummary(run=name, experiment=experiment)
        summaries.append(summ)
        split, why = config.splits.assign(name, experiment, str(meta["split"]))
        if split is None:
            summ.status, summ.reason = "excluded", why
            continue
        summ.split = split
        mpath = None
        for cand in ([mdir / run_dir.name / "markers.parquet"] if mdir else []) + [
            run_dir / "markers.parquet"
        ]:
            if cand.is_file():
                mpath = cand
                break
        if mpath is None:
            summ.status = "skipped"
            summ.reason = (
                "no markers.parquet (run `gtkit extract` on its frames and pass --markers-dir)"
            )
            continue
        summ.markers_source = str(mpath)
        bar.set_postfix_str(name)
        data = _prepare_run(run_dir, mpath, config, summ)
        k = data.shapes.shape[1]
        if n_markers is None:
            n_markers = k
        elif k != n_markers:
            raise InputError(f"{mpath}: {k} markers, earlier runs have {n_markers}")
        prepared.append(data)
        references[name] = data.processor.reference.tolist()
        if data.ref_cov is not None:
            noise[name] = {"n": data.ref_n, "cov": data.ref_cov.tolist(), "split": split}
        proc_template = proc_template or data.processor
    bar.close()

    offsets, pooled = _clock_offsets(prepared, config)
    chunks = []
    for data in prepared:
        chunk = _pair_run(data, config, offsets[data.summary.run], plot_dir)
        chunk["run"] = np.full(chunk["t"].size, data.summary.run, dtype=object)
        chunk["experiment"] = np.full(chunk["t"].size, data.summary.experiment, dtype=object)
        chunk["split"] = np.full(chunk["t"].size, data.summary.split, dtype=object)
        chunks.append(chunk)

    if proc_template is None or n_markers is None:
        why = "; ".join(f"{s.run}: {s.reason}" for s in summaries if s.status != "ok")
        raise InputError(f"{rec}: no usable run ({why})")

    summary = DatasetSummary(summaries, clock_offset=pooled)
    if summary.n_rows == 0:
        drops: dict[str, int] = {}
        for s in summaries:
            for k, v in s.drop_counts.items():
                drops[k] = drops.get(k, 0) + v
        raise InputError(f"{rec}: no frame could be paired with the FBG logs (dropped: {drops})")
    layout = config.layout
    fcols = layout.feature_columns()
    cat = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    cols: dict[str, Any] = {
        "run": pa.array(cat["run"].tolist(), pa.string()),
        "experiment": pa.array(cat["experiment"].tolist(), pa.string()),
        "split": pa.array(cat["split"].tolist(), pa.string()),
        "frame": pa.array(cat["frame"].tolist(), pa.string()),
        "t": pa.array(cat["t"], pa.float64()),
        "dt_fbg": pa.array(cat["dt"], pa.float64()),
    }
    for j, c in enumerate(fcols):
        cols[c] = pa.array(cat["features"][:, j], pa.float64())
    for axis, a in (("x", 0), ("y", 1)):
        for k in range(n_markers):
            cols[f"{axis}_{k + 1}"] = pa.array(cat["points"][:, k, a], pa.float64())
    cols["n_substituted"] = pa.array(cat["n_substituted"], pa.int32())
    cols["substituted_marker"] = pa.array(cat["substituted_marker"], pa.int32())

    # The processor in the metadata carries the mean of the runs' references: a starting point
    # for live use only; a live session should re-reference at rest (FbgProcessor.with_reference).
    mean_ref = np.mean([np.asarray(r) for r in references.values()], axis=0)
    processor = proc_template.with_reference(mean_ref)
    metadata = {
        META_PROCESSOR: json.dumps(processor.to_dict(), sort_keys=True),
        META_CONFIG: json.dumps(config.to_dict(), sort_keys=True),
        META_REFERENCES: json.dumps(references, sort_keys=True),
        META_SUMMARY: json.dumps(summary.to_dict(), sort_keys=True),
        META_NOISE: json.dumps(noise, sort_keys=True),
    }
    table = pa.table(cols).replace_schema_metadata(metadata)
    if out is not None:
        outp = Path(out)
        write_parquet_atomic(outp, table)
        write_json_atomic(outp.with_name(outp.stem + ".summary.json"), summary.to_dict())
    return DatasetResult(table=table, summary=summary)


@dataclass(eq=False)
class _RunData:
    """What one run contributes before pairing (features per FBG sample, shapes per frame)."""

    summary: RunSummary
    log: Any
    processor: FbgProcessor
    features: np.ndarray  # (M, F*G)
    markers: MarkerTable
    shapes: np.ndarray  # (N, K, 2) mm, the table's frame
    in_plane: np.ndarray  # (N, K, 2) mm, bending plane, for the tip angle
    # covariance (F*G, F*G) of the features over the reference window (the sensor's noise at
    # rest, after mode correction) and its sample count; None with a reference file
    ref_cov: np.ndarray | None = None
    ref_n: int = 0


def _prepare_run(run_dir: Path, mpath: Path, config: DatasetConfig, summ: RunSummary) -> _RunData:
    """Read and validate one run: FBG features on its own reference, markers and shapes."""
    log = read_fbg_csv(run_dir / "fbg.csv", config.layout, config.checks)
    summ.fbg = log.report.to_dict()
    win: tuple[float, float] | None = None
    if config.reference.file or config.reference.window_s:
        ref = reference_state(log, config.reference)
        summ.reference_window_s = list(config.reference.window_s) or None
        if not config.reference.file and config.reference.window_s:
            win = (float(config.reference.window_s[0]), float(config.reference.window_s[1]))
    else:
        win = detect_quiet_start(log, config.reference)
        ref = reference_state(log, config.reference, window_s=win)
        summ.reference_window_s = [float(win[0]), float(win[1])]
    proc = FbgProcessor(ref, config.layout, config.features)
    ref_cov, ref_n = None, 0
    if win is not None:
        at_rest = log.valid & (log.t >= win[0]) & (log.t <= win[1])
        if at_rest.sum() >= 3:
            ref_n = int(at_rest.sum())
            ref_cov = np.atleast_2d(np.cov(proc.features(log.peaks[at_rest]), rowvar=False))

    # A frame without all markers has no target; a frame the extraction rejected is left out
    # even where its markers were written.
    mk = read_markers(mpath, incomplete="drop", timestamps=run_dir / "frames" / "timestamps.csv")
    mk = mk.select(~mk.rejected)
    summ.n_frames = int(mk.frames.size + mk.n_incomplete)
    summ.n_rejected = mk.n_rejected
    summ.n_incomplete = mk.n_incomplete
    if mk.frames.size == 0:
        raise InputError(f"{mpath}: no complete frame")
    plane = fit_bending_plane(mk.points)
    summ.plane_rms_mm, summ.plane_max_mm = plane.rms_mm, plane.max_mm
    rel = mk.points - mk.points[:, :1]
    in_plane = rel @ plane.axes.T
    shapes = in_plane if config.plane else rel[..., :2]
    return _RunData(summ, log, proc, proc.features(log.peaks), mk, shapes, in_plane, ref_cov, ref_n)


def _clock_offsets(
    runs: list[_RunData], config: DatasetConfig
) -> tuple[dict[str, float], dict[str, Any] | None]:
    """The clock offset (s) each run is paired with, and the pooled estimate (or None)."""
    base = config.pairing.clock_offset_s
    offsets = {r.summary.run: base for r in runs}
    if not config.offset.estimate:
        return offsets, None
    ests = {}
    for r in runs:
        summ = r.summary
        # A long line fit and the clamped base's median direction: timing precision is set by the
        # tip angle's noise (time-delay error ~ noise / sqrt(sum of squared angle rates)).
        tip = tip_angle_deg(r.in_plane, config.offset.fit_markers, base="run")
        try:
            est = estimate_clock_offset(
                r.markers.t,
                tip,
                r.log.t,
                r.features,
                config.offset,
                valid=r.log.valid,
                initial_offset_s=base,
            )
        except InputError as exc:  # e.g. a run without bending: nothing to correlate
            summ.reason = f"clock offset not estimated ({exc})"
            continue
        summ.offset_estimate = est.to_dict()
        if est.trusted(config.offset.min_correlation, config.offset.max_stderr_s):
            ests[summ.run] = est
        else:
            summ.reason = (
                f"clock offset estimate not trusted (r={est.correlation:.3f}, "
                f"stderr {est.stderr_s * 1e3:.1f} ms, edge={est.at_edge})"
            )
    if config.offset.scope == "run":
        offsets.update({k: e.offset_s for k, e in ests.items()})
        return offsets, None
    if not ests:
        return offsets, {"offset_s": base, "stderr_s": None, "runs": [], "estimated": False}
    names = sorted(ests)
    off, se, used = pool_offsets([ests[n] for n in names])
    offsets = {r.summary.run: off for r in runs}
    runs_used = [n for n, u in zip(names, used, strict=True) if u]
    return offsets, {"offset_s": off, "stderr_s": se, "runs": runs_used, "estimated": True}


def _pair_run(
    data: _RunData,
    config: DatasetConfig,
    offset_s: float,
    plot_dir: str | os.PathLike[str] | None,
) -> dict[str, np.ndarray]:
    """Pair one run's frames with its FBG log; fills the summary, returns the row chunk."""
    summ, log, mk, feats = data.summary, data.log, data.markers, data.features
    params = dataclasses.replace(config.pairing, clock_offset_s=offset_s)
    summ.clock_offset_s = offset_s
    gap = (log.flags & np.uint8(FbgFlag.GAP)) != 0
    pr = pair_times(mk.t, log.t, params, valid=log.valid, gap_before=gap)
    summ.n_paired, summ.n_dropped = pr.n_paired, pr.n_dropped
    summ.drop_counts = pr.drop_counts
    summ.mean_abs_dt_s, summ.max_abs_dt_s = pr.mean_abs_dt_s, pr.max_abs_dt_s

    if plot_dir is not None:
        from ..fbg.plots import plot_run_signals

        v = log.valid
        plot_run_signals(
            Path(plot_dir) / f"{summ.run}.png",
            log.t[v] - offset_s,
            feats[v],
            data.processor.feature_columns,
            mk.t,
            tip_angle_deg(data.in_plane, config.tip_fit_markers),
            title=f"{summ.run} ({summ.experiment})",
            unit=data.processor.unit,
        )

    keep = pr.keep
    sub = mk.substituted[keep]
    n_sub = sub.sum(axis=1).astype(np.int32)
    first_sub = np.where(n_sub > 0, np.argmax(sub, axis=1) + 1, 0).astype(np.int32)
    return {
        "frame": mk.frames[keep].astype(object),
        "t": mk.t[keep],
        "dt": pr.dt[keep],
        "features": pr.apply(feats),
        "points": data.shapes[keep],
        "n_substituted": n_sub,
        "substituted_marker": first_sub,
    }


# ---------------------------------------------------------------------------------------------
# reading the table


def processor_from_table(table: Any) -> FbgProcessor:
    """The :class:`~gtkit.fbg.processing.FbgProcessor` stored in a training table's metadata."""
    meta = dataset_metadata(table)
    if "fbg_processor" not in meta:
        raise InputError(f"training table has no {META_PROCESSOR} metadata")
    return FbgProcessor.from_dict(meta["fbg_processor"])
