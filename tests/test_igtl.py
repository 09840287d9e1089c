"""OpenIGTLink out of `gtkit live`: a pyigtl client on the loopback receives every estimate."""

from __future__ import annotations

import io
import json
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from gtkit.errors import ConfigError, InputError  # noqa: E402
from gtkit.live.igtl import IgtlSink, parse_address, tip_transform  # noqa: E402
from gtkit.live.stream import LiveStats, Sm130Source, run_live  # noqa: E402
from gtkit.sim.sm130_emulator import Sm130Emulator  # noqa: E402

LOG = Path(__file__).resolve().parents[1] / "sample_data" / "freespace_02" / "fbg.csv"


class _Recorder(dict):
    """pyigtl keeps only the latest message per device; this keeps every one, with arrival time."""

    def __init__(self) -> None:
        super().__init__()
        self.log: list[tuple[float, object]] = []

    def __setitem__(self, key, value) -> None:
        self.log.append((time.time(), value))
        super().__setitem__(key, value)


class _PolyDataIn(pyigtl.messages.MessageBase):
    """A POLYDATA decoder written from the OpenIGTLink spec (pyigtl 0.3.4 sends POLYDATA but
    cannot receive it): 10 big-endian uint32 counts, float32 points, uint32 cells."""

    def __init__(self) -> None:
        super().__init__()
        self._message_type = "POLYDATA"
        self._valid_message = True

    def _unpack_content(self, content: bytes) -> None:
        hdr = struct.unpack(">10I", content[:40])
        n = hdr[0]
        self.points = np.frombuffer(content, ">f4", 3 * n, 40).reshape(n, 3)
        off = 40 + 12 * n + hdr[2]  # after the points and the vertex cells
        self.lines = np.frombuffer(content, ">u4", hdr[4] // 4, off)


@pytest.fixture(autouse=True)
def _decode_polydata(monkeypatch):
    monkeypatch.setitem(pyigtl.messages.message_type_to_class_constructor, "POLYDATA", _PolyDataIn)


def _client(port: int) -> tuple[object, _Recorder]:
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port, start_now=False)
    rec = _Recorder()
    client.incoming_messages = rec
    client.start()
    return client, rec


def test_address_and_tip_frame():
    assert parse_address("127.0.0.1:18945") == ("127.0.0.1", 18945)
    assert parse_address("slicer-pc") == ("slicer-pc", 18944)
    with pytest.raises(ConfigError, match="numeric port"):
        parse_address("host:port")
    shape = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 2.0]])
    m = tip_transform(shape)
    np.testing.assert_allclose(m[:3, 3], [1.0, 2.0, 0.0])
    np.testing.assert_allclose(m[:3, 0], [np.sqrt(0.5), np.sqrt(0.5), 0.0])  # x = tip tangent
    np.testing.assert_allclose(m[:3, 2], [0.0, 0.0, 1.0])  # z = plane normal
    np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)


