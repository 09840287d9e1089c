"""Live shape estimation: FBG stream in, shape and uncertainty out, in real time.

Sources: :class:`ReplaySource` (an ``fbg.csv`` at its own rate, or as fast as possible) and
:class:`Sm130Source` (a Micron Optics sm130 over TCP, reconnecting after a dropped connection,
counting and skipping malformed replies). :func:`run_live` reads the source on a thread, and on
the main thread drains everything that has arrived, applies the same reference and mode
correction as training (:class:`gtkit.fbg.processing.FbgProcessor`), runs the Monte-Carlo-dropout estimate
for the whole batch in one call, and writes one JSON object per sample.

Output standard: **JSON Lines** (one UTF-8 JSON object per line, ``\\n``-terminated) on stdout
or a file, and optionally the same objects as UDP datagrams (one datagram per sample) so a
robot controller in any language can read them::

    {"seq": 812, "t": 1718.34, "shape_mm": [[x1, y1], ... [x30, y30]],
     "sigma_mm": [[sx1, sy1], ...], "sigma_max_mm": 0.041, "warning": false, "latency_ms": 2.7}

``warning`` is :meth:`ShapeEstimator.warning` (the model's calibrated warning score, by default
the k-NN distance of the inputs to the training set, opened and held over the stream's time by
:class:`gtkit.shape.uncertainty.HeldWarning`: on while the distance is over its threshold, and for
``warn_hold_s`` seconds after it was over the calibrated opening threshold for longer than
``warn_open_s``), i.e. the estimate should not be trusted;
an estimator without that method falls back to its largest sigma against
:attr:`sigma_threshold_mm`. A sample with NaN or absent peaks, or a peak outside its band, is
never estimated: it is written as a gap record ``{"seq", "t", "gap": true, "reason": "nan_peak" |
"out_of_band", "shape_mm": null, "sigma_mm": null, "sigma_max_mm": null, "warning": true}``.

A session ends when the source ends, after ``duration_s``, or with an :class:`InputError` when
the watchdog sees no valid sample for ``watchdog_s`` or a dropped link stays down; the
:class:`LiveStats` passed in are filled on every path (docs/reliability.md).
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

from ..errors import GtkitError, InputError
from ..shape.uncertainty import warning_hold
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
    """Counts kept by a source: malformed replies skipped, reconnection attempts (successful
    or not), replies that never came (timeouts), samples read."""

    samples: int = 0
    malformed: int = 0
    reconnects: int = 0
    wrong_peak_count: int = 0
    timeouts: int = 0
    instrument_errors: int = 0  # samples whose header error byte was set (dropped)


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
        layout: the :class:`gtkit.fbg.processing.FbgLayout` whose column names to read (the model's own);
            default: ``fibres x gratings`` with the standard ``t, ch1_p1..`` names.

    Raises:
        InputError: the log is missing, empty, lacks a column or holds non-numeric cells.
    """

    def __init__(
        self,
        path: str | Path,
        fibres: int = 2,
        gratings: int = 4,
        speed: float | None = 1.0,
        clock_stamps: bool = True,
        layout: Any = None,
    ) -> None:
        from ..fbg.processing import FbgLayout, read_fbg_csv

        p = Path(path)
        # The one FBG log reader (header by name, BOM, empty files, non-numeric cells: one-line
        # errors naming the file); NaN or out-of-band rows stay in and are flagged live.
        log = read_fbg_csv(p, layout or FbgLayout(fibres=fibres, gratings=gratings))
        self.name = str(p)
        self.t = log.t
        self.peaks = log.peaks
        self.speed = speed or 0.0
        self.wall_clock_stamps = bool(clock_stamps and self.speed > 0)
        self.stats = SourceStats()
        dt = np.diff(self.t[np.isfinite(self.t)])
        self.expected_period_s = float(np.median(dt)) if dt.size else 0.01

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

    A dropped connection, a reply that does not come within ``reply_timeout_s`` or a reply whose
    length prefix is garbage (the stream is then out of step) closes the link and reconnects,
    retrying every ``retry_s`` for up to ``reconnect_timeout_s``; each attempt is counted in
    :attr:`stats` and reported once through ``log``. A well-framed but malformed reply is
    counted and skipped (the next ``#GET_DATA`` returns the next buffered sample); a reply whose
    peak count per channel differs from ``gratings`` is counted and skipped, since the grating
    order is then unknown. When the instrument stays unreachable past the timeout, iteration
    raises :class:`InputError` (a link lost for good is a failure, not the end of a session).
    A peer that answers but never with a valid reply (not an sm130) is caught by the
    watchdog of :func:`run_live`.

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
        reply_timeout_s: float = 2.0,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.host, self.port = host, port
        self.name = f"sm130 at {host}:{port}"
        self.wall_clock_stamps = clock_synced
        self.fibres, self.gratings = fibres, gratings
        self.reconnect_timeout_s = reconnect_timeout_s
        self.retry_s = retry_s
        self.reply_timeout_s = reply_timeout_s
        self.command = (command.strip() + "\n").encode("ascii")
        self.stats = SourceStats()
        self.expected_period_s = expected_period_s
        self.log = log
        self._sock: socket.socket | None = None
        self._closed = threading.Event()

    def _connect(self) -> socket.socket | None:
        deadline = time.time() + self.reconnect_timeout_s
        while not self._closed.is_set():
            try:
                s = socket.create_connection((self.host, self.port), timeout=self.reply_timeout_s)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                return s
            except OSError:
                if time.time() > deadline:
                    return None
                time.sleep(self.retry_s)
        return None

    def _reconnect(self, reason: str) -> None:
        self._drop()
        self.stats.reconnects += 1
        n = self.stats.reconnects
        if self.log is not None:
            self.log(f"{self.name}: {reason}; reconnecting (attempt {n})")
        sock = self._connect()
        if sock is None:
            if self._closed.is_set():
                return
            raise InputError(
                f"{self.name}: link lost ({reason}) and not back within "
                f"{self.reconnect_timeout_s:g} s ({n} reconnect attempt{'s' if n != 1 else ''})"
            )
        self._sock = sock

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def close(self) -> None:
        """Stop iterating (from another thread): the pending read fails and iteration ends."""
        self._closed.set()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def __iter__(self) -> Iterator[LiveSample]:
        self._sock = self._connect()
        if self._sock is None:
            if self._closed.is_set():
                return
            raise InputError(f"{self.name}: connection refused or timed out")
        seq = 0
        try:
            while not self._closed.is_set():
                try:
                    assert self._sock is not None
                    self._sock.sendall(self.command)
                    payload = read_reply(self._sock)
                except ProtocolError as exc:
                    # A garbage length prefix: the byte stream is out of step (or the peer
                    # speaks another protocol); only a fresh connection resynchronises.
                    self.stats.malformed += 1
                    if self._closed.is_set():
                        return
                    self._reconnect(f"reply out of step ({exc})")
                    continue
                except TimeoutError:
                    self.stats.timeouts += 1
                    if self._closed.is_set():
                        return
                    self._reconnect(f"no reply within {self.reply_timeout_s:g} s")
                    continue
                except (ConnectionError, OSError) as exc:
                    if self._closed.is_set():
                        return
                    self._reconnect(str(exc.strerror or exc))
                    continue
                try:
                    reply = parse_peaks(payload)
                except ProtocolError:
                    self.stats.malformed += 1
                    continue
                if reply.error:
                    # the instrument flagged this acquisition (header error byte): its peaks
                    # cannot be trusted, and a shape from them would look valid downstream
                    self.stats.instrument_errors += 1
                    continue
                chans = reply.peaks_nm[: self.fibres]
                if len(chans) < self.fibres or any(len(c) != self.gratings for c in chans):
                    self.stats.wrong_peak_count += 1
                    continue
                self.stats.samples += 1
                yield LiveSample(seq, reply.timestamp_s, np.stack(chans), time.time())
                seq += 1
        finally:
            self._drop()


@dataclass
class LiveStats:
    """What a live session did; latencies in ms (output written minus sample time stamp).

    ``gaps``: stretches of the stream without an estimate, either samples missing in time
    (``missing_samples`` of them) or a run of invalid samples (``invalid``: NaN / absent peaks or
    peaks outside their band, by reason). ``exit``: ``ok`` (source ended), ``duration``,
    ``error`` (with ``error``: the one-line message) or ``interrupted``.
    """

    samples: int = 0
    warnings: int = 0
    gaps: int = 0
    missing_samples: int = 0
    invalid: dict[str, int] = field(default_factory=dict)
    batches: int = 0
    latency_ms: list[float] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)
    source: SourceStats | None = None
    duration_s: float = 0.0
    exit: str = "running"
    error: str = ""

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
            "invalid_samples": int(sum(self.invalid.values())),
            "invalid": dict(sorted(self.invalid.items())),
            "batches": self.batches,
            "latency_ms": {f"p{q}": float(np.percentile(lat, q)) for q in (50, 95, 99)}
            | {"max": float(lat.max())},
            "compute_ms_per_batch": {
                "p50": float(np.percentile(comp, 50)),
                "p99": float(np.percentile(comp, 99)),
            },
            "duration_s": round(self.duration_s, 3),
            "exit": self.exit,
        }
        if self.error:
            out["error"] = self.error
        if self.source is not None:
            out["malformed"] = self.source.malformed
            out["reconnects"] = self.source.reconnects
            out["wrong_peak_count"] = self.source.wrong_peak_count
            out["timeouts"] = self.source.timeouts
            out["instrument_errors"] = self.source.instrument_errors
        return out


