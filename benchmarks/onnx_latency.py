"""Single-sample MC-dropout latency of the ONNX path beside the Rust kernel and torch.

For K = 25 and 100, on one model and one input, it times ``predict(x, k=K)`` through

  (r) gtkit's Rust kernel (``ShapeEstimator``, backend rust),
  (t) the batched torch path (``ShapeEstimator``, backend torch, 1 thread),
  (o) onnxruntime on the exported graph (``OnnxEstimator``: numpy mask draw + one graph call,
      1 intra-op thread), and its two parts: the mask draw alone and the graph call alone,

and prints the rates and ratios. Every path runs one sample, one thread, the way ``gtkit live``
calls it. ``--model`` uses a trained ``.pt`` (default: a quick synthetic one).

    python benchmarks/onnx_latency.py [--model results/model/dse.pt] [--repeat 300]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from _timing import rate

from gtkit.shape.network import ShapeEstimator, TrainConfig, load_table, make_synthetic_table, train
from gtkit.shape.onnx_model import OnnxEstimator, export_onnx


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
    x = load_table(table).features[200]
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(est, Path(tmp) / "model.onnx")
        onx = OnnxEstimator(path, num_threads=1)
        import onnxruntime
        import torch

        torch.set_num_threads(1)
        print(
            f"network {len(est.feature_names)} -> {tuple(est.config.hidden)} -> {2 * est.n_markers}, "
            f"dropout {est.config.dropout}; onnxruntime {onnxruntime.__version__}, "
            f"torch {torch.__version__}; one sample, one thread"
        )
        print(
            f"{'K':>4} {'(r) rust':>11} {'(t) torch':>11} {'(o) onnx':>11} "
            f"{'masks only':>11} {'graph only':>11} {'(o)/(t)':>8} {'(o)/(r)':>8}"
        )
        for k in (25, 100):
            r = rate(lambda k=k: est.predict(x, k=k, backend="rust", num_threads=1), args.repeat)
            t = rate(lambda k=k: est.predict(x, k=k, backend="torch", num_threads=1), args.repeat)
            o = rate(lambda k=k: onx.predict(x, k=k, num_threads=1), args.repeat)
            m = rate(lambda k=k: onx.masks(1, k, seed=1), args.repeat)
            masks = onx.masks(1, k, seed=1)
            xx = x[None, :]
            g = rate(lambda xx=xx, masks=masks: onx.run(xx, masks, 1), args.repeat)
            print(
                f"{k:>4} {r:>8.0f} Hz {t:>8.0f} Hz {o:>8.0f} Hz {m:>8.0f} Hz {g:>8.0f} Hz "
                f"{o / t:>7.2f}x {o / r:>7.2f}x"
            )
        # the deterministic network (dropout off), the floor of any MC path
        d_t = rate(lambda: est.predict(x, mc=False), args.repeat)
        d_o = rate(lambda: onx.predict(x, mc=False), args.repeat)
        print(f"dropout off: torch {d_t:.0f} Hz, onnx {d_o:.0f} Hz")


if __name__ == "__main__":
    main()
