"""The evaluation report: ``metrics.json``, ``index.md`` and the paper's figures as PNG.

Figures (matplotlib, Agg):

* ``fig5_shapes.png`` (paper Fig. 5): the shape at several bending stages of one run, truth
  against the DNN (with 3-sigma ellipses per marker), Lin and Poly; a second row zooms on the
  tip so that the ellipses are visible.
* ``fig6_tracking.png`` (Fig. 6): the tip over time for one run, truth and estimates with the
  conformal band ``omega * sigma``, the tip error of each method and the sample sigma with the
  warning threshold; contact intervals shaded when a truth folder was given.
* ``fig7_error_sigma.png`` (Fig. 7): 2-D histograms of per-sample error vs sigma, in-distribution
  test rows and OOD rows.
* ``training.png``: training and validation loss per epoch.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .io import atomic_path, write_json_atomic, write_text_atomic

if TYPE_CHECKING:
    from .evaluate import EvalConfig, EvalResult

COLOURS = {
    "truth": "black",
    "DNN": "tab:blue",
    "DNN-TPE": "tab:cyan",
    "Lin": "tab:orange",
    "Poly": "tab:green",
    "Model": "tab:red",
}


def _savefig(fig: Any, path: Path) -> None:
    # fixed metadata keeps the PNG bytes reproducible
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, metadata={"Software": None})


def _pick_run(data: Any, wanted: str, prefer: list[tuple[str, str]]) -> str | None:
    runs = list(dict.fromkeys(data.run.tolist()))
    if wanted:
        return wanted if wanted in runs else None
    for split, exp in prefer:
        for r in runs:
            m = data.run == r
            if (split == "*" or data.split[m][0] == split) and (
                exp == "*" or (exp == "obstacle") == (data.experiment[m][0] != "freespace")
            ):
                return r
    return runs[0] if runs else None


def _stage_rows(tip_dist: np.ndarray, stages: int) -> np.ndarray:
    """Row indices at evenly spaced tip deflections (``tip_dist`` (N,) mm from the first row)
    on the rising flank of the run's largest bend, in bending order."""
    peak = int(np.argmax(tip_dist))
    # the rising flank of the bend holding the largest deflection: back from the peak to the
    # last sample near straight
    low = np.flatnonzero(tip_dist[: peak + 1] < 0.05 * tip_dist[peak])
    start = int(low[-1]) if low.size else 0
    levels = np.linspace(0.0, 1.0, stages + 1)[1:] * tip_dist[peak]
    rising = tip_dist[start : peak + 1]
    return start + np.array([int(np.argmin(np.abs(rising - lv))) for lv in levels])


