"""The camera: rays through the true, distorted model, caches, lighting, table, sensor noise."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..rig import TUBE_AXIS_HEIGHT_MM, BenchRig
from .params import _FIBONACCI, _GRAY, RenderStyle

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
# Sensor noise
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
