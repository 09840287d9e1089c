"""`gtkit evaluate` (argument definitions only; the work is in the Python API)."""

from __future__ import annotations

import argparse


def add(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "evaluate",
        help="the paper's tables, uncertainty metrics and figures for a trained model",
        description=(
            "Evaluate MODEL (and the Lin/Poly baselines beside it) on the test and ood rows of "
            "DATASET; writes OUT/metrics.json, OUT/index.md and PNG figures."
        ),
    )
    p.add_argument("model", metavar="MODEL", help="model file from `gtkit train` (dse or tpe)")
    p.add_argument("dataset", metavar="DATASET", help="training table (Parquet)")
    p.add_argument("--out", required=True, metavar="DIR", help="report folder")
    p.add_argument("--tpe", metavar="MODEL", help="a tip-only model for Table I")
    p.add_argument(
        "--baselines",
        metavar="JSON",
        help="baselines file (default: beside MODEL, else fitted on the train rows)",
    )
    p.add_argument(
        "--truth", metavar="DIR", help="simulator truth/ folder: shade contact in Fig. 6"
    )
    p.add_argument(
        "--config", metavar="TOML", help="EvalConfig overrides (top level or [evaluate])"
    )
    p.add_argument("--k", type=int, metavar="K", help="MC-dropout passes (overrides the config)")
    p.add_argument("--seed", type=int, metavar="N", help="seed (overrides the config)")
    return p


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import sys

    from gtkit.evaluation.metrics import EvalConfig, evaluate

    cfg = EvalConfig.from_file(args.config) if args.config else EvalConfig()
    changes = {k: v for k, v in (("k", args.k), ("seed", args.seed)) if v is not None}
    cfg = dataclasses.replace(cfg, **changes)
    res = evaluate(
        args.model,
        args.dataset,
        args.out,
        tpe_model=args.tpe,
        baselines=args.baselines,
        truth=args.truth,
        config=cfg,
    )
    shape = res.metrics["table_II_shape"]
    for group in ("freespace", "obstacles"):
        row = shape.get(group)
        if row and "DNN" in row:
            print(
                f"{group}: DNN shape median {row['DNN']['median']:.3f} mm, max {row['DNN']['max']:.3f} mm",
                file=sys.stderr,
            )
    um = res.metrics["uncertainty_methods"]
    default_row = um.get("default_score", um["default"])
    for name, r in um["methods"].items():
        print(
            f"{name}{' (default warning)' if name == default_row else ''}: AUROC OOD vs test "
            f"{r['auroc_ood_vs_test']:.3f}, recall of errors > {um['error_threshold_mm']:g} mm "
            f"{r['recall_large_all']:.3f} (n = {r['n_large_all']}), false positives in "
            f"distribution {r['fpr_test']:.3f}",
            file=sys.stderr,
        )
    print(f"report -> {args.out}/index.md", file=sys.stderr)
    return 0
