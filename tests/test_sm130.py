"""The sm130 protocol: encoding/parsing are inverses; the live client survives the emulator's faults."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from gtkit.errors import InputError
from gtkit.live.sm130 import (
    HEADER_SIZE,
    ProtocolError,
    encode_reply,
    frame,
    parse_peaks,
    read_reply,
)
from gtkit.live.stream import Sm130Source
from gtkit.sim.sm130_emulator import Sm130Emulator


def test_reply_round_trip_quantises_to_granularity():
    peaks = [
        np.array([1530.1234567, 1545.5, 1560.25, 1575.0]),
        np.array([1531.0, 1546.0, 1561.0, 1576.0]),
    ]
    payload = encode_reply(peaks, 1718000000.123456, granularity=20000, serial=42)
    assert len(payload) == HEADER_SIZE + 8 * 4
    reply = parse_peaks(payload)
    assert reply.serial == 42
    assert reply.timestamp_s == pytest.approx(1718000000.123456, abs=1e-6)
    assert [len(p) for p in reply.peaks_nm] == [4, 4, 0, 0]
    for got, want in zip(reply.peaks_nm, peaks, strict=False):
        np.testing.assert_allclose(got, want, atol=0.5 / 20000)


def test_header_fields_sit_at_the_documented_offsets():
    payload = encode_reply([np.array([1550.0])], 12.5, granularity=1000)
    assert int.from_bytes(payload[16:18], "little") == 1  # peaks on channel 1
    assert int.from_bytes(payload[72:76], "little") == 1000  # granularity
    assert int.from_bytes(payload[36:40], "little") == 12  # seconds
    assert int.from_bytes(payload[32:36], "little") == 500000  # microseconds
    assert int.from_bytes(payload[HEADER_SIZE : HEADER_SIZE + 4], "little") == 1550000


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda b: b[:40], "shorter than the 88-byte header"),
        (lambda b: b[:16] + (9).to_bytes(2, "little") + b[18:], "header announces 9 peaks"),
        (lambda b: b[:72] + bytes(4) + b[76:], "granularity 0"),
        (lambda b: b[:50] + (64).to_bytes(2, "little") + b[52:], "header size field is 64"),
    ],
)
def test_malformed_replies_raise_protocol_error(mutate, message):
    good = encode_reply([np.array([1530.0, 1545.0])], 1.0)
    with pytest.raises(ProtocolError, match=message):
        parse_peaks(mutate(good))


def test_length_prefix_must_be_decimal():
    a, b = socket.socketpair()
    with a, b:
        a.sendall(b"00000x0012" + bytes(12))
        with pytest.raises(ProtocolError, match="not a decimal number"):
            read_reply(b)
        a.sendall(frame(b"hello"))


def _peaks(n: int) -> np.ndarray:
    base = np.array([[1530.0, 1545.0, 1560.0, 1575.0], [1532.0, 1547.0, 1562.0, 1577.0]])
    return base[None] + 0.001 * np.arange(n)[:, None, None]


def _drain(src: Sm130Source) -> list:
    """Every sample until the emulator, its run over, stops listening: to the client a link
    lost for good, which ends iteration with an error."""
    got = []
    with pytest.raises(InputError, match="link lost .* not back within"):
        for s in src:
            got.append(s)
    return got


def test_client_gets_every_sample_in_order_despite_disconnect_and_corrupt_reply():
    peaks = _peaks(60)
    with Sm130Emulator(peaks, rate_hz=400.0, disconnect_at=(20,), corrupt_at=(35,)) as emu:
        src = Sm130Source(port=emu.port, reconnect_timeout_s=1.0)
        got = _drain(src)
    assert len(got) == 60
    np.testing.assert_allclose(np.stack([s.peaks for s in got]), peaks, atol=1e-4)
    stamps = np.array([s.t for s in got])
    np.testing.assert_allclose(np.diff(stamps), 1 / 400.0, atol=2e-6)
    assert src.stats.reconnects == 2  # after the drop (back at once), after the end (refused)
    assert src.stats.malformed == 1
    assert emu.stats.disconnects == 1 and emu.stats.corrupt_replies == 1
    assert emu.stats.overflowed == 0


def test_wrong_peak_count_is_counted_and_skipped():
    peaks = _peaks(10)
    with Sm130Emulator(peaks, rate_hz=500.0) as emu:
        src = Sm130Source(port=emu.port, gratings=3, reconnect_timeout_s=0.5)
        got = _drain(src)
    assert got == []
    assert src.stats.wrong_peak_count == 10


# ------------------------------------------------------------------ the emulator as an instrument
# A third-party client's view: raw commands over a socket, replies read with the same framing.


def _ask(sock: socket.socket, cmd: str) -> bytes:
    sock.sendall((cmd + "\n").encode("ascii"))
    return read_reply(sock)


def _connect(emu) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", emu.port), timeout=5)
    s.settimeout(5)
    return s


def test_identity_commands_and_invalid_ones():
    with Sm130Emulator(_peaks(20), rate_hz=200.0, serial=4242) as emu, _connect(emu) as s:
        assert _ask(s, "#GET_SN") == b"4242"
        assert _ask(s, "#IDN?").startswith(b"Micron Optics sm130")
        assert _ask(s, "#NOT_A_COMMAND") == b"!Invalid command or argument"
        assert _ask(s, "#SET_NUM_AVERAGES x") == b"!Invalid command or argument"
        assert _ask(s, "#SET_STREAMING_DATA 7") == b"!Invalid command or argument"
        assert parse_peaks(_ask(s, "#GET_DATA")).serial == 4242


def test_num_averages_and_interleave_divide_the_rate():
    peaks = _peaks(80)
    with Sm130Emulator(peaks, rate_hz=400.0) as emu, _connect(emu) as s:
        assert _ask(s, "#SET_NUM_AVERAGES 4") == b"Setting number of averages to 4."
        a, b = (parse_peaks(_ask(s, "#GET_DATA")) for _ in range(2))
        # the mean of acquisitions 0-3, stamped at acquisition 3; then 4-7 at 7
        np.testing.assert_allclose(a.peaks_nm[0], peaks[0:4, 0].mean(0), atol=1e-4)
        np.testing.assert_allclose(b.peaks_nm[1], peaks[4:8, 1].mean(0), atol=1e-4)
        assert b.timestamp_s - a.timestamp_s == pytest.approx(4 / 400.0, abs=2e-6)
        assert _ask(s, "#SET_NUM_AVERAGES 1") == b"Setting number of averages to 1."
        assert _ask(s, "#SET_DATA_INTERLEAVE 3") == b"Setting data interleave to 3."
        c, d = (parse_peaks(_ask(s, "#GET_DATA")) for _ in range(2))
        np.testing.assert_allclose(c.peaks_nm[0], peaks[10, 0], atol=1e-4)  # group 8-10
        np.testing.assert_allclose(d.peaks_nm[0], peaks[13, 0], atol=1e-4)
        assert d.timestamp_s - c.timestamp_s == pytest.approx(3 / 400.0, abs=2e-6)


def test_buffer_count_and_flush():
    with Sm130Emulator(_peaks(5000), rate_hz=1000.0) as emu, _connect(emu) as s:
        parse_peaks(_ask(s, "#GET_DATA"))  # starts the acquisition clock
        import time

        time.sleep(0.2)
        count = int(_ask(s, "#GET_BUFFER_COUNT"))
        assert 150 <= count <= 400  # ~200 acquired at 1 kHz (scheduler slack either way)
        assert _ask(s, "#FLUSH_BUFFER") == b"Buffer flushed."
        assert int(_ask(s, "#GET_BUFFER_COUNT")) < 20
        # the next sample is a fresh one, not the oldest buffered
        nxt = parse_peaks(_ask(s, "#GET_DATA"))
        assert nxt.timestamp_s - emu._stamp(0) > 0.15
        assert emu.stats.flushed >= 150


def test_data_and_levels():
    from gtkit.live.sm130 import parse_peaks_and_levels

    peaks = _peaks(10)
    with Sm130Emulator(peaks, rate_hz=500.0) as emu, _connect(emu) as s:
        reply, levels = parse_peaks_and_levels(_ask(s, "#GET_DATA_AND_LEVELS"))
    np.testing.assert_allclose(np.concatenate(reply.peaks_nm), peaks[0].reshape(-1), atol=1e-4)
    assert levels.shape == (8,) and np.all((levels <= -8.0) & (levels >= -14.0))
    assert np.all(np.diff(levels[:4]) < 0)  # roll-off toward long wavelengths


def test_streaming_pushes_every_sample_then_hangs_up():
    peaks = _peaks(120)
    with Sm130Emulator(peaks, rate_hz=600.0) as emu, _connect(emu) as s:
        assert _ask(s, "#SET_STREAMING_DATA 1") == b"Streaming data enabled."
        got = []
        while True:
            try:
                got.append(parse_peaks(read_reply(s)))
            except ConnectionError:
                break
    assert len(got) == 120
    np.testing.assert_allclose(np.stack([g.peaks_nm[0] for g in got]), peaks[:, 0], atol=1e-4)
    np.testing.assert_allclose(np.diff([g.timestamp_s for g in got]), 1 / 600.0, atol=2e-6)


def test_header_error_byte_samples_are_dropped_and_counted():
    peaks = _peaks(50)
    with Sm130Emulator(peaks, rate_hz=500.0, error_at=(7, 8, 30)) as emu:
        src = Sm130Source(port=emu.port, reconnect_timeout_s=0.5)
        got = _drain(src)
    assert src.stats.instrument_errors == 3 and emu.stats.error_replies == 3
    kept = [i for i in range(50) if i not in (7, 8, 30)]
    np.testing.assert_allclose(np.stack([g.peaks for g in got]), peaks[kept], atol=1e-4)
    payload = encode_reply([np.array([1550.0])], 1.0, error=5)
    assert payload[47] == 5 and parse_peaks(payload).error == 5


@pytest.mark.parametrize("granularity", [1000, 20000, 100000])
def test_any_granularity_is_read_from_the_header(granularity):
    peaks = _peaks(10)
    with Sm130Emulator(peaks, rate_hz=500.0, granularity=granularity) as emu:
        got = _drain(Sm130Source(port=emu.port, reconnect_timeout_s=0.5))
    np.testing.assert_allclose(
        np.stack([g.peaks for g in got]), peaks, atol=0.5 / granularity + 1e-9
    )


def test_sample_rate_is_measured_from_the_stamps_at_1_khz():
    from gtkit.live.sources import MeasuredRate

    with Sm130Emulator(_peaks(300), rate_hz=1000.0) as emu:
        src = MeasuredRate(Sm130Source(port=emu.port, reconnect_timeout_s=0.5))
        assert src.expected_period_s == pytest.approx(0.01)  # the client's guess before data
        got = _drain(src)
    assert len(got) == 300 and src.measured
    assert src.rate_hz == pytest.approx(1000.0, rel=1e-3)
    assert src.stats.samples == 300  # attributes pass through to the wrapped source


def test_measured_rate_ignores_lost_samples():
    from gtkit.live.sources import MeasuredRate
    from gtkit.live.stream import LiveSample

    t = np.delete(np.arange(100) * 0.002, [10, 11, 12, 40])  # 500 Hz with two gaps
    samples = [LiveSample(i, float(v), np.zeros((2, 4)), 0.0) for i, v in enumerate(t)]
    src = MeasuredRate(samples)
    assert len(list(src)) == 96
    assert src.expected_period_s == pytest.approx(0.002)


def test_emulator_help_lists_its_options(capsys):
    from gtkit.sim.sm130_emulator import main as emu_main

    with pytest.raises(SystemExit):
        emu_main(["--help"])
    out = capsys.readouterr().out
    for opt in ("--granularity", "--error-at", "--rate", "--serial", "--buffer-size"):
        assert opt in out
