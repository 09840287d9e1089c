"""The README's model-based results: the paper preset simulated (no rendering), paired, the DNN
trained, Lin / Poly / Model fitted on the same training rows, evaluated on test + OOD rows.

    python benchmarks/model_based_accuracy.py --seed 12 --work /tmp/mb   # about 3-6 min on 2 cores

Prints Table II (shape) and Table I (tip): median / max per experiment group and model (mm),
and the model-based fit's choices; the report (figures included) goes to WORK/report. Seed 11
was the validation seed (the only one looked at while choosing the model's candidate lists);
seed 12 is the test seed the README reports.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--work", type=Path, default=Path("/tmp/gtkit_model_based"))
    ap.add_argument("--k", type=int, default=100, help="MC-dropout passes")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from gtkit.dataset.builder import build_dataset
    from gtkit.evaluation.metrics import EvalConfig, evaluate
    from gtkit.evaluation.report import table_rows
    from gtkit.shape.baselines import baselines_path, fit_table_baselines, save_baselines
    from gtkit.shape.network import TrainConfig, load_table, train
    from gtkit.sim import simulate

    rec = args.work / f"paper_s{args.seed}"
    if not (rec / "truth" / "recording.json").is_file():
        t0 = time.perf_counter()
        simulate(rec, preset="paper", seed=args.seed, render="none", progress=False)
        print(f"simulated in {time.perf_counter() - t0:.1f} s")
    ds = args.work / f"dataset_s{args.seed}.parquet"
    if not ds.is_file():
        build_dataset(rec, ds, progress=False)
    table = load_table(ds)
    model = args.work / f"dse_s{args.seed}.pt"
    if not model.is_file():
        t0 = time.perf_counter()
        train(table, TrainConfig(), out=model, progress=False)
        print(f"DNN trained in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    base = fit_table_baselines(table)
    print(f"Lin + Poly + Model fitted in {time.perf_counter() - t0:.2f} s")
    save_baselines(baselines_path(model), base)
    m = base["model"]
    print(
        f"model: {m.config.calibration} calibration, {m.interpolation} profile, "
        f"{m.extrapolation} ends, window {m.info['window_mm']:g} mm, noise: {m.noise_source}"
    )
    res = evaluate(
        model,
        ds,
        args.work / f"report_s{args.seed}",
        baselines=baselines_path(model),
        truth=rec / "truth",
        config=EvalConfig(k=args.k),
        progress=False,
    )
    print("\n".join(table_rows(res.metrics)))
    um, ud = res.metrics["uncertainty_model"], res.metrics["uncertainty"]
    for name, u in (("DNN", ud), ("Model", um)):
        print(
            f"uncertainty {name}: Spearman(sample) test {u['test']['spearman_sample']:.3f} "
            f"ood {u['ood']['spearman_sample']:.3f}; coverage test {u['test']['coverage_markers']:.3f} "
            f"ood {u['ood']['coverage_markers']:.3f}; AUROC ood/test {u['auroc_ood_vs_test']:.3f}"
        )
    # the classical curvature-only calibration, and every model in and out of contact
    import numpy as np

    from gtkit.evaluation.metrics import experiment_groups
    from gtkit.shape.model_based import ModelBasedConfig, ModelBasedEstimator

    data = res.data
    classic = ModelBasedEstimator.fit(table, ModelBasedConfig(refine_iterations=0))
    shapes = {k: p.shape for k, p in res.predictions.items()}
    shapes["Model-curv"] = classic.predict(data.features)[0]
    print("Model-curv (refine_iterations = 0): shape / tip median / max (mm)")
    for g, mask, ood in experiment_groups(data):
        e = np.linalg.norm(shapes["Model-curv"][mask] - data.shapes[mask], axis=-1)
        print(
            f"  {g + (' (OOD)' if ood else ''):<22} {np.median(e):.3f} / {e.max():.3f}   "
            f"tip {np.median(e[:, -1]):.3f} / {e[:, -1].max():.3f}"
        )
    if res.contact:
        touch = np.zeros(len(data.t), dtype=bool)
        for run, flags in res.contact.items():
            touch[data.run == run] = flags
        obst = data.experiment != "freespace"
        print("obstacle runs, median shape / tip error (mm): in contact | not in contact")
        for k, sh in shapes.items():
            e = np.linalg.norm(sh - data.shapes, axis=-1)
            a, b = obst & touch, obst & ~touch
            print(
                f"  {k:<11} {np.median(e[a]):.3f} / {np.median(e[a, -1]):.3f}  |  "
                f"{np.median(e[b]):.3f} / {np.median(e[b, -1]):.3f}   (n = {a.sum()} | {b.sum()})"
            )
    out = args.work / f"summary_s{args.seed}.json"
    out.write_text(json.dumps({"tables": table_rows(res.metrics), "model": m.info}, indent=1))


if __name__ == "__main__":
    main()
