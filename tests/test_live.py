"""`gtkit live`: shape and sigma per FBG sample, from a replayed log or an sm130 stream."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from gtkit.cli import main
from gtkit.errors import InputError
from gtkit.live.stream import LiveStats, ReplaySource, Sm130Source, processor_of, run_live
from gtkit.shape.network import ShapeEstimator
from gtkit.sim.sm130_emulator import Sm130Emulator

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
LOG = SAMPLE / "freespace_02" / "fbg.csv"


@pytest.fixture(scope="module")
def model(sample_results):
    out, _ = sample_results
    return out / "model" / "dse.pt"


def _lines(buf: io.StringIO) -> list[dict]:
    return [json.loads(line) for line in buf.getvalue().splitlines()]


def test_replay_estimates_every_sample_after_the_reference_window(model):
    est = ShapeEstimator.load(model)
    buf = io.StringIO()
    src = ReplaySource(LOG, speed=0)  # as fast as possible
    stats = run_live(est, src, reference_s=2.0, k=20, out=buf)
    recs = _lines(buf)
    n = len(src.t)
    n_ref = int(np.sum(src.t - src.t[0] <= 2.0 + 1e-9))
    assert stats.samples == len(recs) == n - n_ref
    assert [r["seq"] for r in recs] == list(range(n_ref, n))
    first = recs[0]
    assert np.asarray(first["shape_mm"]).shape == (30, 2) and np.asarray(
        first["sigma_mm"]
    ).shape == (30, 2)
    assert first["shape_mm"][0] == pytest.approx([0.0, 0.0], abs=0.05)  # marker 1 is the origin
    # The CDM is straight at the start of the log: the tip lies ~34 mm from the base.
    assert np.linalg.norm(first["shape_mm"][-1]) == pytest.approx(34.0, abs=1.5)
    # The simulated interrogator log itself lost a few samples (its packet-drop model): live
    # reports exactly those gaps.
    dt = np.diff(src.t[n_ref - 1 :])
    assert stats.gaps == int(np.sum(dt > 1.5 * np.median(dt)))
    assert stats.missing_samples == int(
        np.sum(np.round(dt[dt > 1.5 * np.median(dt)] / np.median(dt)) - 1)
    )


def test_a_slow_batch_does_not_trip_the_watchdog(model):
    """The watchdog times the source's silence: a replay at --speed 0 arrives as one backlog,
    and seconds of computing it (a loaded machine) are not seconds without a valid sample."""
    import time

    est = ShapeEstimator.load(model)

    class Slow:
        """The first batches (one or two) take 1.5 s each, longer than the 1 s watchdog (which
        leaves the replay itself a second of slack on a loaded machine)."""

        def __init__(self, inner):
            self.inner = inner
            self.calls = 0

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def predict(self, *a, **kw):
            self.calls += 1
            if self.calls <= 2:
                time.sleep(1.5)
            return self.inner.predict(*a, **kw)

    buf = io.StringIO()
    src = ReplaySource(LOG, speed=0)
    slow = Slow(est)
    stats = run_live(slow, src, reference_s=2.0, k=5, out=buf, watchdog_s=1.0)
    # at --speed 0 the replay may arrive as one backlog: at least one slow batch was computed
    assert slow.calls >= 1
    assert stats.samples == len(_lines(buf)) > 0


def test_live_features_match_the_training_table(model, sample_results):
    """The live path applies the same reference + mode correction as `gtkit pair`."""
    import pyarrow.parquet as pq

    out, _ = sample_results
    est = ShapeEstimator.load(model)
    proc = processor_of(est)
    src = ReplaySource(LOG, speed=0)
    ref = src.peaks[src.t - src.t[0] <= 2.0].mean(axis=0)
    feats = proc.with_reference(ref).features(src.peaks)
    table = pq.read_table(out / "dataset.parquet")
    sel = np.asarray(table.column("run").to_pylist()) == "freespace_02"
    col = {
        name: np.asarray(table.column(name))[sel] for name in table.column_names if name != "run"
    }
    cols = [c for c in table.column_names if c.startswith("dl_")]
    # Nearest FBG sample of each paired frame: t_fbg = t + dt_fbg on the log's clock.
    t_fbg = col["t"] + col["dt_fbg"]
    idx = np.clip(np.searchsorted(src.t, t_fbg - 1e-6), 0, len(src.t) - 1)
    assert np.abs(src.t[idx] - t_fbg).max() < 1e-5
    # The training reference is the run's detected quiet start, the live one its first 2 s:
    # both are the straight CDM at rest, so they agree to the noise (a few pm).
    assert np.abs(feats[idx] - np.stack([col[c] for c in cols], axis=1)).max() < 0.01


def test_stream_survives_disconnect_and_corrupt_reply_without_losing_samples(model):
    est = ShapeEstimator.load(model)
    peaks = np.loadtxt(LOG, delimiter=",", skiprows=1)[:500, 1:].reshape(-1, 2, 4)
    buf = io.StringIO()
    stats = LiveStats()
    logged: list[str] = []
    with Sm130Emulator(peaks, rate_hz=250.0, disconnect_at=(300,), corrupt_at=(350,)) as emu:
        src = Sm130Source(
            port=emu.port, reconnect_timeout_s=1.0, expected_period_s=1 / 250.0, log=logged.append
        )
        # The emulator stops listening after its last sample: to the client that is a link
        # lost for good, which ends the session with an error (and the counts kept).
        with pytest.raises(InputError, match=r"link lost .* not back within 1 s"):
            run_live(est, src, reference_s=0.5, k=20, out=buf, stats=stats)
    recs = _lines(buf)
    seqs = [r["seq"] for r in recs]
    assert seqs == list(range(seqs[0], 500)) and stats.missing_samples == 0 and stats.gaps == 0
    # Two reconnect attempts, each logged once: after the drop at 300 (it succeeds) and after
    # the end of the run (refused until the timeout).
    assert src.stats.reconnects == 2 and src.stats.malformed == 1
    assert [m.endswith(f"(attempt {i})") for i, m in enumerate(logged, 1)] == [True, True]
    assert stats.exit == "error" and "link lost" in stats.summary()["error"]
    assert stats.summary()["latency_ms"]["p99"] > 0


def test_sigma_warning_fires_for_inputs_far_outside_training(model, tmp_path):
    est = ShapeEstimator.load(model)
    data = np.loadtxt(LOG, delimiter=",", skiprows=1)[:400]
    # After the 2 s reference, fibre 1 shifts by +7 nm and fibre 2 by -7 nm (a differential
    # strain 10x a full bend's), yet every peak stays inside its band (half the 15 nm grating
    # gap, spacings unchanged): valid samples, far outside training.
    bad = data.copy()
    bad[300:, 1:5] += 7.0
    bad[300:, 5:9] -= 7.0
    path = tmp_path / "fbg.csv"
    np.savetxt(
        path,
        bad,
        delimiter=",",
        header="t,ch1_p1,ch1_p2,ch1_p3,ch1_p4,ch2_p1,ch2_p2,ch2_p3,ch2_p4",
        comments="",
        fmt="%.6f",
    )
    buf = io.StringIO()
    run_live(est, ReplaySource(path, speed=0), reference_s=2.0, k=50, out=buf)
    recs = _lines(buf)
    normal = [r for r in recs if r["seq"] < 300]
    far = [r for r in recs if r["seq"] >= 300]
    assert np.mean([r["sigma_max_mm"] for r in far]) > 3 * np.mean(
        [r["sigma_max_mm"] for r in normal]
    )
    assert all(r["warning"] for r in far)
    assert not any(r["warning"] for r in normal)  # the straight CDM at rest is well inside


def test_held_warning_stays_on_after_a_lasting_novelty_and_not_after_a_transient(model, tmp_path):
    est = ShapeEstimator.load(model)
    # the held warning is a warn_method a model can be trained with (the default is per frame)
    est.config = est.config.replace(warn_method="distance_held")
    hold_s, open_s = est.config.warn_hold_s, est.config.warn_open_s
    # held with its calibrated opening threshold, which a far novelty still exceeds
    assert est.warn_thresholds["distance_open"] >= est.warn_thresholds["distance"]
    data = np.loadtxt(LOG, delimiter=",", skiprows=1)
    bad = data.copy()
    t = data[:, 0]
    novel = (t >= 3.0) & (t < 3.0 + 2 * open_s)  # a lasting novelty, then the CDM at rest
    t_spike = 3.0 + 2 * open_s + hold_s + 1.0
    assert t_spike + 1.0 < t[-1]  # the log is long enough to see the hold released
    spike = (t >= t_spike) & (t < t_spike + open_s / 3)  # a transient, shorter than open_s
    for m in (novel, spike):
        bad[m, 1:5] += 7.0
        bad[m, 5:9] -= 7.0
    path = tmp_path / "fbg.csv"
    header = "t,ch1_p1,ch1_p2,ch1_p3,ch1_p4,ch2_p1,ch2_p2,ch2_p3,ch2_p4"
    np.savetxt(path, bad, delimiter=",", header=header, comments="", fmt="%.6f")
    buf = io.StringIO()
    run_live(est, ReplaySource(path, speed=0), reference_s=2.0, k=20, out=buf)
    recs = _lines(buf)
    tr = np.array([r["t"] for r in recs])
    warn = np.array([r["warning"] for r in recs])
    t_end = t[novel].max()
    assert not warn[tr < 3.0].any()
    assert warn[(tr >= 3.0) & (tr <= t_end + hold_s - 0.1)].all()  # held after the novelty
    assert not warn[(tr > t_end + hold_s + 0.1) & (tr < t_spike)].any()  # released
    sp = (tr >= t_spike) & (tr <= t[spike].max())
    assert warn[sp].all() and not warn[tr > t[spike].max() + 0.05].any()  # not held


def test_cli_replays_a_log_to_json_lines(model, capsys, tmp_path):
    stats = tmp_path / "stats.json"
    rc = main(
        [
            "live",
            str(model),
            "--source",
            str(LOG),
            "--speed",
            "0",
            "--k",
            "10",
            "--stats",
            str(stats),
        ]
    )
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) > 100 and json.loads(lines[0])["shape_mm"]
    assert json.loads(stats.read_text())["samples"] == len(lines)


def test_unreachable_interrogator_is_a_one_line_error(model, capsys):
    rc = main(["live", str(model), "--source", "sm130://127.0.0.1:1", "--k", "10"])
    assert rc == 1
    assert "127.0.0.1:1" in capsys.readouterr().err


# --- faults: issue 13 (a peer that is no sm130, a link lost for good, NaN rows, Ctrl-C, bad logs)


def _write_log(path: Path, data: np.ndarray) -> Path:
    header = "t,ch1_p1,ch1_p2,ch1_p3,ch1_p4,ch2_p1,ch2_p2,ch2_p3,ch2_p4"
    np.savetxt(path, data, delimiter=",", header=header, comments="", fmt="%.6f")
    return path


@pytest.mark.parametrize("peer", ["mute", "http"])
def test_peer_that_is_not_an_sm130_trips_the_watchdog_with_stats_written(
    model, capsys, tmp_path, peer
):
    import time

    peaks = np.loadtxt(LOG, delimiter=",", skiprows=1)[:50, 1:].reshape(-1, 2, 4)
    stats = tmp_path / "stats.json"
    t0 = time.time()
    with Sm130Emulator(peaks, peer=peer) as emu:
        rc = main(
            ["live", str(model), "--source", f"sm130://127.0.0.1:{emu.port}", "--k", "5"]
            + ["--watchdog", "1.5", "--stats", str(stats)]
        )
    assert time.time() - t0 < 8.0  # before: looped forever, silently
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "no valid sample for 1.5 s" in err[-1] and f"127.0.0.1:{emu.port}" in err[-1]
    summary = json.loads(stats.read_text())
    assert summary["exit"] == "error" and summary["samples"] == 0
    if peer == "http":
        assert summary["malformed"] >= 1 and summary["reconnects"] >= 1


def test_duration_holds_even_when_the_peer_never_answers(model, capsys, tmp_path):
    import time

    peaks = np.loadtxt(LOG, delimiter=",", skiprows=1)[:50, 1:].reshape(-1, 2, 4)
    stats = tmp_path / "stats.json"
    t0 = time.time()
    with Sm130Emulator(peaks, peer="mute") as emu:
        rc = main(
            ["live", str(model), "--source", f"sm130://127.0.0.1:{emu.port}", "--k", "5"]
            + ["--watchdog", "0", "--duration", "1", "--stats", str(stats)]
        )
    assert rc == 0 and time.time() - t0 < 4.0
    assert json.loads(stats.read_text())["exit"] == "duration"


def test_link_lost_for_good_is_a_one_line_error_and_each_reconnect_is_logged(
    model, capsys, tmp_path
):
    peaks = np.loadtxt(LOG, delimiter=",", skiprows=1)[:400, 1:].reshape(-1, 2, 4)
    stats = tmp_path / "stats.json"
    with Sm130Emulator(peaks, rate_hz=400.0, disconnect_at=(300,)) as emu:
        rc = main(
            ["live", str(model), "--source", f"sm130://127.0.0.1:{emu.port}", "--k", "5"]
            + ["--reference-s", "0.3", "--reconnect-timeout", "0.5", "--stats", str(stats)]
        )
    assert rc == 1  # before: exit 0 with only a summary
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert [ln for ln in err if "reconnecting" in ln] == [
        ln for ln in err if ln.endswith(("(attempt 1)", "(attempt 2)"))
    ]
    assert sum("reconnecting" in ln for ln in err) == 2
    assert "link lost" in err[-1] and "not back within 0.5 s" in err[-1]
    summary = json.loads(stats.read_text())
    assert summary["exit"] == "error" and summary["samples"] == len(cap.out.splitlines()) > 0


def test_nan_rows_are_never_estimated_but_emitted_as_flagged_gaps_and_counted(model, tmp_path):
    data = np.loadtxt(LOG, delimiter=",", skiprows=1)[:500]
    data[300:320, 1:] = np.nan  # all peaks lost for 20 samples
    data[400, 3] = np.nan  # one peak lost
    est = ShapeEstimator.load(model)
    buf = io.StringIO()
    stats = run_live(
        est, ReplaySource(_write_log(tmp_path / "fbg.csv", data), speed=0), k=10, out=buf
    )
    recs = {r["seq"]: r for r in _lines(buf)}
    flagged = sorted(s for s, r in recs.items() if r.get("gap"))
    assert flagged == [*range(300, 320), 400]
    assert all(recs[s]["shape_mm"] is None and recs[s]["warning"] for s in flagged)
    assert all(recs[s]["reason"] == "nan_peak" for s in flagged)
    assert stats.invalid == {"nan_peak": 21}
    log_gaps = int(np.sum(np.diff(data[:, 0]) > 1.5 * np.median(np.diff(data[:, 0]))))
    assert stats.gaps == 2 + log_gaps
    assert stats.samples == sum(not r.get("gap") for r in recs.values())


def test_out_of_band_peaks_are_flagged_not_estimated(model, tmp_path):
    data = np.loadtxt(LOG, delimiter=",", skiprows=1)[:400]
    data[300:, 4] += 100.0  # a grating far outside its band (a swapped or foreign peak)
    est = ShapeEstimator.load(model)
    buf = io.StringIO()
    stats = run_live(
        est, ReplaySource(_write_log(tmp_path / "fbg.csv", data), speed=0), k=10, out=buf
    )
    recs = _lines(buf)
    assert all(r["gap"] and r["reason"] == "out_of_band" for r in recs if r["seq"] >= 300)
    assert stats.invalid == {"out_of_band": 100}


def test_nan_in_the_reference_window_is_skipped_and_all_nan_log_names_the_file(
    model, capsys, tmp_path
):
    data = np.loadtxt(LOG, delimiter=",", skiprows=1)[:500]
    data[:50, 1:] = np.nan
    path = _write_log(tmp_path / "fbg.csv", data)
    rc = main(["live", str(model), "--source", str(path), "--speed", "0", "--k", "5"])
    assert rc == 0
    recs = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [r["seq"] for r in recs if r.get("gap")] == list(range(50))
    data[:, 1:] = np.nan
    _write_log(path, data)
    rc = main(["live", str(model), "--source", str(path), "--speed", "0", "--k", "5"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and str(path) in err[0]


def test_empty_log_is_one_line_naming_the_file_without_a_warning(model, tmp_path):
    import subprocess
    import sys

    path = tmp_path / "empty.csv"
    path.write_text("")
    proc = subprocess.run(
        [sys.executable, "-m", "gtkit", "live", str(model), "--source", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(err) == 1, proc.stderr
    assert str(path) in err[0] and "Warning" not in proc.stderr


def test_ctrl_c_exits_130_and_still_writes_the_stats(model, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    stats = tmp_path / "stats.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gtkit", "live", str(model), "--source", str(LOG)]
        + ["--speed", "1", "--k", "5", "--reference-s", "0.5", "--stats", str(stats)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    try:
        assert proc.stdout is not None
        proc.stdout.readline()  # the first estimate: the session is running
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "interrupted" in err
    summary = json.loads(stats.read_text())
    assert summary["exit"] == "interrupted" and summary["samples"] > 0
