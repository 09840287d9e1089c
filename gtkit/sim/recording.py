"""``simulate()``: write a complete simulated recording (docs/formats.md) with its ground truth.

Pipeline per run: protocol (motor cable vs time) -> timing (true and logged sample times of both
streams on one clock) -> play operator + slack (effective cable) -> precomputed mechanics shape
table (joint angles, tension, contact) -> FBG model (raw peaks, 100 Hz) and camera truth
(markers, shapes, 15 Hz) -> rendered frames for the frames ``render`` asks for, and a simulated
extraction (``markers.parquet`` + ``markers.frames.parquet``) for every run whose frames are not
all rendered.

Simulated extraction: the true marker centres are projected through the true cameras, the
pixel centroids get isotropic Gaussian noise, and they are triangulated back (linear
triangulation of undistorted rays, Hartley & Zisserman 2004, sec. 12.2). This gives the
realistic anisotropy of stereo error (depth error about ``Z / baseline * sqrt(2)`` times the
in-plane error: about 0.06 vs 0.012 mm). A few percent of frames have one marker replaced by
a substitute with up to ~0.3 mm error (status ``substituted``), and under 4 % are dropped
(status ``rejected``, reason ``too_many_outliers``), as the paper's extraction does.

Determinism: every random stream is seeded from ``(seed, run index, stream)``; Parquet is
written by :func:`gtkit.io.write_parquet_atomic`, PNG by ``cv2.imwrite``, CSV with fixed
formatting, so the same seed gives byte-identical files.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import config as _cfg
from ..errors import ConfigError, InputError
from ..formats.markers import frames_path, frames_schema, markers_schema, schema_subset
from ..formats.recording import TIMESTAMPS_CSV, write_timestamps
from ..io import write_json_atomic, write_parquet_atomic, write_text_atomic
from .fbg_model import FbgParams, measure
from .mechanics import Cdm, MechanicsParams, Obstacle, ShapeTable, effective_cable, place_obstacle
from .protocol import ProtocolParams, RunSpec, build_protocol, hard_case_of
from .rig import IMAGE_SIZE, TUBE_AXIS_HEIGHT_MM, BenchRig, make_rig
from .timing import TimingParams, camera_times, expected_mean_abs_dt, fbg_times, nearest_dt

N_MARKERS = 30
DENSE_POINTS = 141  # 0.25 mm spacing of the centreline passed to the renderer
_LOCATIONS = ("base", "centre", "tip")


@dataclass(frozen=True)
class ExtractionNoiseParams:
    """The simulated extraction for runs without rendered frames.

    Attributes:
        pixel_sigma_px: centroid noise per marker and view, px [E] (gives about 0.012 mm
            in-plane and 0.06 mm along depth at 30 cm).
        substitute_prob: fraction of frames with one marker substituted [P]/[E].
        substitute_error_mm: largest substitute error, mm [E] (~0.3).
        reject_prob: fraction of frames dropped as ``too_many_outliers`` [P] (< 4 %).
        spurious_blob_rate: mean extra blobs per view and frame (red specks) [E].
    """

    pixel_sigma_px: float = 0.09
    substitute_prob: float = 0.03
    substitute_error_mm: float = 0.3
    reject_prob: float = 0.02
    spurious_blob_rate: float = 0.05

    def __post_init__(self) -> None:
        if not 0 <= self.reject_prob < 0.04:
            raise ConfigError("extraction.reject_prob must be in [0, 0.04)")
        if not 0 <= self.substitute_prob < 0.5 or self.pixel_sigma_px < 0:
            raise ConfigError("extraction: substitute_prob in [0, 0.5), pixel_sigma_px >= 0")


@dataclass(frozen=True)
class SimConfig:
    """All simulator parameters; a TOML file with tables ``[mechanics]``, ``[fbg]``,
    ``[timing]``, ``[protocol]`` (and ``[protocol.placement]``), ``[extraction]`` and the
    top-level keys below overrides any of them.

    Attributes:
        calib_pairs: chessboard stereo pairs in ``calib/`` (0: none) [issue: >= 15]. 60 because
            the ~24 deg field of view leaves the principal point poorly determined: its scatter
            is 0.23-0.33 % with 18 views and <= 0.15 % with 60 (docs/calibrate.md).
        calib_pairs_sample: the same for the ``sample`` preset.
        frame_format, frame_format_sample: ``png`` or ``jpg`` for camera frames and calibration
            images (docs/formats.md allows both). With realistic sensor noise a BGR frame is about
            1 MB as PNG and 125 kB as JPEG at quality 95 with 4:4:4 chroma (a grayscale chessboard
            330 kB vs 130 kB), so the shippable sample uses JPEG and the paper preset PNG.
        jpeg_quality: JPEG quality of camera frames, 1-100 (95 keeps marker centroids within 0.04 px).
        calib_jpeg_quality: JPEG quality of grayscale chessboard images (no chroma to lose).
        board_cols, board_rows, board_square_mm: the chessboard (inner corners, mm).
    """

    mechanics: MechanicsParams = field(default_factory=MechanicsParams)
    fbg: FbgParams = field(default_factory=FbgParams)
    timing: TimingParams = field(default_factory=TimingParams)
    protocol: ProtocolParams = field(default_factory=ProtocolParams)
    extraction: ExtractionNoiseParams = field(default_factory=ExtractionNoiseParams)
    calib_pairs: int = 60
    calib_pairs_sample: int = 15
    frame_format: str = "png"
    frame_format_sample: str = "jpg"
    jpeg_quality: int = 95
    calib_jpeg_quality: int = 90
    board_cols: int = 9
    board_rows: int = 6
    board_square_mm: float = 6.0

    @classmethod
    def from_source(cls, source: str | os.PathLike[str] | dict | SimConfig | None) -> SimConfig:
        """Defaults overridden by a TOML path, a dict, or an existing config."""
        if source is None:
            return cls()
        if isinstance(source, SimConfig):
            return source
        if isinstance(source, dict):
            return _cfg.override(cls(), source, "config")
        return _cfg.override(cls(), _cfg.load_toml(source), str(source))


# --------------------------------------------------------------------------------------- API


# Long (132 lines) on purpose: the recording's sequence (rig, protocol, runs, calibration set, truth) top to bottom.
def simulate(
    out_dir: str | os.PathLike[str],
    preset: str = "sample",
    seed: int = 0,
    render: str | int | None = None,
    *,
    config: Any = None,
    progress: bool = True,
) -> Path:
    """Simulate a recording of the rig and write it to ``out_dir``.

    Args:
        out_dir: the recording folder (created; must be empty or an earlier simulated
            recording, whose files are replaced).
        preset: ``sample`` (small, shippable) or ``paper`` (the paper's scale).
        seed: seeds the rig, the protocol and every noise process.
        render: ``"none"`` (no frames), ``"all"`` (every frame of every run), an int ``N``
            (the first N frames of the preset's designated rendered runs), or None for the
            preset's default (``sample``: the whole clip; ``paper``: none).
        config: parameter overrides (:class:`SimConfig`, a dict, or a TOML path).
        progress: tqdm bars on stderr.
    Returns:
        ``Path(out_dir)``.

    Raises:
        ConfigError: a bad preset, render value or parameter.
        InputError: ``out_dir`` holds files that are not a simulated recording.
    """
    cfg = SimConfig.from_source(config)
    render_mode = _parse_render(render, preset, cfg)
    out = Path(out_dir)
    _prepare_out(out)
    rig = make_rig(seed)
    runs = build_protocol(preset, seed, cfg.protocol)
    cdm = Cdm(cfg.mechanics)
    if cfg.fbg.centres_mm[-1] + cfg.fbg.grating_length_mm / 2 > cfg.mechanics.length_mm:
        raise ConfigError("fbg: the last grating extends beyond the CDM's tip")
    obstacles = _obstacles(cdm, cfg, seed)
    from ..progress import tqdm

    needed = sorted({(r.tendon, r.experiment) for r in runs})
    tables: dict[tuple[str, str], ShapeTable] = {}
    for tendon, experiment in tqdm(
        needed, desc="mechanics", unit="table", file=sys.stderr, disable=not progress
    ):
        tables[(tendon, experiment)] = ShapeTable.build(cdm, tendon, obstacles.get(experiment))

    from ..camera import save_stereo

    save_stereo(out / "truth" / "stereo.yaml", rig.calib)
    write_json_atomic(
        out / "truth" / "bench.json",
        {
            "R_bench_to_left": rig.bench_R.tolist(),
            "t_bench_to_left_mm": rig.bench_t.tolist(),
            "convention": "X_left = R_bench_to_left @ X_bench + t_bench_to_left_mm",
            "table_z_mm": -TUBE_AXIS_HEIGHT_MM,
            "marker_z_mm": cfg.mechanics.tube_radius_mm,
        },
    )
    n_calib = cfg.calib_pairs if preset == "paper" else cfg.calib_pairs_sample
    fmt = cfg.frame_format if preset == "paper" else cfg.frame_format_sample
    if fmt not in ("png", "jpg"):
        raise ConfigError(f"frame_format must be 'png' or 'jpg', got {fmt!r}")
    # Chessboards whatever ``render`` says: without them `gtkit run` cannot calibrate, and
    # ``render`` is about the runs' camera frames.
    if n_calib > 0:
        from .render import BoardSpec, render_calibration_set

        board = BoardSpec(cols=cfg.board_cols, rows=cfg.board_rows, square_mm=cfg.board_square_mm)
        render_calibration_set(
            rig,
            out / "calib",
            n_calib,
            seed,
            board,
            progress=progress,
            image_format=fmt,
            jpeg_quality=cfg.calib_jpeg_quality,
        )

    dts: list[np.ndarray] = []
    summary = []
    for index, run in enumerate(
        tqdm(runs, desc="runs", unit="run", file=sys.stderr, disable=not progress)
    ):
        info = _simulate_run(
            out,
            index,
            run,
            seed,
            cfg,
            rig,
            cdm,
            tables,
            obstacles.get(run.experiment),
            render_mode,
            fmt,
            progress,
        )
        dts.append(info.pop("dt"))
        summary.append(info)

    all_dt = np.concatenate(dts) if dts else np.zeros(0)
    write_json_atomic(
        out / "truth" / "timing.json",
        {
            "expected_mean_abs_dt_s": round(expected_mean_abs_dt(cfg.timing), 9),
            "observed_mean_abs_dt_s": round(float(np.mean(np.abs(all_dt))), 9)
            if all_dt.size
            else None,
            "latency_offset_s": round(cfg.timing.latency_offset_s, 9),
            "note": "dt = logged t_fbg - logged t_camera of the nearest FBG sample; true offset = "
            "dt - latency_offset_s on average",
            "params": _cfg.as_dict(cfg.timing),
        },
    )
    write_json_atomic(
        out / "truth" / "recording.json",
        {
            "preset": preset,
            "seed": int(seed),
            "render": render_mode if isinstance(render_mode, str) else int(render_mode),
            "runs": summary,
            "config": _cfg.as_dict(cfg),
            "obstacles": {
                k: {"centre_bench_mm": list(v.centre), "radius_mm": v.radius_mm}
                for k, v in sorted(obstacles.items())
            },
        },
    )
    return out


# ----------------------------------------------------------------------------------- helpers


def _parse_render(render: str | int | None, preset: str, cfg: SimConfig) -> str | int:
    if render is None:
        return cfg.protocol.clip_frames if preset == "sample" else "none"
    if isinstance(render, str):
        if render in ("none", "all"):
            return render
        try:
            render = int(render)
        except ValueError:
            raise ConfigError(
                f"render must be 'none', 'all' or a frame count, got {render!r}"
            ) from None
    if isinstance(render, bool) or not isinstance(render, (int, np.integer)) or render < 0:
        raise ConfigError(f"render must be 'none', 'all' or a frame count >= 0, got {render!r}")
    return int(render) if render > 0 else "none"


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        out.mkdir(parents=True, exist_ok=True)
        return
    meta = out / "truth" / "recording.json"
    if not meta.is_file():
        raise InputError(
            f"{out}: folder is not empty and is not a simulated recording; "
            "choose an empty or new folder"
        )
    try:
        old = json.loads(meta.read_text())
        names = [r["run"] for r in old["runs"]]
    except (ValueError, KeyError, TypeError):
        raise InputError(f"{meta}: unreadable recording.json; remove the folder first") from None
    for name in [*names, "calib", "truth"]:
        target = out / name
        if target.is_dir() and target.resolve().parent == out.resolve():
            shutil.rmtree(target)


def _obstacles(cdm: Cdm, cfg: SimConfig, seed: int) -> dict[str, Obstacle]:
    pl = cfg.protocol.placement
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x0B5]))
    result = {}
    for loc_i, loc in enumerate(_LOCATIONS):
        for side in ("left", "right"):
            s = pl.s_contact_mm[loc_i] + rng.uniform(-pl.jitter_mm, pl.jitter_mm)
            s = float(np.clip(s, 0.5, cdm.params.length_mm))
            result[f"{loc}_{side}"] = place_obstacle(
                cdm, side, s, pl.onset_fraction[loc_i], pl.radius_mm
            )
    return result


def _rngs(seed: int, index: int) -> list[np.random.Generator]:
    ss = np.random.SeedSequence([seed, 0x7A11, index])
    return [np.random.default_rng(s) for s in ss.spawn(5)]


# Long (169 lines) on purpose: one run: mechanics, FBG, timing, rendering and truth tables from one random stream (reordering the draws would change every recording).
def _simulate_run(
    out: Path,
    index: int,
    run: RunSpec,
    seed: int,
    cfg: SimConfig,
    rig: BenchRig,
    cdm: Cdm,
    tables: dict,
    obstacle: Obstacle | None,
    render_mode: str | int,
    fmt: str,
    progress: bool,
) -> dict:
    r_time, r_fbg, r_ext, r_render, r_hard = _rngs(seed, index)
    run_seed = int(np.random.SeedSequence([seed, 0x7A11, index]).generate_state(1)[0])
    tc_true, tc = camera_times(run.camera_window[0], run.camera_window[1], r_time, cfg.timing)
    if run.render_designated:
        tc_true, tc = tc_true[: cfg.protocol.clip_frames], tc[: cfg.protocol.clip_frames]
    tf_true, tf = fbg_times(0.0, run.duration_s, r_time, cfg.timing)

    # The play operator is path dependent: evaluate it once on both streams' merged times.
    t_all = np.concatenate([tc_true, tf_true])
    order = np.argsort(t_all, kind="stable")
    motor_all = run.cable_at(t_all)
    u_sorted = effective_cable(motor_all[order], cfg.mechanics)
    u_all = np.empty_like(u_sorted)
    u_all[order] = u_sorted
    table = tables[(run.tendon, run.experiment)]
    theta, tension, contact = table.at(u_all)
    nc = tc_true.size
    th_c, th_f = theta[:nc], theta[nc:]

    # ---- FBG
    a = cdm.mean_curvature_matrix(cfg.fbg.centres_mm, cfg.fbg.grating_length_mm)
    kappa = th_f @ a.T
    peaks, temperature = measure(kappa, tension[nc:], tf_true, r_fbg, cfg.fbg)
    run_dir = out / run.name
    _write_fbg_csv(run_dir / "fbg.csv", tf, peaks, cfg.fbg)
    import pyarrow as pa

    tip_f = np.degrees(cdm.tip_angle(th_f))
    fbg_cols: dict[str, Any] = {
        "t_true": _q(tf_true, 30),
        "t": tf,
        "cable_mm": _q(motor_all[nc:], 24),
    }
    for g in range(cfg.fbg.n_gratings):
        fbg_cols[f"kappa_g{g + 1}"] = _q(kappa[:, g], 36)
    fbg_cols.update(
        temperature_K=_q(temperature, 24), tip_angle_deg=_q(tip_f, 20), in_contact=contact[nc:]
    )
    _write_table(out / "truth" / run.name / "fbg.parquet", fbg_cols)

    # ---- camera truth
    s_markers = (np.arange(N_MARKERS) + 0.5) * cfg.mechanics.length_mm / N_MARKERS
    xy = cdm.points_at(th_c, s_markers)  # (F, N, 2)
    z = np.full(xy.shape[:-1] + (1,), cfg.mechanics.tube_radius_mm)
    m_bench = np.concatenate([xy, z], axis=-1)
    m_left = rig.bench_to_left(m_bench)
    frames = [f"{i:06d}" for i in range(nc)]
    hard = [hard_case_of(run, i) if run.render_designated else "" for i in range(nc)]
    n_render = _frames_to_render(run, render_mode, nc)
    visible = _in_image(rig, m_left)
    hard_marker = _hard_markers(hard, r_hard)
    if n_render:
        visible[:n_render] = _render_frames(
            run_dir,
            rig,
            cdm,
            th_c[:n_render],
            m_bench[:n_render],
            obstacle,
            hard,
            hard_marker,
            tc[:n_render],
            r_render,
            fmt,
            cfg.jpeg_quality,
            progress,
        )
    tip_c = np.degrees(cdm.tip_angle(th_c))
    _write_table(
        out / "truth" / run.name / "frames.parquet",
        {
            "frame": pa.array(frames, pa.string()),
            "t_true": _q(tc_true, 30),
            "t": tc,
            "cable_mm": _q(motor_all[:nc], 24),
            "tip_angle_deg": _q(tip_c, 20),
            "in_contact": contact[:nc],
            "hard_case": pa.array(hard, pa.string()),
        },
    )
    f_rep = np.repeat(np.array(frames, dtype=object), N_MARKERS)
    _write_table(
        out / "truth" / run.name / "markers.parquet",
        {
            "frame": pa.array(f_rep, pa.string()),
            "t": np.repeat(tc, N_MARKERS),
            "marker": pa.array(np.tile(np.arange(1, N_MARKERS + 1, dtype=np.int32), nc)),
            "x": _q(m_left[..., 0].ravel(), 16),
            "y": _q(m_left[..., 1].ravel(), 16),
            "z": _q(m_left[..., 2].ravel(), 16),
            "s_mm": np.tile(s_markers, nc),
            "x_bench": _q(xy[..., 0].ravel(), 16),
            "y_bench": _q(xy[..., 1].ravel(), 16),
            "visible_left": visible[..., 0].ravel(),
            "visible_right": visible[..., 1].ravel(),
        },
    )
    verts = cdm.vertices(th_c)  # (F, n + 2, 2): the PRB centreline is exactly this polyline
    nv = verts.shape[1]
    offsets = pa.array(np.arange(nc + 1, dtype=np.int32) * nv)
    write_parquet_atomic(
        out / "truth" / run.name / "shapes.parquet",
        pa.table(
            {
                "frame": pa.array(frames, pa.string()),
                "s_mm": pa.ListArray.from_arrays(offsets, pa.array(np.tile(cdm.s_vertex, nc))),
                "x_bench": pa.ListArray.from_arrays(
                    offsets, pa.array(_q(verts[..., 0].ravel(), 16))
                ),
                "y_bench": pa.ListArray.from_arrays(
                    offsets, pa.array(_q(verts[..., 1].ravel(), 16))
                ),
            }
        ),
        use_byte_stream_split=["s_mm.list.element", "x_bench.list.element", "y_bench.list.element"],
        compression_level=9,
    )

    if n_render < nc:
        _simulated_extraction(run_dir, rig, m_left, frames, tc, cfg.extraction, r_ext)

    obstacle_json = None
    if obstacle is not None:
        obstacle_json = {
            "placement": run.experiment,
            "centre_bench_mm": list(obstacle.centre),
            "radius_mm": obstacle.radius_mm,
        }
    write_json_atomic(
        run_dir / "run.json",
        {
            "run": run.name,
            "experiment": run.experiment,
            "split": run.split,
            "ood": run.ood,
            "tendon": run.tendon,
            "seed": run_seed,
            "frames_rendered": int(n_render),
            "n_frames": int(nc),
            "n_fbg": int(tf.size),
            "obstacle": obstacle_json,
            "bends": [b.to_json() for b in run.bends],
            "camera_window_s": [round(run.camera_window[0], 6), round(run.camera_window[1], 6)],
        },
    )
    return {
        "run": run.name,
        "experiment": run.experiment,
        "split": run.split,
        "ood": run.ood,
        "n_frames": int(nc),
        "n_fbg": int(tf.size),
        "frames_rendered": int(n_render),
        "dt": nearest_dt(tc, tf) if tf.size > 1 and nc else np.zeros(0),
    }


def _q(values: np.ndarray, bits: int) -> np.ndarray:
    """Round to a multiple of ``2**-bits`` (exact in binary). Zeroed low mantissa bits make
    Parquet's byte-stream-split + zstd several times smaller; the quanta used are far below
    every noise level and tolerance (truth positions: 2^-16 mm, about 1.5e-5 mm)."""
    scale = float(2**bits)
    return np.round(np.asarray(values, dtype=np.float64) * scale) / scale


def _write_table(path: Path, columns: dict, schema: Any = None) -> None:
    """Write ``columns`` (a subset of ``schema``'s, when one is given: the markers files keep
    the extraction's column types, :mod:`gtkit.formats.markers`)."""
    import pyarrow as pa

    if schema is not None:
        schema = schema_subset(schema, list(columns))
    table = pa.table(columns, schema=schema)
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    write_parquet_atomic(path, table, use_byte_stream_split=floats or False, compression_level=9)


def _frames_to_render(run: RunSpec, render_mode: str | int, n_frames: int) -> int:
    if render_mode == "none":
        return 0
    if render_mode == "all":
        return n_frames
    return min(int(render_mode), n_frames) if run.render_designated else 0


def _in_image(rig: BenchRig, m_left: np.ndarray) -> np.ndarray:
    w, h = IMAGE_SIZE
    flat = m_left.reshape(-1, 3)
    vis = []
    for which in ("left", "right"):
        uv = rig.calib.project(flat, which) if flat.size else np.zeros((0, 2))
        vis.append(
            (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
        )
    return np.stack(vis, axis=-1).reshape(m_left.shape[:-1] + (2,))


def _hard_markers(hard: list[str], rng: np.random.Generator) -> list[int]:
    # One target marker per contiguous span of glare/hidden frames, away from the ends.
    out, prev, k = [], "", 0
    for case in hard:
        if case in ("glare", "hidden"):
            if case != prev:
                k = int(rng.integers(4, N_MARKERS - 3))
            out.append(k)
        else:
            out.append(0)
        prev = case
    return out


def _render_frames(
    run_dir: Path,
    rig: BenchRig,
    cdm: Cdm,
    theta: np.ndarray,
    m_bench: np.ndarray,
    obstacle: Obstacle | None,
    hard: list[str],
    hard_marker: list[int],
    t_log: np.ndarray,
    rng: np.random.Generator,
    fmt: str,
    quality: int,
    progress: bool,
) -> np.ndarray:
    from ..progress import tqdm
    from .render import Scene, render_pair, write_image

    s_dense = np.linspace(0.0, cdm.params.length_mm, DENSE_POINTS)
    seeds = rng.integers(0, 2**31 - 1, size=theta.shape[0])
    vis = np.zeros((theta.shape[0], N_MARKERS, 2), dtype=bool)
    names: list[str] = []
    for i in tqdm(
        range(theta.shape[0]),
        desc=f"render {run_dir.name}",
        unit="pair",
        file=sys.stderr,
        disable=not progress,
    ):
        c2 = cdm.points_at(theta[i], s_dense)
        centre = np.concatenate([c2, np.zeros((DENSE_POINTS, 1))], axis=1)
        scene = Scene(
            centreline=centre,
            markers=m_bench[i],
            obstacle_xy=None if obstacle is None else np.asarray(obstacle.centre),
            obstacle_radius_mm=10.0 if obstacle is None else obstacle.radius_mm,
            hard_case=hard[i],
            hard_marker=hard_marker[i],
        )
        left, right, v = render_pair(rig, scene, int(seeds[i]))
        name = f"{i:06d}"
        for which, img in (("left", left), ("right", right)):
            write_image(run_dir / "frames" / which / f"{name}.{fmt}", img, jpeg_quality=quality)
        vis[i] = v
        names.append(name)
    write_timestamps(run_dir / "frames" / TIMESTAMPS_CSV, names, list(t_log[: len(names)]))
    return vis


def _fixed(values: np.ndarray, decimals: int) -> Any:
    """Fixed-point decimal strings of non-negative ``values`` (pyarrow string array)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    scale = 10**decimals
    q = np.rint(np.asarray(values, dtype=np.float64) * scale).astype(np.int64)
    if q.size and q.min() < 0:
        raise ValueError("fixed formatting expects non-negative values")
    whole = pc.cast(pa.array(q // scale), pa.string())
    frac = pc.utf8_lpad(pc.cast(pa.array(q % scale), pa.string()), decimals, "0")
    return pc.binary_join_element_wise(whole, frac, ".")


def _write_fbg_csv(path: Path, t: np.ndarray, peaks: np.ndarray, params: FbgParams) -> None:
    import pyarrow.compute as pc

    decimals = max(0, int(np.ceil(-np.log10(params.quantum_pm * 1e-3) - 1e-9)))
    cols = [_fixed(t, 6)] + [
        _fixed(peaks[:, c, g], decimals)
        for c in range(params.n_fibres)
        for g in range(params.n_gratings)
    ]
    rows = pc.binary_join_element_wise(*cols, ",") if cols else None
    body = "\n".join(rows.to_pylist()) if rows is not None and len(rows) else ""
    header = ",".join(["t", *params.columns()])
    write_text_atomic(path, header + "\n" + (body + "\n" if body else ""))


def _triangulate(rig: BenchRig, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
    """Linear triangulation of distorted pixel pairs ``(P, 2)`` -> ``(P, 3)`` mm, left frame."""
    import cv2

    c = rig.calib
    xl = cv2.undistortPoints(uv_l.reshape(-1, 1, 2), c.K1, c.D1).reshape(-1, 2)
    xr = cv2.undistortPoints(uv_r.reshape(-1, 1, 2), c.K2, c.D2).reshape(-1, 2)
    p1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    p2 = np.hstack([c.R, c.T.reshape(3, 1)])
    x4 = cv2.triangulatePoints(p1, p2, xl.T.astype(np.float64), xr.T.astype(np.float64))
    return (x4[:3] / x4[3]).T


# Long (94 lines) on purpose: the extraction's noise model in one place, drawn from one random stream in a fixed order.
def _simulated_extraction(
    run_dir: Path,
    rig: BenchRig,
    m_left: np.ndarray,
    frames: list[str],
    t: np.ndarray,
    p: ExtractionNoiseParams,
    rng: np.random.Generator,
) -> None:
    import pyarrow as pa

    nf, nm = m_left.shape[:2]
    flat = m_left.reshape(-1, 3)
    uv_l = rig.calib.project(flat, "left") + p.pixel_sigma_px * rng.standard_normal(
        (flat.shape[0], 2)
    )
    uv_r = rig.calib.project(flat, "right") + p.pixel_sigma_px * rng.standard_normal(
        (flat.shape[0], 2)
    )
    xyz = _triangulate(rig, uv_l, uv_r) if flat.size else np.zeros((0, 3))
    err_l = (
        np.linalg.norm(rig.calib.project(xyz, "left") - uv_l, axis=1) if flat.size else np.zeros(0)
    )
    err_r = (
        np.linalg.norm(rig.calib.project(xyz, "right") - uv_r, axis=1) if flat.size else np.zeros(0)
    )
    reproj = np.sqrt(0.5 * (err_l**2 + err_r**2))
    xyz, uv_l, uv_r, reproj = (a.reshape(nf, nm, -1) for a in (xyz, uv_l, uv_r, reproj))
    reproj = reproj[..., 0]
    status = np.full((nf, nm), "ok", dtype=object)

    u = rng.random(nf)
    rejected = u < p.reject_prob
    substituted = (~rejected) & (u < p.reject_prob + p.substitute_prob)
    which = rng.integers(1, nm, size=nf)  # 0-based index 1..nm-1: never the base marker
    # Substitute error: mostly along the tube (the constant-curvature fill-in slides along the
    # arc), magnitude spread up to substitute_error_mm.
    mag = p.substitute_error_mm * np.sqrt(rng.random(nf))
    direction = rng.standard_normal((nf, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    for f in np.flatnonzero(substituted):
        k = which[f]
        xyz[f, k] = m_left[f, k] + mag[f] * direction[f]
        uv_l[f, k] = np.nan
        uv_r[f, k] = np.nan
        reproj[f, k] = np.nan
        status[f, k] = "substituted"

    keep = ~rejected
    rows = np.repeat(keep, nm)
    frame_arr = np.repeat(np.array(frames, dtype=object), nm)[rows]
    # Quanta of 2^-12 mm and 2^-8 px are 1/50 and 1/25 of the noise they carry.
    _write_table(
        run_dir / "markers.parquet",
        {
            "frame": pa.array(frame_arr, pa.string()),
            "t": np.repeat(t, nm)[rows],
            "marker": pa.array(np.tile(np.arange(1, nm + 1, dtype=np.int32), nf)[rows]),
            "x": _q(xyz[..., 0].ravel()[rows], 12),
            "y": _q(xyz[..., 1].ravel()[rows], 12),
            "z": _q(xyz[..., 2].ravel()[rows], 12),
            "u_left": _q(uv_l[..., 0].ravel()[rows], 8),
            "v_left": _q(uv_l[..., 1].ravel()[rows], 8),
            "u_right": _q(uv_r[..., 0].ravel()[rows], 8),
            "v_right": _q(uv_r[..., 1].ravel()[rows], 8),
            "reproj_err": _q(reproj.ravel()[rows], 12),
            "status": pa.array(status.ravel()[rows], pa.string()),
        },
        markers_schema(),
    )

    f_status = np.where(rejected, "rejected", np.where(substituted, "substituted", "ok"))
    reason = np.where(rejected, "too_many_outliers", "")
    spur = rng.poisson(p.spurious_blob_rate, size=(nf, 2))
    n_blobs = np.where(substituted[:, None], nm - 1, nm) + spur
    n_out = np.where(rejected, 2 + rng.poisson(0.5, nf), substituted.astype(np.int64))
    with np.errstate(all="ignore"):
        max_err = np.where(
            rejected, np.nan, np.nanmax(np.where(status == "ok", reproj, np.nan), axis=1)
        )
    _write_table(
        frames_path(run_dir / "markers.parquet"),
        {
            "frame": pa.array(frames, pa.string()),
            "t": t,
            "status": pa.array(f_status.tolist(), pa.string()),
            "reason": pa.array(reason.tolist(), pa.string()),
            "n_left": pa.array(n_blobs[:, 0].astype(np.int32)),
            "n_right": pa.array(n_blobs[:, 1].astype(np.int32)),
            "n_outliers": pa.array(n_out.astype(np.int32)),
            "max_reproj_err": _q(max_err, 12),
        },
        frames_schema(),
    )


def config_dict(config: SimConfig) -> dict:
    """JSON-ready dict of a :class:`SimConfig`."""
    return _cfg.as_dict(config)


__all__ = ["ExtractionNoiseParams", "SimConfig", "config_dict", "simulate"]
