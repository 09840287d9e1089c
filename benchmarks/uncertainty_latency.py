"""One-sample latency of each uncertainty method at the live setting, beside batched torch.

``gtkit live`` estimates one interrogator sample at a time (one thread, K = 100). For the same
weights this times, per method:

* MC dropout, K = 100, one network: ``ShapeEstimator.predict`` (Rust kernel) vs one batched
  torch call on the input repeated K times;
* deep ensemble, 5 members, deterministic: ``predict(mc=False)`` (5 compiled forwards) vs one
  batched torch ``bmm`` over the stacked members' weights;
* ensemble with MC dropout, K = 100 shared by 5 members (20 passes each): ``predict`` vs the
  batched torch call per member;
* k-NN distance score (k = 10 neighbours among up to 20 k fit rows): ``distance`` (scipy
  cKDTree) vs a brute-force torch ``cdist`` to the same reference;
* the default warning: ``predict`` + ``warning`` + its hold over time (``distance_held``:
  :class:`gtkit.shape.uncertainty.NoveltyHold`), what ``gtkit live`` does per sample.

The networks are trained for a few epochs on a synthetic table (realistic ReLU patterns);
``--model`` uses a trained single network for the MC rows.

    python benchmarks/uncertainty_latency.py [--model model.pt] [--repeat 300]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from _timing import rate

from gtkit.shape.network import ShapeEstimator, TrainConfig, load_table, make_synthetic_table, train
from gtkit.shape.uncertainty import warning_hold


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="a trained single-network model for the MC rows")
    ap.add_argument("--repeat", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(1)
    table = make_synthetic_table(runs_per_experiment=3, bends_per_run=2, bend_s=10.0, seed=0)
    quick = dict(max_epochs=4, search=(), num_threads=1)
    ens = train(table, TrainConfig(ensemble=5, **quick), progress=False)
    single = ShapeEstimator.load(args.model) if args.model else ens
    x = load_table(table).features[200]
    rows: list[tuple[str, float, float]] = []

    def xn_of(est: ShapeEstimator) -> torch.Tensor:
        return torch.from_numpy(est._normalise(x[None, :]))

    # MC dropout, one network
    net = single.net
    net.train()
    xs = xn_of(single)

    def torch_mc(k: int = 100) -> None:
        with torch.inference_mode():
            y = net(xs.expand(k, -1))
            y.mean(0), y.std(0, correction=0)

    one = ShapeEstimator(
        config=single.config.replace(ensemble=1),
        state_dict=single.net.state_dict(),
        feature_names=single.feature_names,
        markers=list(single.markers),
        x_min=single.x_min,
        x_range=single.x_range,
        y_offset=single.y_offset,
        y_scale=single.y_scale,
        knn_ref=single.knn_ref,
        warn_thresholds=single.warn_thresholds,
    )
    rows.append(
        (
            "MC dropout K=100 (1 network)",
            rate(lambda: one.predict(x, k=100, num_threads=1), args.repeat),
            rate(torch_mc, args.repeat),
        )
    )
    net.eval()

    # deterministic ensemble: stacked weights, one bmm per layer
    stacked = []
    for li in range(len(ens._weights_t_all[0])):
        w = torch.stack([m[li][0] for m in ens._weights_t_all])  # (E, out, in)
        b = torch.stack([m[li][1] for m in ens._weights_t_all])  # (E, out)
        stacked.append((w.transpose(1, 2).contiguous(), b[:, None, :]))
    xe = xn_of(ens)

    def torch_ens() -> None:
        with torch.inference_mode():
            h = xe.expand(len(stacked[0][0]), 1, -1)
            for i, (w, b) in enumerate(stacked):
                h = torch.baddbmm(b, h, w)
                if i < len(stacked) - 1:
                    h = torch.relu(h)
            h.mean(0), h.std(0, correction=0)

    rows.append(
        (
            "deep ensemble, 5 members",
            rate(lambda: ens.predict(x, mc=False, num_threads=1), args.repeat),
            rate(torch_ens, args.repeat),
        )
    )
    for n in ens.nets:
        n.train()

    def torch_ens_mc(k: int = 20) -> None:
        with torch.inference_mode():
            for n in ens.nets:
                y = n(xe.expand(k, -1))
                y.mean(0), y.std(0, correction=0)

    rows.append(
        (
            "ensemble 5 x MC 20 (K=100 in all)",
            rate(lambda: ens.predict(x, k=100, num_threads=1), args.repeat),
            rate(torch_ens_mc, args.repeat),
        )
    )
    for n in ens.nets:
        n.eval()
    ens.distance(x)  # builds the tree
    mu, sd = ens._tree._norm  # the DistanceScore built by the call above
    ref = torch.from_numpy(((ens.knn_ref - mu) / sd).astype(np.float32))
    zq = torch.from_numpy(((x - mu) / sd).astype(np.float32))[None, :]

    def torch_knn() -> None:
        with torch.inference_mode():
            torch.cdist(zq, ref).topk(ens.config.knn_k, largest=False).values.mean()

    rows.append(
        (
            f"k-NN distance ({len(ens.knn_ref)} ref rows)",
            rate(lambda: ens.distance(x), args.repeat),
            rate(torch_knn, args.repeat),
        )
    )

    s0, _ = ens.predict(x, mc=False, num_threads=1)
    ref_shapes = torch.from_numpy(ens.knn_ref_shapes.astype(np.float32))
    s0_t = torch.from_numpy(s0.astype(np.float32))

    def torch_knn_disagreement() -> None:
        with torch.inference_mode():
            idx = torch.cdist(zq, ref).topk(ens.config.knn_k, largest=False).indices[0]
            (s0_t - ref_shapes[idx].mean(0)).norm(dim=-1).max()

    rows.append(
        (
            "k-NN distance + disagreement",
            rate(lambda: ens.knn_scores(x, s0), args.repeat),
            rate(torch_knn_disagreement, args.repeat),
        )
    )

    hold = warning_hold(one)  # the default warning's hold (None for a per-frame method)
    clock = iter(range(10**9))

    def live_step() -> None:
        s, g = one.predict(x, k=100, num_threads=1)
        if hold is not None:  # what gtkit live does: the distance, held
            hold.update(next(clock) * 0.01, float(np.atleast_1d(one.distance(x[None, :]))[0]))
        else:
            bool(one.warning(x[None, :], g[None], s[None])[0])

    rows.append(("MC K=100 + default warning (live)", rate(live_step, args.repeat), float("nan")))
    print(f"torch {torch.__version__}, 1 thread; one sample per call")
    print(f"{'method':<36} {'gtkit':>10} {'batched torch':>14} {'ratio':>7}")
    for name, g, t in rows:
        ratio = f"{g / t:6.1f}x" if np.isfinite(t) else "   -"
        tt = f"{t:>10.0f} Hz" if np.isfinite(t) else f"{'-':>13}"
        print(f"{name:<36} {g:>7.0f} Hz {tt} {ratio}")


if __name__ == "__main__":
    main()
