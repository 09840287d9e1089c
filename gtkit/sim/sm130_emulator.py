"""A protocol-faithful Micron Optics sm130 emulator that streams a recorded or simulated run.

It listens on TCP (loopback by default; port 1852 like the instrument, or 0 for a free port),
answers ``#IDN?``, ``#GET_DATA`` (buffered: successive calls return successive samples, the
way the sm130's acquisition buffer works) and ``#GET_UNBUFFERED_DATA`` (the latest sample), and
acquires a sample every ``1 / rate_hz`` s of wall-clock time. Sample ``i`` is acquired at
``t0 + i / rate_hz`` and stamped with that wall-clock time, so a client on the same machine can
measure true end-to-end latency. If the client falls behind by more than ``buffer_size``
samples the oldest are lost and counted, as on the instrument.

Faults for testing clients: ``disconnect_at`` (sample indices before which the server drops the
connection: the buffer survives, so a client that reconnects loses nothing) and ``corrupt_at``
(sample indices before which one malformed reply is sent in place of a good one; the sample is
not consumed, so a client that skips the malformed reply and asks again loses nothing), and
``error_at`` (acquisitions whose reply has the header's error byte, byte 47, set: a client
should drop and count them).

Beyond ``#GET_DATA`` it answers, as a third-party sm130 client expects: ``#GET_SN`` (serial),
``#GET_BUFFER_COUNT`` (replies waiting), ``#FLUSH_BUFFER`` (drop them), ``#SET_NUM_AVERAGES n``
(each reply the mean of n acquisitions), ``#SET_DATA_INTERLEAVE m`` (one reply per m groups),
``#GET_DATA_AND_LEVELS`` (peaks followed by one int16 level per peak, 0.01 dBm), and
``#SET_STREAMING_DATA 1|0`` (push every reply unasked on this connection until 0 or the end of
the run); anything else gets ``!Invalid command or argument``. ``--help`` lists the options.

``peer`` makes it something that is not a working sm130, for testing a client's watchdog:
``"mute"`` accepts and reads commands but never answers; ``"http"`` answers every line like a
web server (``HTTP/1.1 400 Bad Request``) and hangs up.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..live.sm130 import DEFAULT_GRANULARITY, encode_levels, encode_reply, frame


@dataclass
class EmulatorStats:
    """What the emulator did: samples served to clients, lost to buffer overflow, faults sent."""

    served: int = 0
    overflowed: int = 0
    disconnects: int = 0
    corrupt_replies: int = 0
    connections: int = 0
    error_replies: int = 0
    flushed: int = 0


@dataclass
class Sm130Emulator:
    """Stream ``peaks`` ``(M, F, G)`` nm (channel c = fibre c) over the sm130 protocol.

    Use as a context manager: ``with Sm130Emulator(peaks) as emu: connect to emu.port``.
    """

    peaks: np.ndarray
    rate_hz: float = 100.0
    host: str = "127.0.0.1"
    port: int = 0
    granularity: int = DEFAULT_GRANULARITY
    buffer_size: int = 2000
    disconnect_at: tuple[int, ...] = ()
    corrupt_at: tuple[int, ...] = ()
    peer: str = "sm130"
    error_at: tuple[int, ...] = ()
    serial: int = 130
    stats: EmulatorStats = field(default_factory=EmulatorStats)

    def __post_init__(self) -> None:
        p = np.asarray(self.peaks, dtype=np.float64)
        if p.ndim != 3 or p.shape[1] > 4:
            raise ValueError(f"peaks must be (M, F<=4, G), got {p.shape}")
        if self.peer not in ("sm130", "mute", "http"):
            raise ValueError(f"peer must be 'sm130', 'mute' or 'http', got {self.peer!r}")
        self.peaks = p
        self._next = 0
        self._pending_disconnect = sorted(set(self.disconnect_at))
        self._pending_corrupt = sorted(set(self.corrupt_at))
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t0: float | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._init_instrument()

    @classmethod
    def from_fbg_csv(
        cls, path: str | Path, fibres: int = 2, gratings: int = 4, repeat: int = 1, **kwargs
    ) -> Sm130Emulator:
        """Build from an ``fbg.csv`` (``t, ch1_p1..chF_pG``, nm), played ``repeat`` times over."""
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        peaks = data[:, 1 : 1 + fibres * gratings].reshape(-1, fibres, gratings)
        return cls(peaks=np.concatenate([peaks] * max(1, int(repeat))), **kwargs)

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> Sm130Emulator:
        self._sock = socket.create_server((self.host, self.port))
        self._sock.settimeout(0.2)
        self.port = self._sock.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, name="sm130-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._sock is not None:
            self._sock.close()

    def __enter__(self) -> Sm130Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def finished(self) -> bool:
        """True once every sample has been served or lost."""
        return self._next >= len(self.peaks)

    # -- acquisition clock ----------------------------------------------------------------------
    def _acquired(self, now: float) -> int:
        """Number of samples acquired by wall-clock time ``now``."""
        if self._t0 is None:
            self._t0 = now
        return min(len(self.peaks), int(np.floor((now - self._t0) * self.rate_hz)) + 1)

    def _stamp(self, i: int) -> float:
        assert self._t0 is not None
        return self._t0 + i / self.rate_hz

    def _reply_for(self, i: int, levels: bool = False) -> bytes:
        return frame(self._payload_for(i, levels))

    def _next_buffered(self, levels: bool = False) -> bytes | None:
        """Wait for and return the next buffered sample's reply; None when the run is over."""
        while not self._stop.is_set():
            now = time.time()
            with self._lock:
                n = self._acquired(now)
                if n - self._next > self.buffer_size:
                    lost = n - self._next - self.buffer_size
                    self.stats.overflowed += lost
                    self._next += lost
                group = self._group()
                if self._next + group > len(self.peaks):
                    self._next = len(self.peaks)  # a partial last group is never acquired
                    return None
                if self._next + group <= n:
                    i = self._next
                    self._next += group
                    self.stats.served += 1
                    return self._reply_for(i, levels)
                wait = self._stamp(self._next) - now
            time.sleep(max(0.0, min(wait, 0.05)))
        return None

    # -- server ---------------------------------------------------------------------------------
    def _serve(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.stats.connections += 1
            with conn:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._handle(conn)
            if self.finished:
                # The run is over: stop listening, so clients see a refused connection, as with
                # an instrument that was switched off, instead of reconnecting forever.
                self._sock.close()
                return

    def _handle(self, conn: socket.socket) -> None:
        conn.settimeout(0.5)
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                cmd = line.decode("ascii", errors="replace").strip().upper()
                try:
                    if not self._answer(conn, cmd):
                        return
                except OSError:
                    return

    def _answer(self, conn: socket.socket, cmd: str) -> bool:
        """Answer one command; False means the connection is to be dropped."""
        if self.peer == "mute":
            return True
        if self.peer == "http":
            conn.sendall(
                b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
            )
            return False
        answered = self._answer_instrument(conn, cmd)
        if answered is not None:
            return answered
        if cmd == "#IDN?":
            conn.sendall(frame(b"Micron Optics sm130 (gtkit emulator)"))
            return True
        if cmd in ("#GET_DATA", "#GET_UNBUFFERED_DATA"):
            with self._lock:
                nxt = self._next
                if self._pending_disconnect and nxt >= self._pending_disconnect[0]:
                    self._pending_disconnect.pop(0)
                    self.stats.disconnects += 1
                    return False
                if self._pending_corrupt and nxt >= self._pending_corrupt[0]:
                    self._pending_corrupt.pop(0)
                    self.stats.corrupt_replies += 1
                    # A reply whose header announces more peaks than it carries.
                    bad = bytearray(
                        encode_reply([self.peaks[nxt, c] for c in range(self.peaks.shape[1])], 0.0)
                    )
                    bad[16] = 200
                    conn.sendall(frame(bytes(bad)))
                    return True
            if cmd == "#GET_UNBUFFERED_DATA":
                with self._lock:
                    i = max(0, self._acquired(time.time()) - 1)
                conn.sendall(self._reply_for(i))
                return True
            reply = self._next_buffered()
            if reply is None:
                # Run over: stop listening first, then hang up, so a reconnecting client is
                # refused (as by a switched-off instrument) instead of racing into the backlog.
                if self._sock is not None:
                    self._sock.close()
                return False
            conn.sendall(reply)
            return True
        conn.sendall(frame(b"!Invalid command or argument"))
        return True

    # -- instrument commands beyond #GET_DATA (kept apart from the core server above) -----------
    #
    # Reply texts follow the instrument's "Setting ... to N." style as the public clients
    # (petebachant/MicronOpt-Python) check it; the exact wording of these commands' acks is the
    # emulator's own and a client should not depend on it beyond the framing.

    def _init_instrument(self) -> None:
        self._averages = 1
        self._interleave = 1
        self._errors = {int(i) for i in self.error_at}
        self._send_lock = threading.Lock()
        self._streams: dict[int, threading.Event] = {}

    def _group(self) -> int:
        """Acquisitions consumed per reply: interleave x averages."""
        return self._averages * self._interleave

    def _payload_for(self, i: int, levels: bool = False) -> bytes:
        """The peaks payload for the reply whose group starts at acquisition ``i``.

        With ``#SET_NUM_AVERAGES n`` the peaks are the mean of the group's last n acquisitions;
        with ``#SET_DATA_INTERLEAVE m`` only one reply per m groups of averages is made. The
        stamp is the group's last acquisition; the error byte is set when any acquisition of
        the group is listed in ``error_at``.
        """
        last = i + self._group() - 1
        rows = self.peaks[last - self._averages + 1 : last + 1]
        mean = rows.mean(axis=0)
        bad = any(j in self._errors for j in range(i, last + 1))
        if bad:
            self.stats.error_replies += 1
        payload = encode_reply(
            [mean[c] for c in range(mean.shape[0])],
            self._stamp(last),
            granularity=self.granularity,
            serial=self.serial,
            buffer_fill=min(255, self._acquired(time.time()) - i),
            error=1 if bad else 0,
        )
        if levels:
            payload += encode_levels(self._levels_dbm(mean))
        return payload

    @staticmethod
    def _levels_dbm(peaks: np.ndarray) -> np.ndarray:
        """Peak power per peak, dBm: a fixed, wavelength-dependent profile (-8 to -14 dBm),
        the shape of a broadband source's roll-off, so a client can tell peaks apart."""
        flat = np.asarray(peaks, dtype=np.float64).reshape(-1)
        return -8.0 - 6.0 * np.clip((flat - 1510.0) / 80.0, 0.0, 1.0) ** 2

    def _answer_instrument(self, conn: socket.socket, cmd: str) -> bool | None:
        """Answer the commands beyond the core set; None: not one of them."""
        name, _, arg = cmd.partition(" ")
        arg = arg.strip()
        if name == "#GET_SN":
            self._send(conn, frame(f"{self.serial}".encode("ascii")))
            return True
        if name == "#GET_BUFFER_COUNT":
            with self._lock:
                count = max(0, self._acquired(time.time()) - self._next) // self._group()
            self._send(conn, frame(f"{count}".encode("ascii")))
            return True
        if name == "#FLUSH_BUFFER":
            with self._lock:
                n = self._acquired(time.time())
                self.stats.flushed += max(0, n - self._next)
                self._next = max(self._next, n)
            self._send(conn, frame(b"Buffer flushed."))
            return True
        if name in ("#SET_NUM_AVERAGES", "#SET_DATA_INTERLEAVE"):
            value = int(arg) if arg.isdigit() else 0
            if not 1 <= value <= 1000:
                self._send(conn, frame(b"!Invalid command or argument"))
                return True
            with self._lock:
                if name == "#SET_NUM_AVERAGES":
                    self._averages = value
                    text = f"Setting number of averages to {value}."
                else:
                    self._interleave = value
                    text = f"Setting data interleave to {value}."
            self._send(conn, frame(text.encode("ascii")))
            return True
        if name == "#GET_DATA_AND_LEVELS":
            reply = self._next_buffered(levels=True)
            if reply is None:
                return False
            self._send(conn, reply)
            return True
        if name == "#SET_STREAMING_DATA":
            if arg not in ("0", "1"):
                self._send(conn, frame(b"!Invalid command or argument"))
                return True
            key = conn.fileno()
            if arg == "1" and key not in self._streams:
                self._send(conn, frame(b"Streaming data enabled."))
                on = threading.Event()
                on.set()
                self._streams[key] = on
                threading.Thread(
                    target=self._stream, args=(conn, on, key), name="sm130-stream", daemon=True
                ).start()
            elif arg == "0":
                on = self._streams.pop(key, None)
                if on is not None:
                    on.clear()
                self._send(conn, frame(b"Streaming data disabled."))
            else:
                self._send(conn, frame(b"Streaming data enabled."))
            return True
        return None

    def _send(self, conn: socket.socket, data: bytes) -> None:
        # one lock per emulator: a streaming thread and command replies share the socket
        with self._send_lock:
            conn.sendall(data)

    def _stream(self, conn: socket.socket, on: threading.Event, key: int) -> None:
        """Push every buffered reply unasked while streaming is on (``#SET_STREAMING_DATA 1``)."""
        try:
            while on.is_set() and not self._stop.is_set():
                reply = self._next_buffered()
                if reply is None:
                    # run over: stop listening and hang up, as the #GET_DATA path does
                    if self._sock is not None:
                        self._sock.close()
                    conn.shutdown(socket.SHUT_RDWR)
                    return
                if on.is_set():
                    self._send(conn, reply)
        except OSError:
            return
        finally:
            if self._streams.get(key) is on:
                del self._streams[key]


def main(argv: list[str] | None = None) -> int:
    """``python -m gtkit.sim.sm130_emulator fbg.csv [--port 1852] [--rate 100]``."""
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m gtkit.sim.sm130_emulator", description=__doc__.splitlines()[0]
    )
    ap.add_argument("fbg_csv", type=Path)
    ap.add_argument("--port", type=int, default=1852)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--rate", type=float, default=100.0, help="samples per second (Hz)")
    ap.add_argument("--fibres", type=int, default=2)
    ap.add_argument("--gratings", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=1, help="play the log this many times over")
    _add_instrument_options(ap)
    args = ap.parse_args(argv)
    emu = Sm130Emulator.from_fbg_csv(
        args.fbg_csv,
        args.fibres,
        args.gratings,
        repeat=args.repeat,
        host=args.host,
        port=args.port,
        rate_hz=args.rate,
        **_instrument_kwargs(args),
    )
    with emu:
        print(
            f"sm130 emulator on {args.host}:{emu.port}, {len(emu.peaks)} samples at {args.rate:g} Hz",
            flush=True,
        )
        try:
            while not emu.finished:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
    return 0


