"""FBG logs: reading, validation, reference state, mode correction and the network's features.

The chain, identical for training and live streaming (:class:`FbgProcessor`)::

    raw peaks λ (M, F, G) nm  ->  Δλ = λ − λ_ref  ->  [Δλ / λ_B]  ->  mode correction  ->  [/(1 − p_e)]
                                                                                           -> (M, F·G)

*Mode correction* (the paper, after Eq. 1): at each grating position g, subtract the mean shift over
the F fibres, ``Δλ_c[f, g] = Δλ[f, g] − mean_f Δλ[f, g]``. All fibres at one position see the same
temperature, so the common term ``λ_B (α_Λ + α_n) ΔT`` of Eq. 1 cancels, while bending strain
(``ε = ±δ κ``, of opposite sign on opposite fibres) stays. With **two fibres the corrected values
are antisymmetric**: ``Δλ_c[2, g] = −Δλ_c[1, g]`` exactly, so of the eight features only four are
independent (a linear model on them needs a pseudo-inverse or ridge; an MLP does not care). With one
fibre the correction would zero everything, so it is refused.

*Strain* (the paper's Eq. 2, Eq. 1 solved for ε once temperature is removed):
``ε = Δλ_c / (λ_B (1 − p_e))``, with λ_B the reference wavelength of that grating and p_e the
effective photo-elastic coefficient (0.21–0.22 for SMF-28).

Sample validation (:class:`FbgFlag`) marks, never drops: timestamps that are not increasing,
duplicates, gaps, NaN or missing peaks, peaks outside their expected band (a swapped or lost peak:
interrogators report peaks sorted by wavelength, so a lost peak shifts its neighbours' indices).
Flagged samples are excluded by every consumer through :attr:`FbgLog.valid`.
"""

from __future__ import annotations

import bisect
import dataclasses
import enum
import json
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import from_mapping
from ..errors import ConfigError, InputError, visible
from ..io import write_json_atomic

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover - Python 3.10 only
    pass

__all__ = [
    "FbgLayout",
    "FbgCheckParams",
    "ReferenceParams",
    "FbgOptions",
    "FbgFlag",
    "FbgReport",
    "FbgLog",
    "read_fbg_csv",
    "fbg_log_from_arrays",
    "detect_quiet_start",
    "reference_state",
    "load_reference",
    "mode_correct",
    "FbgProcessor",
]


# ---------------------------------------------------------------------------------------------
# parameters


