"""`gtkit train` (argument definitions only; the work is in the Python API)."""

from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "train",
        help="train the shape network (and the Lin/Poly/Model baselines) on a training table",
        description=(
            "Train the MC-dropout shape network on the 'train' rows of DATASET and save it as one "
            "file; the linear and quadratic baselines and the model-based reconstruction are "
            "fitted on the same rows and saved "
            "beside it as OUT-stem.baselines.json (model.pt -> model.baselines.json)."
        ),
    )
    p.add_argument("dataset", metavar="DATASET", help="training table (Parquet, from `gtkit pair`)")
    p.add_argument(
        "--out", required=True, metavar="MODEL", help="model file to write (e.g. model.pt)"
    )
    p.add_argument(
        "--variant",
        choices=("dse", "tpe"),
        default=None,
        help="dse: all markers (default); tpe: tip only",
    )
    p.add_argument("--config", metavar="TOML", help="TrainConfig overrides (top level or [train])")
    p.add_argument("--epochs", type=int, metavar="N", help="max epochs (overrides the config)")
    p.add_argument("--seed", type=int, metavar="N", help="seed (overrides the config)")
    p.add_argument(
        "--ensemble", type=int, metavar="M", help="deep-ensemble members (overrides the config)"
    )
    p.add_argument(
        "--budget",
        type=float,
        metavar="S",
        help="seconds for the final training (max_train_s; the recipe search has its own "
        "search_budget_s)",
    )
    p.add_argument(
        "--no-search",
        action="store_true",
        help="train the configured recipe as it is (no recipe search on held-out bends)",
    )
    p.add_argument("--no-baselines", action="store_true", help="do not fit the baselines")
    p.add_argument(
        "--export",
        metavar="PATH",
        help="also export the model there: PATH.onnx as ONNX (torch-free inference), else TorchScript",
    )
    return p


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from gtkit.formats.table import read_table
    from gtkit.shape.baselines import baselines_path, fit_table_baselines, save_baselines
    from gtkit.shape.network import TrainConfig, train

    cfg = TrainConfig.from_file(args.config) if args.config else TrainConfig()
    changes = {}
    if args.variant:
        changes["variant"] = args.variant
    if args.epochs is not None:
        changes["max_epochs"] = args.epochs
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.ensemble is not None:
        changes["ensemble"] = args.ensemble
    if args.budget is not None:
        changes["max_train_s"] = args.budget
    if args.no_search:
        changes["search"] = ()
    cfg = cfg.replace(**changes)
    table = read_table(args.dataset)
    t0 = time.perf_counter()
    est = train(table, cfg, out=args.out)
    dt = time.perf_counter() - t0
    h = est.history
    cal = h["calibration"]
    for r in h.get("search") or []:
        print(
            f"  recipe {r['recipe']:<12} val median {r['val_median_mm']:.4f} mm, "
            f"RMSE {r['val_rmse_mm']:.4f} mm ({r['epochs_run']} epochs on {r['fit_rows']} rows)"
            + ("  <- chosen" if r["recipe"] == h["recipe"] else ""),
            file=sys.stderr,
        )
    split = h["split"]
    print(
        f"  hold-out by {split['unit']} ({split['n_groups']} groups): rows {split['rows']}; "
        f"{est.n_members} network(s); warning: {est.config.warn_method}",
        file=sys.stderr,
    )
    print(
        f"trained {cfg.variant} in {dt:.1f} s: {h['epochs_run']} epochs (best {h['best_epoch'] + 1}), "
        f"val RMSE {min(h['val_rmse_mm']):.4f} mm, omega {est.omega:.3f}, "
        f"sigma threshold {est.sigma_threshold_mm:.4f} mm (calib coverage {cal['coverage_calib']:.3f}) "
        f"-> {args.out}",
        file=sys.stderr,
    )
    if not args.no_baselines:
        path = save_baselines(baselines_path(args.out), fit_table_baselines(table))
        print(f"baselines (linear, poly2, model) -> {path}", file=sys.stderr)
    if args.export:
        from gtkit.cli.export_cmd import export_model

        print(export_model(est, args.export), file=sys.stderr)
    return 0
