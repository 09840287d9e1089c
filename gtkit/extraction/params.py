"""The extraction's parameters (``[extract]`` in TOML, ``gtkit extract --config``): marker
colour and count, segmentation thresholds, blob limits, outlier rules."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any

from ..config import from_file, from_mapping, section_of
from ..errors import ConfigError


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
            elongated is tried as k touching markers, kept where each junction between the
            parts shows a marker boundary (a chroma dip, a width neck, or parts over a marker
            apart).
        marker_area_fallback_px: the marker area, px, an image uses when it has fewer than
            three compact blobs to measure its own median from (its markers merged into runs);
            0 = the learned colour model's median area of the markers it chained.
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
            outside strict mode each needs measured neighbours, so its arc is fixed by
            measured markers.
        max_adjacent: longest run of adjacent substituted markers inside the chain (2): a
            pair needs two measured markers on each side, and the two arcs that substitute
            each of its markers must agree within the frame's continuity tolerance; 1 = no
            two adjacent (the rule before).
        one_view: a marker that fails in stereo but is seen whole in exactly one view (the
            other view's blob missing, searched for, refit, partly hidden or cut from a split
            blob) is placed on that view's ray, at the depth where the bend plane and the arc
            through its neighbours agree, and kept (``source = "one_view"``) if it passes the
            continuity check at the suspects' half tolerance; it counts against
            ``max_substituted`` but is not a substitute. Off in strict mode.
        plane_refine: a kept marker whose blob is not whole in a view (split, searched, refit,
            partly hidden) is refined along the whole view's ray, or the depth direction where
            neither view is whole: its stereo depth (spread from the frame's epipolar
            distances of such pairs), the bend plane and the arc through its neighbours,
            weighted by their variances, after the frame's checks; a refinement of more than
            half the continuity tolerance is not taken.
        strict: the paper's rule, at most one substituted marker per frame.
        targeted_search: look for a marker missing in one view in a window of
            ``targeted_radius`` spacings around its predicted position (chain neighbours and
            the other view's epipolar line) with relaxed colour thresholds.
        realign: a frame that fails with more outliers than it may substitute is tried once
            more with the two views' chains re-aligned by a monotone sequence alignment on the
            epipolar distance (an extra blob in one view skipped, a marker missing in one view
            left to the targeted search). Off by default: on the blind renderer's validation3
            hard set it kept 21 more frames, 7 of them one slot off (about 1 mm in depth) yet
            passing every check; wrong ground truth is worse than a rejected frame.
        refit_strict: hold a marker whose blob centre came from the occluded-disc fit (partly
            hidden or glint-cut) to half the continuity tolerance, as a searched marker is.
        end_check_tol: an end marker (base or tip) is substituted by extrapolating the arc
            through its three neighbours; the same extrapolation is tried one and two slots
            inward, and the substitution is kept only when the RMS of those misses is at
            most this fraction of the frame's 3-D marker spacing (0 disables the check).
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
    split_area_ratio: float = 1.3
    split_elong_min: float = 1.35
    partial_area_ratio: float = 0.93
    partial_elong_min: float = 1.15
    marker_area_fallback_px: float = 0.0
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
    max_adjacent: int = 2
    one_view: bool = True
    plane_refine: bool = True
    strict: bool = False
    targeted_search: bool = True
    targeted_radius: float = 0.5
    realign: bool = False
    refit_strict: bool = True
    end_check_tol: float = 0.25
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
        from .. import _gtkit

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
        mapping, where = section_of(dict(values), "extract", source)
        return from_mapping(cls, mapping, where)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> ExtractParams:
        """Read overrides from TOML (``.toml``: top level or ``[extract]``) or YAML
        (``.yaml``/``.yml``). Raises ConfigError naming the file, section and key."""
        return from_file(cls, path, "extract")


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
