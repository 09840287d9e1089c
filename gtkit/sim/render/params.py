"""What a frame shows and how it looks: :class:`RenderStyle`, :class:`Scene`, :class:`BoardSpec`."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...config import from_mapping, load_toml
from ...errors import ConfigError, InputError

HARD_CASES = ("", "glare", "hidden", "distractor", "noise")
_GRAY = np.array([0.114, 0.587, 0.299])  # BGR -> luma (ITU-R BT.601, as cv2.cvtColor)
_FIBONACCI = (5, 8, 13, 21, 34, 55, 89, 144)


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
