"""A domain-randomised appearance preset: the marker and camera looks a real rig has and the
physically rendered default does not.

Hand-painted markers each have their own hue and saturation; two cameras have their own gain,
colour cast and white balance; lenses vignette and the lamp falls off across the field; frames
are saved through JPEG with subsampled chroma; neighbours touch where the tube is seen
foreshortened; markers may be of another colour than red. :func:`draw_appearance` draws one
recording's look from a seed; :func:`apply_camera` applies a camera's look to a rendered frame
(the camera's ISP acts after the sensor noise, so this is a post-process of the rendered bytes).

Two seeds are kept apart by convention: :data:`VALIDATION_SEED` (tune on it) and
:data:`TEST_SEED` (only report it).

Units: colours BGR in 0..1 (reflectance) or DN; hues in OpenCV units (degrees / 2, 0..180).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

VALIDATION_SEED = 1401
TEST_SEED = 2402
CASES = ("noise", "marker_colour", "colour_cast", "merges", "glare", "hidden", "distractor")


@dataclass(frozen=True)
class CameraLook:
    """One camera's image pipeline after the sensor.

    Attributes:
        gain_bgr: per-channel gain (overall gain times white balance times colour cast).
        vignetting: extra radial fall-off, relative brightness lost at the image corner.
        falloff: ``(gu, gv)`` lighting fall-off across the field: relative brightness change
            from the image centre to its right (``gu``) and bottom (``gv``) edge.
        jpeg_quality: 0 = no JPEG round trip, else the quality (1..100).
        jpeg_subsampling: ``"420"`` | ``"422"`` | ``"444"`` chroma subsampling of the JPEG.
    """

    gain_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignetting: float = 0.0
    falloff: tuple[float, float] = (0.0, 0.0)
    jpeg_quality: int = 0
    jpeg_subsampling: str = "420"

    def __post_init__(self) -> None:
        if len(self.gain_bgr) != 3 or not all(0 < g < 4 for g in self.gain_bgr):
            raise InputError(f"CameraLook.gain_bgr must be 3 values in (0, 4), got {self.gain_bgr}")
        if not 0 <= self.jpeg_quality <= 100:
            raise InputError(f"CameraLook.jpeg_quality must be 0..100, got {self.jpeg_quality}")
        if self.jpeg_subsampling not in ("420", "422", "444"):
            raise InputError(
                f"CameraLook.jpeg_subsampling must be 420, 422 or 444, got {self.jpeg_subsampling!r}"
            )


@dataclass(frozen=True)
class Appearance:
    """One recording's look.

    Attributes:
        marker_bgr: ``(N, 3)`` marker reflectances (BGR, 0..1).
        cameras: the left and right :class:`CameraLook`.
        noise_factor: sensor noise multiplier (the renderer's ``hard_noise_factor`` semantics).
        blur_sigma_px: optical blur, px.
        merge_scale: diameter factor of the markers made to touch (see :func:`merge_scale`).
    """

    marker_bgr: np.ndarray
    cameras: tuple[CameraLook, CameraLook]
    noise_factor: float = 1.0
    blur_sigma_px: float = 0.8
    merge_scale: float = 1.0


def hsv_to_bgr(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """OpenCV-unit hue (0..180), saturation and value (0..1) -> BGR (0..1), ``(N, 3)``."""
    h = np.asarray(h, float) * 2.0
    s, v = np.asarray(s, float), np.asarray(v, float)
    c = v * s
    hp = (h % 360.0) / 60.0
    x = c * (1 - np.abs(hp % 2 - 1))
    z = np.zeros_like(c)
    sector = np.floor(hp).astype(int) % 6
    rgb = np.select(
        [sector[:, None] == k for k in range(6)],
        [
            np.stack(t, 1)
            for t in ((c, x, z), (x, c, z), (z, c, x), (z, x, c), (x, z, c), (c, z, x))
        ],
    )
    rgb += (v - c)[:, None]
    return rgb[:, ::-1].copy()


def draw_appearance(seed: int, n_markers: int = 30, *, hue: float | None = None) -> Appearance:
    """Draw one recording's randomised look.

    Markers: hue uniform in OpenCV 170..188 (i.e. 170-180 and 0-8, red) unless ``hue`` is
    given (another colour, +-6 around it), saturation 0.55..1.0, value 0.55..0.9. Cameras:
    overall gain 0.85..1.15 each; the right one gets a colour cast (each channel x 0.88..1.12);
    vignetting 0..0.25; lighting fall-off +-0.15 across the field; JPEG at quality 80..92 with
    4:2:0 or 4:2:2 chroma. Noise x 1..2.5, blur 0.6..1.0 px.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA9E]))
    if hue is None:
        h = rng.uniform(170.0, 188.0, n_markers) % 180.0
    else:
        h = (float(hue) + rng.uniform(-6.0, 6.0, n_markers)) % 180.0
    s = rng.uniform(0.55, 1.0, n_markers)
    v = rng.uniform(0.55, 0.9, n_markers)
    cams = []
    for c in range(2):
        g = rng.uniform(0.85, 1.15)
        cast = rng.uniform(0.88, 1.12, 3) if c == 1 else rng.uniform(0.97, 1.03, 3)
        cams.append(
            CameraLook(
                gain_bgr=tuple(float(x) for x in g * cast),
                vignetting=float(rng.uniform(0.0, 0.25)),
                falloff=(float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.15, 0.15))),
                jpeg_quality=int(rng.integers(80, 93)),
                jpeg_subsampling=("420", "422")[int(rng.integers(0, 2))],
            )
        )
    return Appearance(
        marker_bgr=hsv_to_bgr(h, s, v),
        cameras=(cams[0], cams[1]),
        noise_factor=float(rng.uniform(1.0, 2.5)),
        blur_sigma_px=float(rng.uniform(0.6, 1.0)),
    )


