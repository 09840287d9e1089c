"""Benchmark of `gtkit simulate`: paper-scale simulation time and rendering rate.

Prints, in one run on the same data:

* the wall time of ``simulate(preset="paper", render="none")`` (target: < 2 min on 2 cores for
  ~100 k camera samples), with the sample counts it produced;
* the shape-table approach vs. the obvious alternative, solving the mechanics at every sample
  (measured on a slice of samples and extrapolated), as a ratio;
* the vectorised play operator vs. a per-sample Python loop, as a ratio;
* the rendering rate in stereo pairs/s.

Usage: ``python benchmarks/simulate.py [--skip-paper] [--pairs N]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-paper", action="store_true", help="skip the paper-scale run")
    ap.add_argument("--pairs", type=int, default=4, help="stereo pairs to render")
    args = ap.parse_args()

    from gtkit.sim.mechanics import Cdm, ShapeTable, effective_cable, place_obstacle, play_operator
    from gtkit.sim.recording import simulate
    from gtkit.sim.render import Scene, render_pair
    from gtkit.sim.rig import make_rig

    if not args.skip_paper:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            out = simulate(Path(tmp) / "paper", "paper", seed=0, render="none", progress=False)
            wall = time.perf_counter() - t0
            runs = json.loads((out / "truth" / "recording.json").read_text())["runs"]
            frames = {
                s: sum(r["n_frames"] for r in runs if r["split"] == s) for s in ("train", "test")
            }
            ood = sum(r["n_frames"] for r in runs if r["ood"])
            n_fbg = sum(r["n_fbg"] for r in runs)
            size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        print(
            f"paper preset, render=none: {wall:.1f} s for {frames['train']} train + "
            f"{frames['test']} test camera samples ({ood} OOD), {n_fbg} FBG samples, "
            f"{len(runs)} runs, {size / 1e6:.0f} MB written"
        )

    # Shape table vs solving at every sample (the centre placement, the costliest one).
    cdm = Cdm()
    ob = place_obstacle(cdm, "left", 17.5, 0.12)
    t0 = time.perf_counter()
    table = ShapeTable.build(cdm, "left", ob)
    t_table = time.perf_counter() - t0
    motor = np.concatenate([np.linspace(0, 5, 5000), np.linspace(5, 0, 5000)])
    u = effective_cable(motor, cdm.params)
    t0 = time.perf_counter()
    table.at(u)
    t_interp = time.perf_counter() - t0
    sl = u[2000:2200]
    t0 = time.perf_counter()
    prev = None
    for v in sl:
        prev, _ = cdm.solve(float(v), "left", ob, prev)
    t_solve = (time.perf_counter() - t0) / sl.size * u.size
    print(
        f"mechanics for {u.size} samples: table {t_table + t_interp:.2f} s "
        f"(build {t_table:.2f} s) vs per-sample solve {t_solve:.1f} s (extrapolated): "
        f"{t_solve / (t_table + t_interp):.0f}x"
    )

    m = np.interp(np.linspace(0, 10, 700_000), [0, 2, 4, 6, 8, 10], [0, 5, 0, 5, 0, 5])
    t0 = time.perf_counter()
    play_operator(m, 0.3)
    t_vec = time.perf_counter() - t0
    t0 = time.perf_counter()
    y, out_loop = 0.0, np.empty_like(m)
    for i, v in enumerate(m):
        y = min(max(y, v - 0.3), v + 0.3)
        out_loop[i] = y
    t_loop = time.perf_counter() - t0
    print(
        f"play operator on {m.size} samples: vectorised {t_vec * 1e3:.1f} ms vs loop "
        f"{t_loop * 1e3:.0f} ms: {t_loop / t_vec:.0f}x"
    )

    rig = make_rig(0)
    theta, _, _ = table.at(np.array([3.0]))
    c2 = cdm.points_at(theta[0], np.linspace(0, 35, 141))
    mk = cdm.points_at(theta[0], (np.arange(30) + 0.5) * 35 / 30)
    scene = Scene(np.c_[c2, np.zeros(141)], np.c_[mk, np.full(30, 3.0)], np.asarray(ob.centre))
    render_pair(rig, scene, 0)  # static layers are cached per rig and obstacle
    t0 = time.perf_counter()
    for i in range(args.pairs):
        render_pair(rig, scene, i + 1)
    rate = args.pairs / (time.perf_counter() - t0)
    print(f"rendering: {rate:.2f} stereo pairs/s ({1 / rate:.2f} s per pair, 1024x768 BGR x 2)")


if __name__ == "__main__":
    main()