def _indices(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip()) if text else ()


def _add_instrument_options(ap: Any) -> None:
    ap.add_argument(
        "--granularity",
        type=int,
        default=DEFAULT_GRANULARITY,
        help=f"counts per nm in the peak words and header bytes 72-75 (default {DEFAULT_GRANULARITY}: "
        "0.05 pm steps; clients must read it from the header, as the public ones do)",
    )
    ap.add_argument("--serial", type=int, default=130, help="serial number (#GET_SN, header 28-31)")
    ap.add_argument(
        "--buffer-size",
        type=int,
        default=2000,
        help="acquisitions the buffer holds before the oldest are lost (default 2000)",
    )
    ap.add_argument(
        "--error-at",
        default="",
        metavar="I,J,..",
        help="acquisitions whose reply carries a set header error byte (byte 47)",
    )
    ap.add_argument(
        "--disconnect-at", default="", metavar="I,J,..", help="drop the connection before these"
    )
    ap.add_argument(
        "--corrupt-at", default="", metavar="I,J,..", help="send one malformed reply before these"
    )


def _instrument_kwargs(args: Any) -> dict[str, Any]:
    return {
        "granularity": args.granularity,
        "serial": args.serial,
        "buffer_size": args.buffer_size,
        "error_at": _indices(args.error_at),
        "disconnect_at": _indices(args.disconnect_at),
        "corrupt_at": _indices(args.corrupt_at),
    }


if __name__ == "__main__":
    raise SystemExit(main())