def merge_scale(
    markers_bench: np.ndarray, k: int, count: int = 3, gap_mm: float = -0.02
) -> np.ndarray:
    """Per-marker diameter factors making ``count`` neighbours from ``k`` (0-based) touch: their
    diameter becomes their spacing plus ``gap_mm`` (negative: overlapping by that much), relative
    to the renderer's 0.8 mm, ``(N,)``."""
    n = len(markers_bench)
    sc = np.ones(n)
    d = np.linalg.norm(np.diff(markers_bench, axis=0), axis=1)
    spacing = float(np.median(d)) if len(d) else 1.0
    for j in range(k, min(k + count, n)):
        sc[j] = (spacing - gap_mm) / 0.8
    return sc


def apply_camera(img: np.ndarray, look: CameraLook) -> np.ndarray:
    """Apply a camera's gain, colour cast, vignetting, fall-off and JPEG round trip to a
    rendered ``(H, W, 3)`` uint8 BGR frame; returns a new uint8 frame."""
    import cv2

    h, w = img.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    x = (uu - 0.5 * (w - 1)) / (0.5 * w)
    y = (vv - 0.5 * (h - 1)) / (0.5 * h)
    field = 1.0 - look.vignetting * (x * x + y * y) / 2.0
    field *= 1.0 + look.falloff[0] * x + look.falloff[1] * y
    out = img.astype(np.float32) * field[:, :, None] * np.asarray(look.gain_bgr, np.float32)
    out8 = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if look.jpeg_quality:
        factor = {
            "420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420,
            "422": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
            "444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
        }[look.jpeg_subsampling]
        ok, buf = cv2.imencode(
            ".jpg",
            out8,
            [cv2.IMWRITE_JPEG_QUALITY, look.jpeg_quality, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, factor],
        )
        if not ok:
            raise InputError("JPEG encoding failed")
        out8 = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out8


def neutral(app: Appearance) -> Appearance:
    """The same markers with neutral cameras (no cast, vignetting, fall-off or JPEG)."""
    return dataclasses.replace(app, cameras=(CameraLook(), CameraLook()))
