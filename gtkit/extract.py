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

import csv
import dataclasses
import hashlib
import heapq
import io
import json
import math
import os
import re
import shutil
import sys
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .camera import StereoCalib, load_stereo
from .config import from_mapping, load_toml
from .errors import ConfigError, InputError, visible
from .io import atomic_path

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

#: ``(frame name, left image path or None, right image path or None)``.
Pair = tuple[str, str | None, str | None]
FORMAT_VERSION = 2  # bump when the part-file layout or the columns change


@dataclass(frozen=True)
class ExtractParams:
    """Every tunable of the extraction, with its default (one source of defaults: the Rust core
    holds the same values and a test checks that they agree).

    Segmentation (HSV in OpenCV units: hue 0..180 wraps at 0, saturation 0..1, value 0..255):
        n_markers: markers on the manipulator, base to tip (30).
        hue_centre: marker hue, 0 = red (wraps: 175 and 3 are both red).
        hue_tol: accepted hue distance from ``hue_centre``.
        sat_min, val_min: minimum HSV saturation (0..1) and value (0..255).
        chroma_min: minimum ``max(R,G,B) - min(R,G,B)`` of a marker pixel.
        edge_chroma: centroid weights are ``chroma - edge_chroma`` over the blob and a one-pixel
            rim (so anti-aliased edges count and centroids stay unbiased).
        seed_chroma: a blob must hold at least one pixel this saturated.
        area_min_px, area_max_px: absolute blob area limits, px.
        area_rel_min, area_rel_max: blob area limits relative to the image's median marker area.
        elong_max: largest principal-axis ratio of a single marker blob.
        partial_area_ratio: a blob below this fraction of the median area may be a partly
            hidden marker; a blurred disc (the markers' fitted radius and blur) cut by a straight
            edge is fitted to its chroma, and its centre is used when that model explains the
            pixels clearly better than a whole disc.
        partial_elong_min: a blob below the median area and this elongated (major / minor) is
            tried the same way (a disc cut near its edge loses little area but elongates).
        split_area_ratio, split_elong_min: a blob this many times the median area and this
            elongated is split into two touching markers.
        max_blobs: more candidate blobs than this rejects the frame (``too_many_blobs``).
    Chain (ordering base -> tip):
        spacing_px: expected marker spacing in the image, px (0 = estimated per image).
        search_radius: search radius around the predicted next marker, fraction of the spacing.
        anchor_radius: largest distance of marker 1 from the base anchor, fraction of spacing.
        beam_width, max_missing, miss_cost, max_turn_rad: beam search width, markers a chain
            may skip, cost of a skip ((deviation / spacing)^2 units), largest turn per step (rad).
        base_left, base_right: ``(u, v)`` px of marker 1 in each view; None = located
            automatically from ``anchor_frames`` frames spread over the recording.
        anchor_frames: frames sampled to locate the base.
    Stereo and outliers:
        refine: refine the linear triangulation by Gauss-Newton on the reprojection error.
        undistort_iters: iterations of the undistortion fixed point.
        epipolar_tol_px: largest distance from the epipolar line, px.
        reproj_tol_px: largest RMS reprojection error of a kept marker, px.
        continuity_floor_mm, continuity_k: a marker farther from the constant-curvature arc
            through its neighbours than ``max(floor, k * robust sigma)`` is an outlier (mm).
        spacing_tol: largest relative deviation of a marker spacing from the frame's median.
        max_substituted: outliers a frame may have and still be kept by substitution (3);
            outside strict mode no two substituted markers may be adjacent and each needs
            measured neighbours, so its arc is fixed by measured markers.
        strict: the paper's rule, at most one substituted marker per frame.
        targeted_search: look for a marker missing in one view in a window of
            ``targeted_radius`` spacings around its predicted position (chain neighbours and
            the other view's epipolar line) with relaxed colour thresholds.
    Colour:
        marker_colour: ``"auto"`` (learn the markers' colour from the recording, hue found
            automatically), a named colour (``red``, ``orange``, ``yellow``, ``green``,
            ``cyan``, ``blue``, ``magenta``) or ``#rrggbb`` (learn, at that hue), or
            ``"fixed"`` (no learning: the fixed thresholds above). The learned model (per
            camera white balance and thresholds, ``gtkit.colour_model`` in the Parquet
            metadata) replaces the fixed thresholds; when it cannot be fitted (no marker
            chain in the sampled frames) they apply, at the named colour's hue.
    Driving:
        chunk_size: pairs per parallel chunk, part file and Parquet row group.
    """

    n_markers: int = 30
    hue_centre: float = 0.0
    hue_tol: float = 14.0
    sat_min: float = 0.40
    val_min: float = 50.0
    chroma_min: float = 40.0
    edge_chroma: float = 8.0
    seed_chroma: float = 90.0
    area_min_px: float = 5.0
    area_max_px: float = 1500.0
    area_rel_min: float = 0.25
    area_rel_max: float = 3.2
    elong_max: float = 3.0
    split_area_ratio: float = 1.55
    split_elong_min: float = 1.35
    partial_area_ratio: float = 0.93
    partial_elong_min: float = 1.15
    max_blobs: int = 2000
    spacing_px: float = 0.0
    search_radius: float = 0.45
    anchor_radius: float = 0.6
    beam_width: int = 16
    max_missing: int = 3
    miss_cost: float = 0.6
    max_turn_rad: float = 0.45
    refine: bool = True
    undistort_iters: int = 20
    epipolar_tol_px: float = 1.5
    reproj_tol_px: float = 1.0
    continuity_floor_mm: float = 0.15
    continuity_k: float = 6.0
    spacing_tol: float = 0.35
    max_substituted: int = 3
    strict: bool = False
    targeted_search: bool = True
    targeted_radius: float = 0.5
    anchor_frames: int = 24
    marker_colour: str = "auto"
    base_left: tuple[float, float] | None = None
    base_right: tuple[float, float] | None = None
    chunk_size: int = 256

    def __post_init__(self) -> None:
        for name in ("base_left", "base_right"):
            v = getattr(self, name)
            if v is not None:
                try:
                    t = tuple(float(x) for x in v)
                except (TypeError, ValueError):
                    raise ConfigError(f"{name} must be two numbers (u, v) px, got {v!r}") from None
                if len(t) != 2 or not all(math.isfinite(x) for x in t):
                    raise ConfigError(f"{name} must be two finite numbers (u, v) px, got {v!r}")
                object.__setattr__(self, name, t)
        if (self.base_left is None) != (self.base_right is None):
            raise ConfigError("base_left and base_right must be given together")
        if int(self.chunk_size) < 1:
            raise ConfigError(f"chunk_size must be >= 1, got {self.chunk_size}")
        marker_hue(self.marker_colour)  # raises ConfigError naming the value
        from . import _gtkit

        try:
            _gtkit.check_params(self.core_dict())
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    def core_dict(self) -> dict[str, float]:
        """The parameters the Rust core takes, ``name -> float`` (booleans as 0/1)."""
        skip = {"base_left", "base_right", "chunk_size", "marker_colour"}
        d = {
            f.name: float(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name not in skip
        }
        hue = marker_hue(self.marker_colour)
        if hue is not None:
            d["hue_centre"] = hue  # the fixed fallback looks for the named colour too
        return d

    def to_dict(self) -> dict[str, Any]:
        """All fields as plain JSON-able values."""
        d = dataclasses.asdict(self)
        for name in ("base_left", "base_right"):
            if d[name] is not None:
                d[name] = list(d[name])
        return d

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, source: str = "<dict>") -> ExtractParams:
        """Defaults overridden by ``values`` (flat mapping; an ``extract`` sub-table is used when
        present). Raises ConfigError naming ``source`` and the bad key."""
        if isinstance(values.get("extract"), dict):
            values = values["extract"]
        return from_mapping(cls, dict(values), source)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> ExtractParams:
        """Read overrides from TOML (``.toml``) or YAML (``.yaml``/``.yml``; flat ``key: value``
        lines, or PyYAML when installed). Raises ConfigError naming the file."""
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: parameter file not found")
        text = p.read_text(encoding="utf-8", errors="replace")
        if p.suffix.lower() in (".yaml", ".yml"):
            data = _load_yaml(text, p)
        else:
            data = load_toml(p)
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: expected a mapping of parameters")
        return cls.from_dict(data, source=str(p))


