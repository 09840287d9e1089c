"""The sm130 protocol: encoding/parsing are inverses; the live client survives the emulator's faults."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from gtkit.errors import InputError
from gtkit.live import Sm130Source
from gtkit.sim.sm130_emulator import Sm130Emulator
from gtkit.sm130 import HEADER_SIZE, ProtocolError, encode_reply, frame, parse_peaks, read_reply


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
