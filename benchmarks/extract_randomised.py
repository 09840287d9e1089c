"""Extraction on frames gtkit's default renderer does not draw: the domain-randomised appearance
preset (gtkit.sim.appearance) per hard case, green markers, and an independent "plain" renderer.

Usage: python benchmarks/extract_randomised.py --seed validation|validation2|validation3|validation4|test
       [--pairs 30] [--cases ...] [--cache DIR] [--params k=v,...] [--marker-colour auto]

Seeds: tune on the ``validation*`` draws only; ``test`` is only reported. Each case is its own recording
(its own randomised look drawn from the seed and the case): per-marker hue/saturation/value,
per-camera gain, colour cast (right camera), vignetting, fall-off, JPEG 4:2:0/4:2:2, noise and
blur, plus the case's stress:
  noise          sensor noise x 5 more (the renderer's "noise" case)
  marker_colour  markers down to saturation and value 0.45 (test) / 0.35 (validation draws)
  colour_cast    the right camera's channels x 0.8..1.2
  merges         three neighbouring markers drawn touching (diameter = spacing + 0.02 mm)
  glare, hidden, distractor   the renderer's hard cases
  green          gtkit's default look with green markers (run with --marker-colour auto)
  plain          an independent renderer: flat anti-aliased discs (OpenCV LINE_AA, sub-pixel)
                 with per-marker hue on a textured grey background, projected with the true
                 cameras, blurred, noisy, JPEG; no tube, no shading model
Prints per case: frames complete, 3-D error median / p95 vs truth, substituted and one-view
markers' error, searched markers, misordered frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_extract import cc_scene  # noqa: E402

from gtkit.camera import save_stereo  # noqa: E402
from gtkit.extraction.params import ExtractParams  # noqa: E402
from gtkit.extraction.pipeline import extract  # noqa: E402

try:  # grading only (an older gtkit without the preset, as the "before" run) needs no renderer
    from gtkit.sim.appearance import (  # noqa: E402
        TEST_SEED,
        VALIDATION_SEED,
        CameraLook,
        apply_camera,
        draw_appearance,
        hsv_to_bgr,
        merge_scale,
    )
except ImportError:
    VALIDATION_SEED, TEST_SEED = 1401, 2402
from gtkit.sim.render import RenderStyle, render_pair  # noqa: E402
from gtkit.sim.rig import make_rig  # noqa: E402

# Tune on the validation draws (the second and third: other looks of every case, added when
# the first proved too easy for the per-marker colour case); the test draw is only reported.
SEEDS = {
    "validation": VALIDATION_SEED,
    "validation2": VALIDATION_SEED + 2,
    "validation3": VALIDATION_SEED + 4,
    "validation4": VALIDATION_SEED + 6,
    "test": TEST_SEED,
}

ALL = (
    "noise",
    "marker_colour",
    "colour_cast",
    "merges",
    "glare",
    "hidden",
    "distractor",
    "green",
    "plain",
)


def _write(root: Path, i: int, left: np.ndarray, right: np.ndarray) -> None:
    cv2.imwrite(str(root / "left" / f"{i:06d}.png"), left)
    cv2.imwrite(str(root / "right" / f"{i:06d}.png"), right)


def render_case(root: Path, rig, case: str, seed: int, n: int) -> np.ndarray:
    """Render ``n`` pairs of one case into root/{left,right}; returns the truth (n, 30, 3) mm
    in the left camera frame."""
    (root / "left").mkdir(parents=True, exist_ok=True)
    (root / "right").mkdir(parents=True, exist_ok=True)
    ci = ALL.index(case)
    rng = np.random.default_rng(np.random.SeedSequence([seed, ci, 7]))
    angles = rng.uniform(-1.45, 1.45, n)
    truth = []
    if case == "plain":
        return render_plain(root, rig, seed, angles)
    app = draw_appearance(seed * 100 + ci)
    cams = list(app.cameras)
    bgr = app.marker_bgr
    if case == "marker_colour":
        # The validation draws reach further down (0.35) than the test draw (0.45): the first
        # validation draw at the test's range chained every frame and so could not show what
        # dim markers need.
        lo = 0.45 if seed == TEST_SEED else 0.35
        h = rng.uniform(170.0, 188.0, len(bgr)) % 180.0
        bgr = hsv_to_bgr(h, rng.uniform(lo, 1.0, len(bgr)), rng.uniform(lo, 0.9, len(bgr)))
    if case == "colour_cast":
        cams[1] = dataclasses.replace(
            cams[1], gain_bgr=tuple(float(x) for x in rng.uniform(0.8, 1.2, 3))
        )
    if case == "green":
        bgr = np.broadcast_to(np.array([0.15, 0.7, 0.12]), bgr.shape).copy()
        cams = [CameraLook(), CameraLook()]
    nf = app.noise_factor
    style = RenderStyle(
        blur_sigma_px=app.blur_sigma_px if case != "green" else RenderStyle().blur_sigma_px,
        gain_e_per_dn=80.0 / nf**2 if case != "green" else 80.0,
        read_noise_dn=0.35 * nf if case != "green" else 0.35,
    )
    hard = case if case in ("glare", "hidden", "distractor", "noise") else ""
    for i, a in enumerate(angles):
        sc = cc_scene(float(a), hard)
        scale = None
        if case == "merges":
            scale = merge_scale(sc.markers, int(rng.integers(3, 25)))
        sc = dataclasses.replace(sc, marker_bgr=bgr, marker_scale=scale)
        left, right, _ = render_pair(rig, sc, seed=seed * 1000 + ci * 100 + i, style=style)
        _write(root, i, apply_camera(left, cams[0]), apply_camera(right, cams[1]))
        truth.append(rig.bench_to_left(sc.markers))
    return np.array(truth)


def render_plain(root: Path, rig, seed: int, angles: np.ndarray) -> np.ndarray:
    """The independent renderer: flat discs of per-marker hue on a textured background."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 99]))
    c = rig.calib
    w, h = c.image_size
    n = 30
    hue = rng.uniform(172.0, 186.0, n) % 180.0
    cols = hsv_to_bgr(hue, rng.uniform(0.6, 1.0, n), rng.uniform(0.6, 0.95, n)) * 255.0
    tex = cv2.GaussianBlur(rng.normal(0, 1, (h // 8, w // 8)).astype(np.float32), (0, 0), 2)
    tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_CUBIC)
    bg = (118 + 14 * tex / max(tex.std(), 1e-6))[:, :, None] * np.array([1.0, 0.98, 0.95])
    truth = []
    R2, _ = cv2.Rodrigues(c.R)
    for i, a in enumerate(angles):
        sc = cc_scene(float(a))
        X = rig.bench_to_left(sc.markers)
        views = []
        for K, D, rv, tv in (
            (c.K1, c.D1, np.zeros(3), np.zeros(3)),
            (c.K2, c.D2, R2.ravel(), c.T.ravel()),
        ):
            uv, _ = cv2.projectPoints(X, rv, tv, K, D)
            uv = uv.reshape(-1, 2)
            zc = (X @ (cv2.Rodrigues(rv)[0].T) + tv)[:, 2]
            img = bg.copy()
            # A dull grey band where the tube is, so the markers do not sit on the table.
            cv2.polylines(
                img,
                [np.round(uv * 16).astype(np.int32).reshape(-1, 1, 2)],
                False,
                (150, 150, 152),
                thickness=int(6.0 * K[0, 0] / zc.mean()),
                lineType=cv2.LINE_AA,
                shift=4,
            )
            for k in range(n):
                r = 0.42 * K[0, 0] / zc[k]
                cv2.circle(
                    img,
                    tuple(int(round(x * 16)) for x in uv[k]),
                    int(round(r * 16)),
                    tuple(float(x) for x in cols[k]),
                    -1,
                    cv2.LINE_AA,
                    shift=4,
                )
            img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.75)
            img += rng.normal(0, 3.0, img.shape).astype(np.float32)
            img8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            ok, buf = cv2.imencode(".jpg", img8, [cv2.IMWRITE_JPEG_QUALITY, 88])
            views.append(cv2.imdecode(buf, cv2.IMREAD_COLOR))
        _write(root, i, views[0], views[1])
        truth.append(X)
    return np.array(truth)


def grade(frames: Path, calib: Path, out: Path, params: ExtractParams) -> dict:
    import pyarrow.parquet as pq

    truth = np.load(frames / "truth.npy")
    s = extract(frames, out, calib=calib, params=params, num_threads=2, progress=False)
    t = pq.read_table(out)
    xyz = np.stack([t.column(c).to_numpy() for c in "xyz"], 1)
    fr = np.array([int(f) for f in t.column("frame").to_pylist()], dtype=int)
    mk = t.column("marker").to_numpy() - 1
    err = np.linalg.norm(xyz - truth[fr, mk], axis=1) if len(fr) else np.zeros(0)
    status = np.asarray(t.column("status").to_pylist())
    src = (
        np.asarray(t.column("source").to_pylist())
        if "source" in t.column_names
        else np.where(status == "substituted", "substituted", "measured")
    )
    sub = src == "substituted"
    one = src == "one_view"
    misordered = len({int(f) for f in fr[err > 0.59]})  # half a marker spacing
    kept = s.n_ok + s.n_substituted
    return dict(
        frames=s.n_frames,
        kept=kept,
        pct=100.0 * kept / max(s.n_frames, 1),
        median=float(np.median(err)) if len(err) else float("nan"),
        p95=float(np.percentile(err, 95)) if len(err) else float("nan"),
        sub_n=int(sub.sum()),
        sub_med=float(np.median(err[sub])) if sub.any() else float("nan"),
        sub_max=float(err[sub].max()) if sub.any() else float("nan"),
        one_n=int(one.sum()),
        one_med=float(np.median(err[one])) if one.any() else float("nan"),
        one_max=float(err[one].max()) if one.any() else float("nan"),
        searched=int((src == "searched").sum()),
        misordered=misordered,
        rejected=s.rejected_by_reason,
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seed", choices=tuple(SEEDS), default="validation")
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--cases", default=",".join(ALL))
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "gtkit_rand_frames"))
    ap.add_argument("--params", default="", help="k=v,... ExtractParams overrides")
    ap.add_argument("--json", default="", help="write the results here too")
    ap.add_argument("--render-only", action="store_true")
    args = ap.parse_args()
    seed = SEEDS[args.seed]
    rig = make_rig(0)
    cache = Path(args.cache) / f"{args.seed}{args.pairs}"
    cache.mkdir(parents=True, exist_ok=True)
    calib = cache / "stereo.yaml"
    if not calib.is_file():
        save_stereo(calib, rig.calib)
    overrides: dict = {}
    for kv in filter(None, args.params.split(",")):
        k, v = kv.split("=")
        overrides[k] = v if k == "marker_colour" else (int(v) if v.isdigit() else float(v))
    params = ExtractParams.from_dict(overrides) if overrides else ExtractParams()
    results = {}
    tmp = Path(tempfile.mkdtemp())
    for case in filter(None, args.cases.split(",")):
        d = cache / case
        if not (d / "truth.npy").is_file():
            print(f"rendering {args.pairs} {case} pairs into {d} ...", file=sys.stderr)
            np.save(d / "truth.npy", render_case(d, rig, case, seed, args.pairs))
        if args.render_only:
            continue
        r = grade(d, calib, tmp / f"{case}.parquet", params)
        results[case] = r
        print(
            f"{case:>14}: complete {r['kept']}/{r['frames']} ({r['pct']:5.1f} %), 3-D median "
            f"{r['median']:.4f} / p95 {r['p95']:.4f} mm, substituted {r['sub_n']} "
            f"(median {r['sub_med']:.3f}, max {r['sub_max']:.3f} mm), one-view {r['one_n']} "
            f"(median {r['one_med']:.3f}, max {r['one_max']:.3f} mm), searched {r['searched']}, "
            f"misordered {r['misordered']}; rejected {r['rejected']}",
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
