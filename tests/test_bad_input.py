"""Bad input, reader by reader: a one-line error naming the file, or a recorded rejection.

Every malformed variant goes through the real CLI in a subprocess, and must end with exit 1 or
2, exactly one line on stderr that names the file and says what is wrong, no traceback, and
nothing left at the output path (no temp names either); a fault that concerns one frame or one
sample must instead be recorded (a rejected frame, a flagged sample) while the run goes on.
Hypothesis throws arbitrary bytes at the in-process readers, which may only raise
:class:`gtkit.errors.GtkitError`. docs/reliability.md is this file's table in prose.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gtkit.errors import GtkitError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
STEREO = SAMPLE / "truth" / "stereo.yaml"
FRAMES = SAMPLE / "base_left_01" / "frames"
RUNS = ("freespace_01", "freespace_02")
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "GTKIT_PROGRESS": "off"}


def gtkit(*args: str | Path, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gtkit", *map(str, args)],
        capture_output=True,
        text=True,
        errors="backslashreplace",
        env=ENV,
        timeout=timeout,
    )


def assert_one_line_error(proc: subprocess.CompletedProcess[str], names: str, problem: str):
    """Exit 1/2, one stderr line naming ``names`` and matching ``problem``, no traceback."""
    err = proc.stderr.strip().splitlines()
    assert proc.returncode in (1, 2), proc.stderr
    assert "Traceback" not in proc.stderr and len(err) == 1, proc.stderr
    assert names in err[0], err[0]
    assert re.search(problem, err[0], re.IGNORECASE), err[0]


def assert_nothing_written(out: Path) -> None:
    """No output file and no temporary file left behind in ``out``'s folder."""
    assert not out.exists(), out
    if out.parent.is_dir():
        left = [p.name for p in out.parent.iterdir()]
        assert not [n for n in left if ".tmp" in n or n.startswith(".")], left


@dataclass(frozen=True)
class Case:
    """One malformed variant of one reader's file."""

    id: str
    data: bytes | Callable[[bytes], bytes]
    problem: str  # regex the error line must match; "" = accepted (exit 0)


def _apply(case: Case, good: bytes) -> bytes:
    return case.data(good) if callable(case.data) else case.data


BINARY = bytes(range(256)) * 8
LATIN1 = "caf\xe9,\xb5m\n".encode("latin-1")


# ---------------------------------------------------------------------------------------------
# stereo.yaml, read by every command that takes --calib (here: extract)


def _replace_first_number(key: str, value: str) -> Callable[[bytes], bytes]:
    def f(good: bytes) -> bytes:
        text = good.decode()
        i = text.index(f"{key}:")
        j = text.index("data: [ ", i) + len("data: [ ")
        k = text.index(",", j)
        return (text[:j] + value + text[k:]).encode()

    return f


