"""One Rerun recording (``.rrd``) of a run, time-aligned on the rig clock (``gtkit[rerun]``).

:func:`log_run` reads what gtkit already wrote (``markers.parquet`` and its frame table through
:mod:`gtkit.inspection.inspector`, ``stereo.yaml`` through :mod:`gtkit.camera`, ``fbg.csv`` through
:mod:`gtkit.fbg.processing`, a model through :func:`gtkit.shape.onnx_model.load_estimator`) and logs it so a
person can scrub through a run in the Rerun viewer: the stereo images, the detections, the
triangulated chain, the FBG signals and, with a model, the estimate beside the truth.

Timelines: ``rig_time`` (duration, s on the rig clock: the frames' ``t`` and the FBG log's
``t``, the clock ``gtkit pair`` pairs on) and ``frame`` (sequence, index of the camera frame in
time order). Entity paths (all 3-D in the left camera frame, mm; pixels in the original,
distorted images):

======================================  =============================================  =========
entity                                  content                                        when
======================================  =============================================  =========
``world``                               view coordinates RDF (x right, y down, z fwd)  static
``world/camera_left``, ``_right``       Transform3D (right: ``-R^T T``, ``R^T``) and   static
                                        Pinhole (K, image size) from stereo.yaml
``world/frusta``                        LineStrips3D: both frusta, undistorted corners static
                                        (:func:`gtkit.inspection.inspector.camera_frustum`)
``world/bending_plane``                 Mesh3D: the TLS plane over all good frames     static
``world/markers``                       Points3D, 30 per frame, coloured by status:    per frame
                                        green ok, magenta substituted, grey the last
                                        good shape of a rejected frame
``world/centreline``                    LineStrips3D through the markers               per frame
``world/frame_status``                  TextLog ``ok`` / ``substituted`` /             per frame
                                        ``rejected: <reason>``
``world/camera_{left,right}/image``     EncodedImage, every ``image_step``-th frame    per frame
``.../image/detections``                Points2D: the chain's centroids, labelled with per frame
                                        their order number (1 = base)
``.../image/reprojected``               Points2D: 3-D markers through the full lens     per frame
                                        model (:meth:`StereoCalib.project`)
``fbg/raw/ch{c}_p{g}``                  Scalars: peak wavelength, nm                    per sample
``fbg/corrected/ch{c}_p{g}``            Scalars: reference-subtracted, mode-corrected   per sample
                                        shift, nm (the network's input)
``estimate/shape``                      LineStrips2D + ``estimate/markers`` Points2D:  per frame
                                        the MC mean, mm, marker 1 at the origin
``estimate/sigma``                      Boxes2D: +-3 sigma per marker, mm               per frame
``estimate/truth``                      LineStrips2D: the triangulated shape in the     per frame
                                        same frame (x, y relative to marker 1)
``estimate/sigma_max_mm``               Scalars: largest per-coordinate sigma, mm       per frame
``estimate/warning``                    Scalars: 1 when sigma exceeds the threshold     per frame
======================================  =============================================  =========

The estimate uses the FBG sample nearest each frame (as pairing does) and the model's own
reference and mode correction with the reference re-taken from this log's quiet start, as
``gtkit pair`` does. Reading a recording back: :func:`summarise_rrd`, :func:`entity_rows`.
"""

from __future__ import annotations

import hashlib
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import GtkitError, InputError
from ..extras import require
from ..formats.markers import MarkerTable, frames_path, read_frames_table, read_markers
from ..geometry import BendingPlane, camera_frustum, fit_bending_plane
from .inspector import (
    COLOUR_GHOST,
    COLOUR_LEFT_CAMERA,
    COLOUR_PLANE,
    COLOUR_RIGHT_CAMERA,
    COLOUR_SUBSTITUTED,
    IMAGE_SUFFIXES,
    display_available,
    shapes_of,
)

COLOUR_OK = (0.15, 0.75, 0.25)
COLOUR_ESTIMATE = (0.10, 0.45, 0.95)
COLOUR_TRUTH = (0.20, 0.20, 0.20)


@dataclass(frozen=True)
class RunInputs:
    """What :func:`log_run` reads for one run (None where absent)."""

    run: str
    markers: Path
    calib: Path | None = None
    frames_dir: Path | None = None
    fbg_csv: Path | None = None
    model: Path | None = None


