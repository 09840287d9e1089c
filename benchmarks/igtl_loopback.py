"""OpenIGTLink out of the live loop on the loopback: messages sent and received, and latency.

The sm130 emulator streams a recorded ``fbg.csv`` at its rate; ``run_live`` estimates every
sample (MC dropout, K passes) and hands it to :class:`gtkit.live.igtl.IgtlSink` (serving, as for 3D
Slicer); a pyigtl client records every message with its arrival time. Latency is arrival minus
the sample's acquisition stamp (same clock: the emulator stamps with this machine's time), the
JSON line's latency (written minus acquired) beside it.

    python benchmarks/igtl_loopback.py results/model/dse.pt [--seconds 20] [--rate 100] [--k 100]
"""

from __future__ import annotations

import argparse
import io
import json
import struct
import time
from pathlib import Path

import numpy as np
import pyigtl

from gtkit.errors import InputError
from gtkit.live.igtl import IgtlSink
from gtkit.live.stream import LiveStats, Sm130Source, run_live
from gtkit.shape.onnx_model import load_estimator
from gtkit.sim.sm130_emulator import Sm130Emulator

LOG = Path(__file__).resolve().parents[1] / "sample_data" / "freespace_02" / "fbg.csv"


class _PolyDataIn(pyigtl.messages.MessageBase):
    # pyigtl 0.3.4 cannot decode the POLYDATA it sends; the spec's layout, minimally
    def __init__(self) -> None:
        super().__init__()
        self._message_type = "POLYDATA"
        self._valid_message = True

    def _unpack_content(self, content: bytes) -> None:
        n = struct.unpack(">I", content[:4])[0]
        self.points = np.frombuffer(content, ">f4", 3 * n, 40).reshape(n, 3)


class _Recorder(dict):
    def __init__(self) -> None:
        super().__init__()
        self.log: list[tuple[float, object]] = []

    def __setitem__(self, key, value) -> None:
        self.log.append((time.time(), value))
        super().__setitem__(key, value)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help=".pt or .onnx")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--backend", default="auto")
    args = ap.parse_args()

    pyigtl.messages.message_type_to_class_constructor["POLYDATA"] = _PolyDataIn
    est = load_estimator(args.model, backend=args.backend)
    data = np.loadtxt(LOG, delimiter=",", skiprows=1)[:, 1:].reshape(-1, 2, 4)
    n = int(args.seconds * args.rate)
    peaks = np.concatenate([data] * (n // len(data) + 1))[:n]
    sink = IgtlSink("127.0.0.1:0")
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=sink.port, start_now=False)
    rec = _Recorder()
    client.incoming_messages = rec
    client.start()
    assert sink.wait_connected(5.0), "client did not connect"
    buf = io.StringIO()
    with Sm130Emulator(peaks, rate_hz=args.rate) as emu:
        src = Sm130Source(port=emu.port, reconnect_timeout_s=0.5, expected_period_s=1 / args.rate)
        stats = LiveStats()
        try:
            run_live(est, src, reference_s=1.0, k=args.k, out=buf, on_result=sink, stats=stats)
        except InputError:  # the emulator's run is over: to the client a link lost for good
            pass
    sink.drain(5.0)
    deadline = time.time() + 5.0
    while len(rec.log) < sink.stats.messages and time.time() < deadline:
        time.sleep(0.01)
    sink.close()
    client.stop()
    recs = {r["seq"]: r for r in map(json.loads, buf.getvalue().splitlines())}
    shapes = [(t, m) for t, m in rec.log if m.device_name == "gtkitShape"]
    lat = np.array([(t - m.timestamp) * 1e3 for t, m in shapes])
    # a check that the received points are the estimates, not just a count
    status = [json.loads(m.string) for _, m in rec.log if m.device_name == "gtkitStatus"]
    worst = max(
        float(np.abs(np.asarray(m.points)[:, :2] - recs[s["seq"]]["shape_mm"]).max())
        for (_, m), s in zip(shapes, status, strict=False)
    )
    s = stats.summary()
    print(
        f"{args.model} ({type(est).__name__}), K={args.k}, {args.rate:g} Hz for {args.seconds:g} s"
    )
    print(
        f"estimates {stats.samples}; OpenIGTLink messages sent {sink.stats.messages}, received "
        f"{len(rec.log)} (shape {len(shapes)}, tip "
        f"{sum(m.device_name == 'gtkitTip' for _, m in rec.log)}, status {len(status)}); "
        f"largest point difference {worst:.1e} mm"
    )
    q = {p: float(np.percentile(lat, p)) for p in (50, 95, 99)}
    print(
        f"shape message latency (acquired -> received by the client): p50 {q[50]:.2f} ms, "
        f"p95 {q[95]:.2f} ms, p99 {q[99]:.2f} ms, max {lat.max():.2f} ms"
    )
    jl = s["latency_ms"]
    print(
        f"JSON line latency (acquired -> written): p50 {jl['p50']:.2f} ms, p95 {jl['p95']:.2f} ms, "
        f"p99 {jl['p99']:.2f} ms; compute per batch p50 {s['compute_ms_per_batch']['p50']:.2f} ms"
    )


if __name__ == "__main__":
    main()
