"""The newcomer's path (issue 13, items 11-14): simulate -> run works and says what it did,
logs stay readable when redirected, errors say what to do, docs state what the code does."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gtkit.cli import main
from gtkit.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
ESCAPES = re.compile(r"\r|\x1b\[")

# Three bend runs and the clip run, no rendered frames, two chessboard pairs: a small recording in a few seconds.
SMALL = {
    "calib_pairs_sample": 2,
    "protocol": {
        "train_bends_sample": [["freespace", 1], ["centre_right", 1]],
        "test_bends_sample": [["centre_left", 1]],
    },
}


def test_sample_readme_states_the_paper_presets_calibration_pairs_from_the_code():
    from gtkit.sim.recording import SimConfig

    text = (SAMPLE / "README.md").read_text(encoding="utf-8")
    m = re.search(r"the `paper` preset writes (\d+) (PNG|JPEG) pairs", text)
    assert m is not None
    cfg = SimConfig()
    assert int(m.group(1)) == cfg.calib_pairs  # was 40 while the code wrote 60
    assert m.group(2) == {"png": "PNG", "jpg": "JPEG"}[cfg.frame_format]


def test_simulate_without_rendering_still_writes_chessboards_and_says_what_it_wrote(
    tmp_path, capsys, monkeypatch
):
    import tomli_w

    cfg = tmp_path / "sim.toml"
    cfg.write_text(tomli_w.dumps(SMALL))
    out = tmp_path / "rec"
    rc = main(["simulate", str(out), "--render", "none", "--config", str(cfg), "--no-progress"])
    assert rc == 0
    # Before: `--render none` (the paper preset's default) wrote no calib/ at all.
    assert len(list((out / "calib" / "left").iterdir())) == 2
    assert len(list((out / "calib" / "right").iterdir())) == 2
    line = capsys.readouterr().out.strip().splitlines()[-1]
    m = re.fullmatch(
        rf"wrote {re.escape(str(out))}: 4 runs, (\d+) camera frames \(0 rendered as images\), "
        r"(\d+) FBG samples, 2 calibration pairs, ([\d.]+) MB in ([\d.]+) s",
        line,
    )
    assert m is not None, line
    assert int(m.group(1)) > 0 and int(m.group(2)) > 1000 and float(m.group(3)) > 0


def _recording_without_calib(tmp_path: Path) -> Path:
    rec = tmp_path / "rec"
    for run in ("freespace_01", "freespace_02"):
        shutil.copytree(SAMPLE / run, rec / run)
    shutil.copytree(SAMPLE / "truth", rec / "truth")
    return rec


def test_run_without_calibration_images_says_what_to_do(tmp_path):
    from gtkit.workflow import run

    rec = _recording_without_calib(tmp_path)
    # Before: TypeError "Object of type NoneType is not TOML serializable" (no board known).
    with pytest.raises(InputError) as err:
        run(rec, tmp_path / "out", progress=False, log=lambda m: None)
    msg = str(err.value)
    assert "no calibration images" in msg and "calib/left" in msg
    assert f"--calib {rec / 'truth' / 'stereo.yaml'}" in msg


def test_run_config_without_a_board_is_valid_toml(tmp_path):
    import tomllib

    from gtkit.workflow import parse_config

    cfg = parse_config(_recording_without_calib(tmp_path), {}, "defaults")
    assert cfg.board is None
    doc = tomllib.loads(cfg.to_toml())
    assert "board" not in doc["calibrate"] and doc["train"]["variant"] == "dse"


def test_run_with_a_given_calibration_skips_calibrating(tmp_path, monkeypatch):
    """`gtkit run --calib` copies the file and goes on (stopped here after the first stage)."""
    import gtkit.workflow as gr

    rec = _recording_without_calib(tmp_path)
    out = tmp_path / "out"
    said: list[str] = []

    class Stop(Exception):
        pass

    def stop_at_pairing(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(
        gr, "_fingerprint", lambda key, *a: stop_at_pairing() if key == "pair" else key
    )
    given = rec / "truth" / "stereo.yaml"
    with pytest.raises(Stop):
        gr.run(rec, out, calib=given, progress=False, log=said.append)
    assert (out / "calib" / "stereo.yaml").read_bytes() == given.read_bytes()
    assert (
        len(said) == 1
        and said[0].startswith("[    ran] calibrate")
        and f"given: {given}" in said[0]
    )


def test_progress_in_a_log_is_plain_lines_at_each_tenth(monkeypatch):
    import io

    import gtkit.progress as gp

    monkeypatch.setattr(gp, "QUIET_S", 0.0)
    monkeypatch.delenv("GTKIT_PROGRESS", raising=False)
    buf = io.StringIO()
    for _ in gp.tqdm(range(200), desc="extract", unit="pair", file=buf):
        pass
    lines = buf.getvalue().splitlines()
    assert len(lines) == 10 and not ESCAPES.search(buf.getvalue())
    assert lines[0].startswith("extract:  10 % (20/200 pair)")
    assert lines[-1].startswith("extract: 100 % (200/200 pair)")


def test_short_work_in_a_log_prints_no_progress_line(monkeypatch):
    import io

    import gtkit.progress as gp

    monkeypatch.delenv("GTKIT_PROGRESS", raising=False)
    buf = io.StringIO()
    bar = gp.tqdm(total=5, desc="x", file=buf)
    bar.update(5)
    bar.close()
    assert buf.getvalue() == ""


def test_pair_redirected_to_a_file_writes_no_cursor_escapes(tmp_path):
    rec = _recording_without_calib(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "gtkit", "pair", str(rec), "--out", str(tmp_path / "d.parquet")],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert not ESCAPES.search(proc.stderr), proc.stderr[:500]


def test_inspect_overlay_without_frames_folder_names_the_option(tmp_path, capsys):
    rc = main(
        [
            "inspect",
            str(SAMPLE / "base_right_01" / "markers.parquet"),
            "--frame",
            "3",
            "--calib",
            str(SAMPLE / "truth" / "stereo.yaml"),
            "--out",
            str(tmp_path),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and "--frames-dir" in err  # before: "no left/ folder of frames" only


def test_worth_a_look_keeps_to_the_frame_selection():
    from gtkit.inspection.inspector import select_frames, worth_inspecting

    ft = SAMPLE / "base_right_01" / "markers.frames.parquet"
    every = worth_inspecting(ft)
    some = worth_inspecting(ft, frames=slice(0, 100))
    import pyarrow.parquet as pq

    order = pq.read_table(ft, columns=["frame"]).column("frame").to_pylist()
    chosen = set(select_frames(order, slice(0, 100)))
    for key, names in some.items():
        assert set(names) <= chosen
        assert [n for n in every[key] if n in chosen][: len(names)] == names or key == (
            "highest_reproj_err"
        )
    assert any(set(v) - chosen for v in every.values())  # the unfiltered list went beyond it