def fig_shapes(result: EvalResult, path: Path, cfg: EvalConfig) -> str | None:
    """Fig. 5: shapes at ``cfg.stages`` bending stages; returns the run drawn (or None)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    data, preds = result.data, result.predictions
    dnn = preds.get("DNN")
    run = _pick_run(data, cfg.shapes_run, [("test", "freespace"), ("test", "*"), ("*", "*")])
    if run is None or dnn is None:
        return None
    rows = np.flatnonzero(data.run == run)
    truth = data.shapes[rows]
    tip = np.linalg.norm(truth[:, -1, :] - truth[:, -1, :][0], axis=-1)
    stages = rows[_stage_rows(tip, cfg.stages)]
    fig, axes = plt.subplots(2, len(stages), figsize=(3.6 * len(stages), 7.4), squeeze=False)
    for c, r in enumerate(stages):
        i = int(np.flatnonzero(rows == r)[0])
        gt = truth[i]
        for row_ax, zoom in ((axes[0, c], False), (axes[1, c], True)):
            ax = row_ax
            ax.plot(gt[:, 0], gt[:, 1], "o-", color=COLOURS["truth"], ms=3, lw=1, label="truth")
            for label in ("Lin", "Poly", "Model"):
                if label in preds:
                    s = preds[label].shape[r]
                    ax.plot(s[:, 0], s[:, 1], ".--", color=COLOURS[label], ms=3, lw=1, label=label)
            s, g = dnn.shape[r], dnn.sigma[r]
            ax.plot(s[:, 0], s[:, 1], "x-", color=COLOURS["DNN"], ms=4, lw=1, label="DNN")
            for (x, y), (sx, sy) in zip(s, g, strict=True):
                ax.add_patch(
                    Ellipse((x, y), 6 * sx, 6 * sy, fill=False, color=COLOURS["DNN"], lw=0.8)
                )
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
            if zoom:
                half = max(1.0, 4 * float(np.max(g[-5:]))) * 1.5
                ax.set_xlim(gt[-1, 0] - half, gt[-1, 0] + half)
                ax.set_ylim(gt[-1, 1] - half, gt[-1, 1] + half)
                ax.set_title(
                    f"tip zoom (3σ ellipses), err {np.linalg.norm(s[-1] - gt[-1]):.3f} mm",
                    fontsize=8,
                )
            else:
                ax.set_title(f"{run} t={data.t[r]:.1f} s", fontsize=9)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle("Fig. 5: estimated shapes at four bending stages (ellipses: 3σ)")
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return run


def fig_tracking(result: EvalResult, path: Path, cfg: EvalConfig) -> str | None:
    """Fig. 6: tip tracking over time with error and sigma; returns the run drawn (or None)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, preds = result.data, result.predictions
    main = preds.get("DNN") or preds.get("DNN-TPE")
    run = _pick_run(data, cfg.tracking_run, [("ood", "*"), ("test", "obstacle"), ("*", "*")])
    if run is None or main is None:
        return None
    rows = np.flatnonzero(data.run == run)
    t = data.t[rows]
    tip_idx = data.n_markers - 1
    gt = data.shapes[rows, tip_idx, :]
    contact = result.contact.get(run)
    omega = float(result.dnn.interval_omega()[-1])  # the tip's multiplier
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)

    def shade(ax: Any) -> None:
        if contact is None or not contact.any():
            return
        edges = np.diff(np.concatenate([[0], contact.astype(int), [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1, strict=True):
            ax.axvspan(t[a], t[b], color="0.85", zorder=0, lw=0)

    for ax, comp, name in ((axes[0], 0, "tip x (mm)"), (axes[1], 1, "tip y (mm)")):
        shade(ax)
        ax.plot(t, gt[:, comp], color="black", lw=1.2, label="truth")
        for label, p in preds.items():
            col = np.flatnonzero(p.markers == tip_idx + 1)
            if col.size == 0:
                continue
            v = p.shape[rows, col[0], comp]
            ax.plot(t, v, color=COLOURS.get(label, "gray"), lw=0.8, label=label)
            if p is main:
                u = omega * p.sigma[rows, col[0], comp]
                ax.fill_between(
                    t, v - u, v + u, color=COLOURS["DNN"], alpha=0.25, lw=0, label="DNN ± ωσ"
                )
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=5, loc="upper left")
    ax = axes[2]
    shade(ax)
    for label, p in preds.items():
        col = np.flatnonzero(p.markers == tip_idx + 1)
        if col.size:
            e = np.linalg.norm(p.shape[rows, col[0], :] - gt, axis=-1)
            ax.plot(t, e, color=COLOURS.get(label, "gray"), lw=0.8, label=label)
    ax.set_ylabel("tip error (mm)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4)
    ax = axes[3]
    shade(ax)
    sig = result.dnn.sample_sigma(main.sigma[rows])
    ax.plot(t, sig, color=COLOURS["DNN"], lw=0.8, label="sample σ")
    thr = cfg.sigma_threshold_mm or result.dnn.sigma_threshold_mm
    ax.axhline(thr, color="red", ls="--", lw=1, label=f"warning threshold {thr:.3f} mm")
    ax.set_ylabel("σ (mm)")
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    split = data.split[rows][0]
    shaded = " (grey: in contact)" if contact is not None and contact.any() else ""
    fig.suptitle(f"Fig. 6: tracking, run {run} ({data.experiment[rows][0]}, {split}){shaded}")
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return run


def _log_bins(v: np.ndarray, n: int) -> np.ndarray:
    """``n`` log-spaced bin edges spanning the positive values of ``v`` (robust to outliers)."""
    pos = v[v > 0]
    if pos.size == 0:
        return np.geomspace(1e-3, 1.0, n)
    lo, hi = float(np.quantile(pos, 0.001)) / 1.2, float(pos.max()) * 1.2
    return np.geomspace(lo, max(hi, lo * 10), n)


def fig_error_sigma(result: EvalResult, path: Path, cfg: EvalConfig) -> None:
    """Fig. 7: per-sample error vs sigma 2-D histograms (log counts), test and OOD rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import NullFormatter

    data = result.data
    main = result.predictions.get("DNN") or result.predictions["DNN-TPE"]
    err = main.errors(data.shapes).max(axis=1)
    sig = result.dnn.sample_sigma(main.sigma)
    be = _log_bins(err, cfg.hist_bins)
    bs = _log_bins(sig, cfg.hist_bins)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharex=True, sharey=True)
    thr = cfg.sigma_threshold_mm or result.dnn.sigma_threshold_mm
    for ax, split, title in (
        (axes[0], "test", "in-distribution (test)"),
        (axes[1], "ood", "out-of-distribution"),
    ):
        m = data.split == split
        if m.any():
            h = ax.hist2d(sig[m], err[m], bins=[bs, be], norm=LogNorm(), cmap="viridis")
            fig.colorbar(h[3], ax=ax, label="samples")
        ax.axvline(thr, color="red", ls="--", lw=1, label="σ threshold")
        ax.axhline(cfg.error_threshold_mm, color="orange", ls="--", lw=1, label="error threshold")
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_minor_formatter(NullFormatter())  # minor labels collide on short decades
        ax.set_xlabel("sample σ (mm)")
        ax.set_title(f"{title}, n = {int(m.sum())}")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("sample error (mm, largest marker)")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Fig. 7: error vs MC-dropout σ")
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


def fig_training(result: EvalResult, path: Path) -> bool:
    """Training and validation loss per epoch of the DNN; False when there is no history."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.dnn.history
    if not h.get("train_loss"):
        return False
    fig, ax = plt.subplots(figsize=(7, 4))
    ep = np.arange(1, len(h["train_loss"]) + 1)
    ax.plot(ep, h["train_loss"], label="train (dropout on)")
    ax.plot(ep, h["val_loss"], label="validation (dropout off)")
    ax.axvline(h["best_epoch"] + 1, color="gray", ls="--", lw=1, label="best epoch")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (normalised)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"training ({result.dnn.variant}), split by {h.get('split', {}).get('unit', '?')}")
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return True


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "–" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def _table_md(table: dict[str, Any], which: str) -> str:
    methods = [
        m
        for m in ("Lin", "Poly", "Model", "DNN", "DNN-DSE")
        if any(m in row for row in table.values())
    ]
    head = "| experiment | n | " + " | ".join(f"{m} median | {m} max" for m in methods)
    head += " | paper DNN median | paper DNN max |"
    sep = "|" + "---|" * (2 + 2 * len(methods) + 2)
    lines = [head, sep]
    from .evaluate import PAPER_DNN

    for name, row in table.items():
        label = name + (" (OOD)" if row["ood"] else "")
        cells = [label, str(row["n_samples"])]
        for m in methods:
            st = row.get(m)
            cells += [_fmt(st["median"]), _fmt(st["max"])] if st else ["–", "–"]
        paper = PAPER_DNN.get(which, {}).get(name, {})
        cells += [_fmt(paper.get("median", float("nan"))), _fmt(paper.get("max", float("nan")))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_report(result: EvalResult, out: Path, cfg: EvalConfig) -> Path:
    """Write ``metrics.json``, the figures and ``index.md`` into ``out``; returns index.md."""
    out.mkdir(parents=True, exist_ok=True)
    figs: dict[str, str] = {}
    run5 = fig_shapes(result, out / "fig5_shapes.png", cfg)
    if run5:
        figs["fig5"] = "fig5_shapes.png"
    run6 = fig_tracking(result, out / "fig6_tracking.png", cfg)
    if run6:
        figs["fig6"] = "fig6_tracking.png"
    fig_error_sigma(result, out / "fig7_error_sigma.png", cfg)
    figs["fig7"] = "fig7_error_sigma.png"
    if fig_training(result, out / "training.png"):
        figs["training"] = "training.png"
    metrics = dict(result.metrics)
    metrics["figures"] = {**figs, "fig5_run": run5, "fig6_run": run6}
    write_json_atomic(out / "metrics.json", _jsonable(metrics))

    u = metrics["uncertainty"]
    md = [
        "# gtkit evaluation report",
        "",
        f"Evaluated rows: {metrics['models']['n_eval_samples']} (test + ood); "
        f"OOD placements: {', '.join(metrics['models']['ood_experiments']) or 'none'}; "
        f"MC dropout K = {metrics['models']['k']}. Errors are Euclidean per marker (mm); "
        "max = the highest single-marker error; shape statistics pool all markers.",
        "",
        f"## Table I: tip error (mm), tip from the {metrics['models']['tip_from']}",
        "",
        _table_md(metrics["table_I_tip"], "tip"),
        "",
        "## Table II: shape error (mm)",
        "",
        _table_md(metrics["table_II_shape"], "shape"),
        "",
        "## Uncertainty",
        "",
        f"Split-conformal intervals u = ω·σ, target {u['coverage_target']:.0%} of markers, "
        f"mode {u['interval_mode']}: ω per marker from {u['omega_markers'][0]:.2f} (marker 1) to "
        f"{u['omega_markers'][-1]:.2f} (tip); pooled ω = {u['omega']:.3f}; "
        f"sigma threshold = {u['sigma_threshold_mm']:.4f} mm; error threshold = "
        f"{u['error_threshold_mm']:.3f} mm. {u['per_sample_definition']}.",
        "",
        "| rows | n | mean σ (mm) | mean error (mm) | Spearman (sample) | Spearman (marker) | "
        "coverage (markers) | coverage (pooled ω) | large errors | missed large errors | confident & wrong | warnings |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = [(name, u[name]) for name in ("test", "ood", "all")]
    if "uncertainty_model" in metrics:
        rows += [(f"Model: {n}", metrics["uncertainty_model"][n]) for n in ("test", "ood", "all")]
    for name, s in rows:
        md.append(
            f"| {name} | {s['n_samples']} | {_fmt(s['mean_sigma_mm'])} | {_fmt(s['mean_error_mm'])} | "
            f"{_fmt(s['spearman_sample'])} | {_fmt(s['spearman_marker'])} | {_fmt(s['coverage_markers'])} | "
            f"{_fmt(s['coverage_markers_pooled_omega'])} | "
            f"{s['n_large_error']} | {_fmt(s['fpr_large_error_missed'])} | "
            f"{_fmt(s['rate_confident_and_wrong'])} | {_fmt(s['warning_rate'])} |"
        )
    md += ["", f"AUROC of σ, OOD vs test: {_fmt(u['auroc_ood_vs_test'])}", ""]
    if "uncertainty_model" in metrics:
        um = metrics["uncertainty_model"]
        md += [
            "Model rows: the model-based σ is the FBG noise propagated through the model, "
            f"scaled by conformal ω on the training rows (pooled ω = {um['omega']:.1f}); its "
            f"AUROC, OOD vs test: {_fmt(um['auroc_ood_vs_test'])}.",
            "",
        ]
    captions = {
        "fig5": f"Fig. 5: shapes at bending stages, run {run5}",
        "fig6": f"Fig. 6: tracking, run {run6}",
        "fig7": "Fig. 7: error vs σ",
        "training": "Training curves",
    }
    md += ["## Figures", ""]
    for key, name in figs.items():
        md += [f"### {captions[key]}", "", f"![{captions[key]}]({name})", ""]
    index = out / "index.md"
    write_text_atomic(index, "\n".join(md))
    return index


def _jsonable(obj: Any) -> Any:
    """Replace NaN/inf by None (strict JSON) and numpy scalars by Python ones."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def table_rows(metrics: dict[str, Any]) -> list[str]:
    """Plain-text rows of Tables I and II from a ``metrics.json`` dict (for terminal summaries):
    median / max error in mm per experiment and model."""
    lines: list[str] = []
    for key, title in (
        ("table_I_tip", "Table I, tip error"),
        ("table_II_shape", "Table II, shape error"),
    ):
        table = metrics.get(key) or {}
        if not table:
            continue
        methods = [
            m for m in ("Lin", "Poly", "Model", "DNN") if any(m in row for row in table.values())
        ]
        lines.append(f"{title} (median / max, mm):")
        lines.append(f"  {'experiment':<22}" + "".join(f"{m:>16}" for m in methods))
        order = [
            "freespace",
            "obstacles",
            "base_left",
            "base_right",
            "centre_left",
            "centre_right",
            "tip_left",
            "tip_right",
        ]
        names = sorted(table, key=lambda n: (order.index(n) if n in order else len(order), n))
        for name in names:
            row = table[name]
            label = name + (" (OOD)" if row.get("ood") else "")
            cells = []
            for m in methods:
                st = row.get(m)
                cells.append(f"{_fmt(st['median'])} / {_fmt(st['max'])}" if st else "–")
            lines.append(f"  {label:<22}" + "".join(f"{c:>16}" for c in cells))
    return lines
