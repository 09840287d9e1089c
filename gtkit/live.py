"""Live shape estimation: FBG stream in, shape and uncertainty out, in real time.

Sources: :class:`ReplaySource` (an ``fbg.csv`` at its own rate, or as fast as possible) and
:class:`Sm130Source` (a Micron Optics sm130 over TCP, reconnecting after a dropped connection,
counting and skipping malformed replies). :func:`run_live` reads the source on a thread, and on
the main thread drains everything that has arrived, applies the same reference and mode
correction as training (:class:`gtkit.fbg.FbgProcessor`), runs the Monte-Carlo-dropout estimate
for the whole batch in one call, and writes one JSON object per sample.

Output standard: **JSON Lines** (one UTF-8 JSON object per line, ``\\n``-terminated) on stdout
or a file, and optionally the same objects as UDP datagrams (one datagram per sample) so a
robot controller in any language can read them::

    {"seq": 812, "t": 1718.34, "shape_mm": [[x1, y1], ... [x30, y30]],
     "sigma_mm": [[sx1, sy1], ...], "sigma_max_mm": 0.041, "warning": false, "latency_ms": 2.7}

``warning`` is :meth:`ShapeEstimator.warning` (the model's calibrated warning score, by default
the k-NN distance of the inputs to the training set), i.e. the estimate should not be trusted;
an estimator without that method falls back to its largest sigma against
:attr:`sigma_threshold_mm`.
"""

from __future__ import annotations

import json
import queue
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from .errors import InputError
from .sm130 import PORT, ProtocolError, parse_peaks, read_reply


@dataclass(frozen=True)
class LiveSample:
    """One FBG sample as it arrived.

    Attributes:
        seq: running sample number from the source (0, 1, ...).
        t: source time stamp, s (interrogator clock, or the log's ``t`` when replaying).
        peaks: ``(F, G)`` raw peak wavelengths, nm.
        received: ``time.time()`` when the sample reached gtkit, s.
    """

    seq: int
    t: float
    peaks: np.ndarray
    received: float


@dataclass
class SourceStats:
    """Counts kept by a source: malformed replies skipped, reconnections, samples read."""

    samples: int = 0
    malformed: int = 0
    reconnects: int = 0
    wrong_peak_count: int = 0


class ReplaySource:
    """Replay an ``fbg.csv`` (``t, ch1_p1..``; s, nm).

    Args:
        path: the log.
        fibres, gratings: layout of the peak columns after ``t``.
        speed: 1.0 plays at the log's own rate (sleeping to match its ``t``), 2.0 twice as fast,
            0 (or ``None``) as fast as possible.
        clock_stamps: when replaying in real time (``speed > 0``), stamp samples with the
            wall-clock time of their release instead of the log's ``t``, so latency is measured
            end to end as with a live interrogator. As fast as possible, samples keep the log's
            ``t`` (the reference window and gap checks need it) and latency counts from arrival.
    """

    def __init__(
        self,
        path: str | Path,
        fibres: int = 2,
        gratings: int = 4,
        speed: float | None = 1.0,
        clock_stamps: bool = True,
    ) -> None:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: FBG log not found")
        try:
            data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
        except ValueError as exc:
            raise InputError(f"{p}: not a numeric CSV FBG log ({exc})") from None
        if data.shape[1] < 1 + fibres * gratings:
            raise InputError(
                f"{p}: expected {1 + fibres * gratings} columns, found {data.shape[1]}"
            )
        self.t = data[:, 0]
        self.peaks = data[:, 1 : 1 + fibres * gratings].reshape(-1, fibres, gratings)
        self.speed = speed or 0.0
        self.wall_clock_stamps = bool(clock_stamps and self.speed > 0)
        self.stats = SourceStats()
        self.expected_period_s = float(np.median(np.diff(self.t))) if len(self.t) > 1 else 0.01

    def __iter__(self) -> Iterator[LiveSample]:
        start_wall = time.time()
        t0 = self.t[0] if len(self.t) else 0.0
        for i in range(len(self.t)):
            release = start_wall + (self.t[i] - t0) / self.speed if self.speed > 0 else time.time()
            delay = release - time.time()
            if delay > 0:
                time.sleep(delay)
            now = time.time()
            self.stats.samples += 1
            yield LiveSample(
                i, release if self.wall_clock_stamps else float(self.t[i]), self.peaks[i], now
            )