NAMED_HUES = {
    "red": 0.0,
    "orange": 15.0,
    "yellow": 30.0,
    "green": 60.0,
    "cyan": 90.0,
    "blue": 120.0,
    "magenta": 150.0,
}


def marker_hue(colour: str) -> float | None:
    """The hue (OpenCV units, 0..180) of a ``marker_colour``: None for ``auto``/``fixed``.

    Raises ConfigError for an unknown name or a malformed ``#rrggbb``."""
    c = str(colour).strip().lower()
    if c in ("auto", "fixed"):
        return None
    if c in NAMED_HUES:
        return NAMED_HUES[c]
    if len(c) == 7 and c.startswith("#"):
        try:
            r, g, b = (int(c[i : i + 2], 16) for i in (1, 3, 5))
        except ValueError:
            pass
        else:
            mx, mn = max(r, g, b), min(r, g, b)
            if mx == mn:
                raise ConfigError(f"marker_colour {colour!r} is grey: it has no hue")
            d = mx - mn
            if mx == r:
                h = 60.0 * (g - b) / d
            elif mx == g:
                h = 120.0 + 60.0 * (b - r) / d
            else:
                h = 240.0 + 60.0 * (r - g) / d
            return (h % 360.0) / 2.0 % 180.0
    names = ", ".join(["auto", "fixed", *NAMED_HUES])
    raise ConfigError(f"marker_colour must be one of {names} or #rrggbb, got {colour!r}")


