"""Extraction on a renderer written apart from gtkit.sim: gtkit against a plain OpenCV pipeline.

The scene is drawn here with its own geometry and shading model (none of gtkit.sim's code,
cameras or appearance preset): a 6 mm grey tube of ~36 mm bending in a plane tilted 5-55 deg
towards a toed-in stereo pair 300 mm above a textured table (baseline 60-110 mm, f 2300-2600 px,
1024x768, barrel distortion), an S-bend against a peg half way through each 200-frame sweep
(a 15 Hz sequence), and 30 flat disc markers painted on the tube (1.2 mm apart, normal = the
bending plane's normal). ``clean``: one red, noise 1. ``hard``: per-marker hue (OpenCV 170-180
or 0-8), saturation 0.55-1 and value 0.55-0.95, per-camera gain and the right camera's colour
cast, vignetting, light fall-off along the tube, discs 0.8-1.0 mm (touching where the tube
turns towards the cameras), blur 0.7, noise 4, JPEG 4:2:2 at quality 82-88 saved as PNG,
glints, a thin probe hiding one marker in one view (10 % of frames) and a red cable >= 15 mm
from the tube (30 %).

Seeds: ``--seed validation``, ``validation2`` ... ``validation7`` draw sets to look at and tune on;
``--seed test`` draws the sets that are only reported (README). The truth is the disc centres in the left camera frame.

The plain pipeline is the one issue 14 names: HSV threshold S >= 120, V >= 70, a 3x3 open,
4-connected components, nearest-neighbour ordering from the base, undistortPoints +
triangulatePoints.

Usage: python benchmarks/extract_blind.py --seed validation|validation2|...|validation7|test [--frames 200] [--cache DIR]
       [--sets clean,hard]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np

from gtkit.extraction.pipeline import extract
from gtkit.formats.markers import read_markers

W, H = 1024, 768
SUPERSAMPLE = 4
N_MARKERS = 30
SPACING_MM = 1.2
TUBE_RADIUS_MM = 3.0
SEEDS = {
    "validation": {"clean": 31, "hard": 21},
    "validation2": {"clean": 41, "hard": 23},
    "validation3": {"clean": 51, "hard": 25},
    # fresh draws added in session 13 (validation: looked at while the oblique-marker test was chosen)
    "validation4": {"clean": 71, "hard": 61},
    "validation5": {"clean": 73, "hard": 63},
    "validation6": {"clean": 75, "hard": 65},
    "validation7": {"clean": 77, "hard": 67},
    "test": {"clean": 11, "hard": 12},
}
# OpenCV hue (0-180) each marker colour's draws are shifted by (red: the sets above as drawn)
HUES = {"red": 0.0, "green": 60.0, "blue": 115.0}


class Camera:
    """A pinhole camera with OpenCV distortion at ``centre`` (mm) looking at ``target``."""

    def __init__(self, centre, target, f, cx, cy, dist):
        self.C = np.asarray(centre, float)
        z = np.asarray(target, float) - self.C
        z /= np.linalg.norm(z)
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        self.R = np.stack([x, np.cross(z, x), z])  # X_cam = R (X_world - C)
        self.K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        self.D = np.asarray(dist, float)
        self.rvec = cv2.Rodrigues(self.R)[0]
        self.tvec = -self.R @ self.C

    def project(self, pts: np.ndarray) -> np.ndarray:
        uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), self.rvec, self.tvec, self.K, self.D)
        return uv.reshape(-1, 2)

    def depth(self, pts: np.ndarray) -> np.ndarray:
        return ((pts - self.C) @ self.R.T)[:, 2]


def planar_curve(s, kappa, base, e1, e2, ds=0.02):
    """Points and tangents at arc lengths ``s`` (mm) of the curve of curvature ``kappa(s)``."""
    grid = np.arange(0.0, s.max() + ds, ds)
    theta = np.concatenate([[0.0], np.cumsum(kappa(grid[:-1] + ds / 2) * ds)])
    cx, cy = np.cos(theta), np.sin(theta)
    px = np.concatenate([[0.0], np.cumsum((cx[:-1] + cx[1:]) / 2 * ds)])
    py = np.concatenate([[0.0], np.cumsum((cy[:-1] + cy[1:]) / 2 * ds)])
    x, y, th = np.interp(s, grid, px), np.interp(s, grid, py), np.interp(s, grid, theta)
    p = base + x[:, None] * e1 + y[:, None] * e2
    t = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    return p, t


def hsv_bgr(h: float, s: float, v: float) -> np.ndarray:
    px = np.uint8([[[int(round(h)) % 180, int(round(s * 255)), int(round(v * 255))]]])
    return cv2.cvtColor(px, cv2.COLOR_HSV2BGR)[0, 0].astype(float)


def table_texture(seed: int, shade: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = cv2.GaussianBlur(rng.normal(0, 1, (H // 8, W // 8)).astype(np.float32), (0, 0), 3)
    coarse = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 1.2)
    g = shade + 14 * coarse + 4 * fine
    return np.stack([g * 0.98, g, g * 1.03], -1)


def draw_view(cam: Camera, table: np.ndarray, scene: dict, look: dict, rng) -> np.ndarray:
    """Linear BGR float image of one view (before gain, blur, noise and JPEG)."""
    img = table.copy()
    if scene["peg"] is not None:
        uv = cam.project(scene["peg"][None])[0]
        r_px = cam.K[0, 0] * 4.0 / cam.depth(scene["peg"][None])[0]
        centre = tuple(int(round(v * 16)) for v in uv)
        cv2.circle(img, centre, int(r_px * 16), (200, 200, 205), -1, cv2.LINE_AA, 4)
    if scene["cable"] is not None:
        uv = np.round(cam.project(scene["cable"]) * 16).astype(np.int32)
        cv2.polylines(img, [uv], False, look["cable_bgr"], 6, cv2.LINE_AA, 4)
    p, t, discs = scene["tube_p"], scene["tube_t"], scene["discs"]
    uv_all = cam.project(np.concatenate([p, discs]))
    x0, y0 = np.maximum(np.floor(uv_all.min(0) - 30).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(uv_all.max(0) + 30).astype(int), [W, H])
    ss = SUPERSAMPLE
    roi = cv2.resize(
        img[y0:y1, x0:x1], ((x1 - x0) * ss, (y1 - y0) * ss), interpolation=cv2.INTER_NEAREST
    )
    off = np.array([x0, y0], float)

    def to_roi(uv):
        # supersampled pixel i covers [off + i/ss - 0.5, off + (i+1)/ss - 0.5): centres align
        return np.round(((uv - off + 0.5) * ss - 0.5) * 16).astype(np.int32)

    view = p - cam.C
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    side = np.cross(t, view)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    order = [i for i in np.argsort(-cam.depth(p)) if i < len(p) - 1]
    edges = np.linspace(-1, 1, 10)
    r = TUBE_RADIUS_MM
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        mid = (a + b) / 2
        shade = (
            60 + 110 * np.sqrt(max(0.0, 1 - mid**2)) + 70 * np.exp(-(((mid + 0.25) / 0.18) ** 2))
        )
        for i in order:
            j = i + 1
            quad = np.array(
                [
                    p[i] + a * r * side[i],
                    p[j] + a * r * side[j],
                    p[j] + b * r * side[j],
                    p[i] + b * r * side[i],
                ]
            )
            level = shade * look["falloff"](p[i])
            cv2.fillConvexPoly(
                roi, to_roi(cam.project(quad)), (level, level, level * 1.02), cv2.LINE_8, 4
            )
    ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    normal = scene["normal"]
    for m in np.argsort(-cam.depth(discs)):
        tm = scene["disc_t"][m]
        bm = np.cross(normal, tm)
        rad = scene["disc_r"]
        ring = discs[m] + rad * (np.cos(ang)[:, None] * tm + np.sin(ang)[:, None] * bm)
        to_cam = cam.C - discs[m]
        lam = max(0.25, float(np.dot(normal, to_cam / np.linalg.norm(to_cam))))
        bgr = look["marker_bgr"][m] * look["falloff"](discs[m]) * (0.75 + 0.25 * lam)
        cv2.fillPoly(roi, [to_roi(cam.project(ring))], tuple(float(v) for v in bgr), cv2.LINE_8, 4)
        if rng.random() < look["glint_p"]:
            c = discs[m] + rad * 0.5 * (rng.uniform(-1, 1) * tm + rng.uniform(-1, 1) * bm)
            cuv = tuple(int(v) for v in to_roi(cam.project(c[None]))[0])
            axes = (int(rng.uniform(1.5, 3.5) * ss * 16), int(rng.uniform(1, 2.5) * ss * 16))
            cv2.ellipse(
                roi, cuv, axes, rng.uniform(0, 180), 0, 360, (250, 250, 250), -1, cv2.LINE_8, 4
            )
    img[y0:y1, x0:x1] = cv2.resize(roi, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    if scene["probe_view"] is cam:
        # a thin probe coming in across the tube, its tip just past the marker's centre
        m = scene["probe_marker"]
        c = cam.project(discs[m][None])[0]
        ahead = cam.project(discs[m + 1][None])[0] - c
        d = np.array([-ahead[1], ahead[0]]) / max(np.linalg.norm(ahead), 1e-9) * scene["probe_sign"]
        a, b = np.round((c - 400 * d) * 16).astype(int), np.round((c + 3 * d) * 16).astype(int)
        cv2.line(img, tuple(a), tuple(b), (45, 45, 50), 11, cv2.LINE_AA, 4)
    return img


def finish(img: np.ndarray, look: dict, rng, cam_idx: int) -> np.ndarray:
    """Gain/cast, vignetting, blur, noise, 8 bits and (hard set) JPEG 4:2:2."""
    img = img * look["gain"][cam_idx][None, None, :]
    yy, xx = np.mgrid[0:H, 0:W]
    rr = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    img = img * (1 - look["vignette"] * rr)[..., None]
    img = cv2.GaussianBlur(img, (0, 0), look["blur"])
    img = img + rng.normal(0, look["noise"], img.shape)
    img8 = np.clip(np.round(img), 0, 255).astype(np.uint8)
    if look["jpeg"]:
        flags = [
            cv2.IMWRITE_JPEG_QUALITY,
            int(rng.integers(82, 89)),
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
        ]
        img8 = cv2.imdecode(cv2.imencode(".jpg", img8, flags)[1], cv2.IMREAD_COLOR)
    return img8


def write_stereo(path: Path, left: Camera, right: Camera) -> None:
    """The rig's stereo.yaml as a lab would write it (OpenCV FileStorage, T in mm)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", W)
    fs.write("image_height", H)
    fs.write("K1", left.K)
    fs.write("D1", left.D.reshape(1, -1))
    fs.write("K2", right.K)
    fs.write("D2", right.D.reshape(1, -1))
    fs.write("R", right.R @ left.R.T)
    fs.write("T", (right.R @ (left.C - right.C)).reshape(3, 1))
    fs.release()


