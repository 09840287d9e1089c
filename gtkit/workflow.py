"""``gtkit run``: the main job, from a recording folder to a trained model and a report.

Stages, in order (outputs under ``RESULTS``)::

    calibrate  REC/calib/{left,right}/*        -> calib/stereo.yaml (+ report PNGs)
    extract    REC/<run>/frames/ (every run)   -> extract/<run>/markers.parquet (+ frames table)
    pair       fbg.csv, run.json, markers      -> dataset.parquet (+ plots/<run>.png)
    train      dataset.parquet                 -> model/dse.pt, model/tpe.pt, baselines
    evaluate   models + dataset                -> report/index.md, report/metrics.json, PNGs

Every stage records a fingerprint of what it consumed (the content of produced inputs, the
size and modification time of raw recording files, its own parameters and the gtkit version) in
``RESULTS/.stamps/<stage>.json``. A stage whose fingerprint is unchanged and whose outputs exist
is skipped, so a second run with nothing changed does no work, and a changed parameter reruns
only that stage and the stages whose inputs it changes.

A run's markers come from extracting its frames when every camera frame was recorded as an
image; a run without frames (or with only some: the simulator renders a subset) uses the
recording's own ``<run>/markers.parquet``; frames of such a run are still extracted, into
``extract_qa/<run>/``, so extraction can be checked against the truth there.

All parameters live in one TOML file (``REC/gtkit.toml`` or ``--config``), one table per stage:
``[calibrate]`` (``board = {cols, rows, square_mm}`` or from ``REC/calib/board.json``, plus
:class:`gtkit.calibration.pipeline.CalibrateOptions`), ``[extract]`` (:class:`gtkit.extraction.params.ExtractParams`),
``[dataset]`` (:class:`gtkit.dataset.builder.DatasetConfig`), ``[train]`` (:class:`gtkit.shape.network.TrainConfig`),
``[train_tpe]`` (overrides for the tip-only model), ``[evaluate]`` (:class:`gtkit.evaluation.metrics.EvalConfig`)
and ``[run]`` (:class:`RunOptions`). The complete configuration actually used, defaults
included, is written to ``RESULTS/gtkit.toml``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import STAGE_SECTIONS
from .errors import ConfigError, InputError, text_of_file
from .formats.recording import discover_runs, read_run_json
from .formats.vocab import STAGES
from .io import write_bytes_atomic, write_json_atomic, write_text_atomic

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@dataclass(frozen=True)
class RunOptions:
    """Options of the pipeline itself.

    Attributes:
        tpe: also train the tip-only (TPE) network for Table I (else the DSE model's tip is used).
        num_threads: worker threads for extraction and calibration (0 = all cores; the old key
            ``threads`` is accepted).
        force: stages to rerun even if their fingerprint is unchanged.
    """

    CONFIG_ALIASES = {"threads": "num_threads"}

    tpe: bool = True
    num_threads: int = 0
    force: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.num_threads < 0:
            raise ConfigError(f"num_threads must be >= 0 (0 = all cores), got {self.num_threads}")
        unknown = sorted(set(self.force) - set(STAGES))
        if unknown:
            raise ConfigError(
                f"force: unknown stage(s) {', '.join(unknown)} (stages: {', '.join(STAGES)})"
            )


@dataclass
class StageReport:
    """What one stage did: ``ran`` or ``skipped``, wall time (s), outputs, a one-line note."""

    name: str
    status: str = "pending"
    seconds: float = 0.0
    outputs: list[str] = field(default_factory=list)
    note: str = ""


@dataclass
class RunResult:
    """The outcome of :func:`run`: per-stage reports, the report path, the table rows."""

    results: Path
    stages: list[StageReport]
    report: Path | None
    table_rows: list[str]
    seconds: float


# -- configuration --------------------------------------------------------------------------------
def load_run_config(
    recording: Path, config: str | os.PathLike[str] | None
) -> tuple[dict[str, Any], str]:
    """Read the TOML config (explicit path, else ``REC/gtkit.toml``, else empty)."""
    path = Path(config) if config is not None else recording / "gtkit.toml"
    if config is not None and not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    if not path.is_file():
        return {}, "defaults"
    try:
        data = tomllib.loads(text_of_file(path, "config file"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from None
    known = set(STAGE_SECTIONS) | {a for al in STAGE_SECTIONS.values() for a in al}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            f"{path}: unknown table(s) {', '.join(unknown)} (known: {', '.join(STAGE_SECTIONS)})"
        )
    return data, str(path)


def _plain(obj: Any) -> Any:
    """Dataclasses / tuples / paths -> TOML-friendly values (None dropped)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: _plain(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if getattr(obj, f.name) is not None
        }
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


@dataclass(frozen=True)
class PipelineConfig:
    """The parsed parameters of every stage (see the module docstring)."""

    board: Any
    calibrate: Any
    extract: Any
    dataset: Any
    train: Any
    train_tpe: Any
    evaluate: Any
    run: RunOptions
    source: str

    def section(self, name: str) -> dict[str, Any]:
        """The TOML-ready dict of one stage's parameters (what its fingerprint covers)."""
        if name == "calibrate":
            return {"board": _plain(self.board), "options": _plain(self.calibrate)}
        if name == "train":
            return {
                "dse": _plain(self.train),
                "tpe": _plain(self.train_tpe) if self.run.tpe else None,
            }
        return _plain(getattr(self, {"pair": "dataset"}.get(name, name)))

    def to_toml(self) -> str:
        import tomli_w

        # TOML has no null: a board that is neither configured nor in calib/board.json is
        # left out (the calibrate stage then says what to do).
        board = {} if self.board is None else {"board": _plain(self.board)}
        doc = {
            "calibrate": {**board, **_plain(self.calibrate)},
            "extract": _plain(self.extract),
            "dataset": _plain(self.dataset),
            "train": _plain(self.train),
            "train_tpe": _plain(self.train_tpe),
            "evaluate": _plain(self.evaluate),
            "run": _plain(self.run),
        }
        return f"# gtkit run: the configuration used (source: {self.source})\n" + tomli_w.dumps(doc)


def parse_config(recording: Path, data: dict[str, Any], source: str) -> PipelineConfig:
    """Turn the TOML tables into the stages' parameter objects, defaults filled in."""
    from .calibration.pipeline import CalibrateOptions, as_board, read_board_json
    from .config import from_mapping, section_of
    from .dataset.builder import DatasetConfig
    from .evaluation.metrics import EvalConfig
    from .extraction.params import ExtractParams
    from .shape.network import TrainConfig

    cal = dict(data.get("calibrate", {}))
    board_spec = cal.pop("board", None)
    if board_spec is not None:
        board = as_board(board_spec)
    elif (recording / "calib" / "board.json").is_file():
        board = read_board_json(recording / "calib" / "board.json")
    else:
        board = None
    run_opts = from_mapping(RunOptions, data.get("run", {}), f"{source} [run]")
    cal.setdefault("num_threads", run_opts.num_threads or None)
    calib_opts = from_mapping(CalibrateOptions, cal, f"{source} [calibrate]")
    extract = from_mapping(ExtractParams, data.get("extract", {}), f"{source} [extract]")
    dataset_table, dataset_where = section_of(data, "dataset", source)
    dataset = from_mapping(
        DatasetConfig, dataset_table if dataset_where != source else {}, dataset_where
    )
    train = from_mapping(
        TrainConfig, {"variant": "dse", **data.get("train", {})}, f"{source} [train]"
    )
    tpe_over = {
        **{k: v for k, v in data.get("train", {}).items()},
        **data.get("train_tpe", {}),
        "variant": "tpe",
    }
    train_tpe = from_mapping(TrainConfig, tpe_over, f"{source} [train_tpe]")
    evaluate = from_mapping(EvalConfig, data.get("evaluate", {}), f"{source} [evaluate]")
    return PipelineConfig(
        board, calib_opts, extract, dataset, train, train_tpe, evaluate, run_opts, source
    )


# -- fingerprints ---------------------------------------------------------------------------------
_HASH_CACHE: dict[tuple[str, int, int], str] = {}


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes (cached per path, size and mtime within this process)."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASH_CACHE:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        _HASH_CACHE[key] = h.hexdigest()
    return _HASH_CACHE[key]


def tree_digest(folder: Path) -> str:
    """Digest of a folder of raw recording files by name, size and mtime (thousands of frames:
    re-reading them all to decide whether to skip would cost as much as the stage)."""
    h = hashlib.sha256()
    if folder.exists():
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                st = p.stat()
                h.update(f"{p.relative_to(folder)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _fingerprint(stage: str, params: Any, inputs: dict[str, str]) -> str:
    from . import __version__

    blob = json.dumps(
        {"stage": stage, "gtkit": __version__, "params": params, "inputs": inputs},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


class _Stamps:
    def __init__(self, results: Path, force: tuple[str, ...]) -> None:
        self.dir = results / ".stamps"
        self.force = set(force)

    def fresh(self, key: str, fp: str, outputs: list[Path]) -> bool:
        if key.split(":")[0] in self.force:
            return False
        p = self.dir / f"{key.replace(':', '__')}.json"
        if not p.is_file() or not all(o.exists() for o in outputs):
            return False
        try:
            return json.loads(p.read_text())["fingerprint"] == fp
        except (OSError, ValueError, KeyError):
            return False

    def record(self, key: str, fp: str) -> None:
        write_json_atomic(self.dir / f"{key.replace(':', '__')}.json", {"fingerprint": fp})


# -- recording layout -----------------------------------------------------------------------------
def frames_complete(run: Path) -> bool:
    """True when every camera frame of ``run`` exists as an image pair (so extraction is the
    source of its markers); False for runs with no frames or only some rendered."""
    frames = run / "frames"
    if not (frames / "left").is_dir():
        return False
    if not (run / "markers.parquet").is_file():
        return True
    meta = read_run_json(run / "run.json")
    n_frames = int(meta.get("n_frames", -1))
    n_images = sum(1 for _ in (frames / "left").iterdir())
    return n_frames >= 0 and n_images >= n_frames


# -- the pipeline ---------------------------------------------------------------------------------
# Long (262 lines) on purpose: the stage list declared once, as stage() calls with their inputs and outputs; each stage body is a nested helper.
def run(
    recording: str | os.PathLike[str] = "sample_data",
    results: str | os.PathLike[str] = "results",
    *,
    config: str | os.PathLike[str] | None = None,
    force: tuple[str, ...] = (),
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    calib: str | os.PathLike[str] | None = None,
) -> RunResult:
    """Run calibrate -> extract -> pair -> train -> evaluate on a recording folder.

    Args:
        recording: the recording folder (docs/formats.md).
        results: output folder (created).
        config: TOML file with the stages' parameters (default ``REC/gtkit.toml`` if present).
        force: stages to rerun even when up to date (added to ``[run] force``).
        progress: show the stage progress bar (stderr).
        log: where one-line stage messages go (default: stderr).
        calib: an existing ``stereo.yaml`` to use instead of calibrating from ``REC/calib/``
            (e.g. a simulated recording's ``truth/stereo.yaml``); copied to
            ``RESULTS/calib/stereo.yaml``.
    Returns:
        :class:`RunResult`.
    """
    from .progress import draws_bars, tqdm

    t_start = time.perf_counter()
    rec = Path(recording)
    out = Path(results)
    if not rec.is_dir():
        raise InputError(f"{rec}: recording folder not found")
    say = log or (lambda msg: tqdm.write(msg, file=sys.stderr))
    data, source = load_run_config(rec, config)
    cfg = parse_config(rec, data, source)
    unknown = sorted(set(force) - set(STAGES))
    if unknown:
        raise ConfigError(
            f"unknown stage(s) to force: {', '.join(unknown)} (stages: {', '.join(STAGES)})"
        )
    if force:
        cfg = dataclasses.replace(
            cfg, run=dataclasses.replace(cfg.run, force=tuple(cfg.run.force) + tuple(force))
        )
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "gtkit.toml", cfg.to_toml())
    stamps = _Stamps(out, cfg.run.force)
    runs = discover_runs(rec)
    reports: list[StageReport] = []
    # In a log (stderr not a terminal) the one line per stage from `say` is the progress.
    bar = tqdm(
        total=len(STAGES),
        desc="gtkit run",
        unit="stage",
        disable=not progress or not draws_bars(sys.stderr),
        file=sys.stderr,
        bar_format="{desc}: {n}/{total} stages |{bar}| {elapsed} {postfix}",
    )

    def stage(
        name: str,
        key: str,
        params: Any,
        inputs: dict[str, str],
        outputs: list[Path],
        work: Callable[[], str],
    ) -> StageReport:
        rep = StageReport(key, outputs=[str(o) for o in outputs])
        fp = _fingerprint(key, params, inputs)
        if stamps.fresh(key, fp, outputs):
            rep.status = "skipped"
            rep.note = "up to date"
        else:
            bar.set_postfix_str(key)
            t0 = time.perf_counter()
            rep.note = work() or ""
            rep.seconds = time.perf_counter() - t0
            rep.status = "ran"
            stamps.record(key, fp)
        say(f"[{rep.status:>7}] {key:<24} {rep.seconds:7.1f} s  {rep.note}")
        reports.append(rep)
        return rep

    # 1. calibrate
    calib_dir = rec / "calib"
    stereo = out / "calib" / "stereo.yaml"
    if calib is not None:
        from .camera import load_stereo

        given = Path(calib)
        load_stereo(given)  # a one-line error now rather than in extract

        def do_copy() -> str:
            write_bytes_atomic(stereo, given.read_bytes())
            return f"given: {given}"

        stage(
            "calibrate",
            "calibrate",
            {"given": str(given)},
            {"calib": file_digest(given)},
            [stereo],
            do_copy,
        )
    else:
        if not (calib_dir / "left").is_dir() or not (calib_dir / "right").is_dir():
            hint = (
                f" or pass --calib {rec / 'truth' / 'stereo.yaml'} (this simulated recording's"
                " true cameras)"
                if (rec / "truth" / "stereo.yaml").is_file()
                else " or pass --calib stereo.yaml (an existing calibration)"
            )
            raise InputError(
                f"{calib_dir}: no calibration images (expected calib/left and calib/right "
                f"chessboard pairs): record them there{hint}"
            )

        def do_calibrate() -> str:
            from .calibration.pipeline import calibrate

            opts = dataclasses.replace(cfg.calibrate, progress=cfg.calibrate.progress and progress)
            res = calibrate(calib_dir, board=cfg.board, out=stereo, options=opts)
            return f"rms left {res.rms_left:.3f} px, right {res.rms_right:.3f} px, stereo {res.rms_stereo:.3f} px, {len(res.used)} pairs"

        stage(
            "calibrate",
            "calibrate",
            cfg.section("calibrate"),
            {"calib": tree_digest(calib_dir)},
            [stereo],
            do_calibrate,
        )
    bar.update()

    # 2. extract every run that has frames
    markers_dir = out / "extract"
    for run_dir in runs:
        frames = run_dir / "frames"
        if not (frames / "left").is_dir():
            continue
        complete = frames_complete(run_dir)
        dest = (markers_dir if complete else out / "extract_qa") / run_dir.name / "markers.parquet"

        def do_extract(frames: Path = frames, dest: Path = dest) -> str:
            from .extraction.pipeline import extract

            s = extract(
                frames,
                dest,
                calib=stereo,
                params=cfg.extract,
                num_threads=cfg.run.num_threads or None,
                progress=progress,
            )
            return getattr(s, "one_line", lambda: str(s))()

        stage(
            "extract",
            f"extract:{run_dir.name}",
            cfg.section("extract"),
            {"frames": tree_digest(frames), "calib": file_digest(stereo)},
            [dest],
            do_extract,
        )
    bar.update()

    # 3. pair: FBG + markers -> the training table
    dataset = out / "dataset.parquet"
    pair_inputs: dict[str, str] = {}
    for run_dir in runs:
        for f in ("run.json", "fbg.csv", "markers.parquet", "markers.frames.parquet"):
            if (run_dir / f).is_file():
                pair_inputs[f"{run_dir.name}/{f}"] = file_digest(run_dir / f)
        ts = run_dir / "frames" / "timestamps.csv"
        if ts.is_file():
            pair_inputs[f"{run_dir.name}/timestamps.csv"] = file_digest(ts)
        extracted = markers_dir / run_dir.name / "markers.parquet"
        if extracted.is_file():
            pair_inputs[f"extract/{run_dir.name}"] = file_digest(extracted)

    def do_pair() -> str:
        from .dataset.builder import build_dataset

        res = build_dataset(
            rec,
            dataset,
            config=cfg.dataset,
            markers_dir=markers_dir,
            plot_dir=out / "plots",
            progress=progress,
        )
        return getattr(res.summary, "one_line", lambda: f"{res.table.num_rows} paired frames")()

    stage("pair", "pair", cfg.section("pair"), pair_inputs, [dataset], do_pair)
    bar.update()

    # 4. train the DSE (and TPE) networks and the baselines
    model_dir = out / "model"
    dse_path, tpe_path = model_dir / "dse.pt", model_dir / "tpe.pt"
    from .shape.baselines import baselines_path

    train_outputs = [dse_path, baselines_path(dse_path)] + ([tpe_path] if cfg.run.tpe else [])

    def do_train() -> str:
        from .formats.table import read_table
        from .shape.baselines import fit_table_baselines, save_baselines
        from .shape.network import train

        table = read_table(dataset)
        est = train(table, cfg.train, out=dse_path, progress=progress)
        save_baselines(baselines_path(dse_path), fit_table_baselines(table))
        h = est.history
        note = f"DSE {h['epochs_run']} epochs, val RMSE {min(h['val_rmse_mm']):.3f} mm"
        if cfg.run.tpe:
            tpe = train(table, cfg.train_tpe, out=tpe_path, progress=progress)
            note += f"; TPE {tpe.history['epochs_run']} epochs, val RMSE {min(tpe.history['val_rmse_mm']):.3f} mm"
        return note

    stage(
        "train",
        "train",
        cfg.section("train"),
        {"dataset": file_digest(dataset)},
        train_outputs,
        do_train,
    )
    bar.update()

    # 5. evaluate
    report_dir = out / "report"
    truth = rec / "truth" if (rec / "truth").is_dir() else None
    eval_inputs = {str(p.relative_to(out)): file_digest(p) for p in train_outputs}
    eval_inputs["dataset"] = file_digest(dataset)
    if truth is not None:
        eval_inputs["truth"] = tree_digest(truth)

    def do_evaluate() -> str:
        from .evaluation.metrics import evaluate

        evaluate(
            dse_path,
            dataset,
            report_dir,
            tpe_model=tpe_path if cfg.run.tpe else None,
            baselines=baselines_path(dse_path),
            truth=truth,
            config=cfg.evaluate,
            progress=progress,
        )
        return f"report in {report_dir / 'index.md'}"

    stage(
        "evaluate",
        "evaluate",
        cfg.section("evaluate"),
        eval_inputs,
        [report_dir / "metrics.json", report_dir / "index.md"],
        do_evaluate,
    )
    bar.update()
    bar.close()
    rows = summary_rows(report_dir / "metrics.json")
    return RunResult(out, reports, report_dir / "index.md", rows, time.perf_counter() - t_start)


def summary_rows(metrics_path: Path) -> list[str]:
    """Table II-style lines (shape error median / max, mm, per model and experiment)."""
    if not metrics_path.is_file():
        return []
    m = json.loads(metrics_path.read_text())
    from .evaluation.report import table_rows  # the report module knows the metrics layout

    return table_rows(m)