STEREO_CASES = [
    Case("empty", b"", "empty file"),
    Case("binary", BINARY, "binary data"),
    Case("plain_text", b"hello, this is not a calibration\n", "not an OpenCV FileStorage"),
    Case("not_yaml", b"%YAML 1.2\n---\nK1: [1, 2\n", "not an OpenCV FileStorage"),
    Case("latin1", LATIN1, "not UTF-8"),
    Case("truncated", lambda g: g[: len(g) // 3], "not an OpenCV|missing required"),
    Case("missing_key", lambda g: g.replace(b"\nT:", b"\nTT:"), "missing required key.*T"),
    Case("nan", _replace_first_number("K1", ".nan"), "K1 holds NaN"),
    Case("inf", _replace_first_number("T", ".inf"), "T holds NaN or infinite"),
    Case("wrong_type", lambda g: g.replace(b"image_width: 1024", b"image_width: wide"), "integer"),
    Case("huge", lambda g: g.replace(b"image_width: 1024", b"image_width: 1.0e+300"), "integer"),
    Case("negative_focal", _replace_first_number("K2", "-2400."), "not a camera matrix"),
]


@pytest.mark.parametrize("case", STEREO_CASES, ids=lambda c: c.id)
def test_bad_stereo_yaml_is_one_line_error(case, tmp_path):
    bad = tmp_path / "stereo.yaml"
    bad.write_bytes(_apply(case, STEREO.read_bytes()))
    out = tmp_path / "out" / "markers.parquet"
    proc = gtkit("extract", FRAMES, "--calib", bad, "--out", out)
    assert_one_line_error(proc, str(bad), case.problem)
    assert_nothing_written(out)


# ---------------------------------------------------------------------------------------------
# frames (per-frame faults: recorded rejections) and timestamps.csv (one-line errors)


@pytest.fixture(scope="module")
def bad_frames(tmp_path_factory):
    """A copy of the rendered clip with broken images, extracted once; returns (dir, statuses)."""
    import pyarrow.parquet as pq

    root = tmp_path_factory.mktemp("frames") / "frames"
    shutil.copytree(FRAMES, root)
    faults = {
        ("left", "000003"): lambda b: b[: int(len(b) * 0.95)],  # before: "ok", grey-padded
        ("left", "000004"): lambda b: b[: int(len(b) * 0.75)],
        ("right", "000007"): lambda b: b[: len(b) // 2],  # before: chain_not_found
        ("left", "000010"): lambda b: b"",
        ("right", "000011"): lambda b: BINARY,
        ("left", "000014"): lambda b: b[:2] + b"\x05" + b[3:],  # a reserved JPEG marker
    }
    for (side, frame), f in faults.items():
        p = root / side / f"{frame}.jpg"
        p.write_bytes(f(p.read_bytes()))
    out = root.parent / "out" / "markers.parquet"
    proc = gtkit("extract", root, "--calib", STEREO, "--out", out)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    t = pq.read_table(out.with_name("markers.frames.parquet"))
    rows = zip(*(t.column(c).to_pylist() for c in ("frame", "status", "reason")), strict=True)
    return root, {f: (s, r) for f, s, r in rows}, {f for _, f in faults}


@pytest.mark.parametrize("frame", ["000003", "000004", "000007", "000010", "000011", "000014"])
def test_broken_frame_is_a_recorded_decode_rejection_and_the_run_goes_on(bad_frames, frame):
    _, status, _ = bad_frames
    assert status[frame] == ("rejected", "decode_error")


def test_frames_next_to_broken_ones_are_still_processed(bad_frames):
    _, status, broken = bad_frames
    fine = [f for f in status if f not in broken]
    assert len(fine) == 10 and all(
        status[f][0] != "rejected" or status[f][1] != "decode_error" for f in fine
    )
    assert sum(status[f][0] in ("ok", "substituted") for f in fine) >= 8


def test_non_utf8_frame_names_are_extracted(tmp_path):
    import pyarrow.parquet as pq

    root = tmp_path / "frames"
    shutil.copytree(FRAMES, root)
    odd = os.fsdecode(b"00\xff0003.jpg")
    for side in ("left", "right"):
        os.rename(root / side / "000003.jpg", root / side / odd)
    (root / "timestamps.csv").unlink()
    out = tmp_path / "out" / "markers.parquet"
    proc = gtkit("extract", root, "--calib", STEREO, "--out", out)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr  # before: crash
    t = pq.read_table(out.with_name("markers.frames.parquet"))
    frames = dict(zip(t.column("frame").to_pylist(), t.column("status").to_pylist(), strict=True))
    assert frames["00\\xff0003"] in ("ok", "substituted")  # its bytes shown, its image read


TIMESTAMP_CASES = [
    Case("binary", BINARY, "binary data"),
    Case("latin1", b"frame,t\n" + LATIN1, "not UTF-8"),
    Case("header", b"frames,time\n000000,1.0\n", "expected the header 'frame,t'"),
    Case(
        "nan",
        lambda g: g.replace(b"000002,", b"000002,nan#", 1).split(b"#")[0] + b"\n",
        "not a finite number",
    ),
    Case("text_time", b"frame,t\n000000,soon\n", "bad time"),
    Case("short_row", b"frame,t\n000000\n", "expected 'frame,t'"),
]


@pytest.mark.parametrize("case", TIMESTAMP_CASES, ids=lambda c: c.id)
def test_bad_timestamps_csv_is_one_line_error(case, tmp_path):
    root = tmp_path / "frames"
    shutil.copytree(FRAMES, root)
    ts = root / "timestamps.csv"
    ts.write_bytes(_apply(case, ts.read_bytes()))
    out = tmp_path / "out" / "markers.parquet"
    proc = gtkit("extract", root, "--calib", STEREO, "--out", out)
    assert_one_line_error(proc, "timestamps.csv", case.problem)
    assert_nothing_written(out)


def test_timestamps_with_a_byte_order_mark_are_read(tmp_path):
    from gtkit.formats.recording import read_timestamps

    ts = tmp_path / "timestamps.csv"
    ts.write_bytes(b"\xef\xbb\xbf" + (FRAMES / "timestamps.csv").read_bytes())
    assert read_timestamps(ts) == read_timestamps(FRAMES / "timestamps.csv")


# ---------------------------------------------------------------------------------------------
# a recording: fbg.csv, run.json, markers.parquet (gtkit pair)


@pytest.fixture()
def recording(tmp_path):
    rec = tmp_path / "rec"
    for run in RUNS:
        shutil.copytree(SAMPLE / run, rec / run)
    return rec


FBG_ERRORS = [
    Case("empty", b"", "empty file"),
    Case("binary", BINARY, "binary data"),
    Case("latin1_header", "t,ch1_p1,\xe9\n1,2,3\n".encode("latin-1"), "not UTF-8"),
    Case("header_only", lambda g: g.split(b"\n", 1)[0] + b"\n", "no samples"),
    Case("text_cell", lambda g: g.replace(b"1530.0", b"peak!", 1), "not a numeric FBG log"),
    Case("wrong_columns", lambda g: g.replace(b"ch1_p2", b"chl_p2", 1), r"missing column.*ch1_p2"),
    Case(
        "invisible_header",
        lambda g: g.replace(b"t,", "t\u200b,".encode(), 1),
        r"missing column\(s\) t .*\\u200b",
    ),
    Case(
        "all_nan",
        lambda g: re.sub(rb"\n([0-9.]+),[^\n]*", rb"\n\1,,,,,,,,", g),
        "no sample with a valid time and all peaks present",
    ),
]


@pytest.mark.parametrize("case", FBG_ERRORS, ids=lambda c: c.id)
def test_bad_fbg_csv_is_one_line_error(case, recording, tmp_path):
    log = recording / RUNS[0] / "fbg.csv"
    log.write_bytes(_apply(case, log.read_bytes()))
    out = tmp_path / "out" / "dataset.parquet"
    proc = gtkit("pair", recording, "--out", out)
    assert_one_line_error(proc, str(log), case.problem)
    assert_nothing_written(out)


def _nan_rows(good: bytes) -> bytes:
    lines = good.split(b"\n")
    for i in range(600, 620):  # 0.2 s of lost peaks in the middle of the bend
        t = lines[i].split(b",")[0]
        lines[i] = t + b",nan,nan,nan,nan,nan,nan,nan,nan"
    lines[700] = lines[700].split(b",")[0] + b",inf,1545,1560,1575,1530.4,1545.3,1559.6,1574.7"
    lines[800] = lines[800].split(b",")[0] + b",1e308,1545,1560,1575,1530.4,1545.3,1559.6,1574.7"
    return b"\n".join(lines)


FBG_RECORDED = [
    Case("byte_order_mark", lambda g: b"\xef\xbb\xbf" + g, ""),
    Case("nan_inf_huge_rows", _nan_rows, ""),
]


@pytest.mark.parametrize("case", FBG_RECORDED, ids=lambda c: c.id)
def test_fbg_faults_per_sample_are_recorded_and_pairing_goes_on(case, recording, tmp_path):
    log = recording / RUNS[0] / "fbg.csv"
    good = log.read_bytes()
    log.write_bytes(_apply(case, good))
    out = tmp_path / "out" / "dataset.parquet"
    proc = gtkit("pair", recording, "--out", out)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    summary = json.loads(out.with_name("dataset.summary.json").read_text())
    run = next(r for r in summary["runs"] if r["run"] == RUNS[0])
    counts = run["fbg"]["counts"]
    if case.id == "nan_inf_huge_rows":
        assert counts["NAN_PEAK"] == 21 and counts["OUT_OF_BAND"] >= 1
    else:
        assert counts["NAN_PEAK"] == 0


RUN_JSON_CASES = [
    Case("empty", b"", "invalid JSON"),
    Case("binary", BINARY, "binary data"),
    Case("latin1", b'{"experiment": "caf\xe9"}', "not UTF-8"),
    Case("truncated", lambda g: g[: len(g) // 2], "invalid JSON"),
    Case("not_an_object", b"[1, 2, 3]", "expected a JSON object"),
    Case("missing_split", lambda g: g.replace(b'"split"', b'"splat"'), "missing key 'split'"),
    Case("wrong_split", lambda g: re.sub(rb'"split": "\w+"', b'"split": 5', g), "split must be"),
    Case("deeply_nested", b"[" * 100_000 + b"]" * 100_000, "invalid JSON|nested"),
]


@pytest.mark.parametrize("case", RUN_JSON_CASES, ids=lambda c: c.id)
def test_bad_run_json_is_one_line_error(case, recording, tmp_path):
    meta = recording / RUNS[0] / "run.json"
    meta.write_bytes(_apply(case, meta.read_bytes()))
    out = tmp_path / "out" / "dataset.parquet"
    proc = gtkit("pair", recording, "--out", out)
    assert_one_line_error(proc, str(meta), case.problem)
    assert_nothing_written(out)


NOT_PARQUET = "not a (readable )?Parquet file"
PARQUET_CASES = [
    Case("empty", b"", NOT_PARQUET),
    Case("binary", BINARY, NOT_PARQUET),
    Case("truncated", lambda g: g[: len(g) // 2], NOT_PARQUET),
    Case("csv_renamed", b"frame,marker,x,y,z\n0,1,0,0,0\n", NOT_PARQUET),
]


@pytest.mark.parametrize("table", ["markers.parquet", "markers.frames.parquet"])
@pytest.mark.parametrize("case", PARQUET_CASES, ids=lambda c: c.id)
def test_bad_markers_table_is_one_line_error(case, table, recording, tmp_path):
    path = recording / RUNS[0] / table
    path.write_bytes(_apply(case, path.read_bytes()))
    out = tmp_path / "out" / "dataset.parquet"
    proc = gtkit("pair", recording, "--out", out)
    assert_one_line_error(proc, str(path), case.problem)
    assert_nothing_written(out)


# ---------------------------------------------------------------------------------------------
# the training table (train, evaluate) and model files (live, evaluate)


def _wrong_columns_parquet(_: bytes) -> bytes:
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(pa.table({"a": [1.0, 2.0], "b": ["x", "y"]}), buf)
    return buf.getvalue()


@pytest.mark.parametrize(
    "case",
    [*PARQUET_CASES, Case("wrong_columns", _wrong_columns_parquet, r"lacks column\(s\) \['run'")],
    ids=lambda c: c.id,
)
def test_bad_training_table_is_one_line_error(case, sample_results, tmp_path):
    results, _ = sample_results
    bad = tmp_path / "dataset.parquet"
    bad.write_bytes(_apply(case, (results / "dataset.parquet").read_bytes()))
    out = tmp_path / "out" / "model.pt"
    proc = gtkit("train", bad, "--out", out)
    assert_one_line_error(proc, str(bad), case.problem)
    assert_nothing_written(out)


def _foreign_torch_file(_: bytes) -> bytes:
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"weights": torch.zeros(3)}, buf)
    return buf.getvalue()


# Each case imports torch in a fresh process (seconds): three variants cover the readers'
# paths (nothing to unpickle, a zip cut short, a valid torch file of something else).
MODEL_CASES = [
    Case("empty", b"", "not a gtkit model file"),
    Case("truncated", lambda g: g[: len(g) // 2], "not a gtkit model file"),
    Case("foreign_torch", _foreign_torch_file, "not a gtkit model file"),
]


@pytest.mark.parametrize("case", MODEL_CASES, ids=lambda c: c.id)
def test_bad_model_file_is_one_line_error(case, sample_results, tmp_path):
    results, _ = sample_results
    bad = tmp_path / "model.pt"
    bad.write_bytes(_apply(case, (results / "model" / "dse.pt").read_bytes()))
    stats = tmp_path / "out" / "stats.json"
    proc = gtkit("live", bad, "--source", SAMPLE / RUNS[1] / "fbg.csv", "--quiet")
    assert_one_line_error(proc, str(bad), case.problem)
    assert_nothing_written(stats)


# ---------------------------------------------------------------------------------------------
# TOML configs (gtkit run --config: parsed before anything is written)

TOML_CASES = [
    Case("binary", BINARY, "binary data"),
    Case("latin1", b"[train]\n# caf\xe9\n", "not UTF-8"),
    Case("invalid", b"[train\n", "invalid TOML"),
    Case("unknown_table", b"[trian]\nmax_epochs = 3\n", "unknown table"),
    Case("unknown_key", b"[train]\nmax_epoch = 3\n", "max_epoch"),
    Case("wrong_type", b'[train]\nmax_epochs = "many"\n', "expected an integer"),
    Case("nan", b"[train]\nmax_epochs = nan\n", "expected an integer"),
    Case("huge", b"[train]\nmax_epochs = 1e300\n", "expected an integer"),
]


@pytest.mark.parametrize("case", TOML_CASES, ids=lambda c: c.id)
def test_bad_toml_config_is_one_line_error(case, tmp_path):
    cfg = tmp_path / "gtkit.toml"
    cfg.write_bytes(_apply(case, b""))
    out = tmp_path / "results"
    proc = gtkit("run", SAMPLE, "--config", cfg, "--out", out)
    assert_one_line_error(proc, str(cfg), case.problem)
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# the sm130 byte stream


def test_peer_sending_garbage_bytes_ends_with_one_line_error(sample_results, tmp_path):
    results, _ = sample_results
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    stop = threading.Event()
    rng = np.random.default_rng(13)

    def serve() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            with conn:
                try:
                    conn.recv(64)
                    conn.sendall(rng.integers(0, 256, 500, dtype=np.uint8).tobytes())
                except OSError:
                    pass

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    stats = tmp_path / "stats.json"
    try:
        proc = gtkit(
            "live",
            results / "model" / "dse.pt",
            "--source",
            f"sm130://127.0.0.1:{port}",
            "--watchdog",
            "1.5",
            "--stats",
            stats,
            timeout=60,
        )
    finally:
        stop.set()
        th.join(2)
        srv.close()
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    # reconnect attempts are logged once each; the last line is the one error
    assert all("reconnecting (attempt" in ln for ln in err[:-1])
    assert f"127.0.0.1:{port}: no valid sample for 1.5 s" in err[-1]
    assert json.loads(stats.read_text())["malformed"] >= 1


HYP = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@HYP
@given(st.binary(max_size=400))
def test_sm130_parser_rejects_arbitrary_bytes_only_with_protocol_error(payload):
    from gtkit.live.sm130 import ProtocolError, parse_peaks

    try:
        reply = parse_peaks(payload)
    except ProtocolError:
        return
    assert all(np.all(np.isfinite(c)) for c in reply.peaks_nm)


@HYP
@given(st.binary(max_size=64))
def test_sm130_framing_rejects_arbitrary_prefixes(prefix):
    from gtkit.live.sm130 import ProtocolError, read_reply

    a, b = socket.socketpair()
    try:
        a.sendall(prefix)
        a.shutdown(socket.SHUT_WR)
        try:
            read_reply(b)
        except (ProtocolError, ConnectionError):
            pass
    finally:
        a.close()
        b.close()


# ---------------------------------------------------------------------------------------------
# arbitrary bytes into the in-process readers: GtkitError or a result, never anything else


def _reader_cases() -> list[tuple[str, str, Callable[[Path], object]]]:
    from gtkit.camera import load_stereo
    from gtkit.config import load_toml
    from gtkit.fbg.processing import read_fbg_csv
    from gtkit.formats.recording import read_run_json, read_timestamps

    return [
        ("fbg.csv", "fbg", read_fbg_csv),
        ("stereo.yaml", "stereo", load_stereo),
        ("run.json", "run", read_run_json),
        ("timestamps.csv", "ts", read_timestamps),
        ("gtkit.toml", "toml", load_toml),
    ]


_TEXTISH = st.one_of(
    st.binary(max_size=300),
    st.text(max_size=200).map(lambda s: s.encode("utf-8", "surrogatepass")),
    st.lists(
        st.sampled_from(["t", "ch1_p1", ",", "\n", "nan", "1e400", "-", "\ufeff", "1530.1", '"'])
    ).map(lambda parts: "".join(parts).encode()),
)


@pytest.mark.parametrize(
    "name,tag,reader", _reader_cases(), ids=lambda v: v if isinstance(v, str) else ""
)
def test_readers_raise_only_gtkit_errors_on_arbitrary_bytes(name, tag, reader, tmp_path_factory):
    folder = tmp_path_factory.mktemp(tag)
    path = folder / name

    @HYP
    @given(_TEXTISH)
    def check(data: bytes) -> None:
        path.write_bytes(data)
        try:
            reader(path)
        except GtkitError as exc:
            assert str(path) in str(exc) and "\n" not in str(exc).strip()

    check()


# ---------------------------------------------------------------------------------------------
# calibration images with odd names (gtkit calibrate used to segfault writing stereo.yaml)


def test_calibration_image_with_non_utf8_name_calibrates(tmp_path):
    import cv2

    calib = tmp_path / "calib"
    shutil.copytree(SAMPLE / "calib", calib)
    odd = os.fsdecode(b"0\xe90.jpg")
    for side in ("left", "right"):
        os.rename(calib / side / "000.jpg", calib / side / odd)
    out = tmp_path / "out" / "stereo.yaml"
    proc = gtkit("calibrate", calib, "--out", out)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr  # before: 139
    assert [p.name for p in out.parent.iterdir() if ".tmp" in p.name] == []
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.getNode("K1").mat().shape == (3, 3)
    fs.release()
    assert re.search(r'"0\\+xe90"', out.read_text(encoding="utf-8"))  # the name, visible
