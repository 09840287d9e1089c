"""Live shape estimation against the sm130 emulator: sustained rate, dropped samples, latency.

The emulator runs in its own process (as the interrogator is its own machine) and streams an
``fbg.csv`` at 100 Hz over TCP; ``gtkit live`` reads it with K = 100 MC-dropout passes per
sample and reports end-to-end latency (acquisition time stamp -> JSON line written).

    python benchmarks/live.py MODEL.pt [--fbg sample_data/freespace_02/fbg.csv] [--seconds 60]

MODEL.pt: e.g. results/model/dse.pt from ``gtkit run`` (the README's first command).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--fbg", default="sample_data/freespace_02/fbg.csv")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--rate", type=float, default=100.0)
    args = ap.parse_args()

    n_log = sum(1 for _ in open(args.fbg)) - 1
    repeat = int((args.seconds + 5.0) * args.rate / n_log) + 1
    emu = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gtkit.sim.sm130_emulator",
            args.fbg,
            "--port",
            "0",
            "--rate",
            str(args.rate),
            "--repeat",
            str(repeat),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = emu.stdout.readline()  # "sm130 emulator on HOST:PORT, ..."
        port = int(line.split(":")[1].split(",")[0])
        stats_path = Path(tempfile.mkdtemp()) / "live_stats.json"
        t0 = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "gtkit",
                "live",
                args.model,
                "--source",
                f"sm130://127.0.0.1:{port}",
                "--k",
                str(args.k),
                "--duration",
                str(args.seconds),
                "--quiet",
                "--stats",
                str(stats_path),
            ],
            check=True,
        )
        wall = time.perf_counter() - t0
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    s = json.loads(stats_path.read_text())
    lat = s["latency_ms"]
    print(
        f"gtkit live, sm130 emulator at {args.rate:g} Hz, K = {args.k}, {args.seconds:g} s ({wall:.1f} s wall):"
    )
    print(
        f"  samples estimated {s['samples']}, source rate {s['rate_hz']:.1f} Hz, gaps {s['gaps']}, "
        f"missing samples {s['missing_samples']}, malformed {s.get('malformed', 0)}, reconnects {s.get('reconnects', 0)}"
    )
    print(
        f"  end-to-end latency p50 {lat['p50']:.2f} ms, p95 {lat['p95']:.2f} ms, p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms"
    )
    print(
        f"  compute per batch p50 {s['compute_ms_per_batch']['p50']:.2f} ms, p99 {s['compute_ms_per_batch']['p99']:.2f} ms "
        f"({s['samples'] / max(1, s['batches']):.2f} samples per batch)"
    )


if __name__ == "__main__":
    main()