def processor_of(estimator: Any) -> Any:
    """The :class:`gtkit.fbg.processing.FbgProcessor` a model was trained with (layout, mode correction,
    normalisation), rebuilt from the dict the model file stores.

    Raises:
        InputError: the model was trained on a table without FBG processing metadata.
    """
    from ..fbg.processing import FbgProcessor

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


def _invalid_reason(flags: int) -> str:
    from ..fbg.processing import FbgFlag

    return "nan_peak" if flags & int(FbgFlag.NAN_PEAK) else "out_of_band"


# Long (238 lines) on purpose: the real-time loop: source, processor, estimator, sinks and the watchdog share its state.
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
    watchdog_s: float | None = 5.0,
    stats: LiveStats | None = None,
) -> LiveStats:
    """Estimate shape and sigma for every sample of ``source`` until it ends (or ``duration_s``).

    Every sample is checked first (:meth:`gtkit.fbg.processing.FbgProcessor.check`: NaN or absent peaks,
    a peak outside its band, peaks out of order): an invalid sample is never estimated; it is
    written as a gap record ``{"seq", "t", "gap": true, "reason": "nan_peak" | "out_of_band",
    "shape_mm": null, "sigma_mm": null, "warning": true}``, counted in :attr:`LiveStats.invalid`,
    and left out of the reference.

    Args:
        estimator: a :class:`gtkit.shape.network.ShapeEstimator`.
        source: an iterable of :class:`LiveSample` (:class:`ReplaySource`, :class:`Sm130Source`).
        processor: the :class:`gtkit.fbg.processing.FbgProcessor` to use. ``None``: the model's own
            processor with its reference replaced by the mean of this stream's first
            ``reference_s`` seconds (the CDM straight and at rest, as in the paper's protocol).
        k: Monte-Carlo dropout passes per sample.
        out: text stream for JSON Lines (``None`` for none); ``udp``: ``HOST:PORT`` to send them to.
        duration_s: stop after this many seconds of wall-clock time, whatever the source does.
        watchdog_s: fail when no valid sample arrived for this many seconds (``None``: never).
        stats: a :class:`LiveStats` to fill in place, so a caller still has the counts when
            this raises (the CLI writes them on every exit path).
    Returns:
        :class:`LiveStats` with counts and latency percentiles.
    Raises:
        InputError: the source failed (unreachable, link lost for good), or the watchdog fired;
            ``stats.exit`` is then ``"error"``. ``KeyboardInterrupt`` leaves ``"interrupted"``.
    """
    if stats is None:
        stats = LiveStats()
    stats.source = getattr(source, "stats", None)
    name = str(getattr(source, "name", "FBG source"))
    sink_udp = UdpSink(udp) if udp else None
    threshold = float(getattr(estimator, "sigma_threshold_mm", np.inf) or np.inf)
    # a "distance_held" warning keeps the novelty of the last seconds (the distance, held)
    hold = warning_hold(estimator)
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

    def emit(rec: dict[str, Any]) -> None:
        line = json.dumps(rec, separators=(",", ":"))
        if out is not None:
            out.write(line + "\n")
        if sink_udp is not None:
            sink_udp(line)
        if on_result is not None:
            on_result(rec)

    def watchdog_message() -> str:
        src = stats.source
        parts = [f"{stats.samples} estimated"]
        if stats.invalid:
            parts.append(f"{sum(stats.invalid.values())} invalid")
        if src is not None:
            parts += [
                f"{src.malformed} malformed replies",
                f"{src.timeouts} timeouts",
                f"{src.reconnects} reconnects",
            ]
        hint = " (is it an sm130 interrogator?)" if src is not None and not src.samples else ""
        return f"{name}: no valid sample for {watchdog_s:g} s ({', '.join(parts)}){hint}"

    # The reader thread must get the GIL back quickly when a reply arrives: the default 5 ms
    # switch interval would add up to 5 ms (and, compounded, tens of ms) to a sample's latency.
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)
    thread = threading.Thread(target=reader, name="gtkit-live-source", daemon=True)
    start = time.time()
    last_valid = start
    thread.start()
    rng_seed = seed
    # Until the session's reference exists, samples are checked against the bands of the
    # model's training reference (wide: a fraction of the gaps between gratings).
    checker = processor if processor is not None else processor_of(estimator)
    ref_buf: list[np.ndarray] = []
    t_first: float | None = None
    last_t: float | None = None
    in_gap = False
    done = False
    try:
        while not done:
            now = time.time()
            if duration_s is not None and now - start >= duration_s:
                stats.exit = "duration"
                break
            if watchdog_s is not None and now - last_valid > watchdog_s:
                raise InputError(watchdog_message())
            # Wake at least every 0.1 s: --duration and the watchdog hold whatever the source does.
            try:
                item = q.get(timeout=0.1)
            except queue.Empty:
                continue
            if item is None:
                break
            batch: list[LiveSample] = [item]
            while True:  # drain: everything that arrived while we computed goes in one call
                try:
                    nxt = q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    done = True
                    break
                batch.append(nxt)
            # re-read: a source may learn its rate from the instrument's own stamps
            period = float(getattr(source, "expected_period_s", period))
            for s in batch:
                if last_t is not None and s.t - last_t > 1.5 * period:
                    stats.gaps += 1
                    stats.missing_samples += int(round((s.t - last_t) / period)) - 1
                last_t = s.t
            flags = checker.check(np.stack([s.peaks for s in batch]))
            good: list[LiveSample] = []
            for s, f in zip(batch, flags, strict=True):
                if f:
                    reason = _invalid_reason(int(f))
                    stats.invalid[reason] = stats.invalid.get(reason, 0) + 1
                    if not in_gap:
                        stats.gaps += 1
                    in_gap = True
                    emit(
                        {
                            "seq": s.seq,
                            "t": s.t,
                            "gap": True,
                            "reason": reason,
                            "shape_mm": None,
                            "sigma_mm": None,
                            "sigma_max_mm": None,
                            "warning": True,
                        }
                    )
                else:
                    in_gap = False
                    good.append(s)
            batch = good
            if batch:
                last_valid = time.time()
            if processor is None:
                if t_first is None and batch:
                    t_first = batch[0].t
                if t_first is None:
                    continue
                ref_buf.extend(s.peaks for s in batch if s.t - t_first <= reference_s)
                if not batch or batch[-1].t - t_first <= reference_s:
                    continue
                try:
                    processor = checker = processor_of(estimator).with_reference(
                        np.mean(ref_buf, axis=0)
                    )
                except GtkitError as exc:
                    raise InputError(f"{name}: cannot take the reference: {exc}") from None
                batch = [s for s in batch if s.t - t_first > reference_s]
            if not batch:  # every sample of this batch was a flagged gap
                continue
            c0 = time.perf_counter()
            peaks = np.stack([s.peaks for s in batch])
            feats = processor.features(peaks)
            # One thread: a live batch is a handful of samples, and a thread pool per call
            # costs more than it saves while competing with the reader for the two cores.
            shape, sigma = estimator.predict(feats, k=k, mc=True, seed=rng_seed, num_threads=1)
            rng_seed += 1
            # the model's own warning (its calibrated score, e.g. the k-NN input distance);
            # a held warning takes the distance itself (its hold has two thresholds)
            dist = np.atleast_1d(estimator.distance(feats)) if hold is not None else None
            flags = (
                estimator.warning(feats, sigma, shape)
                if hold is None and hasattr(estimator, "warning")
                else None
            )
            stats.compute_ms.append((time.perf_counter() - c0) * 1e3)
            # The watchdog times the source's silence, not this batch's compute: a backlog
            # (a replay at --speed 0, a stall of the machine) is one large batch, and its
            # seconds of MC passes are not seconds without a valid sample.
            last_valid = time.time()
            stats.batches += 1
            for j, s in enumerate(batch):
                smax = float(sigma[j].max())
                if hold is not None and dist is not None:
                    warn = hold.update(s.t, float(dist[j]))
                else:
                    warn = bool(flags[j]) if flags is not None else bool(smax > threshold)
                now = time.time()
                latency = (now - (s.t if from_acquisition else s.received)) * 1e3
                emit(
                    {
                        "seq": s.seq,
                        "t": s.t,
                        "shape_mm": np.round(shape[j], 4).tolist(),
                        "sigma_mm": np.round(sigma[j], 4).tolist(),
                        "sigma_max_mm": round(smax, 5),
                        "warning": warn,
                        "latency_ms": round(latency, 3),
                    }
                )
                stats.samples += 1
                stats.warnings += warn
                stats.latency_ms.append(latency)
            if out is not None:
                out.flush()
        if error and not isinstance(error[0], StopIteration):
            raise error[0]
        if stats.exit == "running":
            if processor is None:
                raise InputError(
                    f"{name}: ended before a reference could be taken "
                    f"(no valid sample after the first {reference_s:g} s)"
                )
            stats.exit = "ok"
    except KeyboardInterrupt:
        stats.exit = "interrupted"
        raise
    except Exception as exc:
        stats.exit = "error"
        stats.error = str(exc)
        raise
    finally:
        stop.set()
        close = getattr(source, "close", None)
        if close is not None:
            close()
        sys.setswitchinterval(old_switch)
        stats.duration_s = time.time() - start
        if out is not None:
            out.flush()
    return stats