def _asdict(obj: Any) -> dict[str, Any]:
    """``dataclasses.asdict`` with tuples as lists (JSON/TOML friendly)."""

    def conv(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return {k: conv(v) for k, v in dataclasses.asdict(obj).items()}


@dataclass(frozen=True)
class FbgLayout:
    """How the fibres and gratings of a rig map onto log columns.

    Attributes:
        fibres: F, number of fibres (interrogator channels); 2 on the paper's CDM, 3 or 4 elsewhere.
        gratings: G, gratings per fibre; grating 1 is nearest the base.
        time_column: name of the time column (s).
        peak_pattern: column name of fibre c, grating g, formatted with ``c`` and ``g`` (1-based).
        columns: explicit peak column names, fibre-major (``F*G`` names); overrides ``peak_pattern``.
        bragg_nm: nominal Bragg wavelengths λ_B (nm), either G values (same on every fibre) or F*G
            values fibre-major; empty = take the bands from the log's own start.
        spacing_mm: distance between neighbouring gratings along the CDM (mm).
        first_grating_mm: arc length of grating 1's centre from the base (marker 1), mm. The
            paper does not state it; 5.0 is the simulator's estimate (``shared/rig-model.md``
            [E]): set it (or ``positions_mm``) for a real rig. Used by the model-based
            reconstruction (:mod:`gtkit.shape.model_based`).
        positions_mm: explicit arc lengths of the G grating centres from the base, mm;
            overrides ``first_grating_mm`` and ``spacing_mm`` (unequal spacing).
    """

    fibres: int = 2
    gratings: int = 4
    time_column: str = "t"
    peak_pattern: str = "ch{c}_p{g}"
    columns: tuple[str, ...] = ()
    bragg_nm: tuple[float, ...] = ()
    spacing_mm: float = 8.0
    first_grating_mm: float = 5.0
    positions_mm: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.positions_mm and (
            len(self.positions_mm) != self.gratings or np.any(np.diff(self.positions_mm) <= 0)
        ):
            raise ConfigError(
                f"FbgLayout: positions_mm needs {self.gratings} increasing values, "
                f"got {list(self.positions_mm)}"
            )
        if int(self.fibres) < 1 or int(self.gratings) < 1:
            raise ConfigError(
                f"FbgLayout: fibres and gratings must be >= 1, got {self.fibres}, {self.gratings}"
            )
        n = self.fibres * self.gratings
        if self.columns and len(self.columns) != n:
            raise ConfigError(f"FbgLayout: {len(self.columns)} columns given, layout needs {n}")
        if self.bragg_nm and len(self.bragg_nm) not in (self.gratings, n):
            raise ConfigError(
                f"FbgLayout: bragg_nm needs {self.gratings} or {n} values, got {len(self.bragg_nm)}"
            )

    @property
    def n_peaks(self) -> int:
        """F * G."""
        return self.fibres * self.gratings

    def canonical_names(self) -> list[str]:
        """``ch{c}_p{g}`` for every peak, fibre-major (ch1_p1..ch1_pG, ch2_p1..)."""
        return [
            f"ch{c}_p{g}" for c in range(1, self.fibres + 1) for g in range(1, self.gratings + 1)
        ]

    def peak_columns(self) -> list[str]:
        """Column names of the peaks in the log, fibre-major."""
        if self.columns:
            return list(self.columns)
        return [
            self.peak_pattern.format(c=c, g=g)
            for c in range(1, self.fibres + 1)
            for g in range(1, self.gratings + 1)
        ]

    def feature_columns(self) -> list[str]:
        """``dl_ch{c}_p{g}`` feature names, fibre-major (the training table's feature columns)."""
        return ["dl_" + n for n in self.canonical_names()]

    def grating_positions(self) -> np.ndarray:
        """``(G,)`` arc lengths of the grating centres from the base, mm."""
        if self.positions_mm:
            return np.asarray(self.positions_mm, dtype=np.float64)
        return self.first_grating_mm + self.spacing_mm * np.arange(self.gratings)

    def bragg(self) -> np.ndarray | None:
        """Nominal λ_B as ``(F, G)`` nm, or None when not configured."""
        if not self.bragg_nm:
            return None
        b = np.asarray(self.bragg_nm, dtype=np.float64)
        if b.size == self.gratings:
            b = np.tile(b, (self.fibres, 1))
        return b.reshape(self.fibres, self.gratings)

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-friendly dict (round-trips through :meth:`from_dict`)."""
        return _asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "layout") -> FbgLayout:
        """Build from a dict (e.g. a TOML table); unknown keys raise :class:`ConfigError`."""
        return from_mapping(cls, data, where)


@dataclass(frozen=True)
class FbgCheckParams:
    """Validation thresholds for FBG logs.

    Attributes:
        gap_samples: a step between two good samples longer than this many nominal periods is a gap
            (the sample after it is flagged ``GAP``; pairing never bridges it).
        band_fraction: the spacing of two neighbouring peaks of a fibre may depart from its rest
            value by at most this fraction of it (0.5 = half the gap to the neighbour). A bend
            moves all gratings of a fibre the same way, so spacings change by the *difference* of
            neighbouring shifts (a few nm), while a swapped or lost peak changes one by a full gap.
        abs_band_fraction: each peak must stay within this fraction of the gap to its neighbour
            around its own rest wavelength (1.0 = it may not reach the neighbour's rest value).
            Shifts reach 8 nm of a 15 nm gap at full bend on a standard fibre offset, so a
            half-gap absolute band would reject valid large bends.
        band_half_width_nm: absolute half-width where a fibre has a single grating (nm).
        band_window_s: without configured λ_B, band centres are the median of the first seconds (s).
    """

    gap_samples: float = 3.0
    band_fraction: float = 0.5
    abs_band_fraction: float = 1.0
    band_half_width_nm: float = 10.0
    band_window_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.gap_samples > 1.0:
            raise ConfigError(f"FbgCheckParams: gap_samples must be > 1, got {self.gap_samples}")
        for name in ("band_fraction", "abs_band_fraction"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ConfigError(
                    f"FbgCheckParams: {name} must be in (0, 1], got {getattr(self, name)}"
                )


@dataclass(frozen=True)
class ReferenceParams:
    """How the zero-load reference state λ_ref is found.

    Attributes:
        window_s: explicit ``(t0, t1)`` window (s, log clock); empty = detect the quiet start.
        file: a reference file (see :func:`load_reference`); overrides everything else.
        duration_s: the reference is the mean over at most this long a quiet start (s; 1-2 s).
        min_duration_s: a quiet start shorter than this is an error (s).
        smooth_s: moving-average length for onset detection (s).
        threshold_sigma: onset = smoothed deviation above this many noise sigmas...
        threshold_floor_nm: ...or above this floor (nm), whichever is larger.
        margin_s: the reference window ends this long before the detected onset (s).
    """

    window_s: tuple[float, ...] = ()
    file: str = ""
    duration_s: float = 1.5
    min_duration_s: float = 0.5
    smooth_s: float = 0.1
    threshold_sigma: float = 8.0
    threshold_floor_nm: float = 0.002
    margin_s: float = 0.1

    def __post_init__(self) -> None:
        if self.window_s and (len(self.window_s) != 2 or not self.window_s[0] < self.window_s[1]):
            raise ConfigError(
                f"ReferenceParams: window_s must be (t0, t1) with t0 < t1, got {self.window_s}"
            )
        if not 0 < self.min_duration_s <= self.duration_s:
            raise ConfigError("ReferenceParams: need 0 < min_duration_s <= duration_s")


@dataclass(frozen=True)
class FbgOptions:
    """Feature options of :class:`FbgProcessor`.

    Attributes:
        mode_correction: subtract the mean shift over fibres at each grating (removes temperature).
        normalise: divide Δλ by λ_B (the reference wavelength) first: features become relative
            shifts (dimensionless), which makes gratings of different λ_B comparable.
        strain: convert to strain with Eq. 2, ``ε = Δλ_c / (λ_B (1 − p_e))``, in microstrain
            (implies ``normalise``).
        p_e: effective photo-elastic coefficient (SMF-28: 0.21-0.22).
    """

    mode_correction: bool = True
    normalise: bool = False
    strain: bool = False
    p_e: float = 0.22

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_e < 1.0:
            raise ConfigError(f"FbgOptions: p_e must be in [0, 1), got {self.p_e}")

    @property
    def unit(self) -> str:
        """Unit of the features: ``nm``, ``1`` (relative shift) or ``ustrain``."""
        if self.strain:
            return "ustrain"
        return "1" if self.normalise else "nm"


# ---------------------------------------------------------------------------------------------
# the log


class FbgFlag(enum.IntFlag):
    """Per-sample validation bits (``FbgLog.flags``, uint8)."""

    BAD_TIME = 1  # timestamp missing or not finite
    NOT_INCREASING = 2  # timestamp out of order (outside the longest increasing run of samples)
    DUPLICATE = 4  # same timestamp as the previous good sample
    GAP = 8  # follows a gap longer than ``gap_samples`` periods (the sample itself is good)
    NAN_PEAK = 16  # a peak is NaN, missing or non-positive
    OUT_OF_BAND = 32  # a peak outside its grating's band, or peaks out of order (swap, lost peak)


#: Flags that make a sample unusable. ``GAP`` only marks where pairing must not bridge.
BAD_FLAGS = (
    FbgFlag.BAD_TIME
    | FbgFlag.NOT_INCREASING
    | FbgFlag.DUPLICATE
    | FbgFlag.NAN_PEAK
    | FbgFlag.OUT_OF_BAND
)


@dataclass(frozen=True)
class FbgReport:
    """What validation found in one log.

    Attributes:
        path: the log file ("" for arrays).
        n_samples: rows read.
        n_valid: rows with no bad flag.
        counts: flag name -> number of samples carrying it (every flag listed, zeros included).
        rate_hz: nominal sample rate (1 / median period of good samples).
        n_gaps: number of gaps; longest_gap_s: the longest (s).
    """

    path: str
    n_samples: int
    n_valid: int
    counts: dict[str, int]
    rate_hz: float
    n_gaps: int
    longest_gap_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return dataclasses.asdict(self)

    def problems(self) -> list[str]:
        """One human-readable line per flag that occurred (empty when the log is clean)."""
        out = []
        for name, n in self.counts.items():
            if n:
                extra = f", longest {self.longest_gap_s * 1e3:.0f} ms" if name == "GAP" else ""
                out.append(f"{name.lower()}: {n} sample(s){extra}")
        return out


@dataclass(frozen=True, eq=False)
class FbgLog:
    """One FBG log, validated.

    Attributes:
        t: ``(M,)`` float64 s, as logged (NaN where missing).
        peaks: ``(M, F, G)`` float64 nm.
        flags: ``(M,)`` uint8 :class:`FbgFlag` bitmask.
        bands: ``(F, G, 2)`` nm, the absolute ``[low, high]`` band of each peak (its rest value ±
            ``abs_band_fraction`` of the gaps to its neighbours); see :class:`FbgCheckParams` for
            the spacing check that comes on top.
        layout: the :class:`FbgLayout` used to read it.
        report: the :class:`FbgReport` of the checks.
    """

    t: np.ndarray
    peaks: np.ndarray
    flags: np.ndarray
    bands: np.ndarray
    layout: FbgLayout
    report: FbgReport

    @property
    def valid(self) -> np.ndarray:
        """``(M,)`` bool: samples with no bad flag (usable)."""
        return (self.flags & np.uint8(BAD_FLAGS)) == 0

    @property
    def path(self) -> str:
        """The file the log came from."""
        return self.report.path


def read_fbg_csv(
    path: str | os.PathLike[str],
    layout: FbgLayout = FbgLayout(),
    checks: FbgCheckParams = FbgCheckParams(),
) -> FbgLog:
    """Read and validate an FBG log (CSV with a header: time column + one column per peak).

    Args:
        path: the CSV (``t, ch1_p1..ch1_p4, ch2_p1..ch2_p4`` by default; s and nm). Extra columns
            are ignored; empty cells are missing peaks.
        layout: fibres, gratings and column names.
        checks: validation thresholds.

    Returns:
        :class:`FbgLog` with ``t (M,)`` s, ``peaks (M, F, G)`` nm, ``flags (M,)`` and a report.

    Raises:
        InputError: missing file, missing columns, non-numeric content or no rows.
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: FBG log not found")
    with p.open("rb") as fh:
        first = fh.readline(1 << 16)
    if not first.strip():
        raise InputError(f"{p}: empty file, expected an FBG log with a header line")
    if b"\x00" in first:
        raise InputError(f"{p}: binary data (NUL bytes), expected a CSV FBG log")
    try:
        # utf-8-sig: spreadsheet programs often start a CSV with a byte-order mark.
        line = first.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{p}: header is not UTF-8 text (invalid byte 0x{first[exc.start]:02x} at offset {exc.start})"
        ) from None
    header = [h.strip() for h in line.strip().split(",")]
    cols = layout.peak_columns()
    wanted = [layout.time_column, *cols]
    missing = [c for c in wanted if c not in header]
    if missing:
        raise InputError(
            f"{p}: missing column(s) {', '.join(missing)} "
            f"(layout: {layout.fibres} fibres x {layout.gratings} gratings; "
            f"header has {', '.join(visible(h) for h in header)})"
        )
    try:
        table = pacsv.read_csv(
            p,
            convert_options=pacsv.ConvertOptions(
                include_columns=wanted, column_types={c: pa.float64() for c in wanted}
            ),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        first = str(exc).splitlines()[0]
        raise InputError(f"{p}: not a numeric FBG log ({first})") from None
    if table.num_rows == 0:
        raise InputError(f"{p}: FBG log has no samples")

    def col(name: str) -> np.ndarray:
        return table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)

    t = col(layout.time_column)
    peaks = np.stack([col(c) for c in cols], axis=1).reshape(-1, layout.fibres, layout.gratings)
    return fbg_log_from_arrays(t, peaks, layout, checks, path=str(p))


def fbg_log_from_arrays(
    t: np.ndarray,
    peaks: np.ndarray,
    layout: FbgLayout = FbgLayout(),
    checks: FbgCheckParams = FbgCheckParams(),
    *,
    path: str = "",
    band_centres_nm: np.ndarray | None = None,
) -> FbgLog:
    """Validate in-memory samples (``t (M,)`` s, ``peaks (M, F, G)`` or ``(M, F*G)`` nm) into an FbgLog.

    ``band_centres_nm`` ``(F, G)`` overrides where the bands are centred (e.g. a known reference
    state); otherwise the layout's λ_B, otherwise the median of the first ``band_window_s``.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    peaks = np.asarray(peaks, dtype=np.float64).reshape(t.size, layout.fibres, layout.gratings)
    flags = _time_flags(t)
    bad_time = (flags & (FbgFlag.BAD_TIME | FbgFlag.NOT_INCREASING | FbgFlag.DUPLICATE)) != 0

    good_t = t[~bad_time]
    dts = np.diff(good_t)
    period = float(np.median(dts)) if dts.size else float("nan")
    n_gaps, longest = 0, 0.0
    if dts.size and period > 0:
        gap = dts > checks.gap_samples * period
        idx_good = np.flatnonzero(~bad_time)
        flags[idx_good[1:][gap]] |= np.uint8(FbgFlag.GAP)
        n_gaps = int(gap.sum())
        longest = float(dts[gap].max()) if n_gaps else 0.0

    finite = np.isfinite(peaks) & (peaks > 0)
    flags[~finite.all(axis=(1, 2))] |= np.uint8(FbgFlag.NAN_PEAK)

    if band_centres_nm is None:
        band_centres_nm = layout.bragg()
    if band_centres_nm is None:
        ok = ~bad_time & finite.all(axis=(1, 2))
        if not ok.any():
            raise InputError(
                f"{path or 'FBG log'}: no sample with a valid time and all peaks present"
            )
        t0 = t[ok][0]
        early = ok & (t <= t0 + checks.band_window_s)
        band_centres_nm = np.median(peaks[early], axis=0)
    centres = np.asarray(band_centres_nm, dtype=np.float64)
    bands = _bands(centres, checks)
    flags[_out_of_band(peaks, centres, checks)] |= np.uint8(FbgFlag.OUT_OF_BAND)

    counts = {f.name: int(((flags & np.uint8(f)) != 0).sum()) for f in FbgFlag}
    valid = (flags & np.uint8(BAD_FLAGS)) == 0
    report = FbgReport(
        path=path,
        n_samples=int(t.size),
        n_valid=int(valid.sum()),
        counts=counts,
        rate_hz=float(1.0 / period) if period > 0 else float("nan"),
        n_gaps=n_gaps,
        longest_gap_s=longest,
    )
    return FbgLog(t=t, peaks=peaks, flags=flags, bands=bands, layout=layout, report=report)


def _time_flags(t: np.ndarray) -> np.ndarray:
    """Flag missing, duplicate and out-of-order timestamps.

    Out of order is defined against the longest strictly increasing subsequence of the
    timestamps: the samples outside it are the fewest whose removal restores order, so a single
    glitch (forward or backward) costs one sample, not the rest of the log.
    """
    flags = np.zeros(t.size, dtype=np.uint8)
    finite = np.isfinite(t)
    flags[~finite] |= np.uint8(FbgFlag.BAD_TIME)
    idx = np.flatnonzero(finite)
    if idx.size < 2:
        return flags
    tf = t[idx]
    dup = np.zeros(tf.size, dtype=bool)
    dup[1:] = tf[1:] == tf[:-1]
    flags[idx[dup]] |= np.uint8(FbgFlag.DUPLICATE)
    idx, tf = idx[~dup], tf[~dup]
    if np.all(np.diff(tf) > 0):
        return flags
    keep = _longest_increasing(tf)
    rest = ~keep
    # A non-adjacent repeat of an earlier time is a duplicate, not a reordering.
    kept_times = tf[keep]
    pos = np.searchsorted(kept_times, tf[rest])
    pos = np.clip(pos, 0, kept_times.size - 1)
    is_dup = kept_times[pos] == tf[rest]
    bad_idx = idx[rest]
    flags[bad_idx[is_dup]] |= np.uint8(FbgFlag.DUPLICATE)
    flags[bad_idx[~is_dup]] |= np.uint8(FbgFlag.NOT_INCREASING)
    return flags


def _longest_increasing(x: np.ndarray) -> np.ndarray:
    """Mask of one longest strictly increasing subsequence of ``x`` (patience sorting, O(n log n)).

    Only reached for broken logs, so a Python loop is acceptable here; ties are resolved toward
    the earliest samples, which makes the choice deterministic.
    """
    n = x.size
    tails: list[float] = []
    tail_idx: list[int] = []
    prev = np.full(n, -1, dtype=np.int64)
    xs = x.tolist()
    for i, v in enumerate(xs):
        k = bisect.bisect_left(tails, v)
        if k == len(tails):
            tails.append(v)
            tail_idx.append(i)
        else:
            tails[k] = v
            tail_idx[k] = i
        prev[i] = tail_idx[k - 1] if k > 0 else -1
    keep = np.zeros(n, dtype=bool)
    i = tail_idx[-1]
    while i >= 0:
        keep[i] = True
        i = int(prev[i])
    return keep


def _gaps(centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(F, G)`` gaps from each rest wavelength to its lower and upper neighbour on the fibre
    (an end grating uses its one neighbour's gap on both sides); NaN for single-grating fibres."""
    F, G = centres.shape
    lo = np.full((F, G), np.nan)
    hi = np.full((F, G), np.nan)
    if G < 2:
        return lo, hi
    for f in range(F):
        order = np.argsort(centres[f])
        gaps = np.diff(centres[f, order])
        lo[f, order] = np.concatenate([[gaps[0]], gaps])
        hi[f, order] = np.concatenate([gaps, [gaps[-1]]])
    return lo, hi


def _bands(centres: np.ndarray, checks: FbgCheckParams) -> np.ndarray:
    """``(F, G, 2)`` absolute bands: rest value ± ``abs_band_fraction`` of the neighbour gaps."""
    lo, hi = _gaps(centres)
    if centres.shape[1] < 2:
        lo = hi = np.full(centres.shape, checks.band_half_width_nm / checks.abs_band_fraction)
    f = checks.abs_band_fraction
    return np.stack([centres - f * lo, centres + f * hi], axis=-1)


def _out_of_band(peaks: np.ndarray, centres: np.ndarray, checks: FbgCheckParams) -> np.ndarray:
    """``(M,)`` bool: a peak left its absolute band, a neighbour spacing changed by more than
    ``band_fraction`` of its rest value, or the peaks of a fibre are out of order (a swap).

    NaN peaks compare false here; they are flagged ``NAN_PEAK`` separately.
    """
    bands = _bands(centres, checks)
    order = np.argsort(centres, axis=-1)  # (F, G) wavelength order of the gratings
    with np.errstate(invalid="ignore"):
        out = ((peaks < bands[..., 0]) | (peaks > bands[..., 1])).any(axis=(1, 2))
        if centres.shape[1] >= 2:
            p = np.take_along_axis(peaks, np.broadcast_to(order, peaks.shape), axis=-1)
            rest = np.diff(np.take_along_axis(centres, order, axis=-1), axis=-1)  # (F, G-1)
            spacing = np.diff(p, axis=-1)
            out |= (np.abs(spacing - rest) > checks.band_fraction * rest).any(axis=(1, 2))
            out |= (spacing <= 0).any(axis=(1, 2))
    return out


# ---------------------------------------------------------------------------------------------
# reference state


def detect_quiet_start(
    log: FbgLog, params: ReferenceParams = ReferenceParams()
) -> tuple[float, float]:
    """Find the quiet (zero-load) stretch at the start of a log.

    Every peak is compared with its median over the first ``min_duration_s``; the onset of motion
    is the first sample where the moving average (``smooth_s``) of any peak's deviation exceeds
    ``max(threshold_sigma * noise / sqrt(n_smooth), threshold_floor_nm)``. The white noise is
    estimated robustly from first differences (MAD / sqrt 2), which the slow bending barely
    affects. Temperature drift over a few seconds (≈ 0.02 pm/s) is far below the threshold.

    Returns:
        ``(t0, t1)`` s, the reference window: from the first valid sample to the onset minus
        ``smooth_s + margin_s``, at most ``duration_s`` long.

    Raises:
        InputError: the quiet start is shorter than ``min_duration_s``.
    """
    ok = log.valid
    t = log.t[ok]
    P = log.peaks[ok].reshape(t.size, -1)
    if t.size < 3:
        raise InputError(f"{log.path or 'FBG log'}: too few valid samples for a reference state")
    t0 = float(t[0])
    period = float(np.median(np.diff(t)))
    d = np.diff(P, axis=0)
    sigma = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0) / np.sqrt(2.0)
    n_smooth = max(1, int(round(params.smooth_s / period)))
    thr = np.maximum(params.threshold_sigma * sigma / np.sqrt(n_smooth), params.threshold_floor_nm)
    head = t <= t0 + params.min_duration_s
    level = np.median(P[head], axis=0)
    dev = P - level
    c = np.cumsum(np.vstack([np.zeros((1, dev.shape[1])), dev]), axis=0)
    n = np.minimum(np.arange(1, t.size + 1), n_smooth)
    smooth = (c[1:] - c[np.arange(1, t.size + 1) - n]) / n[:, None]
    moving = np.flatnonzero((np.abs(smooth) > thr).any(axis=1))
    if moving.size:
        onset = float(t[moving[0]]) - params.smooth_s - params.margin_s
    else:
        onset = float(t[-1])
    quiet = onset - t0
    if quiet < params.min_duration_s:
        raise InputError(
            f"{log.path or 'FBG log'}: no quiet start (signals move {max(quiet, 0.0):.2f} s after "
            f"the first sample, need {params.min_duration_s:.2f} s); give a reference window or file"
        )
    return t0, min(onset, t0 + params.duration_s)