def _load_yaml(text: str, path: Path) -> dict[str, Any]:
    try:
        import yaml  # type: ignore[import-untyped]
    except ModuleNotFoundError:
        yaml = None
    if yaml is not None:
        try:
            return yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    # Without PyYAML: the flat subset parameters need (`key: value`, optional `extract:` header,
    # numbers, booleans, null, [a, b] lists), parsed with JSON's scalar rules.
    out: dict[str, Any] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip() or line.strip() == "---":
            continue
        key, sep, value = line.strip().partition(":")
        if not sep:
            raise ConfigError(f"{path}:{lineno}: expected 'key: value'")
        value = value.strip()
        if value == "" and key == "extract":
            continue
        low = value.lower()
        if low in ("true", "false"):
            out[key] = low == "true"
        elif low in ("null", "~", "none"):
            out[key] = None
        else:
            try:
                out[key] = json.loads(value)
            except json.JSONDecodeError:
                raise ConfigError(f"{path}:{lineno}: cannot read value {value!r}") from None
    return out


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
            ``substituted`` (a marker placed on the arc); markers by cause in
            ``recovered_markers``.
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
                m = self.recovered_markers.get(cause, 0)
                lines.append(f"  recovered ({cause}): {n} frames, {m} markers")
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
            lines.append("base anchor: not found (no complete marker chain in the sampled frames)")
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


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------


def _natural_key(name: str) -> tuple[Any, ...]:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def _list_side(folder: Path) -> dict[str, str]:
    # Plain strings from scandir, not Path objects: a 100 k-frame listing stays a few MiB
    # (Path objects cost ~1.7 KiB per frame pair).
    out: dict[str, str] = {}
    with os.scandir(folder) as it:
        for e in it:
            stem, ext = os.path.splitext(e.name)
            # A name that is not UTF-8 (lone surrogates) cannot go into Parquet: the frame id
            # shows its bytes as \xNN escapes; the path keeps the real name for reading.
            stem = os.fsencode(stem).decode("utf-8", "backslashreplace")
            if ext.lower() in IMAGE_SUFFIXES and not e.name.startswith(".") and e.is_file():
                if stem in out:
                    raise InputError(
                        f"{folder}: frame {stem!r} exists twice "
                        f"({os.path.basename(out[stem])}, {e.name})"
                    )
                out[stem] = os.path.join(folder, e.name)
    return out


def list_pairs(frames_dir: str | os.PathLike[str]) -> list[Pair]:
    """``(frame, left path or None, right path or None)`` for every frame in ``left/`` or
    ``right/`` (PNG/JPEG), in natural order of the frame names; paths are strings.

    Raises:
        InputError: the folder or its ``left/`` / ``right/`` is missing, or holds no frames.
    """
    root = Path(frames_dir)
    if not root.is_dir():
        raise InputError(f"{root}: frames folder not found")
    sides = []
    for name in ("left", "right"):
        d = root / name
        if not d.is_dir():
            raise InputError(
                f"{root}: no {name}/ folder (expected left/ and right/ with identical file names)"
            )
        sides.append(_list_side(d))
    names = sorted(set(sides[0]) | set(sides[1]), key=_natural_key)
    if not names:
        raise InputError(f"{root}: no frames (PNG or JPEG) in left/ or right/")
    return [(n, sides[0].get(n), sides[1].get(n)) for n in names]


