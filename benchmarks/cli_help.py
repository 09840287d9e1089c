"""How long ``gtkit --help`` takes, beside a bare ``python -c pass`` (the floor).

    python benchmarks/cli_help.py [--runs 15] [--root CHECKOUT]

Prints the best and median wall time of each over ``--runs`` fresh interpreters, and the CPU
time of the best run (wall time on a loaded machine mostly measures the scheduler). The target
of issue 12 is under 0.2 s. Run it with bytecode caching on (``env -u PYTHONDONTWRITEBYTECODE``):
an installed gtkit has its ``.pyc`` files, and compiling every module each time is not what a
user waits for.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(cmd: list[str], runs: int, root: Path) -> tuple[float, float, float]:
    walls, cpus = [], []
    env = {**os.environ, "PYTHONPATH": str(root)}
    for _ in range(runs):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL, check=True)
        walls.append(time.perf_counter() - t0)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    best = min(range(runs), key=walls.__getitem__)
    return walls[best], statistics.median(walls), cpus[best]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--root", type=Path, default=ROOT, help="checkout whose gtkit/ is timed")
    args = ap.parse_args()
    rows = [
        ("python -c pass", [sys.executable, "-c", "pass"]),
        ("gtkit --help", [sys.executable, "-m", "gtkit", "--help"]),
        ("gtkit extract --help", [sys.executable, "-m", "gtkit", "extract", "--help"]),
    ]
    print(
        f"{'command':<24}{'best wall s':>12}{'median s':>10}{'CPU s':>8}   (load {os.getloadavg()[0]:.1f})"
    )
    for label, cmd in rows:
        best, med, cpu = measure(cmd, args.runs, args.root)
        print(f"{label:<24}{best:>12.3f}{med:>10.3f}{cpu:>8.3f}")


if __name__ == "__main__":
    main()
