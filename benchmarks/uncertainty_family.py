"""Defaults chosen on rigs they were not tuned on: train and evaluate recipes on randomised rigs.

Rigs come from :mod:`gtkit.sim.family` (device parameters drawn per seed: stiffness profile,
notch pattern, fibre offsets, grating positions and gains, obstacle placements, table size).
``--role val`` uses the validation seeds (where defaults are chosen), ``--role test`` the test
seeds (only reported). Each recipe is trained on the rig's train rows and graded by
``gtkit.evaluation.metrics`` on its test and OOD rows; one JSON line per (rig, recipe) goes to ``--out``.

Recipes:

* ``old_default``: gtkit's previous default (global output scale, Adam 2e-3, batch 1024,
  60 s hold-out blocks).
* ``plain``: the plain recipe of the paper's method (standardised outputs, Adam 1e-3, batch
  256, early stopping on random rows with patience 10, no schedule).
* ``default``: the current :class:`gtkit.shape.network.TrainConfig` (held-out bends, the
  ``distance_held`` warning, the ``local`` conformal scale).
* ``ensemble5``: the default with a 5-member deep ensemble.

Usage: ``python benchmarks/uncertainty_family.py --role val --recipes default,plain --out r.jsonl``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gtkit.evaluation.metrics import EvalConfig, evaluate
from gtkit.shape.baselines import fit_table_baselines
from gtkit.shape.network import TrainConfig, train
from gtkit.sim.family import TEST_SEEDS, VALIDATION_SEEDS, family_table

OLD_DEFAULT = dict(
    lr=2e-3,
    batch_size=1024,
    patience=15,
    lr_patience=5,
    target_norm="global",
    holdout_unit="block",
    block_s=60.0,
    val_fraction=0.1,
    calib_fraction=0.1,
    max_epochs=200,
    warn_method="sigma",
    search=(),
    max_train_s=1e9,
    lr_schedule="plateau",
    interval_scale="sigma",
    point_estimate="mc_mean",
)
# random rows: blocks far shorter than a frame period put every row in its own group
PLAIN = dict(
    lr=1e-3,
    batch_size=256,
    patience=10,
    lr_patience=0,
    target_norm="standard",
    holdout_unit="block",
    block_s=1e-3,
    val_fraction=0.1,
    calib_fraction=0.1,
    warn_method="sigma",
    search=(),
    max_train_s=1e9,
    lr_schedule="constant",
    interval_scale="sigma",
    point_estimate="mc_mean",
)
RECIPES = {
    "old_default": OLD_DEFAULT,
    "plain": PLAIN,
    "default": {},
    "ensemble5": {"ensemble": 5},
}


def summarise(metrics: dict) -> dict:
    shape, tip = metrics["table_II_shape"], metrics["table_I_tip"]
    out = {
        "shape_median": {
            g: {k: v["median"] for k, v in row.items() if isinstance(v, dict)}
            for g, row in shape.items()
        },
        "tip_median": {
            g: {k: v["median"] for k, v in row.items() if isinstance(v, dict)}
            for g, row in tip.items()
        },
        "ood": [g for g, row in shape.items() if row["ood"]],
        "methods": metrics["uncertainty_methods"]["methods"],
        "coverage": metrics["coverage"]["per_experiment"],
        "coverage_per_marker": metrics["coverage"]["per_marker"],
        "warning": metrics["warning"],
        "ood_in_contact_fraction": metrics["uncertainty_methods"].get("ood_in_contact_fraction"),
        "auroc_bound_chance_before_contact": metrics["uncertainty_methods"].get(
            "auroc_bound_chance_before_contact"
        ),
        "chosen_recipe": metrics["models"]["recipe"],
        "recipe_search": metrics["models"]["recipe_search"],
    }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=("val", "test"), default="val")
    ap.add_argument("--seeds", default="", help="comma-separated rig seeds (default: the role's)")
    ap.add_argument("--recipes", default="default,plain,old_default")
    ap.add_argument("--root", default="/tmp/gtkit_family", help="where rigs are simulated")
    ap.add_argument("--out", default="family_results.jsonl")
    ap.add_argument("--max-epochs", type=int, default=0, help="cap epochs (0: the recipe's)")
    ap.add_argument("--k", type=int, default=50)
    ap.add_argument("--save-scores", action="store_true", help="write per-row scores (.npz)")
    ap.add_argument("--save-models", default="", help="folder for the trained models (.pt)")
    ap.add_argument(
        "--plain-cap-s", type=float, default=0.0, help="wall-clock cap of plain (0: none)"
    )
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s] or list(
        VALIDATION_SEEDS if args.role == "val" else TEST_SEEDS
    )
    out = Path(args.out)
    for seed in seeds:
        table = family_table(seed, args.root)
        base = fit_table_baselines(table)
        for name in args.recipes.split(","):
            over = dict(RECIPES[name])
            if args.max_epochs:
                over["max_epochs"] = args.max_epochs
            if name == "plain" and args.plain_cap_s:
                over["max_train_s"] = args.plain_cap_s
            cfg = TrainConfig(**over)
            t0 = time.perf_counter()
            est = train(table, cfg, progress=False)
            dt = time.perf_counter() - t0
            if args.save_models:
                Path(args.save_models).mkdir(parents=True, exist_ok=True)
                est.save(Path(args.save_models) / f"rig{seed}.{name}.pt")
            truth = Path(args.root) / f"rig_{seed}" / "truth"
            res = evaluate(
                est, table, baselines=base, truth=truth, config=EvalConfig(k=args.k), progress=False
            )
            rec = {
                "rig": seed,
                "role": args.role,
                "recipe": name,
                "train_s": round(dt, 1),
                "epochs": est.history["epochs_run"],
                "split": est.history["split"],
                "epochs_planned": est.history.get("epochs_planned"),
                "point_estimate": est.history.get("point_estimate"),
                "point_estimate_val_median_mm": est.history.get("point_estimate_val_median_mm"),
                "interval_spread": {
                    k: v
                    for k, v in (est.history.get("interval_spread") or {}).items()
                    if k != "intercepts"
                },
                "timing": est.timing,
                **summarise(res.metrics),
            }
            if args.save_scores:
                # per-row scores, errors and contact, for offline score comparisons
                d = res.data
                contact = np.zeros(len(d.t), dtype=bool)
                for run, c in res.contact.items():
                    contact[d.run == run] = c
                np.savez_compressed(
                    out.parent / f"{out.stem}.rig{seed}.{name}.npz",
                    run=d.run.astype(str),
                    t=d.t,
                    split=d.split.astype(str),
                    experiment=d.experiment.astype(str),
                    contact=contact,
                    err_max=res.predictions["DNN"].errors(d.shapes).max(axis=1),
                    **{f"score_{k}": np.asarray(v) for k, v in res.scores.items()},
                )
            with out.open("a") as fh:
                fh.write(json.dumps(rec, default=float) + "\n")
            m = rec["methods"]
            print(
                f"rig {seed} {name}: {dt:.0f}s shape "
                + " ".join(
                    f"{g}={v.get('DNN', np.nan):.3f}/{v.get('Poly', np.nan):.3f}"
                    for g, v in rec["shape_median"].items()
                )
                + " | AUROC "
                + " ".join(f"{k}={v['auroc_ood_vs_test']:.2f}" for k, v in m.items())
                + " | recall/fpr "
                + " ".join(
                    f"{k}={v['recall_large_all']:.2f}/{v['fpr_test']:.3f}" for k, v in m.items()
                ),
                file=sys.stderr,
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