@dataclass
class RerunSummary:
    """What went into the recording: frames, images, FBG samples, estimates, entity paths."""

    path: Path
    run: str
    frames: int = 0
    images: int = 0
    fbg_samples: int = 0
    estimates: int = 0
    warnings: int = 0
    entities: list[str] = field(default_factory=list)


def resolve_inputs(
    target: str | os.PathLike[str],
    *,
    recording: str | os.PathLike[str] | None = None,
    run: str | None = None,
    calib: str | os.PathLike[str] | None = None,
    model: str | os.PathLike[str] | None = None,
    frames_dir: str | os.PathLike[str] | None = None,
) -> RunInputs:
    """Find one run's files from a ``gtkit run`` RESULTS folder or a ``markers.parquet``.

    RESULTS: the run is ``run`` (or the first under ``RESULTS/extract/``); the calibration
    ``RESULTS/calib/stereo.yaml``, the model ``RESULTS/model/dse.onnx`` or ``dse.pt`` unless
    given; images and ``fbg.csv`` from ``recording/<run>/`` (``recording`` is the folder
    ``gtkit run`` was given). A markers file: images and ``fbg.csv`` beside it (or in
    ``recording``).

    Raises:
        InputError: no markers file, or an unknown run.
    """
    t = Path(target)
    if t.is_dir():
        extract = t / "extract"
        runs = sorted(p.parent.name for p in extract.glob("*/markers.parquet"))
        if not runs:
            raise InputError(f"{t}: no extract/<run>/markers.parquet (not a gtkit run folder)")
        name = run or runs[0]
        if name not in runs:
            raise InputError(f"{t}: no run {name!r} (runs: {', '.join(runs)})")
        markers = extract / name / "markers.parquet"
        calib = calib or (t / "calib" / "stereo.yaml")
        if model is None:
            for cand in (t / "model" / "dse.onnx", t / "model" / "dse.pt"):
                if cand.is_file():
                    model = cand
                    break
        run_dir = Path(recording) / name if recording else None
    else:
        if not t.is_file():
            raise InputError(f"{t}: markers file or results folder not found")
        markers = t
        name = run or t.parent.name
        run_dir = Path(recording) / name if recording else t.parent
    fdir = Path(frames_dir) if frames_dir else (run_dir / "frames" if run_dir else None)
    fbg = run_dir / "fbg.csv" if run_dir else None
    return RunInputs(
        run=name,
        markers=markers,
        calib=Path(calib) if calib and Path(calib).is_file() else None,
        frames_dir=fdir if fdir and (fdir / "left").is_dir() else None,
        fbg_csv=fbg if fbg and fbg.is_file() else None,
        model=Path(model) if model else None,
    )


def _u8(c: tuple[float, float, float]) -> list[int]:
    return [int(round(v * 255)) for v in c]