def read_timestamps(path: Path) -> dict[str, float]:
    """``frame -> t`` (s) from a ``frame,t`` CSV (UTF-8, a byte-order mark allowed).

    Raises:
        InputError: naming the file (and line): unreadable, binary or not UTF-8, a wrong
            header, a row without a time, a time that is not a finite number.
    """
    from .errors import text_of_file

    out: dict[str, float] = {}
    text = text_of_file(path, "timestamps file")
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None or [h.strip() for h in header[:2]] != ["frame", "t"]:
        raise InputError(f"{path}: expected the header 'frame,t', got {visible(header)}")
    for lineno, row in enumerate(reader, 2):
        if not row or not "".join(row).strip():
            continue
        if len(row) < 2:
            raise InputError(f"{path}:{lineno}: expected 'frame,t'")
        try:
            t = float(row[1])
        except ValueError:
            raise InputError(f"{path}:{lineno}: bad time {visible(row[1])}") from None
        if not math.isfinite(t):
            raise InputError(f"{path}:{lineno}: time {row[1].strip()!r} is not a finite number")
        out[row[0].strip()] = t
    return out


def _calib_dict(calib: StereoCalib) -> dict[str, Any]:
    w, h = calib.image_size
    return {
        "K1": np.ascontiguousarray(calib.K1, dtype=np.float64),
        "D1": np.ascontiguousarray(calib.D1, dtype=np.float64),
        "K2": np.ascontiguousarray(calib.K2, dtype=np.float64),
        "D2": np.ascontiguousarray(calib.D2, dtype=np.float64),
        "R": np.ascontiguousarray(calib.R, dtype=np.float64),
        "T": np.ascontiguousarray(calib.T, dtype=np.float64),
        "image_width": int(w),
        "image_height": int(h),
    }


def calibration_candidates(frames_dir: str | os.PathLike[str]) -> list[Path]:
    """Where :func:`find_calibration` looks for ``stereo.yaml``, in order (duplicates removed).

    1. ``./stereo.yaml``: where ``gtkit calibrate`` writes by default;
    2. ``FRAMES/../stereo.yaml``: beside the run (``REC/<run>/stereo.yaml``);
    3. ``FRAMES/../../stereo.yaml``: the recording folder (``gtkit calibrate calib/`` run there);
    4. ``FRAMES/../../calib/stereo.yaml``: the recording's ``calib/`` folder;
    5. ``FRAMES/../../results/calib/stereo.yaml``: ``gtkit run . --out results`` run in it;
    6. ``./results/calib/stereo.yaml``: ``gtkit run REC`` (default ``--out results``) run here.

    Paths are spelled from the current directory and ``frames_dir`` as given (``..`` folded,
    symlinks not resolved), so an error message reads like the command line. A simulator's
    ``truth/stereo.yaml`` is never used: it is the answer, not a measurement.
    """
    frames = os.fspath(frames_dir)
    spelled = [
        os.path.join(".", "stereo.yaml"),
        os.path.join(frames, "..", "stereo.yaml"),
        os.path.join(frames, "..", "..", "stereo.yaml"),
        os.path.join(frames, "..", "..", "calib", "stereo.yaml"),
        os.path.join(frames, "..", "..", "results", "calib", "stereo.yaml"),
        os.path.join(".", "results", "calib", "stereo.yaml"),
    ]
    out: list[Path] = []
    seen: set[str] = set()
    for c in spelled:
        key = os.path.abspath(c)
        if key in seen:
            continue
        seen.add(key)
        out.append(Path(os.path.normpath(c)))
    return out


def _spell(path: Path) -> str:
    s = str(path)
    return s if os.path.isabs(s) or s.startswith("..") else os.path.join(".", s)


def find_calibration(frames_dir: str | os.PathLike[str]) -> Path:
    """The ``stereo.yaml`` for ``frames_dir`` when none is given: the first of
    :func:`calibration_candidates` that exists.

    Raises:
        InputError: none exists; the one-line message lists every place looked at.
    """
    cands = calibration_candidates(frames_dir)
    for c in cands:
        if c.is_file():
            return c
    looked = ", ".join(_spell(c) for c in cands)
    raise InputError(
        f"{frames_dir}: no calibration given and no stereo.yaml found (looked at, in order: "
        f"{looked}); run `gtkit calibrate DIR --square MM` or pass --calib FILE"
    )


def _resolve_calib(
    calib: StereoCalib | str | os.PathLike[str] | None, frames_dir: str | os.PathLike[str] = "."
) -> tuple[StereoCalib, str]:
    if calib is None:
        calib = find_calibration(frames_dir)
    if isinstance(calib, StereoCalib):
        return calib, "<StereoCalib>"
    return load_stereo(calib), str(calib)