def render_set(out: Path, kind: str, seed: int, frames: int, colour: str = "red") -> np.ndarray:
    """Render one sweep into out/frames/{left,right} (+ timestamps.csv, out/stereo.yaml);
    returns the truth ``(frames, 30, 3)`` mm, disc centres in the left camera frame.
    ``colour`` shifts the markers' and the cable's hues to another family (:data:`HUES`)."""
    hue0 = HUES[colour]
    rng = np.random.default_rng(seed)
    hard = kind == "hard"
    for side in ("left", "right"):
        (out / "frames" / side).mkdir(parents=True, exist_ok=True)
    baseline = rng.uniform(60, 110)
    target = np.array([2.0, 6.0, 0.0])
    f = rng.uniform(2300, 2600)

    def camera(x, f_cam):
        dist = [rng.uniform(-0.12, -0.04), rng.uniform(0.0, 0.15), 0, 0, 0]
        principal = (W / 2 + rng.uniform(-8, 8), H / 2 + rng.uniform(-8, 8))
        return Camera([x, rng.uniform(-5, 5), 300.0], target, f_cam, *principal, dist)

    left, right = camera(-baseline / 2, f), camera(baseline / 2, f * rng.uniform(0.99, 1.01))
    write_stereo(out / "stereo.yaml", left, right)

    s_m = SPACING_MM * np.arange(1, N_MARKERS + 1)
    s_tube = np.linspace(0, s_m[-1] + 0.6, 120)
    psi = np.deg2rad(rng.uniform(35, 55) if hard else rng.uniform(5, 25))
    e1, e2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, np.cos(psi), np.sin(psi)])
    normal = np.cross(e1, e2)
    base = np.array([-18.0, rng.uniform(-3, 3), 3.0])
    if hard:
        hsv = zip(
            (hue0 + rng.uniform(-10, 8, N_MARKERS)) % 180,
            rng.uniform(0.55, 1.0, N_MARKERS),
            rng.uniform(0.55, 0.95, N_MARKERS),
            strict=True,
        )
    else:
        hsv = [((hue0 + 177.0) % 180, 0.85, 0.85)] * N_MARKERS
    light_x = rng.uniform(-30, 30)
    look = dict(
        marker_bgr=np.array([hsv_bgr(*c) for c in hsv]),
        cable_bgr=tuple(float(v) for v in hsv_bgr(hue0 + rng.uniform(0, 5), 0.8, 0.7)),
        gain=[
            np.ones(3) * (rng.uniform(0.85, 1.15) if hard else 1.0),
            (rng.uniform(0.8, 1.2, 3) if hard else np.ones(3))
            * (rng.uniform(0.85, 1.15) if hard else 1.0),
        ],
        vignette=rng.uniform(0.15, 0.35) if hard else 0.05,
        falloff=(lambda X: 1.0 / (1.0 + ((X[0] - light_x) / 45.0) ** 2))
        if hard
        else (lambda X: 1.0),
        blur=0.7 if hard else 0.4,
        noise=4.0 if hard else 1.0,
        jpeg=hard,
        glint_p=0.01 if hard else 0.0,
    )
    tables = [table_texture(seed * 10 + k, rng.uniform(100, 150)) for k in range(2)]
    truth = np.zeros((frames, N_MARKERS, 3))
    k_max = rng.uniform(0.05, 0.075)  # 1/mm at full bend: tip angle ~100-150 deg
    for fi in range(frames):
        phase = fi / max(frames - 1, 1)
        k1 = k_max * np.sin(np.pi * phase) ** 1.2
        contact = 0.3 < phase < 0.7
        s_c = rng.uniform(20, 26) if contact else 99.0
        k2 = -0.6 * k1 if contact else k1

        def kappa(s, k1=k1, k2=k2, s_c=s_c):
            return np.where(s < s_c, k1, k2)

        tube_p, tube_t = planar_curve(s_tube, kappa, base, e1, e2)
        mp, mt = planar_curve(s_m, kappa, base, e1, e2)
        discs = mp + TUBE_RADIUS_MM * normal[None]
        ic = int(s_c / SPACING_MM)
        scene = dict(
            tube_p=tube_p,
            tube_t=tube_t,
            discs=discs,
            disc_t=mt,
            normal=normal,
            disc_r=rng.uniform(0.4, 0.5) if hard else 0.4,
            peg=(mp[ic] + 4.5 * np.cross(normal, mt[ic]) * np.sign(k2)) if contact else None,
            cable=None,
            probe_view=None,
            probe_marker=0,
            probe_sign=1.0,
        )
        if hard and rng.random() < 0.3:
            xs = np.linspace(-40, 40, 60)
            y = (
                base[1]
                - 20
                + rng.uniform(15, 25) * rng.choice([-1, 1])
                + 5 * np.sin(xs / 9 + fi * 0.05)
            )
            cable = np.stack([xs, y, np.zeros_like(xs)], 1)
            gap = np.linalg.norm(cable[:, None, :2] - tube_p[None, :, :2], axis=2).min()
            scene["cable"] = cable if gap >= 15 else None
        if hard and rng.random() < 0.1:
            scene["probe_view"] = left if rng.random() < 0.5 else right
            scene["probe_marker"] = int(rng.integers(3, N_MARKERS - 3))
            scene["probe_sign"] = float(rng.choice([-1.0, 1.0]))
        for cam_idx, (cam, name) in enumerate(((left, "left"), (right, "right"))):
            view_rng = np.random.default_rng([seed, fi, cam_idx])
            img = finish(
                draw_view(cam, tables[cam_idx], scene, look, view_rng), look, view_rng, cam_idx
            )
            cv2.imwrite(str(out / "frames" / name / f"{fi:06d}.png"), img)
        truth[fi] = (discs - left.C) @ left.R.T
    with open(out / "frames" / "timestamps.csv", "w") as fh:
        fh.write("frame,t\n" + "".join(f"{fi:06d},{fi / 15.0:.6f}\n" for fi in range(frames)))
    np.save(out / "truth.npy", truth)
    return truth


