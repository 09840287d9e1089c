"""Occlusion (exact, analytic) and the hard-case injectors: probe (hidden), glare, distractor."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .layers import _Axis, _Flat, _nearest_axis
from .optics import _irradiance, _specular, _table_z, _View
from .params import RenderStyle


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
