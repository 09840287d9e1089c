"""Frames of the simulated bench: the two cameras' views of the CDM, and chessboard sets.

Everything is rendered through the *true* camera model of :func:`gtkit.sim.rig.make_rig`, lens
distortion included, so that the other stages (calibration, marker extraction) can be checked
against exact ground truth:

* every pixel ``(u, v)`` (column, row; origin at the centre of the top-left pixel) is mapped to
  its viewing ray by inverting the OpenCV distortion model (``cv2.undistortPoints`` run to
  convergence, then bilinear interpolation of that smooth map for sub-pixel samples);
* surfaces are intersected analytically with those rays (table plane, tube cylinder, obstacle
  cylinder, probe capsule, chessboard plane), and small or sharp features (marker dots,
  distractors, chessboard edges, obstacle silhouette) are anti-aliased by averaging a Fibonacci
  lattice of sub-pixel samples (a rank-1 lattice: every sample has its own row and column, so an
  axis-aligned edge is resolved in 1/N steps, see Niederreiter, *Random Number Generation and
  Quasi-Monte Carlo Methods*, 1992, ch. 5);
* image formation: radiance (a lamp with inverse-square fall-off, Lambert plus Blinn-Phong
  shading, contact shadows) -> lens vignetting -> Gaussian optical blur -> sensor noise (shot
  noise with variance ``DN / gain`` plus read noise, seeded) -> 8-bit quantisation.

Speed: the table, lighting, vignetting, obstacle and the rigid shaft behind the CDM's base are
static for a rig and an obstacle placement; they are rendered once, blurred, and cached. A frame
re-renders only the region of interest around the tube and markers (blurring it with the same
kernel, so the paste is exact) and then adds fresh noise to the whole image.

Units: bench and camera coordinates in mm, image coordinates in px, radiance in digital numbers
(DN, 0..255 before noise and clipping). Colours are given in OpenCV's BGR order.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import from_mapping, load_toml
from ..errors import CalibrationError, ConfigError, InputError
from ..io import atomic_path, write_json_atomic
from .rig import TUBE_AXIS_HEIGHT_MM, BenchRig

HARD_CASES = ("", "glare", "hidden", "distractor", "noise")
_GRAY = np.array([0.114, 0.587, 0.299])  # BGR -> luma (ITU-R BT.601, as cv2.cvtColor)
_FIBONACCI = (5, 8, 13, 21, 34, 55, 89, 144)


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RenderStyle:
    """Documented rendering parameters (all defaults are engineering estimates, [E]).

    Override from TOML or a dict with :meth:`from_file` / :meth:`from_dict` (unknown keys are
    an error). Colours are albedos in BGR order, 0..1.

    Attributes:
        blur_sigma_px: Gaussian optical blur (lens + sensor MTF), px.
        gain_e_per_dn: photo-electrons per DN; shot-noise variance is ``DN / gain`` (an 8-bit
            output of a sensor with ~20 ke- full well gives ~80 e-/DN).
        read_noise_dn: read noise, DN (rms).
        hard_noise_factor: noise multiplier for the ``"noise"`` hard case (both views).
        white_dn: radiance of a white (albedo 1) surface facing the lamp at the bench centre,
            DN, before vignetting.
        ambient: fraction of the light that is diffuse (from everywhere), 0..1.
        lamp_mm: position of the lamp in the bench frame, mm (inverse-square fall-off gives
            the lighting gradient across the bench).
        vignetting: relative brightness loss at the image corners, 0..1.
        table_bgr: table albedo; table_texture: relative amplitude of its low-frequency
            mottling; table_grain: relative amplitude of its fine paper grain;
            table_seed: seed of the texture (defined in bench coordinates, static per rig).
        tube_diameter_mm: outer diameter of the CDM tube, mm.
        tube_bgr: tube albedo (nitinol, dull grey); shaft_bgr: albedo of the rigid shaft behind
            the base (stainless); tube_specular, tube_shininess: Blinn-Phong highlight.
        base_extension_mm: length of the rigid shaft drawn behind the base (s < 0), mm.
        shaft_direction: bench-frame direction of that shaft from the base (the bench frame of
            :mod:`gtkit.sim.rig` has the straight CDM along +y, so the shaft runs along -y). A
            fixed direction keeps the shaft static, so it is rendered once per setup.
        cdm_length_mm: notched length of the CDM (notches are drawn on 0 <= s <= this), mm.
        notch_count, notch_width_mm, notch_darkness: the faint notch slits on the tube's sides.
        marker_diameter_mm: diameter of a red marker dot, mm; marker_bgr: its albedo.
        obstacle_height_mm, obstacle_bgr: the vertical cylinder obstacle.
        shadow_strength, shadow_width_mm: contact shadow / ambient occlusion on the table.
        supersamples: sub-pixel samples per pixel for anti-aliasing (a Fibonacci number).
        glare_peak: peak of the glare highlight in units of ``white_dn`` (> 1 saturates).
        glare_length_mm, glare_width_mm: 1-sigma extent of the glare along / across the tube.
        probe_diameter_mm, probe_height_mm, probe_bgr: the instrument tip that hides a marker
            in one view (``"hidden"`` hard case) where the obstacle does not.
        distractor_bgr: albedo of the red distractor object.
    """

    blur_sigma_px: float = 0.8
    gain_e_per_dn: float = 80.0
    read_noise_dn: float = 0.35
    hard_noise_factor: float = 5.0
    white_dn: float = 225.0
    ambient: float = 0.3
    lamp_mm: tuple[float, float, float] = (-110.0, -40.0, 420.0)
    vignetting: float = 0.2
    table_bgr: tuple[float, float, float] = (0.50, 0.52, 0.53)
    table_texture: float = 0.05
    table_grain: float = 0.012
    table_seed: int = 0
    tube_diameter_mm: float = 6.0
    tube_bgr: tuple[float, float, float] = (0.60, 0.60, 0.62)
    shaft_bgr: tuple[float, float, float] = (0.70, 0.70, 0.70)
    tube_specular: float = 0.25
    tube_shininess: float = 10.0
    base_extension_mm: float = 60.0
    shaft_direction: tuple[float, float, float] = (0.0, -1.0, 0.0)
    cdm_length_mm: float = 35.0
    notch_count: int = 27
    notch_width_mm: float = 0.3
    notch_darkness: float = 0.3
    marker_diameter_mm: float = 0.8
    marker_bgr: tuple[float, float, float] = (0.10, 0.09, 0.80)
    obstacle_height_mm: float = 15.0
    obstacle_bgr: tuple[float, float, float] = (0.72, 0.74, 0.74)
    shadow_strength: float = 0.35
    shadow_width_mm: float = 1.0
    supersamples: int = 21
    glare_peak: float = 2.5
    glare_length_mm: float = 0.35
    glare_width_mm: float = 0.3
    probe_diameter_mm: float = 1.6
    probe_height_mm: float = 18.0
    probe_bgr: tuple[float, float, float] = (0.35, 0.36, 0.38)
    distractor_bgr: tuple[float, float, float] = (0.12, 0.10, 0.78)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (list, tuple)):
                object.__setattr__(self, f.name, tuple(float(v) for v in value))
                if len(value) != 3:
                    raise ConfigError(f"RenderStyle.{f.name} must hold 3 values, got {len(value)}")
        positive = (
            "blur_sigma_px",
            "gain_e_per_dn",
            "white_dn",
            "tube_diameter_mm",
            "marker_diameter_mm",
            "obstacle_height_mm",
            "probe_diameter_mm",
            "hard_noise_factor",
            "cdm_length_mm",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"RenderStyle.{name} must be > 0, got {getattr(self, name)}")
        for name in ("ambient", "vignetting", "shadow_strength", "notch_darkness"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(
                    f"RenderStyle.{name} must be in [0, 1], got {getattr(self, name)}"
                )
        if self.supersamples not in _FIBONACCI:
            raise ConfigError(
                f"RenderStyle.supersamples must be a Fibonacci number in {_FIBONACCI}, "
                f"got {self.supersamples}"
            )

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, source: str = "<dict>") -> RenderStyle:
        """Defaults overridden by ``values`` (a flat dict, e.g. a TOML table).

        Raises:
            ConfigError: an unknown key or a value of the wrong type (names ``source``).
        """
        return from_mapping(cls, dict(values), source)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], table: str | None = "render") -> RenderStyle:
        """Read overrides from a TOML file (the ``[render]`` table, or the top level when
        ``table`` is None or absent).

        Raises:
            ConfigError: missing file, bad TOML, unknown keys or bad values.
        """
        p = Path(path)
        data = load_toml(p)
        if table is not None and isinstance(data.get(table), dict):
            data = data[table]
        return cls.from_dict(data, source=str(p))


@dataclass(frozen=True)
class Scene:
    """One instant of the bench, all in the bench frame (mm).

    Attributes:
        centreline: ``(M, 3)`` dense points of the tube axis, base -> tip (M >= 2; the
            simulator passes M >= 100), mm.
        markers: ``(N, 3)`` marker dot centres on the tube's top surface, mm.
        obstacle_xy: ``(2,)`` centre of the vertical cylinder obstacle on the table, mm, or None.
        obstacle_radius_mm: its radius, mm.
        hard_case: ``""`` | ``"glare"`` | ``"hidden"`` | ``"distractor"`` | ``"noise"``.
        hard_marker: 1-based marker that ``glare``/``hidden`` target (0: the renderer picks a
            marker seen in both views, from the seed).
        marker_bgr: ``(N, 3)`` reflectance of each marker (BGR, 0..1), or None for
            ``RenderStyle.marker_bgr`` on all (hand-painted markers differ in hue and
            saturation: the domain-randomised preset of :mod:`gtkit.sim.appearance`).
        marker_scale: ``(N,)`` diameter of each marker relative to
            ``RenderStyle.marker_diameter_mm``, or None (all 1): scales > 1 make neighbours
            touch, as at a strong bend seen foreshortened.
    """

    centreline: np.ndarray
    markers: np.ndarray
    obstacle_xy: np.ndarray | None = None
    obstacle_radius_mm: float = 10.0
    hard_case: str = ""
    hard_marker: int = 0
    marker_bgr: np.ndarray | None = None
    marker_scale: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.centreline, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 2 or not np.isfinite(c).all():
            raise InputError(
                f"Scene.centreline must be a finite (M >= 2, 3) array, got shape {c.shape}"
            )
        m = np.asarray(self.markers, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3 or not np.isfinite(m).all():
            raise InputError(f"Scene.markers must be a finite (N, 3) array, got shape {m.shape}")
        object.__setattr__(self, "centreline", c)
        object.__setattr__(self, "markers", m)
        if self.obstacle_xy is not None:
            o = np.asarray(self.obstacle_xy, dtype=np.float64).reshape(-1)
            if o.size != 2 or not np.isfinite(o).all():
                raise InputError(
                    f"Scene.obstacle_xy must be 2 finite values, got {self.obstacle_xy!r}"
                )
            object.__setattr__(self, "obstacle_xy", o)
        if not self.obstacle_radius_mm > 0:
            raise InputError(f"Scene.obstacle_radius_mm must be > 0, got {self.obstacle_radius_mm}")
        if self.hard_case not in HARD_CASES:
            raise InputError(f"Scene.hard_case must be one of {HARD_CASES}, got {self.hard_case!r}")
        if not 0 <= int(self.hard_marker) <= m.shape[0]:
            raise InputError(
                f"Scene.hard_marker must be in 0..{m.shape[0]}, got {self.hard_marker}"
            )
        for name, want in (("marker_bgr", (m.shape[0], 3)), ("marker_scale", (m.shape[0],))):
            v = getattr(self, name)
            if v is None:
                continue
            a = np.asarray(v, dtype=np.float64)
            if a.shape != want or not np.isfinite(a).all() or (a < 0).any():
                raise InputError(
                    f"Scene.{name} must be a finite non-negative {want} array, got shape {a.shape}"
                )
            object.__setattr__(self, name, a)


@dataclass(frozen=True)
class BoardSpec:
    """A printed chessboard: ``cols x rows`` *inner* corners, squares of ``square_mm``.

    The printed card holds ``(cols + 1) x (rows + 1)`` squares plus a white border of
    ``border_mm`` around them (OpenCV's detector needs a light quiet zone). The default square
    makes the card (68 x 50 mm) fill about half of the 1024 x 768 view at 300 mm.
    """

    cols: int = 9
    rows: int = 6
    square_mm: float = 6.0
    border_mm: float = 4.0

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2 or not self.square_mm > 0 or self.border_mm < 0:
            raise ConfigError(f"bad chessboard {self}: need cols, rows >= 2 and square_mm > 0")

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame, ``(rows * cols, 3)`` mm, row by row (OpenCV order)."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1)
        return pts * self.square_mm

    def to_dict(self) -> dict[str, Any]:
        """The ``calib/board.json`` content: ``{"cols", "rows", "square_mm"}``."""
        return {"cols": int(self.cols), "rows": int(self.rows), "square_mm": float(self.square_mm)}


# --------------------------------------------------------------------------------------------
# Camera views: per-pixel rays through the true, distorted model
# --------------------------------------------------------------------------------------------

_PAD = 2  # the ray map covers [-_PAD, W + _PAD) so sub-pixel samples at the border interpolate


def _lattice(n: int) -> np.ndarray:
    """Fibonacci lattice offsets within one pixel, ``(n, 2)`` px in (-0.5, 0.5)."""
    i = _FIBONACCI.index(n)
    g = _FIBONACCI[i - 1] if i > 0 else 3
    k = np.arange(n)
    # Centred in their cells so the pattern is point-symmetric about the pixel centre, which
    # keeps the anti-aliased centroid of a symmetric blob unbiased.
    x = (k + 0.5) / n
    y = ((k * g) % n + 0.5) / n
    return np.stack([x, y], axis=1) - 0.5


class _View:
    """One camera of the rig: pose in the bench frame and a cached per-pixel ray map."""

    def __init__(
        self,
        K: np.ndarray,
        D: np.ndarray,
        R_bc: np.ndarray,
        t_bc: np.ndarray,
        size: tuple[int, int],
    ) -> None:
        import cv2

        self.K, self.D = np.asarray(K, float), np.asarray(D, float)
        self.R_bc, self.t_bc = np.asarray(R_bc, float), np.asarray(t_bc, float)  # bench -> cam
        self.size = size
        self.centre = -self.R_bc.T @ self.t_bc  # optical centre in the bench frame, mm
        self.f = float(0.5 * (self.K[0, 0] + self.K[1, 1]))
        w, h = size
        u, v = np.meshgrid(
            np.arange(-_PAD, w + _PAD, dtype=np.float64),
            np.arange(-_PAD, h + _PAD, dtype=np.float64),
        )
        pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
        # The default 5 fixed iterations leave ~1e-2 px error near the corners; iterate to
        # convergence (reprojection error < 1e-8 px).
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xn = cv2.undistortPoints(pts, self.K, self.D, criteria=crit).reshape(
            h + 2 * _PAD, w + 2 * _PAD, 2
        )
        self.norm = xn  # (H + 4, W + 4, 2) normalised image coordinates, float64

    def project(self, points_bench: np.ndarray) -> np.ndarray:
        """``(n, 3)`` bench mm -> ``(n, 2)`` distorted px (the same model as ``calib.project``)."""
        import cv2

        p = np.asarray(points_bench, dtype=np.float64).reshape(-1, 3)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        rvec, _ = cv2.Rodrigues(self.R_bc)
        uv, _ = cv2.projectPoints(
            p.reshape(-1, 1, 3), rvec, self.t_bc.reshape(3, 1), self.K, self.D
        )
        return uv.reshape(-1, 2)

    def depth(self, points_bench: np.ndarray) -> np.ndarray:
        """Camera-frame z of bench points, ``(n,)`` mm."""
        return (np.asarray(points_bench, float).reshape(-1, 3) @ self.R_bc.T + self.t_bc)[:, 2]

    def dirs_pixels(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Ray directions (bench frame, not normalised) of integer pixels, ``(n, 3)``."""
        xn = self.norm[v + _PAD, u + _PAD]
        return self._to_bench(xn[..., 0], xn[..., 1])

    def norm_subpixel(self, u: np.ndarray, v: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Normalised coordinates at integer pixels ``(u, v)`` (n,) plus sub-pixel
        ``offsets`` (k, 2) px, ``(n, k, 2)``: the map's value and central-difference Jacobian
        at the pixel centre (the map is smooth: the linearisation error is < 1e-4 px)."""
        m = self.norm
        iu, iv = np.asarray(u) + _PAD, np.asarray(v) + _PAD
        c = m[iv, iu]
        ju = 0.5 * (m[iv, iu + 1] - m[iv, iu - 1])
        jv = 0.5 * (m[iv + 1, iu] - m[iv - 1, iu])
        return (
            c[:, None, :]
            + offsets[None, :, 0, None] * ju[:, None, :]
            + offsets[None, :, 1, None] * jv[:, None, :]
        )

    def dirs_subpixel(self, u: np.ndarray, v: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Ray directions (bench frame) at integer pixels plus sub-pixel offsets, ``(n, k, 3)``."""
        xn = self.norm_subpixel(u, v, offsets)
        return self._to_bench(xn[..., 0], xn[..., 1])

    def _to_bench(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        R = self.R_bc  # d_bench = R^T (x, y, 1)
        return np.stack(
            [
                R[0, 0] * x + R[1, 0] * y + R[2, 0],
                R[0, 1] * x + R[1, 1] * y + R[2, 1],
                R[0, 2] * x + R[1, 2] * y + R[2, 2],
            ],
            axis=-1,
        )


def _views(rig: BenchRig) -> tuple[_View, _View]:
    c = rig.calib
    left = _View(c.K1, c.D1, rig.bench_R, rig.bench_t, c.image_size)
    right = _View(c.K2, c.D2, c.R @ rig.bench_R, c.R @ rig.bench_t + c.T, c.image_size)
    return left, right


def _rig_key(rig: BenchRig) -> str:
    h = hashlib.sha1()
    c = rig.calib
    for a in (c.K1, c.D1, c.K2, c.D2, c.R, c.T, rig.bench_R, rig.bench_t):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(repr(c.image_size).encode())
    return h.hexdigest()


class _LRU:
    """A tiny least-recently-used cache (static layers are tens of MB each)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.data: OrderedDict[Any, Any] = OrderedDict()

    def get(self, key: Any, make: Any) -> Any:
        if key in self.data:
            self.data.move_to_end(key)
            return self.data[key]
        value = make()
        self.data[key] = value
        while len(self.data) > self.size:
            self.data.popitem(last=False)
        return value


_VIEW_CACHE = _LRU(2)
_TABLE_CACHE = _LRU(2)
_SETUP_CACHE = _LRU(4)


def clear_caches() -> None:
    """Drop the cached ray maps and static layers (frees ~100 MB per rig)."""
    for c in (_VIEW_CACHE, _TABLE_CACHE, _SETUP_CACHE):
        c.data.clear()


# --------------------------------------------------------------------------------------------
# Lighting and materials
# --------------------------------------------------------------------------------------------

_LIGHT_REF = np.array([0.0, 17.5, 0.0])  # the CDM's middle: lamp irradiance is 1 there


def _irradiance(p: np.ndarray, n: np.ndarray, style: RenderStyle) -> np.ndarray:
    """Relative irradiance at surface points ``p`` (n, 3) with unit normals ``n`` (n, 3)."""
    lamp = np.asarray(style.lamp_mm)
    d = lamp - p
    r2 = np.einsum("ij,ij->i", d, d)
    return _irradiance_from(np.einsum("ij,ij->i", d, n) / np.sqrt(r2), r2, style)


def _irradiance_from(cos: np.ndarray, r2: np.ndarray, style: RenderStyle) -> np.ndarray:
    """:func:`_irradiance` from the lamp's incidence cosine and squared distance (mm^2)."""
    dref = np.asarray(style.lamp_mm) - _LIGHT_REF
    rref2 = float(dref @ dref)
    cref = dref[2] / math.sqrt(rref2)
    return style.ambient + (1.0 - style.ambient) * np.maximum(cos, 0.0) * (rref2 / r2) / cref


def _specular(
    p: np.ndarray, n: np.ndarray, cam: np.ndarray, style: RenderStyle, k: float, shininess: float
) -> np.ndarray:
    """Blinn-Phong highlight (relative to ``white_dn``), ``(n,)``."""
    light = np.asarray(style.lamp_mm) - p
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    view = cam - p
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    h = light + view
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    return k * (1.0 - style.ambient) * np.maximum(np.einsum("ij,ij->i", n, h), 0.0) ** shininess


def _value_noise(x: np.ndarray, y: np.ndarray, cell_mm: float, seed: int) -> np.ndarray:
    """Smooth lattice noise in [-1, 1] at bench points, cubic interpolation (cv2.remap)."""
    import cv2

    x0, y0 = float(x.min()) - 4 * cell_mm, float(y.min()) - 4 * cell_mm
    nx = int((x.max() - x0) / cell_mm) + 8
    ny = int((y.max() - y0) / cell_mm) + 8
    rng = np.random.default_rng(np.random.SeedSequence([seed, int(cell_mm * 1000), 0x7AB1E]))
    grid = rng.uniform(-1.0, 1.0, size=(ny, nx)).astype(np.float32)
    mx = ((x - x0) / cell_mm).astype(np.float32)
    my = ((y - y0) / cell_mm).astype(np.float32)
    return cv2.remap(grid, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def _table_albedo(x: np.ndarray, y: np.ndarray, style: RenderStyle) -> np.ndarray:
    """Albedo ``(H, W, 3)`` of the matte paper-covered table at bench points (H, W)."""
    s = style.table_seed
    mottle = (
        0.6 * _value_noise(x, y, 18.0, s)
        + 0.3 * _value_noise(x, y, 6.0, s)
        + 0.1 * _value_noise(x, y, 2.5, s)
    )
    # Paper grain: elongated fibres (anisotropic cells), kept faint so it reads as texture
    # without adding much entropy to the PNGs.
    grain = _value_noise(x * 0.35, y * 1.5, 0.5, s + 1)
    rel = 1.0 + style.table_texture * mottle + style.table_grain * grain
    return rel[..., None] * np.asarray(style.table_bgr, np.float32)


def _vignetting(view: _View, style: RenderStyle) -> np.ndarray:
    """Relative brightness ``(H, W)``: radial fall-off about the principal point."""
    w, h = view.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    cx, cy = view.K[0, 2], view.K[1, 2]
    r2 = ((u - cx) ** 2 + (v - cy) ** 2) / float(max(cx, w - cx) ** 2 + max(cy, h - cy) ** 2)
    return (1.0 - style.vignetting * r2 * (0.7 + 0.3 * r2)).astype(np.float32)


def _table_z(style: RenderStyle) -> float:
    return -TUBE_AXIS_HEIGHT_MM


def _ray_plane_z(view: _View, d: np.ndarray, z: float) -> np.ndarray:
    """Intersections of rays from the optical centre with the plane ``z`` (bench), ``(n, 3)``."""
    lam = (z - view.centre[2]) / d[..., 2]
    return view.centre + lam[..., None] * d


@dataclass
class _Table:
    """Static table layer of one camera: unvignetted radiance, vignetting, and where each
    pixel's ray meets the table plane."""

    radiance: np.ndarray  # (H, W, 3) float32 DN
    vignette: np.ndarray  # (H, W) float32
    xy: np.ndarray  # (H, W, 2) float32 bench mm on the table plane
    gray: np.ndarray  # (H, W) float32 DN, luma of ``radiance`` (calibration images)
    _planes: dict[float, tuple[np.ndarray, np.ndarray]] = dataclasses.field(default_factory=dict)

    def planes(
        self, view: _View, z_axis: float, style: RenderStyle
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel bench points ``(H, W, 2)`` for the tube: where the ray crosses the
        tube's upper half (band test and nearest axis point are taken there; rays are within
        ~15 deg of vertical), and the table point moved toward the lamp up to the axis height
        (the cast-shadow lookup). Static per camera, so cached."""
        key = round(float(z_axis), 6)
        if key not in self._planes:
            tz = _table_z(style)
            zq = z_axis + 0.35 * style.tube_diameter_mm
            k = (zq - view.centre[2]) / (tz - view.centre[2])
            c = view.centre[:2].astype(np.float32)
            qxy = c + np.float32(k) * (self.xy - c)
            lamp = np.asarray(style.lamp_mm)
            lift = np.float32((z_axis - tz) / (lamp[2] - tz))
            cxy = self.xy + (lamp[:2].astype(np.float32) - self.xy) * lift
            self._planes[key] = (qxy.astype(np.float32), cxy.astype(np.float32))
        return self._planes[key]


def _make_table(view: _View, style: RenderStyle) -> _Table:
    w, h = view.size
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = view.dirs_pixels(u, v)
    p = _ray_plane_z(view, d, _table_z(style))
    albedo = _table_albedo(p[..., 0], p[..., 1], style)
    up = np.zeros_like(p.reshape(-1, 3))
    up[:, 2] = 1.0
    e = _irradiance(p.reshape(-1, 3), up, style).reshape(h, w, 1).astype(np.float32)
    rad = (style.white_dn * albedo * e).astype(np.float32)
    # float32 is ample for shading and band selection (1e-5 mm at 100 mm).
    return _Table(
        radiance=rad,
        vignette=_vignetting(view, style),
        xy=p[..., :2].astype(np.float32),
        gray=(rad @ _GRAY.astype(np.float32)).astype(np.float32),
    )


# --------------------------------------------------------------------------------------------
# The tube
# --------------------------------------------------------------------------------------------

_AXIS_STEP_MM = 0.1  # dense axis sampling; anchored at s = 0 so the shaft samples never move
_FIELD_RES_MM = 0.125  # bench-plane raster of the axis-distance field (shadows, tube band)


@dataclass
class _Axis:
    """The tube axis resampled at fine, uniform arc-length steps (``s = s0 + k * step``)."""

    p: np.ndarray  # (K, 3) mm
    t: np.ndarray  # (K, 3) unit tangents
    s: np.ndarray  # (K,) arc length, mm (0 at the first centreline point, < 0 on the shaft)
    s_tip: float


def _unit(v: Any) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def _make_axis(centreline: np.ndarray, style: RenderStyle) -> _Axis:
    """Axis of the CDM plus the rigid shaft behind its base (along ``style.shaft_direction``)."""
    c = centreline
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    c = c[np.concatenate([[True], seg > 1e-9])]
    if c.shape[0] < 2:
        raise InputError("Scene.centreline has fewer than 2 distinct points")
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    t0 = -_unit(style.shaft_direction)
    k0 = int(math.floor(style.base_extension_mm / _AXIS_STEP_MM))
    sq = np.arange(-k0, int(math.floor(s[-1] / _AXIS_STEP_MM)) + 1) * _AXIS_STEP_MM
    if s[-1] - sq[-1] > 1e-9:
        sq = np.append(sq, s[-1])
    inside = sq >= 0
    p = np.empty((len(sq), 3))
    for k in range(3):
        p[inside, k] = np.interp(sq[inside], s, c[:, k])
    p[~inside] = c[0] + sq[~inside, None] * t0
    t = np.gradient(p, sq, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    t[~inside] = t0
    return _Axis(p=p, t=t, s=sq, s_tip=float(s[-1]))


def _shaft_axis(c0: np.ndarray, style: RenderStyle) -> _Axis:
    """The rigid shaft alone, sampled exactly as :func:`_make_axis` samples it."""
    t0 = -_unit(style.shaft_direction)
    k0 = int(math.floor(style.base_extension_mm / _AXIS_STEP_MM))
    s = np.arange(-k0, 6) * _AXIS_STEP_MM  # ends 0.5 mm past the base
    p = c0 + s[:, None] * t0
    return _Axis(p=p, t=np.broadcast_to(t0, p.shape).copy(), s=s, s_tip=float(s[-1]))


def _distance_field(axis: _Axis, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (mm) from the axis, in the bench plane, on a raster covering ``lo..hi`` (mm).

    Exact Euclidean distance transform of the rasterised axis (``cv2.DIST_MASK_PRECISE``,
    Felzenszwalb & Huttenlocher 2012); the raster is aligned to a global lattice so the same
    axis gives the same field whatever window is asked for. Returns ``(field, origin_xy)``.
    """
    import cv2

    res = _FIELD_RES_MM
    i0 = np.floor(lo / res).astype(int) - 2
    i1 = np.ceil(hi / res).astype(int) + 2
    nx, ny = int(i1[0] - i0[0] + 1), int(i1[1] - i0[1] + 1)
    mask = np.full((ny, nx), 255, np.uint8)
    pts = np.round((axis.p[:, :2] / res - i0) * 16).astype(np.int64)
    ok = (np.abs(pts) < 2**30).all(axis=1)
    cv2.polylines(mask, [pts[ok].astype(np.int32).reshape(-1, 1, 2)], False, 0, 1, cv2.LINE_8, 4)
    field = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * np.float32(res)
    return field, i0 * res


def _sample_field(field: np.ndarray, origin: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a bench-plane raster at points ``xy`` (..., 2) mm."""
    import cv2

    shape = xy.shape[:-1]
    flat = xy.reshape(1, -1, 2)
    mx = ((flat[..., 0] - origin[0]) / _FIELD_RES_MM).astype(np.float32)
    my = ((flat[..., 1] - origin[1]) / _FIELD_RES_MM).astype(np.float32)
    out = np.empty(mx.shape, np.float32)
    # remap takes at most 32767 columns: chunk long point lists.
    step = 32000
    for a in range(0, mx.shape[1], step):
        out[:, a : a + step] = cv2.remap(
            field,
            mx[:, a : a + step],
            my[:, a : a + step],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return out.reshape(shape)


def _nearest_axis(axis: _Axis, q: np.ndarray) -> np.ndarray:
    """Index of the axis sample nearest to bench points ``q`` (n, 2) (in the plane).

    Coarse search over samples 2 mm apart near the points, then projections onto the local
    tangent; the axis's radius of curvature (> 10 mm) makes that converge to the sample grid.
    """
    stride = max(int(round(2.0 / _AXIS_STEP_MM)), 1)
    coarse = np.arange(0, len(axis.s), stride)
    pc = axis.p[coarse, :2]
    lo, hi = q.min(axis=0) - 6.0, q.max(axis=0) + 6.0
    near = ((pc >= lo) & (pc <= hi)).all(axis=1)
    if near.any():
        coarse, pc = coarse[near], pc[near]
    import cv2

    _, nn = cv2.batchDistance(q.astype(np.float32), pc.astype(np.float32), cv2.CV_32F, K=1)
    j = coarse[nn.ravel()]
    last = len(axis.s) - 1
    for _ in range(3):
        ds = np.einsum("ij,ij->i", q - axis.p[j, :2], axis.t[j, :2])
        j = np.clip(j + np.round(ds / _AXIS_STEP_MM).astype(np.intp), 0, last)
    return j


def _tube_layer(
    view: _View, table: _Table, roi: tuple[int, int, int, int], axis: _Axis, style: RenderStyle
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], dict[str, np.ndarray]]:
    """The tube within ``roi`` = (x0, y0, x1, y1) of one camera.

    Returns ``(shade, (iy, ix), surf)``: the table's shadow factor ``(h, w)`` (ambient
    occlusion beside the tube and the lamp's cast shadow), the ROI pixels the tube may cover,
    and for those pixels ``alpha`` (coverage), ``rgb`` (radiance, DN) and ``z`` (hit height).
    """
    x0, y0, x1, y1 = roi
    r = 0.5 * style.tube_diameter_mm
    z_axis = float(np.mean(axis.p[:, 2]))
    txy = table.xy[y0:y1, x0:x1]
    qfull, cfull = table.planes(view, z_axis, style)
    qxy, cxy = qfull[y0:y1, x0:x1], cfull[y0:y1, x0:x1]
    # The maps from pixels to these planes are monotone, so their extremes lie on the border.
    rim = np.concatenate(
        [a[[0, -1]].reshape(-1, 2) for a in (txy, qxy, cxy)]
        + [a[:, [0, -1]].reshape(-1, 2) for a in (txy, qxy, cxy)]
    )
    lo, hi = rim.min(axis=0) - 1.0, rim.max(axis=0) + 1.0
    field, origin = _distance_field(axis, lo, hi)
    d_ao = _sample_field(field, origin, txy)
    d_cast = _sample_field(field, origin, cxy)
    # Occlusion truncated at 3 widths so it ends inside a frame's region of interest.
    e3 = math.exp(-3.0)
    ao = np.clip((np.exp(-np.maximum(d_ao - r, 0.0) / style.shadow_width_mm) - e3) / (1 - e3), 0, 1)
    cast = np.clip(r + 0.5 - d_cast, 0.0, 1.0) * (1.0 - style.ambient)
    shade = (1.0 - style.shadow_strength * np.maximum(ao, cast)).astype(np.float32)

    # Margin: the raster's distance error (< 0.1 mm) plus the anti-aliasing ramp (~ a pixel).
    band = _sample_field(field, origin, qxy) < r + 0.1 + 1.5 * view.centre[2] / view.f
    iy, ix = np.nonzero(band)
    if iy.size == 0:
        return shade, (iy, ix), {}
    u, v = ix + x0, iy + y0
    o = view.centre
    d = view.dirs_pixels(u, v)
    j = _nearest_axis(axis, qxy[iy, ix])
    c, t = axis.p[j], axis.t[j]
    # Ray against the local straight cylinder (exact for a locally straight tube).
    w = o - c
    dt = np.einsum("ij,ij->i", d, t)
    wt = np.einsum("ij,ij->i", w, t)
    dp = d - dt[:, None] * t
    wp = w - wt[:, None] * t
    a = np.einsum("ij,ij->i", dp, dp)
    b = np.einsum("ij,ij->i", wp, dp)
    ww = np.einsum("ij,ij->i", wp, wp)
    dist2 = np.maximum(ww - b * b / a, 0.0)  # squared distance of the ray from the axis line
    dist = np.sqrt(dist2)
    lam = (-b - np.sqrt(np.maximum(r * r - dist2, 0.0) * a)) / a
    x = o + lam[:, None] * d
    rel = x - c
    along = np.einsum("ij,ij->i", rel, t)
    s_hit = axis.s[j] + along
    nrm = rel - along[:, None] * t
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    fp = lam * np.linalg.norm(d, axis=1) / view.f  # pixel footprint at the hit, mm
    alpha = np.clip((r - dist) / fp + 0.5, 0.0, 1.0)
    alpha *= np.clip((axis.s_tip - s_hit) / fp + 0.5, 0.0, 1.0)
    alpha *= np.clip((s_hit - axis.s[0]) / fp + 0.5, 0.0, 1.0)

    e = _irradiance(x, nrm, style)
    spec = _specular(x, nrm, o, style, style.tube_specular, style.tube_shininess)
    albedo = np.where((s_hit < 0)[:, None], np.asarray(style.shaft_bgr), np.asarray(style.tube_bgr))
    # Notch slits: cut from both sides of the bending plane, leaving the top flexure intact;
    # seen from above they are faint dark slits on the tube's flanks.
    notch = _notch_profile(s_hit, style) * np.clip((np.abs(_lateral(nrm, t)) - 0.62) / 0.1, 0, 1)
    albedo = albedo * (1.0 - style.notch_darkness * notch)[:, None]
    rgb = style.white_dn * (albedo * e[:, None] + (spec * (1.0 - notch))[:, None])
    return shade, (iy, ix), {"alpha": alpha, "rgb": rgb, "z": x[:, 2]}


def _lateral(nrm: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Component of the normal along the in-plane side direction (t x z)."""
    side = np.stack([t[:, 1], -t[:, 0], np.zeros(len(t))], axis=1)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    return np.einsum("ij,ij->i", nrm, side)


def _notch_profile(s: np.ndarray, style: RenderStyle) -> np.ndarray:
    """1 on a notch slit, 0 between (slits equally spaced over the CDM's length)."""
    n = style.notch_count
    if n <= 0:
        return np.zeros_like(s)
    pitch = style.cdm_length_mm / n
    k = np.clip(np.round(s / pitch - 0.5), 0, n - 1)
    centre = (k + 0.5) * pitch
    half = 0.5 * style.notch_width_mm
    inside = (s >= 0) & (s <= style.cdm_length_mm)
    return np.where(inside, np.clip((half - np.abs(s - centre)) / 0.05 + 0.5, 0.0, 1.0), 0.0)


def _draw_tube(
    view: _View,
    table: _Table,
    img: np.ndarray,
    zmap: np.ndarray,
    axis: _Axis,
    style: RenderStyle,
    roi: tuple[int, int, int, int],
) -> None:
    """Composite the tube and its table shadow into ``img``/``zmap`` (both cover ``roi``)."""
    shade, (iy, ix), surf = _tube_layer(view, table, roi, axis, style)
    img *= shade[..., None]
    if iy.size == 0:
        return
    a = surf["alpha"][:, None].astype(np.float32)
    img[iy, ix] = img[iy, ix] * (1 - a) + surf["rgb"].astype(np.float32) * a
    cov = surf["alpha"] > 0.5
    zmap[iy[cov], ix[cov]] = surf["z"][cov]


# --------------------------------------------------------------------------------------------
# The obstacle and the static setup
# --------------------------------------------------------------------------------------------


@dataclass
class _Obstacle:
    """Static obstacle layer of one camera over its bounding box ``[y0:y1, x0:x1]``."""

    x0: int
    y0: int
    x1: int
    y1: int
    alpha: np.ndarray  # (h, w) coverage
    rgb: np.ndarray  # (h, w, 3) radiance, DN
    z: np.ndarray  # (h, w) mean hit height, mm


def _ray_obstacle(
    o: np.ndarray, d: np.ndarray, cxy: np.ndarray, radius: float, z0: float, z1: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of rays ``o + lam d`` (from above) on a vertical closed cylinder.

    Returns ``(hit (n,) bool, point (n, 3), normal (n, 3))``.
    """
    n = d.shape[0]
    lam_top = (z1 - o[2]) / d[:, 2]
    p_top = o + lam_top[:, None] * d
    on_top = np.hypot(p_top[:, 0] - cxy[0], p_top[:, 1] - cxy[1]) <= radius
    wx, wy = o[0] - cxy[0], o[1] - cxy[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = wx * d[:, 0] + wy * d[:, 1]
    c = wx * wx + wy * wy - radius * radius
    disc = b * b - a * c
    lam_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-30)
    p_side = o + lam_side[:, None] * d
    on_side = (disc >= 0) & (p_side[:, 2] <= z1) & (p_side[:, 2] >= z0) & ~on_top
    point = np.where(on_top[:, None], p_top, p_side)
    normal = np.zeros((n, 3))
    normal[on_top, 2] = 1.0
    normal[on_side, 0] = (p_side[on_side, 0] - cxy[0]) / radius
    normal[on_side, 1] = (p_side[on_side, 1] - cxy[1]) / radius
    return on_top | on_side, point, normal


def _make_obstacle(
    view: _View, cxy: np.ndarray, radius: float, style: RenderStyle
) -> _Obstacle | None:
    z0 = _table_z(style)
    z1 = z0 + style.obstacle_height_mm
    ang = np.linspace(0, 2 * np.pi, 73)
    ring = np.stack([cxy[0] + radius * np.cos(ang), cxy[1] + radius * np.sin(ang)], axis=1)
    pts = np.concatenate([np.c_[ring, np.full(len(ring), z0)], np.c_[ring, np.full(len(ring), z1)]])
    uv = view.project(pts)
    w, h = view.size
    x0 = max(int(np.floor(uv[:, 0].min())) - 3, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + 4, w)
    y0 = max(int(np.floor(uv[:, 1].min())) - 3, 0)
    y1 = min(int(np.ceil(uv[:, 1].max())) + 4, h)
    if x1 <= x0 or y1 <= y0:
        return None
    lat = _lattice(style.supersamples)
    ns = len(lat)
    vv, uu = np.mgrid[y0:y1, x0:x1]
    d = view.dirs_subpixel(uu.ravel(), vv.ravel(), lat).reshape(-1, 3)
    hit, p, nrm = _ray_obstacle(view.centre, d, cxy, radius, z0, z1)
    rad = np.zeros((len(d), 3))
    if hit.any():
        e = _irradiance(p[hit], nrm[hit], style)
        spec = _specular(p[hit], nrm[hit], view.centre, style, 0.08, 6.0)
        rad[hit] = style.white_dn * (np.asarray(style.obstacle_bgr) * e[:, None] + spec[:, None])
    hit_r = hit.reshape(-1, ns)
    cnt = hit_r.sum(axis=1)
    alpha = (cnt / ns).reshape(y1 - y0, x1 - x0)
    rgb = (rad.reshape(-1, ns, 3).sum(axis=1) / np.maximum(cnt, 1)[:, None]).reshape(
        y1 - y0, x1 - x0, 3
    )
    zz = np.where(hit, p[:, 2], 0.0).reshape(-1, ns).sum(axis=1) / np.maximum(cnt, 1)
    return _Obstacle(
        x0,
        y0,
        x1,
        y1,
        alpha.astype(np.float32),
        rgb.astype(np.float32),
        zz.reshape(y1 - y0, x1 - x0).astype(np.float32),
    )


def _obstacle_shadow(
    table: _Table, cxy: np.ndarray, radius: float, style: RenderStyle
) -> np.ndarray:
    """Table shadow factor ``(H, W)`` around the obstacle: contact occlusion + cast shadow."""
    import cv2

    p = table.xy
    tz = _table_z(style)
    rho = np.hypot(p[..., 0] - cxy[0], p[..., 1] - cxy[1])
    ao = np.exp(-np.maximum(rho - radius, 0.0) / (2.0 * style.shadow_width_mm))
    lamp = np.asarray(style.lamp_mm)
    # A table point is in the cast shadow when its ray to the lamp crosses the cylinder below
    # the top: the closest horizontal approach of that ray's 2-D trace to the axis decides.
    k = style.obstacle_height_mm / (lamp[2] - tz)
    px, py = p[..., 0] - cxy[0], p[..., 1] - cxy[1]
    sx, sy = k * (lamp[0] - p[..., 0]), k * (lamp[1] - p[..., 1])
    tt = np.clip(-(px * sx + py * sy) / np.maximum(sx * sx + sy * sy, 1e-12), 0.0, 1.0)
    cast = (np.hypot(px + tt * sx, py + tt * sy) <= radius).astype(np.float32)
    cast = cv2.GaussianBlur(cast, (0, 0), 3.0) * (1.0 - style.ambient)  # the lamp's penumbra
    return (1.0 - style.shadow_strength * np.maximum(ao, cast)).astype(np.float32)


@dataclass
class _Setup:
    """Static layers of one camera for one rig, style, obstacle and base position."""

    base: np.ndarray  # (H, W, 3) unvignetted table radiance with the obstacle's shadow
    table: _Table
    obstacle: _Obstacle | None
    background: np.ndarray  # (H, W, 3) vignetted, blurred full static frame
    sigma: np.ndarray  # (H, W, 3) its noise rms, DN


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)


def _blur_radius(sigma: float) -> int:
    # cv2.GaussianBlur's kernel for (0, 0) and float images: ksize = 2 * round(4 sigma) + 1.
    return int(round(4.0 * sigma)) + 1


def _make_setup(
    view: _View,
    table: _Table,
    obst: tuple[float, float, float] | None,
    base_xyz: tuple[float, ...],
    style: RenderStyle,
) -> _Setup:
    base = table.radiance.copy()
    obstacle = None
    if obst is not None:
        cxy = np.array(obst[:2])
        base *= _obstacle_shadow(table, cxy, obst[2], style)[..., None]
        obstacle = _make_obstacle(view, cxy, obst[2], style)
    full = base.copy()
    zmap = np.full(full.shape[:2], _table_z(style), np.float32)
    # The rigid shaft behind the base never moves: bake it (and its shadow) in. Its end at
    # the base is always covered by a frame's re-rendered region of interest.
    if style.base_extension_mm > 0:
        w, h = view.size
        _draw_tube(
            view, table, full, zmap, _shaft_axis(np.array(base_xyz), style), style, (0, 0, w, h)
        )
    if obstacle is not None:
        _composite_obstacle(full, zmap, obstacle, 0, 0)
    full *= table.vignette[..., None]
    background = _blur(full, style.blur_sigma_px)
    return _Setup(
        base=base,
        table=table,
        obstacle=obstacle,
        background=background,
        sigma=_noise_sigma(background, style),
    )


def _composite_obstacle(img: np.ndarray, zmap: np.ndarray, ob: _Obstacle, ox: int, oy: int) -> None:
    """Draw the obstacle over ``img`` (whose top-left pixel is image pixel (ox, oy)) wherever
    it is nearer the camera than what is there (along a descending ray, the higher hit)."""
    h, w = img.shape[:2]
    x0, y0 = max(ob.x0, ox), max(ob.y0, oy)
    x1, y1 = min(ob.x1, ox + w), min(ob.y1, oy + h)
    if x1 <= x0 or y1 <= y0:
        return
    sl_img = (slice(y0 - oy, y1 - oy), slice(x0 - ox, x1 - ox))
    sl_ob = (slice(y0 - ob.y0, y1 - ob.y0), slice(x0 - ob.x0, x1 - ob.x0))
    front = ob.z[sl_ob] > zmap[sl_img]
    a = (ob.alpha[sl_ob] * front)[..., None]
    img[sl_img] = img[sl_img] * (1 - a) + ob.rgb[sl_ob] * a
    zmap[sl_img] = np.where(a[..., 0] > 0.5, ob.z[sl_ob], zmap[sl_img])


# --------------------------------------------------------------------------------------------
# Small planar features: marker dots and distractors (supersampled)
# --------------------------------------------------------------------------------------------


@dataclass
class _Flat:
    """A small flat feature lying in a horizontal plane: an inside-test in local coordinates."""

    centre: np.ndarray  # (3,) bench mm; the plane is z = centre[2]
    kind: str  # "disc" | "ring" | "bar"
    size: tuple[float, float]  # disc: (radius, 0); ring: (r_out, r_in); bar: (half_len, half_wid)
    angle: float  # rotation of the local x axis, rad
    radiance: np.ndarray  # (3,) DN, constant over the feature (a tiny matte patch)

    def extent(self) -> float:
        return float(self.size[0])

    def inside(self, p: np.ndarray) -> np.ndarray:
        dx, dy = p[:, 0] - self.centre[0], p[:, 1] - self.centre[1]
        if self.kind == "disc":
            return dx * dx + dy * dy <= self.size[0] ** 2
        if self.kind == "ring":
            r2 = dx * dx + dy * dy
            return (r2 <= self.size[0] ** 2) & (r2 >= self.size[1] ** 2)
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        lx, ly = ca * dx + sa * dy, -sa * dx + ca * dy
        return (np.abs(lx) <= self.size[0]) & (np.abs(ly) <= self.size[1])


def _draw_flats(
    view: _View,
    img: np.ndarray,
    zmap: np.ndarray,
    flats: list[_Flat],
    roi: tuple[int, int, int, int],
    style: RenderStyle,
) -> None:
    """Supersample the features over local patches and composite them (coverage-weighted).

    All patches get the same size (that of the largest feature) so the sub-pixel rays of every
    feature are traced in one vectorised batch.
    """
    if not flats:
        return
    x0, y0, x1, y1 = roi
    lat = _lattice(style.supersamples)
    ns = len(lat)
    centres = np.array([f.centre for f in flats])
    uvc = view.project(centres)
    depth = view.depth(centres)
    # The feature's image radius (+5 % for perspective) plus half a pixel diagonal.
    half = int(
        math.ceil(
            max(f.extent() * view.f / z for f, z in zip(flats, depth, strict=True)) * 1.05 + 0.75
        )
    )
    side = 2 * half + 1
    pu0 = np.round(uvc[:, 0]).astype(int) - half
    pv0 = np.round(uvc[:, 1]).astype(int) - half
    w, h = view.size
    gv, gu = np.mgrid[0:side, 0:side]
    # Patches are traced with clamped pixel indices; the part off the image is dropped below.
    us = np.clip(pu0[:, None, None] + gu[None], -1, w).ravel()
    vs = np.clip(pv0[:, None, None] + gv[None], -1, h).ravel()
    d = view.dirs_subpixel(us, vs, lat).reshape(-1, 3)
    zf = np.repeat(centres[:, 2], side * side * ns)
    lam = (zf - view.centre[2]) / d[:, 2]
    p = view.centre + lam[:, None] * d
    per = side * side * ns
    for k, f in enumerate(flats):
        cov = f.inside(p[k * per : (k + 1) * per]).reshape(side, side, ns).mean(axis=2)
        # Clip the patch to the region of interest.
        ua, va = pu0[k], pv0[k]
        ca, cb = max(x0 - ua, 0), min(x1 - ua, side)
        ra, rb = max(y0 - va, 0), min(y1 - va, side)
        if ca >= cb or ra >= rb:
            continue
        cov = cov[ra:rb, ca:cb]
        sl = (slice(va + ra - y0, va + rb - y0), slice(ua + ca - x0, ua + cb - x0))
        a = cov[..., None].astype(np.float32)
        img[sl] = img[sl] * (1 - a) + f.radiance.astype(np.float32) * a
        zmap[sl] = np.where(cov > 0.5, np.float32(f.centre[2]), zmap[sl])


# --------------------------------------------------------------------------------------------
# Occlusion (exact, analytic) and hard cases
# --------------------------------------------------------------------------------------------


@dataclass
class _Probe:
    """A straight instrument: a capsule from ``tip`` to ``end`` of radius ``radius`` (mm)."""

    tip: np.ndarray
    end: np.ndarray
    radius: float


def _seg_seg_dist(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Distance between segments ``p0 p1`` (n, 3) and ``q0 q1`` (3,), ``(n,)`` mm.

    Closed form of Eberly ("Distance between two line segments", Geometric Tools, 2018):
    minimise over the unit square, clamping one parameter and re-solving the other.
    """
    d1 = p1 - p0
    d2 = (q1 - q0)[None, :]
    r = p0 - q0
    a = np.einsum("ij,ij->i", d1, d1)
    e = float(d2[0] @ d2[0])
    f = r @ d2[0]
    c = np.einsum("ij,ij->i", d1, r)
    b = d1 @ d2[0]
    den = a * e - b * b
    s = np.where(den > 1e-12, np.clip((b * f - c * e) / np.where(den > 1e-12, den, 1.0), 0, 1), 0.0)
    t = (b * s + f) / e
    t_c = np.clip(t, 0, 1)
    s = np.where(t != t_c, np.clip((t_c * b - c) / a, 0, 1), s)
    diff = p0 + s[:, None] * d1 - (q0 + t_c[:, None] * d2)
    return np.linalg.norm(diff, axis=1)


def _segment_hits_obstacle(
    m: np.ndarray, cam: np.ndarray, cxy: np.ndarray, radius: float, z0: float, z1: float
) -> np.ndarray:
    """Does the segment from points ``m`` (n, 3) to ``cam`` (3,) pass through the closed
    vertical cylinder? Exact: the horizontal distance along the segment is minimised over
    the part of it that lies within the cylinder's height."""
    d = cam - m
    lo = np.zeros(len(m))
    hi = np.ones(len(m))
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        la = (z0 - m[:, 2]) / dz
        lb = (z1 - m[:, 2]) / dz
    lmin, lmax = np.minimum(la, lb), np.maximum(la, lb)
    flat = np.abs(dz) < 1e-12
    lo = np.where(flat, lo, np.maximum(lo, lmin))
    hi = np.where(flat, hi, np.minimum(hi, lmax))
    in_height = np.where(flat, (m[:, 2] >= z0) & (m[:, 2] <= z1), lo <= hi)
    wx, wy = m[:, 0] - cxy[0], m[:, 1] - cxy[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    lam = np.clip(-(wx * d[:, 0] + wy * d[:, 1]) / np.maximum(a, 1e-30), lo, hi)
    dist = np.hypot(wx + lam * d[:, 0], wy + lam * d[:, 1])
    return in_height & (dist < radius)


def _visible(
    view: _View,
    markers: np.ndarray,
    cxy: np.ndarray | None,
    radius: float,
    probe: _Probe | None,
    style: RenderStyle,
) -> np.ndarray:
    """Geometric visibility of marker centres: inside the image and not occluded, ``(N,)``."""
    w, h = view.size
    uv = view.project(markers)
    vis = (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    vis &= view.depth(markers) > 0
    cam = np.broadcast_to(view.centre, markers.shape)
    if cxy is not None:
        z0 = _table_z(style)
        vis &= ~_segment_hits_obstacle(
            markers, view.centre, cxy, radius, z0, z0 + style.obstacle_height_mm
        )
    if probe is not None:
        vis &= _seg_seg_dist(markers, cam, probe.tip, probe.end) > probe.radius
    return vis


def _draw_probe(
    view: _View,
    img: np.ndarray,
    zmap: np.ndarray,
    probe: _Probe,
    roi: tuple[int, int, int, int],
    style: RenderStyle,
) -> None:
    """Ray-cast the capsule at the pixels near its projection and composite it on top."""
    import cv2

    x0, y0, x1, y1 = roi
    n = 64
    pts = probe.tip + np.linspace(0, 1, n)[:, None] * (probe.end - probe.tip)
    uv = view.project(pts)
    depth = float(view.depth(probe.tip[None])[0])
    half = probe.radius * view.f / depth + 3
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    poly = np.round((uv - [x0, y0]) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(mask, [poly], False, 1, thickness=int(2 * math.ceil(half) + 1), shift=4)
    vv, uu = np.nonzero(mask)
    if uu.size == 0:
        return
    u, v = uu + x0, vv + y0
    o = view.centre
    d = view.dirs_pixels(u, v)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    far = o + dn * 2000.0
    dist = _seg_seg_dist(np.broadcast_to(o, d.shape).copy(), far, probe.tip, probe.end)
    ax = probe.end - probe.tip
    L = float(np.linalg.norm(ax))
    ax /= L
    # Hit point and normal: nearest point of the capsule's core segment to the ray, pushed
    # out by the radius along the ray's closest-approach direction (exact for the cylinder
    # part up to the grazing rim, which only shades).
    w0 = o - probe.tip
    b = dn @ ax
    dd = w0 @ ax
    e = dn @ w0
    den = np.maximum(1 - b * b, 1e-12)
    tq = np.clip((dd - b * e) / den, 0, L)
    core = probe.tip + tq[:, None] * ax
    lam = np.einsum("ij,ij->i", core - o, dn)
    closest = o + lam[:, None] * dn
    off = closest - core
    on = np.linalg.norm(off, axis=1)
    back = np.sqrt(np.maximum(probe.radius**2 - on**2, 0.0))
    x = closest - back[:, None] * dn
    nrm = x - core
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    fp = lam / view.f
    alpha = np.clip((probe.radius - dist) / fp + 0.5, 0, 1)
    e_ = _irradiance(x, nrm, style)
    spec = _specular(x, nrm, o, style, 0.6, 30.0)
    rgb = style.white_dn * (np.asarray(style.probe_bgr) * e_[:, None] + spec[:, None])
    iy, ix = vv, uu
    a = alpha[:, None]
    img[iy, ix] = img[iy, ix] * (1 - a) + rgb * a
    zmap[iy[alpha > 0.5], ix[alpha > 0.5]] = x[alpha > 0.5, 2]


def _choose_probe(
    views: tuple[_View, _View],
    markers: np.ndarray,
    k: int,
    which: int,
    axis: _Axis,
    cxy: np.ndarray | None,
    radius: float,
    style: RenderStyle,
    rng: np.random.Generator,
) -> _Probe | None:
    """An instrument tip that hides marker ``k`` (0-based) in view ``which`` only, leaving
    every other marker's visibility unchanged; None if no candidate direction works."""
    m = markers[k]
    cam = views[which].centre
    up = (cam - m) / np.linalg.norm(cam - m)
    h = style.probe_height_mm
    tip = m + up * (h / max(up[2], 1e-3))
    j = int(np.argmin(np.linalg.norm(axis.p - m, axis=1)))
    t = axis.t[j]
    side = np.array([t[1], -t[0], 0.0])
    side /= max(np.linalg.norm(side), 1e-12)
    r = 0.5 * style.probe_diameter_mm
    base_vis = [_visible(vw, markers, cxy, radius, None, style) for vw in views]
    start = int(rng.integers(0, 12))
    for i in range(12):
        az = 2 * np.pi * ((start + i) % 12) / 12
        horiz = math.cos(az) * side + math.sin(az) * t
        horiz = np.array([horiz[0], horiz[1], 0.0])
        dirn = horiz * math.cos(math.radians(35)) + np.array([0, 0, math.sin(math.radians(35))])
        probe = _Probe(tip=tip, end=tip + dirn * 150.0, radius=r)
        vis = [_visible(vw, markers, cxy, radius, probe, style) for vw in views]
        changed = [np.flatnonzero(vis[c] != base_vis[c]) for c in range(2)]
        if list(changed[which]) == [k] and changed[1 - which].size == 0:
            return probe
    return None


def _glare_spot(
    view: _View,
    marker: np.ndarray,
    tangent: np.ndarray,
    style: RenderStyle,
    rng: np.random.Generator,
    shape: tuple[int, int],
) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Additive specular glint (DN) over a marker: an elongated Gaussian along the tube."""
    offset = (rng.uniform(-0.5, 0.5) * tangent + np.array([0, 0, 0])) * style.marker_diameter_mm
    pts = np.array([marker + offset, marker + offset + tangent * style.glare_length_mm])
    uv = view.project(pts)
    c = uv[0]
    along = uv[1] - uv[0]
    sa = float(np.linalg.norm(along))
    ea = along / max(sa, 1e-9)
    sw = sa * style.glare_width_mm / style.glare_length_mm
    half = int(math.ceil(4 * 2.5 * max(sa, sw))) + 2  # 4 sigma of the halo
    w, h = shape
    x0, x1 = max(int(c[0]) - half, 0), min(int(c[0]) + half + 1, w)
    y0, y1 = max(int(c[1]) - half, 0), min(int(c[1]) + half + 1, h)
    vv, uu = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    du, dv = uu - c[0], vv - c[1]
    pa = du * ea[0] + dv * ea[1]
    pw = -du * ea[1] + dv * ea[0]
    g = np.exp(-0.5 * ((pa / sa) ** 2 + (pw / sw) ** 2))
    halo = 0.15 * np.exp(-0.5 * ((pa / (2.5 * sa)) ** 2 + (pw / (2.5 * sw)) ** 2))
    spot = (style.glare_peak * style.white_dn * (g + halo)).astype(np.float32)
    return spot, (x0, y0, x1, y1)


def _place_distractor(
    views: tuple[_View, _View],
    axis: _Axis,
    cxy: np.ndarray | None,
    radius: float,
    style: RenderStyle,
    rng: np.random.Generator,
) -> _Flat | None:
    """A red object on the table, away from the CDM and the obstacle, seen by both cameras."""
    z = _table_z(style) + 0.4  # a thin piece of red plastic
    kind = ("disc", "ring", "bar")[int(rng.integers(0, 3))]
    if kind == "disc":
        size = (rng.uniform(1.0, 1.6), 0.0)
    elif kind == "ring":
        ro = rng.uniform(1.3, 1.9)
        size = (ro, ro - rng.uniform(0.45, 0.7))
    else:
        size = (rng.uniform(2.0, 3.5), rng.uniform(0.35, 0.6))
    angle = float(rng.uniform(0, np.pi))
    r_tube = 0.5 * style.tube_diameter_mm
    w, h = views[0].size
    lo, hi = axis.p[:, :2].min(axis=0) - 40.0, axis.p[:, :2].max(axis=0) + 40.0
    for _ in range(500):
        xy = rng.uniform(lo, hi)
        j = _nearest_axis(axis, xy[None])[0]
        if np.hypot(*(xy - axis.p[j, :2])) < r_tube + 6.0:
            continue
        if cxy is not None and np.hypot(*(xy - cxy)) < radius + 6.0:
            continue
        centre = np.array([xy[0], xy[1], z])
        ok = True
        for vw in views:
            uv = vw.project(centre[None])[0]
            if not (30 <= uv[0] <= w - 31 and 30 <= uv[1] <= h - 31):
                ok = False
        if ok:
            up = np.array([[0.0, 0.0, 1.0]])
            e = _irradiance(centre[None], up, style)[0]
            rad = style.white_dn * np.asarray(style.distractor_bgr) * e
            return _Flat(centre=centre, kind=kind, size=size, angle=angle, radiance=rad)
    return None


# --------------------------------------------------------------------------------------------
# Noise and the public entry points
# --------------------------------------------------------------------------------------------


def _noise_sigma(img: np.ndarray, style: RenderStyle) -> np.ndarray:
    """Per-pixel noise rms (DN) of a radiance image: ``sqrt(DN / gain + read^2)``.

    Photon shot noise is Poisson in electrons; at >= 10 e- it is Gaussian to a good
    approximation. float32 like ``img``.
    """
    import cv2

    # numpy, not cv2, for the scalar arithmetic: cv2 applies a Python scalar to channel 0 only.
    var = np.maximum(img, np.float32(0.0))
    var *= np.float32(1.0 / style.gain_e_per_dn)
    var += np.float32(style.read_noise_dn**2)
    return cv2.sqrt(var)


def _add_noise(img: np.ndarray, sigma: np.ndarray, seed: int, factor: float) -> np.ndarray:
    """``img + factor * sigma * N(0, 1)``, rounded and saturated to uint8.

    The normal deviates come from OpenCV's per-thread generator (``cv2.setRNGSeed``; 3x
    faster than numpy's here), seeded from ``seed`` so the same seed gives the same bytes.
    """
    import cv2

    noise = np.empty(img.shape, np.float32)
    cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
    cv2.randn(noise.reshape(img.shape[0], -1), 0.0, 1.0)  # one channel, so all of it is filled
    noise *= sigma
    if factor != 1.0:
        noise *= np.float32(factor)
    # saturate_cast: rounds to nearest and clips to 0..255 in one pass.
    return cv2.add(img, noise, dtype=cv2.CV_8U)


def _scene_rng(seed: int, tag: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), tag]))


def _static(
    rig: BenchRig,
    scene: Scene,
    style: RenderStyle,
    use_cache: bool = True,
) -> tuple[tuple[_View, _View], list[_Setup]]:
    """Ray maps, table layers and static setups of both cameras (cached unless told not)."""
    rk = _rig_key(rig)
    obst = None
    if scene.obstacle_xy is not None:
        obst = (
            float(scene.obstacle_xy[0]),
            float(scene.obstacle_xy[1]),
            float(scene.obstacle_radius_mm),
        )
    base_xyz = tuple(float(x) for x in scene.centreline[0].round(9))
    if not use_cache:
        views = _views(rig)
        tables = [_make_table(v, style) for v in views]
        return views, [
            _make_setup(v, t, obst, base_xyz, style) for v, t in zip(views, tables, strict=True)
        ]
    views = _VIEW_CACHE.get(rk, lambda: _views(rig))
    tables = _TABLE_CACHE.get((rk, style), lambda: [_make_table(v, style) for v in views])
    key = (rk, style, obst, base_xyz)
    setups = _SETUP_CACHE.get(
        key,
        lambda: [
            _make_setup(v, t, obst, base_xyz, style) for v, t in zip(views, tables, strict=True)
        ],
    )
    return views, setups


def render_pair(
    rig: BenchRig,
    scene: Scene,
    seed: int,
    style: RenderStyle | None = None,
    *,
    use_cache: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one stereo pair of the bench.

    Hard cases (``scene.hard_case``): ``"glare"`` puts a saturated specular glint over the
    hard marker in one view; ``"hidden"`` hides it in one view (the obstacle may already do
    so; otherwise an instrument tip is placed on that camera's line of sight, chosen so that
    no other marker's visibility changes); ``"distractor"`` puts a red object (disc, ring or
    bar, larger than a marker) on the table away from the CDM; ``"noise"`` multiplies the
    sensor noise by ``style.hard_noise_factor`` in both views. Which view, and the marker
    when ``hard_marker`` is 0, follow from ``seed``.

    Args:
        rig: the bench (true cameras, ``gtkit.sim.rig.make_rig``).
        scene: the CDM, markers, obstacle and hard case, bench frame, mm.
        seed: seeds the sensor noise and the hard-case choices (same inputs -> same bytes).
        style: rendering parameters (default :class:`RenderStyle`).
        use_cache: False renders every layer from scratch over the whole frame (slow: the
            reference the cached region-of-interest path is checked against).
    Returns:
        ``(left, right, visible)``: two ``(H, W, 3)`` uint8 BGR images (768 x 1024 for the
        standard rig) and ``visible`` ``(N, 2)`` bool ``[left, right]``: the marker's centre
        is inside that image and its line of sight is not blocked (obstacle, probe).
    """
    style = style or RenderStyle()
    axis = _make_axis(scene.centreline, style)
    views, setups = _static(rig, scene, style, use_cache)
    rng = _scene_rng(seed, 0x5E4D)
    noise_seeds = rng.integers(0, 2**31 - 1, size=2)
    cxy = scene.obstacle_xy
    rad = scene.obstacle_radius_mm
    markers = scene.markers
    n = len(markers)
    vis = np.stack([_visible(vw, markers, cxy, rad, None, style) for vw in views], axis=1)

    probe: _Probe | None = None
    glare_view = -1
    distractor: _Flat | None = None
    hard = scene.hard_case
    k = scene.hard_marker - 1
    if hard in ("glare", "hidden") and n > 0:
        if k < 0:
            both = np.flatnonzero(vis.all(axis=1))
            inner = both[(both > 0) & (both < n - 1)]
            pool = inner if inner.size else both
            k = int(rng.choice(pool)) if pool.size else -1
        which = int(rng.integers(0, 2))
        if k >= 0 and hard == "glare":
            glare_view = which if vis[k, which] else (1 - which if vis[k, 1 - which] else -1)
        elif k >= 0 and hard == "hidden" and vis[k].all():
            probe = _choose_probe(views, markers, k, which, axis, cxy, rad, style, rng)
            if probe is not None:
                vis = np.stack(
                    [_visible(vw, markers, cxy, rad, probe, style) for vw in views], axis=1
                )
    elif hard == "distractor":
        distractor = _place_distractor(views, axis, cxy, rad, style, rng)

    images = []
    for c, (vw, st) in enumerate(zip(views, setups, strict=True)):
        glare = None
        if c == glare_view:
            j = int(np.argmin(np.linalg.norm(axis.p - markers[k], axis=1)))
            glare = _glare_spot(vw, markers[k], axis.t[j], style, rng, vw.size)
        img, sigma = _render_view(
            vw, st, scene, axis, style, probe, glare, distractor, full=not use_cache
        )
        factor = style.hard_noise_factor if hard == "noise" else 1.0
        images.append(_add_noise(img, sigma, int(noise_seeds[c]), factor))
    return images[0], images[1], vis


def _render_view(
    view: _View,
    st: _Setup,
    scene: Scene,
    axis: _Axis,
    style: RenderStyle,
    probe: _Probe | None,
    glare: tuple[np.ndarray, tuple[int, int, int, int]] | None,
    distractor: _Flat | None,
    *,
    full: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Radiance image and its noise rms (both ``(H, W, 3)`` float32 DN, blurred, before
    noise) of one camera: the cached static frame with the region of interest re-rendered."""
    w, h = view.size
    r = 0.5 * style.tube_diameter_mm
    moving = axis.s >= -1.0
    pts = axis.p[moving]
    pts = np.concatenate([pts, scene.markers]) if len(scene.markers) else pts
    uv = view.project(pts)
    depth = float(np.median(view.depth(pts)))
    pad = (r + 3 * style.shadow_width_mm + 2.5) * view.f / depth + 4
    boxes = [
        (uv[:, 0].min() - pad, uv[:, 1].min() - pad, uv[:, 0].max() + pad, uv[:, 1].max() + pad)
    ]
    flats = _marker_flats(view, scene.markers, style, scene.marker_bgr, scene.marker_scale)
    if distractor is not None:
        flats.append(distractor)
        duv = view.project(distractor.centre[None])[0]
        e = distractor.extent() * view.f / depth + 4
        boxes.append((duv[0] - e, duv[1] - e, duv[0] + e, duv[1] + e))
    if probe is not None:
        puv = view.project(np.stack([probe.tip, probe.end]))
        boxes.append(
            (puv[:, 0].min() - 30, puv[:, 1].min() - 30, puv[:, 0].max() + 30, puv[:, 1].max() + 30)
        )
    if glare is not None:
        gx0, gy0, gx1, gy1 = glare[1]
        boxes.append((gx0, gy0, gx1, gy1))
    b = np.array(boxes)
    ix0 = max(int(math.floor(b[:, 0].min())), 0)
    iy0 = max(int(math.floor(b[:, 1].min())), 0)
    ix1 = min(int(math.ceil(b[:, 2].max())) + 1, w)
    iy1 = min(int(math.ceil(b[:, 3].max())) + 1, h)
    if full:
        ix0, iy0, ix1, iy1 = 0, 0, w, h
    out = st.background.copy()
    sigma = st.sigma.copy()
    if ix1 <= ix0 or iy1 <= iy0:
        return out, sigma
    m = _blur_radius(style.blur_sigma_px)
    x0, y0, x1, y1 = max(ix0 - m, 0), max(iy0 - m, 0), min(ix1 + m, w), min(iy1 + m, h)
    roi = (x0, y0, x1, y1)
    img = st.base[y0:y1, x0:x1].copy()
    zmap = np.full((y1 - y0, x1 - x0), _table_z(style), np.float32)
    if distractor is not None:
        _draw_flats(view, img, zmap, [distractor], roi, style)
        flats = flats[:-1]
    _draw_tube(view, st.table, img, zmap, axis, style, roi)
    _draw_flats(view, img, zmap, flats, roi, style)
    if st.obstacle is not None:
        _composite_obstacle(img, zmap, st.obstacle, x0, y0)
    if probe is not None:
        _draw_probe(view, img, zmap, probe, roi, style)
    if glare is not None:
        spot, (gx0, gy0, gx1, gy1) = glare
        gx0c, gy0c, gx1c, gy1c = max(gx0, x0), max(gy0, y0), min(gx1, x1), min(gy1, y1)
        img[gy0c - y0 : gy1c - y0, gx0c - x0 : gx1c - x0] += spot[
            gy0c - gy0 : gy1c - gy0, gx0c - gx0 : gx1c - gx0, None
        ]
    img *= st.table.vignette[y0:y1, x0:x1, None]
    blurred = _blur(img, style.blur_sigma_px)
    inner = blurred[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
    out[iy0:iy1, ix0:ix1] = inner
    sigma[iy0:iy1, ix0:ix1] = _noise_sigma(inner, style)
    return out, sigma


def _marker_flats(
    view: _View,
    markers: np.ndarray,
    style: RenderStyle,
    bgr: np.ndarray | None = None,
    scale: np.ndarray | None = None,
) -> list[_Flat]:
    """Red dots on the tube top; each is shaded as a whole (a 0.8 mm dot on a 6 mm tube is
    nearly flat), which keeps the shading gradient from biasing its centroid. ``bgr`` (N, 3)
    and ``scale`` (N,) give each marker its own colour and diameter (None: the style's)."""
    if len(markers) == 0:
        return []
    up = np.zeros_like(markers)
    up[:, 2] = 1.0
    e = _irradiance(markers, up, style)
    cols = np.broadcast_to(np.asarray(style.marker_bgr), markers.shape) if bgr is None else bgr
    sc = np.ones(len(markers)) if scale is None else scale
    return [
        _Flat(
            centre=m,
            kind="disc",
            size=(0.5 * style.marker_diameter_mm * float(sk), 0.0),
            angle=0.0,
            radiance=style.white_dn * np.asarray(ck) * ek,
        )
        for m, ek, ck, sk in zip(markers, e, cols, sc, strict=True)
    ]


# --------------------------------------------------------------------------------------------
# Chessboard calibration sets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoardPoseRange:
    """Where :func:`board_poses` may put the board.

    Attributes:
        distance_mm: range of the board centre's depth in the left camera frame, mm.
        max_tilt_deg: largest tilt of the board's normal away from the left optical axis, deg.
        max_roll_deg: largest in-plane rotation, deg (kept below 45 so the detector's corner
            order stays unambiguous between the two views).
        margin_px: the whole card (border included) stays this far inside both images, px.
    """

    distance_mm: tuple[float, float] = (250.0, 350.0)
    max_tilt_deg: float = 35.0
    max_roll_deg: float = 25.0
    margin_px: float = 6.0


def _card_outline(board: BoardSpec, n: int = 16) -> np.ndarray:
    """Perimeter points of the printed card in the board frame, ``(4 n, 3)`` mm."""
    s, b = board.square_mm, board.border_mm
    x0, y0 = -s - b, -s - b
    x1, y1 = board.cols * s + b, board.rows * s + b
    t = np.linspace(0, 1, n, endpoint=False)
    edges = [
        np.c_[x0 + (x1 - x0) * t, np.full(n, y0)],
        np.c_[np.full(n, x1), y0 + (y1 - y0) * t],
        np.c_[x1 - (x1 - x0) * t, np.full(n, y1)],
        np.c_[np.full(n, x0), y1 - (y1 - y0) * t],
    ]
    e = np.concatenate(edges)
    return np.c_[e, np.zeros(len(e))]


def _rotvec(axis: np.ndarray, angle: float) -> np.ndarray:
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) * angle)
    return R


def board_poses(
    rig: BenchRig,
    n_pairs: int = 18,
    seed: int = 0,
    board: BoardSpec | None = None,
    poses: BoardPoseRange | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Varied, fully visible chessboard poses for a stereo calibration set.

    Board centres are spread over the shared field of view (a shuffled 3 x 3 grid of targets,
    then jitter) and over the depth range; tilts are 80-100 % of ``max_tilt_deg`` about
    in-plane axes cycling through four directions; each pose is kept only if the whole card
    lies inside both images (otherwise the target moves toward the middle, and after many
    tries the tilt eases and the board steps back).

    Returns:
        ``n_pairs`` tuples ``(R (3, 3), t (3,) mm)`` with ``X_left = R @ X_board + t``
        (board frame: origin at the first inner corner, x along ``cols``, z away from the
        cameras).
    Raises:
        CalibrationError: the board cannot be placed fully inside both views.
    """
    board = board or BoardSpec()
    poses = poses or BoardPoseRange()
    c = rig.calib
    w, h = c.image_size
    rng = _scene_rng(seed, 0xB0A7D)
    outline = _card_outline(board)
    centre_local = np.array(
        [(board.cols - 1) * board.square_mm / 2, (board.rows - 1) * board.square_mm / 2, 0.0]
    )
    # The middle of the shared view at depth Z: halfway between the two principal rays.
    c_r = -c.R.T @ c.T
    a_r = c.R.T @ np.array([0.0, 0.0, 1.0])

    def mid(z: float) -> np.ndarray:
        lam = (z - c_r[2]) / a_r[2]
        return 0.5 * (np.array([0.0, 0.0, z]) + c_r + lam * a_r)

    cells = [(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)]
    out: list[tuple[np.ndarray, np.ndarray]] = []
    lo, hi = poses.distance_mm
    order = rng.permutation(n_pairs)
    for k in range(n_pairs):
        if k % len(cells) == 0:
            cell_order = rng.permutation(len(cells))
        ci, cj = cells[cell_order[k % len(cells)]]
        # The shared view widens with distance: image corners are reached from far away,
        # the middle from close up, so depth follows the target's distance from the centre.
        reach_rank = (abs(ci) + abs(cj)) / 2.0
        z = lo + (hi - lo) * float(
            np.clip(0.5 * reach_rank + 0.5 * (order[k] + rng.uniform(0.2, 0.8)) / n_pairs, 0, 1)
        )
        # Steep tilts about axes that cycle through four directions: with a long lens (a
        # ~24 deg field of view) perspective is all that separates the principal point from
        # a rotation, so every view should carry as much of it as the range allows.
        tilt = math.radians(poses.max_tilt_deg) * rng.uniform(0.8, 1.0)
        phi = 0.5 * np.pi * (k % 4) + rng.normal(0.0, 0.2)
        roll = math.radians(rng.uniform(-poses.max_roll_deg, poses.max_roll_deg))
        shrink = 1.0
        for attempt in range(400):
            if attempt and attempt % 40 == 0:
                # This pose does not fit here (the shared view narrows toward the cameras):
                # ease the tilt and roll and step back a little.
                tilt *= 0.85
                roll *= 0.7
                z = min(z + 4.0, hi)
            R = _rotvec(np.array([math.cos(phi), math.sin(phi), 0.0]), tilt) @ _rotvec(
                np.array([0.0, 0.0, 1.0]), roll
            )
            reach = 0.5 * z * np.array([w / c.K1[0, 0], h / c.K1[1, 1]])
            target = mid(z) + shrink * np.array([ci * reach[0], cj * reach[1], 0.0]) * 0.8
            target[:2] += rng.normal(0, 0.04, 2) * reach * shrink
            t = target - R @ centre_local
            pts = outline @ R.T + t
            ok = bool((pts[:, 2] > 1.0).all())
            for which in ("left", "right"):
                if not ok:
                    break
                uv = c.project(pts, which)
                m = poses.margin_px
                ok = bool(
                    (
                        (uv[:, 0] >= m)
                        & (uv[:, 0] <= w - 1 - m)
                        & (uv[:, 1] >= m)
                        & (uv[:, 1] <= h - 1 - m)
                    ).all()
                )
            if ok:
                out.append((R, t))
                break
            shrink *= 0.97
        else:
            raise CalibrationError(
                f"cannot fit the {board.cols}x{board.rows} board of {board.square_mm} mm squares "
                f"inside both views at {z:.0f} mm (use a smaller board or larger distances)"
            )
    return out


def _board_albedo(
    X: np.ndarray, Y: np.ndarray, board: BoardSpec, black: float, white: float
) -> np.ndarray:
    """Albedo of the card at board coordinates (mm); NaN off the card."""
    s, b = board.square_mm, board.border_mm
    on_card = (X >= -s - b) & (X <= board.cols * s + b) & (Y >= -s - b) & (Y <= board.rows * s + b)
    i, j = np.floor(X / s), np.floor(Y / s)
    in_squares = (i >= -1) & (i <= board.cols - 1) & (j >= -1) & (j <= board.rows - 1)
    # Square (-1, -1), the corner before the first inner corner, is black.
    is_black = in_squares & ((i + j) % 2 == 0)
    alb = np.where(is_black, black, white)
    return np.where(on_card, alb, np.nan)


def render_board_view(
    rig: BenchRig,
    which: str,
    R: np.ndarray,
    t: np.ndarray,
    seed: int,
    board: BoardSpec | None = None,
    style: RenderStyle | None = None,
    *,
    black: float = 0.06,
    white: float = 0.85,
) -> np.ndarray:
    """One grayscale calibration image of the board at pose ``(R, t)`` (left camera frame).

    Every pixel's ray (exact distorted model) is intersected with the board plane; pixels
    whose footprint may meet a square edge or the card's outline are supersampled
    (``style.supersamples`` sub-pixel rays), the rest take the value at the pixel centre.
    Then the bench lamp (on the tilted card) and vignetting, blur and sensor noise.

    Args:
        which: "left" or "right".
        R, t: ``X_left = R @ X_board + t`` (see :func:`board_poses`), mm.
        seed: seeds the noise.
        black, white: albedos of the printed squares and the card.
    Returns:
        ``(H, W)`` uint8 image.
    """

    board = board or BoardSpec()
    style = style or RenderStyle()
    rk = _rig_key(rig)
    views = _VIEW_CACHE.get(rk, lambda: _views(rig))
    tables = _TABLE_CACHE.get((rk, style), lambda: [_make_table(v, style) for v in views])
    ci = {"left": 0, "right": 1}[which]
    view, table = views[ci], tables[ci]
    _, _, R_cl, t_cl = rig.calib.camera(which)
    R_cb, t_cb = R_cl @ R, R_cl @ t + t_cl  # board -> this camera
    nrm = R_cb[:, 2]
    ex, ey = R_cb[:, 0], R_cb[:, 1]
    w, h = view.size
    s, b = board.square_mm, board.border_mm
    xlo, xhi = -s - b, board.cols * s + b
    ylo, yhi = -s - b, board.rows * s + b

    img = table.gray.copy()
    # Only the card's bounding box (plus blur margin) needs ray casting.
    uv = rig.calib.project(_card_outline(board, 64) @ R.T + t, which)
    m = _blur_radius(style.blur_sigma_px) + 3
    x0, x1 = max(int(np.floor(uv[:, 0].min())) - m, 0), min(int(np.ceil(uv[:, 0].max())) + m + 1, w)
    y0, y1 = max(int(np.floor(uv[:, 1].min())) - m, 0), min(int(np.ceil(uv[:, 1].max())) + m + 1, h)
    if x1 > x0 and y1 > y0:

        def board_xy(xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            den = nrm[0] * xn + nrm[1] * yn + nrm[2]
            lam = (nrm @ t_cb) / den
            px, py, pz = lam * xn - t_cb[0], lam * yn - t_cb[1], lam - t_cb[2]
            return px * ex[0] + py * ex[1] + pz * ex[2], px * ey[0] + py * ey[1] + pz * ey[2], lam

        xn = view.norm[_PAD + y0 : _PAD + y1, _PAD + x0 : _PAD + x1]
        X, Y, lam = board_xy(xn[..., 0], xn[..., 1])
        alb = _board_albedo(X, Y, board, black, white)
        # Footprint of a pixel on the board (mm): the sum of the neighbour steps is a safe
        # bound for "an edge may cross this pixel" (the pixel spans half of it each way).
        fx = np.abs(np.gradient(X, axis=1)) + np.abs(np.gradient(X, axis=0))
        fy = np.abs(np.gradient(Y, axis=1)) + np.abs(np.gradient(Y, axis=0))
        dx = np.minimum(
            np.abs(X - s * np.round(X / s)), np.minimum(np.abs(X - xlo), np.abs(X - xhi))
        )
        dy = np.minimum(
            np.abs(Y - s * np.round(Y / s)), np.minimum(np.abs(Y - ylo), np.abs(Y - yhi))
        )
        near_card = (
            (X >= xlo - 2 * fx) & (X <= xhi + 2 * fx) & (Y >= ylo - 2 * fy) & (Y <= yhi + 2 * fy)
        )
        edge = near_card & ((dx < fx) | (dy < fy)) & (lam > 0)

        cover = np.where(np.isnan(alb), 0.0, 1.0)
        mean_alb = np.nan_to_num(alb)
        ev, eu = np.nonzero(edge)
        if ev.size:
            lat = _lattice(style.supersamples)
            ns = len(lat)
            sub = view.norm_subpixel(eu + x0, ev + y0, lat).reshape(-1, 2)
            Xs, Ys, _ = board_xy(sub[:, 0], sub[:, 1])
            a = _board_albedo(Xs, Ys, board, black, white).reshape(-1, ns)
            cnt = (~np.isnan(a)).sum(axis=1)
            cover[ev, eu] = cnt / ns
            mean_alb[ev, eu] = np.where(cnt > 0, np.nansum(a, axis=1) / np.maximum(cnt, 1), 0.0)

        # Lamp irradiance on the card, at pixel centres: camera frame -> bench in one affine
        # map, written out per component (a (N, 3) @ (3, 3) matmul is far slower here).
        M = rig.bench_R.T @ R_cl.T
        off = -rig.bench_R.T @ (R_cl.T @ t_cl + rig.bench_t)
        pc = (lam * xn[..., 0], lam * xn[..., 1], lam)
        pb = [M[i, 0] * pc[0] + M[i, 1] * pc[1] + M[i, 2] * pc[2] + off[i] for i in range(3)]
        n_b = rig.bench_R.T @ (-R[:, 2])  # the printed face looks at the cameras
        lamp = np.asarray(style.lamp_mm)
        dl = [lamp[i] - pb[i] for i in range(3)]
        r2 = dl[0] ** 2 + dl[1] ** 2 + dl[2] ** 2
        cos = (dl[0] * n_b[0] + dl[1] * n_b[1] + dl[2] * n_b[2]) / np.sqrt(r2)
        e = _irradiance_from(cos, r2, style)
        card = style.white_dn * mean_alb * e
        img[y0:y1, x0:x1] = cover * card + (1.0 - cover) * img[y0:y1, x0:x1]
    img *= table.vignette
    img = _blur(img, style.blur_sigma_px)
    noise_seed = int(_scene_rng(seed, 0xCA1 + ci).integers(0, 2**31 - 1))
    return _add_noise(img, _noise_sigma(img, style), noise_seed, 1.0)


def write_image(
    path: str | os.PathLike[str],
    image: np.ndarray,
    *,
    jpeg_quality: int = 95,
    png_compression: int = 6,
) -> None:
    """Write an 8-bit image (``(H, W)`` gray or ``(H, W, 3)`` BGR) atomically; the suffix
    (``.png`` or ``.jpg``) picks the format.

    JPEG is written with 4:4:4 chroma: the default 4:2:0 halves the colour resolution and smears
    neighbouring 7 px red markers into one blob (measured: 4:4:4 at quality 95 keeps the
    centroid error at 0.04 px).
    """
    import cv2

    suffix = Path(path).suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        params = [
            cv2.IMWRITE_JPEG_QUALITY,
            int(jpeg_quality),
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
        ]
    elif suffix == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
    else:
        raise ConfigError(f"{path}: image format must be .png or .jpg")
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), image, params):
            raise InputError(f"{path}: could not write the image")


def write_png(path: str | os.PathLike[str], image: np.ndarray, compression: int = 6) -> None:
    """Write an 8-bit image as PNG, atomically (see :func:`write_image`)."""
    write_image(Path(path).with_suffix(".png"), image, png_compression=compression)


def render_calibration_set(
    rig: BenchRig,
    out_dir: str | os.PathLike[str],
    n_pairs: int = 18,
    seed: int = 0,
    board: BoardSpec | None = None,
    *,
    style: RenderStyle | None = None,
    poses: BoardPoseRange | None = None,
    progress: bool = True,
    image_format: str = "png",
    jpeg_quality: int = 95,
) -> list[str]:
    """Write a stereo chessboard calibration set.

    Writes ``out_dir/left/NNN.png`` and ``out_dir/right/NNN.png`` (grayscale 8-bit, identical
    names ``000.png``, ``001.png``, ...) and ``out_dir/board.json``
    (``{"cols", "rows", "square_mm"}``, inner corners).

    Args:
        rig: the true bench.
        out_dir: the ``calib`` folder of a recording.
        n_pairs: number of stereo pairs (>= 1; calibration wants >= 15).
        seed: seeds the poses and the noise.
        board: the printed board (default :class:`BoardSpec`).
        style, poses: rendering parameters and pose ranges.
        progress: show a tqdm bar on stderr.
        image_format: ``png`` (default) or ``jpg`` (quality ``jpeg_quality``; the shipped sample
            uses it to stay small).
    Returns:
        The file names written in each of ``left/`` and ``right/`` (``["000.png", ...]``).
    """
    import sys

    from ..progress import tqdm

    if n_pairs < 1:
        raise ConfigError(f"n_pairs must be >= 1, got {n_pairs}")
    board = board or BoardSpec()
    out = Path(out_dir)
    pose_list = board_poses(rig, n_pairs, seed, board, poses)
    width = max(3, len(str(n_pairs - 1)))
    names: list[str] = []
    for k, (R, t) in enumerate(
        tqdm(pose_list, desc="chessboards", unit="pair", file=sys.stderr, disable=not progress)
    ):
        name = f"{k:0{width}d}.{image_format}"
        for which in ("left", "right"):
            sub_seed = int(np.random.SeedSequence([seed, k]).generate_state(1)[0])
            img = render_board_view(rig, which, R, t, sub_seed, board, style)
            write_image(out / which / name, img, jpeg_quality=jpeg_quality)
        names.append(name)
    write_json_atomic(out / "board.json", board.to_dict())
    return names