def plain_pipeline(set_dir: Path, frames: int, hue0: float = 0.0) -> np.ndarray:
    """The plain OpenCV pipeline: ``(frames, 30, 3)`` mm, NaN where a view has != 30 blobs;
    its hue window is +-10 (OpenCV units) around ``hue0``."""
    fs = cv2.FileStorage(str(set_dir / "stereo.yaml"), cv2.FILE_STORAGE_READ)
    K1, D1, K2, D2, R = (fs.getNode(k).mat() for k in ("K1", "D1", "K2", "D2", "R"))
    T = fs.getNode("T").mat().reshape(3, 1)
    P1, P2 = np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([R, T])
    out = np.full((frames, N_MARKERS, 3), np.nan)
    kernel = np.ones((3, 3), np.uint8)
    for fi in range(frames):
        views = []
        for side in ("left", "right"):
            hsv = cv2.cvtColor(
                cv2.imread(str(set_dir / "frames" / side / f"{fi:06d}.png")), cv2.COLOR_BGR2HSV
            )
            h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
            dh = np.abs((h.astype(np.int16) - int(hue0) + 90) % 180 - 90)
            mask = ((dh <= 10) & (s >= 120) & (v >= 70)).astype(np.uint8)
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
            _, _, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=4)
            c = cent[1:][stats[1:, cv2.CC_STAT_AREA] >= 4]
            if len(c) != N_MARKERS:
                break
            order = [int(np.argmin(c[:, 0]))]  # the base is the leftmost blob
            rest = set(range(N_MARKERS)) - set(order)
            while rest:
                j = min(rest, key=lambda k: float(np.sum((c[k] - c[order[-1]]) ** 2)))
                order.append(j)
                rest.remove(j)
            views.append(c[order])
        if len(views) < 2:
            continue
        u1 = cv2.undistortPoints(views[0].reshape(-1, 1, 2), K1, D1).reshape(-1, 2)
        u2 = cv2.undistortPoints(views[1].reshape(-1, 1, 2), K2, D2).reshape(-1, 2)
        X = cv2.triangulatePoints(P1, P2, u1.T, u2.T)
        out[fi] = (X[:3] / X[3]).T
    return out


