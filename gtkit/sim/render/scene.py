"""The CDM frame renderer :func:`render_pair`: cached static layers, the tube region redrawn."""

from __future__ import annotations

import math

import numpy as np

from ..rig import BenchRig
from .hardcases import _choose_probe, _draw_probe, _glare_spot, _place_distractor, _Probe, _visible
from .layers import (
    _Axis,
    _blur,
    _blur_radius,
    _composite_obstacle,
    _draw_flats,
    _draw_tube,
    _Flat,
    _make_axis,
    _make_setup,
    _Setup,
)
from .optics import (
    _SETUP_CACHE,
    _TABLE_CACHE,
    _VIEW_CACHE,
    _add_noise,
    _irradiance,
    _make_table,
    _noise_sigma,
    _rig_key,
    _scene_rng,
    _table_z,
    _View,
    _views,
)
from .params import RenderStyle, Scene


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
