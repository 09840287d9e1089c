"""The Micron Optics sm130 interrogator's TCP peak protocol (client side and encoding).

The sm130 answers text commands on TCP port 1852. Each reply is a 10-byte ASCII decimal length
followed by that many bytes. For ``#GET_DATA`` (buffered) and ``#GET_UNBUFFERED_DATA`` the
payload is an 88-byte little-endian status header followed by the peaks as ``uint32``, each
``wavelength_nm * granularity``:

==========  ======  ===============================================================
bytes       type    field
==========  ======  ===============================================================
16-23       4xu16   number of peaks on channels 1..4
28-31       u32     serial number
47          u8      error code (high byte of the u32 at 44-47; 0 = no error)
32-35       u32     timestamp, microseconds part
36-39       u32     timestamp, seconds part
48          u8      buffer fill; 49: header version; 50-51 (u16): header size (88)
72-75       u32     granularity (counts per nm)
80-83/84-87 u32     start / end wavelength of the sweep x granularity
==========  ======  ===============================================================

(layout as used by the public sm130 clients ``dlezcan1/ros2_fbg_interrogator`` and
``petebachant/MicronOpt-Python``). :func:`encode_reply` and :func:`parse_peaks` are exact
inverses; the emulator in :mod:`gtkit.sim.sm130_emulator` and the live client share them.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

PORT = 1852
HEADER_SIZE = 88
LENGTH_DIGITS = 10
DEFAULT_GRANULARITY = 20000  # counts per nm: 0.05 pm resolution, below the 0.1 pm quantisation
MAX_REPLY_BYTES = 1 << 20  # a peaks reply is < 1 kB; anything larger is a corrupt length


class ProtocolError(InputError):
    """A reply that does not follow the sm130 framing or header layout."""


@dataclass(frozen=True)
class PeakReply:
    """One parsed ``#GET_DATA`` reply.

    Attributes:
        timestamp_s: interrogator time stamp, s.
        peaks_nm: list of 4 arrays (one per channel), each ``(n_c,)`` float64 nm.
        serial: interrogator serial number.
        error: the header's error byte (0: a good acquisition).
    """

    timestamp_s: float
    peaks_nm: list[np.ndarray]
    serial: int
    error: int = 0


def frame(payload: bytes) -> bytes:
    """Prefix ``payload`` with its 10-digit ASCII length, as the sm130 does."""
    return f"{len(payload):0{LENGTH_DIGITS}d}".encode("ascii") + payload


def encode_reply(
    peaks_nm: list[np.ndarray],
    timestamp_s: float,
    *,
    granularity: int = DEFAULT_GRANULARITY,
    serial: int = 130,
    start_nm: float = 1510.0,
    end_nm: float = 1590.0,
    buffer_fill: int = 0,
    error: int = 0,
) -> bytes:
    """Encode one peaks reply (header + peaks), without the length prefix.

    Args:
        peaks_nm: up to 4 sequences of peak wavelengths (nm), one per channel.
        timestamp_s: time stamp, s (split into whole seconds and microseconds).
    """
    if len(peaks_nm) > 4:
        raise ValueError("the sm130 has at most 4 channels")
    chans = [np.asarray(p, dtype=np.float64).reshape(-1) for p in peaks_nm] + [np.zeros(0)] * (
        4 - len(peaks_nm)
    )
    header = bytearray(HEADER_SIZE)
    struct.pack_into("<4H", header, 16, *(len(c) for c in chans))
    struct.pack_into("<I", header, 28, serial)
    secs = int(np.floor(timestamp_s))
    usecs = int(round((timestamp_s - secs) * 1e6))
    if usecs >= 1_000_000:
        secs, usecs = secs + 1, usecs - 1_000_000
    struct.pack_into("<II", header, 32, usecs, secs)
    header[47] = error & 0xFF
    header[48] = buffer_fill & 0xFF
    header[49] = 1
    struct.pack_into("<H", header, 50, HEADER_SIZE)
    struct.pack_into("<I", header, 72, granularity)
    struct.pack_into(
        "<II", header, 80, int(round(start_nm * granularity)), int(round(end_nm * granularity))
    )
    counts = np.concatenate(chans) * granularity
    if counts.size and (
        not np.all(np.isfinite(counts)) or counts.min() < 0 or counts.max() >= 2**32
    ):
        raise ValueError("peak wavelengths must be finite and within the uint32 range")
    body = np.round(counts).astype("<u4").tobytes()
    return bytes(header) + body


def parse_peaks(payload: bytes) -> PeakReply:
    """Parse a peaks payload (after the length prefix).

    Raises:
        ProtocolError: too short, wrong header size, zero granularity, or peak counts that do
            not match the payload length.
    """
    if len(payload) < HEADER_SIZE:
        raise ProtocolError(
            f"sm130 reply of {len(payload)} bytes is shorter than the {HEADER_SIZE}-byte header"
        )
    counts = struct.unpack_from("<4H", payload, 16)
    (serial,) = struct.unpack_from("<I", payload, 28)
    usecs, secs = struct.unpack_from("<II", payload, 32)
    (hsize,) = struct.unpack_from("<H", payload, 50)
    (granularity,) = struct.unpack_from("<I", payload, 72)
    if hsize != HEADER_SIZE:
        raise ProtocolError(f"sm130 header size field is {hsize}, expected {HEADER_SIZE}")
    if granularity == 0:
        raise ProtocolError("sm130 header has granularity 0")
    if usecs >= 1_000_000:
        raise ProtocolError(f"sm130 header microseconds field {usecs} is out of range")
    n = sum(counts)
    if len(payload) != HEADER_SIZE + 4 * n:
        raise ProtocolError(
            f"sm130 reply has {len(payload) - HEADER_SIZE} peak bytes, header announces {n} peaks ({4 * n} bytes)"
        )
    raw = (
        np.frombuffer(payload, dtype="<u4", count=n, offset=HEADER_SIZE).astype(np.float64)
        / granularity
    )
    peaks, k = [], 0
    for c in counts:
        peaks.append(raw[k : k + c])
        k += c
    return PeakReply(
        timestamp_s=secs + usecs * 1e-6, peaks_nm=peaks, serial=serial, error=payload[47]
    )


def recv_exact(sock: socket.socket, n: int) -> bytes:
    """Read exactly ``n`` bytes or raise ``ConnectionError`` if the peer closes first."""
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("sm130 connection closed by the peer")
        buf += chunk
    return bytes(buf)


def read_reply(sock: socket.socket) -> bytes:
    """Read one length-prefixed reply.

    Raises:
        ProtocolError: the length prefix is not ASCII digits or announces an absurd size (the
            stream is then out of sync: the caller should reconnect).
        ConnectionError: the peer closed the connection.
    """
    prefix = recv_exact(sock, LENGTH_DIGITS)
    text = prefix.decode("ascii", errors="replace").strip()
    if not text.isdigit():
        raise ProtocolError(f"sm130 length prefix {prefix!r} is not a decimal number")
    size = int(text)
    if size > MAX_REPLY_BYTES:
        raise ProtocolError(f"sm130 length prefix announces {size} bytes")
    return recv_exact(sock, size)


LEVEL_UNITS_PER_DB = 100  # #GET_DATA_AND_LEVELS: int16 levels in 0.01 dBm


def encode_levels(levels_dbm: np.ndarray) -> bytes:
    """Peak levels (dBm) as the little-endian int16 block after the peaks (0.01 dBm)."""
    lv = np.round(np.asarray(levels_dbm, dtype=np.float64).reshape(-1) * LEVEL_UNITS_PER_DB)
    return np.clip(lv, -32768, 32767).astype("<i2").tobytes()


def parse_peaks_and_levels(payload: bytes) -> tuple[PeakReply, np.ndarray]:
    """Parse a ``#GET_DATA_AND_LEVELS`` payload: header, n uint32 peaks, n int16 levels.

    Returns:
        ``(reply, levels_dbm (n,))``, levels in channel order like the peaks.

    Raises:
        ProtocolError: the lengths do not add up (see :func:`parse_peaks`).
    """
    if len(payload) < HEADER_SIZE:
        raise ProtocolError(
            f"sm130 reply of {len(payload)} bytes is shorter than the {HEADER_SIZE}-byte header"
        )
    n = sum(struct.unpack_from("<4H", payload, 16))
    if len(payload) != HEADER_SIZE + 6 * n:
        raise ProtocolError(
            f"sm130 peaks-and-levels reply has {len(payload) - HEADER_SIZE} bytes after the "
            f"header, {n} peaks need {6 * n}"
        )
    reply = parse_peaks(payload[: HEADER_SIZE + 4 * n])
    levels = np.frombuffer(payload, dtype="<i2", count=n, offset=HEADER_SIZE + 4 * n)
    return reply, levels.astype(np.float64) / LEVEL_UNITS_PER_DB