def _image_index(side_dir: Path) -> dict[str, Path]:
    return {p.stem: p for p in sorted(side_dir.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}


# Long (138 lines) on purpose: the recording's entity tree logged in timeline order (docs/inspect.md lists it).
def log_run(
    inputs: RunInputs,
    out_rrd: str | os.PathLike[str],
    *,
    image_step: int = 1,
    spawn: bool = False,
    reference_s: float | None = None,
    k: int = 50,
    seed: int = 0,
    plane_margin_mm: float = 3.0,
    frustum_depth_mm: float = 30.0,
) -> RerunSummary:
    """Write one run as a Rerun recording (entity paths in the module docstring).

    Args:
        inputs: from :func:`resolve_inputs`.
        out_rrd: the ``.rrd`` to write (written beside and renamed into place when complete).
        image_step: log the images of every ``image_step``-th frame (0: none); the detections,
            markers and estimates are logged for every frame.
        spawn: also stream to a Rerun viewer spawned on this machine (needs a display).
        reference_s: FBG reference window from the log's start, s; None: its detected quiet
            start (as ``gtkit pair``).
        k, seed: MC-dropout passes and seed of the estimate (with a model).

    Raises:
        MissingExtraError: rerun-sdk is not installed; GtkitError: ``spawn`` without a display.
    """
    rr = require("rerun", "gtkit inspect --rerun")
    if spawn and not display_available():
        raise GtkitError(
            "--rerun-spawn needs a display ($DISPLAY/$WAYLAND_DISPLAY); "
            f"open the file later with `rerun {out_rrd}`"
        )
    out = Path(out_rrd)
    out.parent.mkdir(parents=True, exist_ok=True)
    table = read_markers(inputs.markers, incomplete="keep")
    shapes = shapes_of(table)
    ft = frames_path(inputs.markers)
    info = {i.frame: i for i in read_frames_table(ft)} if ft.is_file() else {}
    t_of = _frame_times(table, info)
    order = sorted(set(shapes) | set(info), key=lambda f: (t_of.get(f, np.inf), f))
    calib = None
    if inputs.calib is not None:
        from ..camera import load_stereo

        calib = load_stereo(inputs.calib)
    uv = _detections(table)

    rid = hashlib.sha256(f"{inputs.markers.resolve()}:{inputs.run}".encode()).hexdigest()[:32]
    rec = rr.RecordingStream("gtkit", recording_id=rid)
    tmp = out.with_name(f".{out.name}.tmp")
    if spawn:
        # the viewer and the file both get every message: two sinks on one stream
        rr.spawn(connect=False)
        rec.set_sinks(rr.FileSink(str(tmp)), rr.GrpcSink())
    else:
        rec.save(str(tmp))
    summary = RerunSummary(path=out, run=inputs.run)
    try:
        _log_static(rr, rec, calib, shapes, info, plane_margin_mm, frustum_depth_mm)
        images = {}
        if inputs.frames_dir is not None and image_step > 0:
            images = {s: _image_index(inputs.frames_dir / s) for s in ("left", "right")}
        last_good: str | None = None
        for idx, f in enumerate(order):
            t = t_of.get(f)
            if t is None or not np.isfinite(t):
                continue
            rec.set_time("rig_time", duration=float(t))
            rec.set_time("frame", sequence=idx)
            fi = info.get(f)
            rejected = (fi is not None and fi.status == "rejected") or f not in shapes
            if rejected:
                reason = fi.reason if fi is not None and fi.reason else "no markers"
                rec.log("world/frame_status", rr.TextLog(f"rejected: {reason}", level="WARN"))
                if last_good is not None:
                    g = shapes[last_good]
                    rec.log(
                        "world/markers",
                        rr.Points3D(g.points, colors=_u8(COLOUR_GHOST), radii=0.25),
                    )
                    rec.log(
                        "world/centreline",
                        rr.LineStrips3D([g.points], colors=_u8(COLOUR_GHOST), radii=0.08),
                    )
            else:
                s = shapes[f]
                last_good = f
                cols = np.tile(_u8(COLOUR_OK), (len(s.points), 1))
                cols[s.substituted] = _u8(COLOUR_SUBSTITUTED)
                rec.log(
                    "world/markers",
                    rr.Points3D(
                        s.points, colors=cols, radii=0.25, labels=[str(m) for m in s.markers]
                    ),
                )
                rec.log(
                    "world/centreline",
                    rr.LineStrips3D([s.points], colors=_u8(COLOUR_OK), radii=0.08),
                )
                status = "substituted" if s.substituted.any() else "ok"
                rec.log("world/frame_status", rr.TextLog(status, level="INFO"))
                for side in ("left", "right"):
                    base = f"world/camera_{side}/image"
                    if f in uv:
                        mk, pts = uv[f][side]
                        good = np.all(np.isfinite(pts), axis=1)
                        rec.log(
                            f"{base}/detections",
                            rr.Points2D(
                                pts[good],
                                labels=[str(m) for m in mk[good]],
                                colors=[0, 220, 255],
                                radii=2.0,
                            ),
                        )
                    if calib is not None:
                        rec.log(
                            f"{base}/reprojected",
                            rr.Points2D(
                                calib.project(s.points, side), colors=[255, 220, 0], radii=1.5
                            ),
                        )
            summary.frames += 1
            if images and idx % image_step == 0:
                for side in ("left", "right"):
                    p = images[side].get(f)
                    if p is not None:
                        rec.log(f"world/camera_{side}/image", rr.EncodedImage(path=p))
                        summary.images += 1
        if inputs.fbg_csv is not None:
            _log_fbg(rr, rec, inputs, order, t_of, shapes, info, reference_s, k, seed, summary)
        rec.flush()
    finally:
        rec.disconnect()
    os.replace(tmp, out)
    summary.entities = sorted(summarise_rrd(out)["entities"])
    return summary


def _frame_times(table: MarkerTable, info: dict[str, Any]) -> dict[str, float]:
    """Frame -> t (s): the frame table's time, else the markers' (rejected frames have only
    the former)."""
    t_of = {f: float(i.t) for f, i in info.items() if np.isfinite(i.t)}
    for f, t in zip(table.frames.tolist(), table.t.tolist(), strict=True):
        if np.isfinite(t):
            t_of.setdefault(str(f), float(t))
    return t_of


def _detections(table: MarkerTable) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Per frame and view, the chain's markers and their centroids ``(N, 2)`` px (empty where
    the file lacks the ``u_*, v_*`` columns)."""
    if np.isnan(table.uv_left).all() and np.isnan(table.uv_right).all():
        return {}
    ids = np.arange(1, table.n_markers + 1)
    out: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for k, f in enumerate(table.frames.tolist()):
        have = table.present[k]
        out[str(f)] = {
            "left": (ids[have], table.uv_left[k][have]),
            "right": (ids[have], table.uv_right[k][have]),
        }
    return out


def _log_static(rr, rec, calib, shapes, info, margin, depth) -> None:
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    if calib is not None:
        w, h = calib.image_size
        strips, colours = [], []
        for side, colour in (("left", COLOUR_LEFT_CAMERA), ("right", COLOUR_RIGHT_CAMERA)):
            K, _, R, T = calib.camera(side)
            # X_cam = R X_left + T: the camera sits at -R^T T with axes R^T in the left frame
            rec.log(
                f"world/camera_{side}",
                rr.Transform3D(translation=-(R.T @ T), mat3x3=R.T),
                static=True,
            )
            rec.log(
                f"world/camera_{side}",
                rr.Pinhole(
                    image_from_camera=K,
                    resolution=[w, h],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=depth,
                ),
                static=True,
            )
            v, e = camera_frustum(calib, side, depth)
            strips += [v[list(pair)] for pair in e]
            colours += [_u8(colour)] * len(e)
        rec.log("world/frusta", rr.LineStrips3D(strips, colors=colours, radii=0.1), static=True)
    good = [s.points for f, s in shapes.items() if not (f in info and info[f].status == "rejected")]
    plane: BendingPlane | None = None
    try:  # the viewer's threshold: a straight CDM spans a line, not a plane
        plane = fit_bending_plane(np.vstack(good), margin_mm=margin, min_aspect=0.01)
    except (InputError, ValueError):  # ValueError: no good frame at all (vstack of nothing)
        plane = None
    if plane is not None:
        tris = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], dtype=np.uint32)
        rec.log(
            "world/bending_plane",
            rr.Mesh3D(
                vertex_positions=plane.corners,
                triangle_indices=tris,
                vertex_colors=np.tile(_u8(COLOUR_PLANE) + [90], (4, 1)),
            ),
            static=True,
        )


def _log_fbg(rr, rec, inputs, order, t_of, shapes, info, reference_s, k, seed, summary) -> None:
    from ..fbg.processing import FbgLayout, FbgProcessor, read_fbg_csv, reference_state

    est = None
    if inputs.model is not None:
        from ..live.stream import processor_of
        from ..shape.onnx_model import load_estimator

        est = load_estimator(inputs.model)
        proc = processor_of(est)
        layout = proc.layout
    else:
        layout = FbgLayout()
    log = read_fbg_csv(inputs.fbg_csv, layout)
    if reference_s is not None:
        ref = reference_state(log, window_s=(float(log.t[0]), float(log.t[0]) + reference_s))
    else:
        try:
            ref = reference_state(log)
        except InputError as exc:
            print(f"gtkit inspect --rerun: {exc}; using the first 1 s", file=sys.stderr)
            ref = reference_state(log, window_s=(float(log.t[0]), float(log.t[0]) + 1.0))
    proc = proc.with_reference(ref) if est is not None else FbgProcessor(ref, layout)
    ok = log.valid & np.isfinite(log.t)
    t = log.t[ok]
    peaks = log.peaks[ok]
    feats = proc.features(peaks)
    time_col = [rr.TimeColumn("rig_time", duration=t)]
    for c in range(layout.fibres):
        for g in range(layout.gratings):
            name = f"ch{c + 1}_p{g + 1}"
            rec.send_columns(
                f"fbg/raw/{name}",
                indexes=time_col,
                columns=rr.Scalars.columns(scalars=peaks[:, c, g]),
            )
            rec.send_columns(
                f"fbg/corrected/{name}",
                indexes=time_col,
                columns=rr.Scalars.columns(scalars=feats[:, c * layout.gratings + g]),
            )
    summary.fbg_samples = int(len(t))
    if est is None or len(t) == 0:
        return
    frames = [f for f in order if f in t_of and np.isfinite(t_of[f])]
    ft = np.array([t_of[f] for f in frames])
    nearest = np.clip(np.searchsorted(t, ft), 1, len(t) - 1)
    nearest -= (ft - t[nearest - 1]) < (t[nearest] - ft)
    shape, sigma = est.predict(feats[nearest], k=k, seed=seed)
    threshold = float(getattr(est, "sigma_threshold_mm", np.inf))
    index = {f: i for i, f in enumerate(order)}
    for j, f in enumerate(frames):
        rec.set_time("rig_time", duration=float(ft[j]))
        rec.set_time("frame", sequence=index[f])
        sh, sg = shape[j], sigma[j]
        smax = float(sg.max())
        warn = smax > threshold
        col = [230, 40, 40] if warn else _u8(COLOUR_ESTIMATE)
        rec.log("estimate/shape", rr.LineStrips2D([sh], colors=col, radii=0.05))
        rec.log("estimate/markers", rr.Points2D(sh, colors=col, radii=0.15))
        rec.log("estimate/sigma", rr.Boxes2D(centers=sh, half_sizes=3.0 * sg, colors=col))
        rec.log("estimate/sigma_max_mm", rr.Scalars(smax))
        rec.log("estimate/warning", rr.Scalars(float(warn)))
        s = shapes.get(f)
        if s is not None and not (f in info and info[f].status == "rejected"):
            rec.log(
                "estimate/truth",
                rr.LineStrips2D(
                    [s.points[:, :2] - s.points[0, :2]], colors=_u8(COLOUR_TRUTH), radii=0.03
                ),
            )
        summary.estimates += 1
        summary.warnings += int(warn)


# --------------------------------------------------------------------------------------------
# reading a recording back


def summarise_rrd(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Entities of a ``.rrd`` with their row counts, timelines and components.

    Returns:
        ``{"entities": {path: {"rows": n, "static": bool, "timelines": [...],
        "components": [...]}}, "timelines": {name: (min, max)}}`` (durations in s).
    """
    rr = require("rerun", "reading a Rerun recording")
    import pyarrow as pa

    reader = rr.chunk.RrdReader(str(path))
    ents: dict[str, dict[str, Any]] = {}
    spans: dict[str, list[float]] = {}
    for ch in reader.stream():
        e = ch.entity_path
        if e.startswith("/__"):
            continue
        rb = ch.to_record_batch()
        d = ents.setdefault(
            e.lstrip("/"),
            {"rows": 0, "static": ch.is_static, "timelines": set(), "components": set()},
        )
        d["rows"] += ch.num_rows
        d["timelines"] |= set(ch.timeline_names)
        d["components"] |= {n for n in rb.schema.names if ":" in n}
        for tl in ch.timeline_names:
            col = rb.column(tl)
            if pa.types.is_duration(col.type):
                v = col.cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
            elif pa.types.is_integer(col.type):
                v = col.to_numpy(zero_copy_only=False).astype(np.float64)
            else:
                continue
            lo, hi = spans.get(tl, [np.inf, -np.inf])
            spans[tl] = [min(lo, float(v.min())), max(hi, float(v.max()))]
    for d in ents.values():
        d["timelines"] = sorted(d["timelines"])
        d["components"] = sorted(d["components"])
    return {"entities": ents, "timelines": {k: tuple(v) for k, v in spans.items()}}


def entity_rows(
    path: str | os.PathLike[str], entity: str, component: str, timeline: str = "frame"
) -> list[tuple[float, Any]]:
    """``[(time, value)]`` of one component of one entity, sorted by ``timeline``
    (durations in s, sequences as numbers); ``value`` as Python lists (Arrow ``to_pylist``)."""
    rr = require("rerun", "reading a Rerun recording")
    import pyarrow as pa

    rows: list[tuple[float, Any]] = []
    want = "/" + entity.lstrip("/")
    for ch in rr.chunk.RrdReader(str(path)).stream():
        if ch.entity_path != want:
            continue
        rb = ch.to_record_batch()
        if component not in rb.schema.names:
            continue
        if ch.is_static:
            times = [float("nan")] * rb.num_rows
        else:
            col = rb.column(timeline)
            if pa.types.is_duration(col.type):
                times = list(col.cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9)
            else:
                times = [float(v) for v in col.to_pylist()]
        rows += list(zip(times, rb.column(component).to_pylist(), strict=True))
    rows.sort(key=lambda tv: tv[0])
    return rows