def _check_sizes(pairs: list[Pair], calib: StereoCalib, calib_name: str) -> None:
    """The first readable pair must match the calibration's image size (a whole recording at
    the wrong size is an input error, not thousands of rejections)."""
    from . import _gtkit

    for _, lp, rp in pairs:
        if lp is None or rp is None:
            continue
        try:
            sizes = [(p, _gtkit.image_size(str(p))) for p in (lp, rp)]
        except (OSError, ValueError):
            continue
        for p, (w, h) in sizes:
            if (w, h) != tuple(calib.image_size):
                cw, ch = calib.image_size
                raise InputError(
                    f"{p}: image is {w}x{h} px but the calibration {calib_name} is for {cw}x{ch} px"
                )
        return


def _complete(pairs: list[Pair]) -> list[tuple[str, str, str]]:
    return [(n, lp, rp) for n, lp, rp in pairs if lp is not None and rp is not None]


def _sample(pairs: list[Pair], k: int) -> list[tuple[str, str, str]]:
    full = _complete(pairs)
    if not full:
        return []
    k = max(1, min(k, len(full)))
    # Evenly spread (deterministic) so the sample sees the tip move.
    idx = sorted({round(i * (len(full) - 1) / max(k - 1, 1)) for i in range(k)})
    return [full[i] for i in idx]


COLOUR_FRAMES = 12  # sampled pairs the colour model is fitted on


def _colour_model(pairs: list[Pair], params: ExtractParams, threads: int) -> dict[str, Any] | None:
    """The recording's learned colour model (Rust core, ``colour.rs``), or None."""
    if str(params.marker_colour).strip().lower() == "fixed":
        return None
    from . import _gtkit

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
    from . import _gtkit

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


def markers_schema() -> Any:
    """Arrow schema of ``markers.parquet``."""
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
    """Arrow schema of ``markers.frames.parquet``."""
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
        ]
    )


def _names(codes: np.ndarray, names: list[str]) -> Any:
    import pyarrow as pa

    return pa.DictionaryArray.from_arrays(pa.array(codes.astype(np.int32)), pa.array(names)).cast(
        pa.string()
    )


def _chunk_tables(
    cols: dict[str, Any], frames: list[str], times: list[float | None]
) -> tuple[Any, Any]:
    import pyarrow as pa

    from . import _gtkit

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
            _names(cols["marker_source"], _gtkit.source_names()),
        ],
        schema=markers_schema(),
    )
    frames_t = pa.Table.from_arrays(
        [
            frame_arr,
            tarr,
            _names(cols["status"], _gtkit.status_names()),
            _names(cols["reason"], _gtkit.reason_names()),
            pa.array(cols["n_left"], pa.int32()),
            pa.array(cols["n_right"], pa.int32()),
            pa.array(cols["n_outliers"], pa.int32()),
            pa.array(cols["max_reproj_err"], pa.float64()),
            pa.array(cols["n_searched"], pa.int32()),
            pa.array(cols["n_split"], pa.int32()),
            pa.array(cols["n_tracked"], pa.int32()),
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
        kept = np.array([st != "rejected" for st in status], dtype=bool)
        for cause, counts in (
            ("searched", nsearch),
            ("split", nsplit),
            ("tracked", ntrack),
            ("substituted", nout),
        ):
            self.recovered[cause] += int(((counts > 0) & kept).sum())
            self.recovered_markers[cause] += int(counts[kept].sum())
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


def frames_path_for(out: str | os.PathLike[str]) -> Path:
    """The frame table beside ``out``: ``markers.parquet`` -> ``markers.frames.parquet``."""
    o = Path(out)
    return o.with_name(o.stem + ".frames" + (o.suffix or ".parquet"))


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
            (:func:`frames_path_for`).
        calib: a :class:`~gtkit.camera.StereoCalib` or a ``stereo.yaml`` path; None looks for
            one (:func:`find_calibration`: ``./stereo.yaml``, then the recording's own); the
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

    from . import __version__, _gtkit
    from .progress import tqdm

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
    frames_out = frames_path_for(out_path)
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
    from . import _gtkit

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
    status = _gtkit.status_names()[int(res["status"][0])]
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
        markers["source"] = np.asarray(_gtkit.source_names())[np.asarray(res["marker_source"])]
    return PairAnalysis(
        frame=frame,
        status=status,
        reason=_gtkit.reason_names()[int(res["reason"][0])],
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