def gtkit_pipeline(
    set_dir: Path, frames: int, work: Path, params: dict | None = None
) -> tuple[np.ndarray, np.ndarray, dict]:
    """gtkit extract with default parameters (or ``params`` overrides): points ``(frames, 30,
    3)`` mm (NaN: rejected), substituted ``(frames, 30)`` bool and the rejection reasons."""
    out = work / f"{set_dir.name}.parquet"
    extract(
        set_dir / "frames",
        out,
        calib=set_dir / "stereo.yaml",
        params=params or None,
        progress=False,
        resume=False,
    )
    table = read_markers(out, incomplete="keep")
    points = np.full((frames, N_MARKERS, 3), np.nan)
    subst = np.zeros((frames, N_MARKERS), bool)
    rows = np.array([int(f) for f in table.frames])
    points[rows], subst[rows] = table.points, table.substituted
    return points, subst, dict(table.rejected_reasons)


def grade(points: np.ndarray, truth: np.ndarray, subst: np.ndarray | None = None) -> dict:
    complete = np.isfinite(points).all(axis=(1, 2))
    err = np.linalg.norm(points - truth, axis=2)
    # misordered: some marker is nearer another marker's true position than its own
    nearest = np.argmin(np.linalg.norm(points[:, :, None] - truth[:, None], axis=3), axis=2)
    misordered = int(np.sum(complete & np.any(nearest != np.arange(N_MARKERS), axis=1)))
    e = err[complete]
    res = dict(
        complete=int(complete.sum()),
        frames=len(points),
        median_mm=float(np.median(e)) if e.size else None,
        p95_mm=float(np.quantile(e, 0.95)) if e.size else None,
        max_mm=float(e.max()) if e.size else None,
        misordered=misordered,
    )
    if subst is not None and subst.any():
        res["substituted"] = int(subst.sum())
        res["substituted_max_mm"] = float(err[subst].max())
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", choices=tuple(SEEDS), default="validation")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--sets", default="clean,hard")
    ap.add_argument(
        "--colour",
        choices=tuple(HUES),
        default="red",
        help="marker (and cable) hue family; gtkit runs with marker_colour=auto unless --params says",
    )
    ap.add_argument("--cache", default=None, help="keep rendered sets here (reused when present)")
    ap.add_argument("--params", default="", help="k=v,... ExtractParams overrides (a diagnostic)")
    a = ap.parse_args()
    words = {"true": True, "false": False}
    overrides = {
        k: words.get(v.lower(), v if not v.replace(".", "", 1).isdigit() else float(v))
        for k, v in (kv.split("=") for kv in filter(None, a.params.split(",")))
    }
    cache = Path(a.cache) if a.cache else Path(tempfile.mkdtemp(prefix="gtkit_blind_"))
    print(f"seed {a.seed} ({SEEDS[a.seed]}), {a.frames} frames per set, sets in {cache}")
    for kind in a.sets.split(","):
        seed = SEEDS[a.seed][kind]
        tag = "" if a.colour == "red" else f"_{a.colour}"
        set_dir = cache / f"{a.seed}_{kind}_{seed}_{a.frames}{tag}"
        if (set_dir / "truth.npy").is_file():
            truth = np.load(set_dir / "truth.npy")
        else:
            truth = render_set(set_dir, kind, seed, a.frames, a.colour)
        plain = grade(plain_pipeline(set_dir, a.frames, HUES[a.colour]), truth)
        points, subst, reasons = gtkit_pipeline(set_dir, a.frames, cache, overrides)
        ours = grade(points, truth, subst)
        for name, r in (("plain OpenCV", plain), ("gtkit", ours)):
            line = (
                f"{kind:>5} {name:>12}: complete {r['complete']}/{r['frames']} "
                f"({100 * r['complete'] / r['frames']:.1f} %), median {r['median_mm'] or np.nan:.3f} mm, "
                f"p95 {r['p95_mm'] or np.nan:.3f} mm, max {r['max_mm'] or np.nan:.2f} mm, "
                f"misordered {r['misordered']}"
            )
            if "substituted" in r:
                line += f", substituted {r['substituted']} (max {r['substituted_max_mm']:.2f} mm)"
            print(line)
        print(f"      gtkit rejections: {reasons}")
        print(json.dumps({"set": kind, "seed": seed, "plain": plain, "gtkit": ours}))


if __name__ == "__main__":
    main()