def reference_state(
    log: FbgLog,
    params: ReferenceParams = ReferenceParams(),
    *,
    window_s: tuple[float, float] | None = None,
) -> np.ndarray:
    """The zero-load reference wavelengths λ_ref, ``(F, G)`` nm.

    Precedence: ``params.file`` (see :func:`load_reference`), then ``window_s`` (argument) or
    ``params.window_s``, then the detected quiet start (:func:`detect_quiet_start`). The reference
    is the mean of the valid samples in the window.

    Raises:
        InputError: no valid sample in the window, or no quiet start.
    """
    if params.file:
        return load_reference(params.file, log.layout)
    win = window_s if window_s is not None else (tuple(params.window_s) or None)
    if win is None:
        win = detect_quiet_start(log, params)
    sel = log.valid & (log.t >= win[0]) & (log.t <= win[1])
    if not sel.any():
        raise InputError(
            f"{log.path or 'FBG log'}: no valid sample in the reference window {win[0]:.3f}-{win[1]:.3f} s"
        )
    return log.peaks[sel].mean(axis=0)


def load_reference(path: str | os.PathLike[str], layout: FbgLayout = FbgLayout()) -> np.ndarray:
    """Load a reference state ``(F, G)`` nm from a file.

    Accepted: a JSON file with ``reference_nm`` (as written by :meth:`FbgProcessor.save`, or a bare
    ``{"reference_nm": [[...], ...]}``), or an FBG CSV recorded at rest (mean of its valid samples).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: reference file not found")
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
            ref = np.asarray(data["reference_nm"], dtype=np.float64)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{p}: not a reference file ({exc})") from None
        if ref.shape != (layout.fibres, layout.gratings):
            raise InputError(
                f"{p}: reference is {ref.shape}, layout needs {(layout.fibres, layout.gratings)}"
            )
        return ref
    log = read_fbg_csv(p, layout)
    if not log.valid.any():
        raise InputError(f"{p}: no valid sample for a reference state")
    return log.peaks[log.valid].mean(axis=0)


# ---------------------------------------------------------------------------------------------
# features


def mode_correct(delta: np.ndarray) -> np.ndarray:
    """Subtract, at each grating position, the mean shift over the fibres.

    Args:
        delta: ``(..., F, G)`` wavelength shifts (nm or relative).

    Returns:
        Same shape; the fibre axis sums to zero. With F = 2 the result is antisymmetric
        (fibre 2 = −fibre 1). A shift common to all fibres (temperature) is removed exactly.
    """
    d = np.asarray(delta, dtype=np.float64)
    return d - d.mean(axis=-2, keepdims=True)


@dataclass(frozen=True, eq=False)
class FbgProcessor:
    """Raw peaks -> network features; the one code path for training tables and live streaming.

    Attributes:
        reference: ``(F, G)`` nm, λ_ref (zero-load state of the session).
        layout: the :class:`FbgLayout`.
        options: :class:`FbgOptions`.

    A live session should take a fresh reference at rest and use :meth:`with_reference`, since
    the zero drifts between recordings (a residual bend of 0-3° after a bend, room temperature).
    """

    reference: np.ndarray
    layout: FbgLayout = FbgLayout()
    options: FbgOptions = FbgOptions()

    def __post_init__(self) -> None:
        ref = np.asarray(self.reference, dtype=np.float64)
        shape = (self.layout.fibres, self.layout.gratings)
        if ref.shape != shape:
            raise ConfigError(f"FbgProcessor: reference is {ref.shape}, layout needs {shape}")
        if not np.all(np.isfinite(ref) & (ref > 0)):
            raise ConfigError("FbgProcessor: reference wavelengths must be finite and positive")
        if self.options.mode_correction and self.layout.fibres < 2:
            raise ConfigError("FbgProcessor: mode correction needs at least 2 fibres")
        object.__setattr__(self, "reference", ref)

    @property
    def feature_columns(self) -> list[str]:
        """Feature names, fibre-major: ``dl_ch1_p1 .. dl_chF_pG``."""
        return self.layout.feature_columns()

    @property
    def unit(self) -> str:
        """Unit of the features (``nm``, ``1`` or ``ustrain``)."""
        return self.options.unit

    def features(self, peaks: np.ndarray) -> np.ndarray:
        """Features of raw peaks.

        Args:
            peaks: ``(M, F, G)``, ``(M, F*G)`` or one sample ``(F, G)`` / ``(F*G,)``, nm.

        Returns:
            ``(M, F*G)`` float64 (``M = 1`` for one sample), ordered ch1_p1..ch1_pG, ch2_p1..;
            in nm unless normalised (dimensionless) or strain (microstrain). NaN peaks give NaN.
        """
        F, G = self.layout.fibres, self.layout.gratings
        p = np.asarray(peaks, dtype=np.float64)
        if p.size % (F * G):
            raise InputError(f"FbgProcessor.features: got shape {p.shape}, need (M, {F}, {G})")
        p = p.reshape(-1, F, G)
        d = p - self.reference
        if self.options.normalise or self.options.strain:
            d = d / self.reference
        if self.options.mode_correction:
            d = mode_correct(d)
        if self.options.strain:
            d = d / (1.0 - self.options.p_e) * 1e6
        return d.reshape(-1, F * G)

    def check(self, peaks: np.ndarray) -> np.ndarray:
        """Live validation of raw peaks ``(M, F, G)`` -> ``(M,)`` uint8 flags (NAN_PEAK, OUT_OF_BAND).

        The bands and spacing checks of :func:`read_fbg_csv` (default :class:`FbgCheckParams`),
        centred on the reference.
        """
        F, G = self.layout.fibres, self.layout.gratings
        p = np.asarray(peaks, dtype=np.float64).reshape(-1, F, G)
        flags = np.zeros(p.shape[0], dtype=np.uint8)
        finite = np.isfinite(p) & (p > 0)
        flags[~finite.all(axis=(1, 2))] |= np.uint8(FbgFlag.NAN_PEAK)
        flags[_out_of_band(p, self.reference, FbgCheckParams())] |= np.uint8(FbgFlag.OUT_OF_BAND)
        return flags

    def with_reference(self, reference: np.ndarray) -> FbgProcessor:
        """The same processor with a new λ_ref ``(F, G)`` nm."""
        return FbgProcessor(reference, self.layout, self.options)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict: ``reference_nm``, ``layout``, ``options``, ``unit``, ``feature_columns``."""
        return {
            "reference_nm": self.reference.tolist(),
            "layout": self.layout.to_dict(),
            "options": _asdict(self.options),
            "unit": self.unit,
            "feature_columns": self.feature_columns,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FbgProcessor:
        """Inverse of :meth:`to_dict` (``unit`` and ``feature_columns`` are derived, not read)."""
        try:
            layout = FbgLayout.from_dict(data.get("layout", {}), "fbg_processor.layout")
            options = from_mapping(FbgOptions, data.get("options", {}), "fbg_processor.options")
            return cls(np.asarray(data["reference_nm"], dtype=np.float64), layout, options)
        except KeyError as exc:
            raise ConfigError(f"fbg_processor: missing {exc}") from None

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_dict` as JSON (atomically)."""
        write_json_atomic(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FbgProcessor:
        """Read a processor written by :meth:`save`."""
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{p}: FBG processor file not found") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{p}: invalid JSON ({exc})") from None
        return cls.from_dict(data)
