"""Single-sample MC-dropout latency: naive loop vs batched torch vs gtkit's estimator.

For K = 25 and 100 it times, on the same paper-size network (8 -> 512 -> 256 -> 60, dropout 0.3)
and the same inputs:

  (a) a Python loop of K torch forward calls with dropout on,
  (b) one batched torch call on the input repeated K times (the obvious fast way),
  (c) ``ShapeEstimator.predict(x, k=K)`` (gtkit: Rust kernel when compiled in, else torch),

with torch at 1 and 2 threads (the best of the two is the figure for (a) and (b)), and prints
the rates and the ratio (c) / (b). By default the network is trained for a few epochs on a
synthetic table so that its ReLU activation pattern is realistic; ``--model`` uses a real one.

    python benchmarks/mc_dropout.py [--model model.pt] [--repeat 400]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from _timing import rate

from gtkit.shape.mlp import _rust_kernel
from gtkit.shape.network import (
    ShapeEstimator,
    TrainConfig,
    load_table,
    make_synthetic_table,
    train,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="a trained model file (default: a quick synthetic one)")
    ap.add_argument("--repeat", type=int, default=300)
    args = ap.parse_args()

    table = make_synthetic_table(runs_per_experiment=2, bends_per_run=2, bend_s=10.0, seed=0)
    if args.model:
        est = ShapeEstimator.load(args.model)
    else:
        est = train(table, TrainConfig(max_epochs=8, block_s=6.0), progress=False)
    x_np = load_table(table).features[200]
    xn = torch.from_numpy(((x_np - est.x_min) / est.x_range).astype(np.float32))[None, :]
    net = est.net
    net.train()  # dropout on

    def naive(k: int) -> None:
        with torch.inference_mode():
            ys = torch.stack([net(xn)[0] for _ in range(k)])
            ys.mean(0), ys.std(0, correction=0)

    def batched(k: int) -> None:
        with torch.inference_mode():
            ys = net(xn.expand(k, -1))
            ys.mean(0), ys.std(0, correction=0)

    backend = "rust" if _rust_kernel() is not None else "torch"
    print(
        f"network {est.feature_names.__len__()} -> {est.config.hidden} -> {2 * est.n_markers}, "
        f"dropout {est.config.dropout}; estimator backend: {backend}; "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads available"
    )
    print(
        f"{'K':>4} {'(a) loop':>12} {'(b) batched':>12} {'(c) gtkit':>12} {'(c) torch path':>15} "
        f"{'(c)/(b)':>8} {'(b)/(a)':>8}"
    )
    old = torch.get_num_threads()
    for k in (25, 100):
        res = {}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            res[("a", threads)] = rate(lambda k=k: naive(k), max(20, args.repeat // 10))
            res[("b", threads)] = rate(lambda k=k: batched(k), args.repeat)
        torch.set_num_threads(1)
        c = rate(lambda k=k: est.predict(x_np, k=k), args.repeat)
        c_t = rate(lambda k=k: est.predict(x_np, k=k, backend="torch"), args.repeat)
        torch.set_num_threads(old)
        a = max(res[("a", 1)], res[("a", 2)])
        b = max(res[("b", 1)], res[("b", 2)])
        bt = 1 if res[("b", 1)] >= res[("b", 2)] else 2
        print(
            f"{k:>4} {a:>9.0f} Hz {b:>9.0f} Hz {c:>9.0f} Hz {c_t:>12.0f} Hz {c / b:>7.1f}x {b / a:>7.1f}x"
            f"   (batched best at {bt} thread(s))"
        )
    print("paper (i7-12700K, K=100): 11.1 Hz; K=25: 44.7 Hz")


if __name__ == "__main__":
    main()