class Sm130Source:
    """Read peaks from an sm130 (or its emulator) with ``#GET_DATA``.

    A dropped connection is retried (every ``retry_s``) for up to ``reconnect_timeout_s``; a
    malformed reply is counted in :attr:`stats` and skipped (the next ``#GET_DATA`` returns the
    next buffered sample); a reply whose peak count per channel differs from ``gratings`` is
    counted and skipped, since the grating order is then unknown. Iteration ends when the
    instrument stays unreachable past the timeout.

    ``clock_synced``: the instrument's time stamps share this computer's clock (NTP/PTP, or the
    emulator on the same machine), so latency is measured from acquisition; otherwise from
    arrival at gtkit.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = PORT,
        fibres: int = 2,
        gratings: int = 4,
        reconnect_timeout_s: float = 5.0,
        retry_s: float = 0.05,
        command: str = "#GET_DATA",
        expected_period_s: float = 0.01,
        clock_synced: bool = True,
    ) -> None:
        self.host, self.port = host, port
        self.wall_clock_stamps = clock_synced
        self.fibres, self.gratings = fibres, gratings
        self.reconnect_timeout_s = reconnect_timeout_s
        self.retry_s = retry_s
        self.command = (command.strip() + "\n").encode("ascii")
        self.stats = SourceStats()
        self.expected_period_s = expected_period_s
        self._sock: socket.socket | None = None

    def _connect(self, first: bool) -> bool:
        deadline = time.time() + self.reconnect_timeout_s
        while True:
            try:
                s = socket.create_connection((self.host, self.port), timeout=2.0)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._sock = s
                if not first:
                    self.stats.reconnects += 1
                return True
            except OSError:
                if time.time() > deadline:
                    return False
                time.sleep(self.retry_s)

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __iter__(self) -> Iterator[LiveSample]:
        if not self._connect(first=True):
            raise InputError(f"sm130 at {self.host}:{self.port}: connection refused or timed out")
        seq = 0
        try:
            while True:
                try:
                    assert self._sock is not None
                    self._sock.sendall(self.command)
                    payload = read_reply(self._sock)
                    reply = parse_peaks(payload)
                except ProtocolError:
                    self.stats.malformed += 1
                    continue
                except (ConnectionError, OSError):
                    self._close()
                    if not self._connect(first=False):
                        return
                    continue
                chans = reply.peaks_nm[: self.fibres]
                if len(chans) < self.fibres or any(len(c) != self.gratings for c in chans):
                    self.stats.wrong_peak_count += 1
                    continue
                self.stats.samples += 1
                yield LiveSample(seq, reply.timestamp_s, np.stack(chans), time.time())
                seq += 1
        finally:
            self._close()


@dataclass
class LiveStats:
    """What a live session did; latencies in ms (output written minus sample time stamp)."""

    samples: int = 0
    warnings: int = 0
    gaps: int = 0
    missing_samples: int = 0
    batches: int = 0
    latency_ms: list[float] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)
    source: SourceStats | None = None
    duration_s: float = 0.0

    def summary(self) -> dict[str, Any]:
        """Counts, rate and latency percentiles (p50/p95/p99/max, ms) as a plain dict."""
        lat = np.asarray(self.latency_ms) if self.latency_ms else np.zeros(1)
        comp = np.asarray(self.compute_ms) if self.compute_ms else np.zeros(1)
        out = {
            "samples": self.samples,
            "rate_hz": (self.source.samples if self.source else self.samples) / self.duration_s
            if self.duration_s > 0
            else 0.0,
            "warnings": self.warnings,
            "gaps": self.gaps,
            "missing_samples": self.missing_samples,
            "batches": self.batches,
            "latency_ms": {f"p{q}": float(np.percentile(lat, q)) for q in (50, 95, 99)}
            | {"max": float(lat.max())},
            "compute_ms_per_batch": {
                "p50": float(np.percentile(comp, 50)),
                "p99": float(np.percentile(comp, 99)),
            },
        }
        if self.source is not None:
            out["malformed"] = self.source.malformed
            out["reconnects"] = self.source.reconnects
            out["wrong_peak_count"] = self.source.wrong_peak_count
        return out


def processor_of(estimator: Any) -> Any:
    """The :class:`gtkit.fbg.FbgProcessor` a model was trained with (layout, mode correction,
    normalisation), rebuilt from the dict the model file stores.

    Raises:
        InputError: the model was trained on a table without FBG processing metadata.
    """
    from .fbg import FbgProcessor

    d = getattr(estimator, "fbg_processor", None)
    if not d:
        raise InputError(
            "the model file holds no FBG processor (train it on a table built by gtkit pair)"
        )
    return FbgProcessor.from_dict(d)


class UdpSink:
    """Send each JSON object as one UDP datagram to ``host:port``."""

    def __init__(self, address: str) -> None:
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise InputError(f"UDP address {address!r} must be HOST:PORT")
        self.addr = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def __call__(self, line: str) -> None:
        self.sock.sendto(line.encode("utf-8"), self.addr)


def run_live(
    estimator: Any,
    source: Any,
    *,
    processor: Any = None,
    reference_s: float = 2.0,
    k: int = 100,
    out: IO[str] | None = sys.stdout,
    udp: str | None = None,
    duration_s: float | None = None,
    seed: int = 0,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> LiveStats:
    """Estimate shape and sigma for every sample of ``source`` until it ends (or ``duration_s``).

    Args:
        estimator: a :class:`gtkit.model.ShapeEstimator`.
        source: an iterable of :class:`LiveSample` (:class:`ReplaySource`, :class:`Sm130Source`).
        processor: the :class:`gtkit.fbg.FbgProcessor` to use. ``None``: the model's own
            processor with its reference replaced by the mean of this stream's first
            ``reference_s`` seconds (the CDM straight and at rest, as in the paper's protocol).
        k: Monte-Carlo dropout passes per sample.
        out: text stream for JSON Lines (``None`` for none); ``udp``: ``HOST:PORT`` to send them to.
    Returns:
        :class:`LiveStats` with counts and latency percentiles.
    """
    stats = LiveStats(source=getattr(source, "stats", None))
    sink_udp = UdpSink(udp) if udp else None
    threshold = float(getattr(estimator, "sigma_threshold_mm", np.inf) or np.inf)
    period = float(getattr(source, "expected_period_s", 0.01))
    from_acquisition = bool(getattr(source, "wall_clock_stamps", False))
    q: queue.Queue[LiveSample | None] = queue.Queue()
    stop = threading.Event()
    error: list[BaseException] = []

    def reader() -> None:
        try:
            for sample in source:
                q.put(sample)
                if stop.is_set():
                    break
        except BaseException as exc:  # surfaced on the main thread
            error.append(exc)
        finally:
            q.put(None)

    # The reader thread must get the GIL back quickly when a reply arrives: the default 5 ms
    # switch interval would add up to 5 ms (and, compounded, tens of ms) to a sample's latency.
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)
    thread = threading.Thread(target=reader, name="gtkit-live-source", daemon=True)
    thread.start()
    rng_seed = seed
    ref_buf: list[np.ndarray] = []
    t_first: float | None = None
    last_t: float | None = None
    start = time.time()
    done = False
    try:
        while not done:
            batch: list[LiveSample] = []
            item = q.get()
            if item is None:
                break
            batch.append(item)
            while True:  # drain: everything that arrived while we computed goes in one call
                try:
                    nxt = q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    done = True
                    break
                batch.append(nxt)
            for s in batch:
                if last_t is not None and s.t - last_t > 1.5 * period:
                    stats.gaps += 1
                    stats.missing_samples += int(round((s.t - last_t) / period)) - 1
                last_t = s.t
            if processor is None:
                if t_first is None:
                    t_first = batch[0].t
                ref_buf.extend(s.peaks for s in batch if s.t - t_first <= reference_s)
                if batch[-1].t - t_first <= reference_s:
                    continue
                processor = processor_of(estimator).with_reference(np.mean(ref_buf, axis=0))
                batch = [s for s in batch if s.t - t_first > reference_s]
                if not batch:
                    continue
            c0 = time.perf_counter()
            peaks = np.stack([s.peaks for s in batch])
            feats = processor.features(peaks)
            # One thread: a live batch is a handful of samples, and a thread pool per call
            # costs more than it saves while competing with the reader for the two cores.
            shape, sigma = estimator.predict(feats, k=k, mc=True, seed=rng_seed, num_threads=1)
            rng_seed += 1
            # the model's own warning (its calibrated score, e.g. the k-NN input distance)
            flags = estimator.warning(feats, sigma) if hasattr(estimator, "warning") else None
            stats.compute_ms.append((time.perf_counter() - c0) * 1e3)
            stats.batches += 1
            for j, s in enumerate(batch):
                smax = float(sigma[j].max())
                warn = bool(flags[j]) if flags is not None else bool(smax > threshold)
                now = time.time()
                latency = (now - (s.t if from_acquisition else s.received)) * 1e3
                rec = {
                    "seq": s.seq,
                    "t": s.t,
                    "shape_mm": np.round(shape[j], 4).tolist(),
                    "sigma_mm": np.round(sigma[j], 4).tolist(),
                    "sigma_max_mm": round(smax, 5),
                    "warning": warn,
                    "latency_ms": round(latency, 3),
                }
                line = json.dumps(rec, separators=(",", ":"))
                if out is not None:
                    out.write(line + "\n")
                if sink_udp is not None:
                    sink_udp(line)
                if on_result is not None:
                    on_result(rec)
                stats.samples += 1
                stats.warnings += warn
                stats.latency_ms.append(latency)
            if out is not None:
                out.flush()
            if duration_s is not None and time.time() - start >= duration_s:
                break
    finally:
        stop.set()
        sys.setswitchinterval(old_switch)
        stats.duration_s = time.time() - start
    if error and not isinstance(error[0], (KeyboardInterrupt, StopIteration)):
        raise error[0]
    return stats
