"""The drawn layers of a CDM frame: the tube, the obstacle and static setup, marker dots."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import InputError
from .optics import _irradiance, _lattice, _noise_sigma, _specular, _Table, _table_z, _View
from .params import RenderStyle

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