def test_live_loop_against_the_emulator_reaches_a_pyigtl_client(sample_results):
    from gtkit.shape.network import ShapeEstimator

    out, _ = sample_results
    est = ShapeEstimator.load(out / "model" / "dse.pt")
    peaks = np.loadtxt(LOG, delimiter=",", skiprows=1)[:400, 1:].reshape(-1, 2, 4)
    sink = IgtlSink("127.0.0.1:0")
    client, got = _client(sink.port)
    try:
        assert sink.wait_connected(5.0)
        buf = io.StringIO()
        with Sm130Emulator(peaks, rate_hz=200.0) as emu:
            src = Sm130Source(port=emu.port, reconnect_timeout_s=0.5, expected_period_s=1 / 200)
            stats = LiveStats()
            # The emulator stops listening after its last sample: to the client a link lost
            # for good, which ends the session with an error (the counts kept).
            with pytest.raises(InputError, match="link lost"):
                run_live(est, src, reference_s=0.5, k=20, out=buf, on_result=sink, stats=stats)
        sink.drain(5.0)
        deadline = time.time() + 5.0
        while len(got.log) < 3 * stats.samples and time.time() < deadline:
            time.sleep(0.01)
    finally:
        sink.close()
        client.stop()
    recs = [json.loads(line) for line in buf.getvalue().splitlines()]
    n = stats.samples
    assert n == len(recs) > 250 and sink.stats.messages == 3 * n
    shapes = [m for _, m in got.log if m.device_name == "gtkitShape"]
    tips = [m for _, m in got.log if m.device_name == "gtkitTip"]
    status = [m for _, m in got.log if m.device_name == "gtkitStatus"]
    assert len(shapes) == len(tips) == len(status) == n  # nothing lost on the loopback
    assert all(m.message_type == "POLYDATA" for m in shapes)
    # the points are the JSON shape, in order, mm, z = 0 (float32 on the wire)
    for k in (0, n // 2, n - 1):
        pts = np.asarray(shapes[k].points)
        assert pts.shape == (30, 3)
        np.testing.assert_allclose(pts[:, :2], recs[k]["shape_mm"], atol=1e-4)
        assert not pts[:, 2].any()
        np.testing.assert_allclose(tips[k].matrix[:2, 3], recs[k]["shape_mm"][-1], atol=1e-4)
        st = json.loads(status[k].string)
        assert st["seq"] == recs[k]["seq"] and st["warning"] == recs[k]["warning"]
        assert st["sigma_max_mm"] == pytest.approx(recs[k]["sigma_max_mm"])
    assert list(np.asarray(shapes[0].lines)) == [30, *range(30)]  # one polyline, base to tip


def test_point_messages_and_client_mode():
    """gtkit connecting to a peer that serves (Slicer's connector as server), POINT shape."""
    server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
    port = server.server_address[1]
    rec = _Recorder()
    server.incoming_messages = rec
    sink = IgtlSink(f"127.0.0.1:{port}", mode="client", shape="point")
    try:
        assert sink.wait_connected(5.0)
        shape = np.c_[np.zeros(30), np.arange(30) * 1.2]
        for seq in range(5):
            sink(
                {
                    "seq": seq,
                    "t": 100.0 + seq,
                    "shape_mm": shape + seq,
                    "sigma_mm": None,
                    "sigma_max_mm": 0.01,
                    "warning": seq == 4,
                }
            )
        sink.drain(5.0)
        deadline = time.time() + 5.0
        while len(rec.log) < 15 and time.time() < deadline:
            time.sleep(0.01)
    finally:
        sink.close()
        threading.Thread(target=server.stop, daemon=True).start()
    points = [m for _, m in rec.log if m.message_type == "POINT"]
    assert len(points) == 5
    np.testing.assert_allclose(np.asarray(points[3].positions)[:, :2], shape + 3, atol=1e-4)
    assert points[0].names[:2] == ["M1", "M2"]


def test_cli_live_at_1_khz_remote_clock_with_igtl(sample_results, tmp_path, capsys):
    """`gtkit live --igtl ... --interrogator-clock remote` on a 1 kHz emulator: the rate comes
    from the stamps (no gaps counted against the 100 Hz guess), and every estimate is sent."""
    from gtkit.cli import main

    out, _ = sample_results
    peaks = np.loadtxt(LOG, delimiter=",", skiprows=1)[:1500, 1:].reshape(-1, 2, 4)
    stats = tmp_path / "stats.json"
    with Sm130Emulator(peaks, rate_hz=1000.0, error_at=(900,)) as emu:
        rc = main(
            ["live", str(out / "model" / "dse.pt"), "--source", f"sm130://127.0.0.1:{emu.port}"]
            + ["--k", "10", "--reference-s", "0.3", "--quiet", "--stats", str(stats)]
            + ["--interrogator-clock", "remote", "--igtl", "127.0.0.1:0"]
            + ["--reconnect-timeout", "0.5"]
        )
    # The emulator stops listening after its last sample: a link lost for good (exit 1), with
    # the stats of the session still written.
    assert rc == 1
    s = json.loads(stats.read_text())
    assert s["exit"] == "error" and "link lost" in s["error"]
    assert s["interrogator_rate_hz"] == pytest.approx(1000.0, rel=1e-3)
    assert s["instrument_errors"] == 1
    # the dropped error sample is the only hole in the stream
    assert s["gaps"] == 1 and s["missing_samples"] == 1
    assert s["igtl"]["messages"] == 3 * s["samples"] and s["samples"] > 1000
    assert "OpenIGTLink server on 127.0.0.1:" in capsys.readouterr().err
