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

from ..formats.vocab import REPORT_ORDER
from ..io import atomic_path, write_json_atomic, write_text_atomic
from ..shape.scores import interval_scale
from .paper import PAPER_DNN

if TYPE_CHECKING:
    from .metrics import EvalConfig, EvalResult

COLOURS = {
    "truth": "black",
    "DNN": "tab:blue",
    "DNN-TPE": "tab:purple",
    "Lin": "tab:orange",
    "Poly": "tab:green",
    "Model": "tab:red",
}
_EXTRA = ("tab:brown", "tab:pink", "tab:olive", "tab:gray")
# what each prediction is, in figure legends (the bare "DNN" was ambiguous next to DNN-TPE)
LEGEND = {"DNN": "DNN-DSE (shape net)", "DNN-TPE": "DNN-TPE (tip net)"}


def _colour(label: str) -> str:
    if label in COLOURS:
        return COLOURS[label]
    return _EXTRA[sum(map(ord, label)) % len(_EXTRA)]


def _baseline_labels(preds: dict[str, Any]) -> list[str]:
    """The point-estimate baselines in the predictions (Lin, Poly, and any other), in order."""
    return [k for k in preds if not k.startswith("DNN")]


def _plain_log_axis(axis: Any) -> None:
    """Log axis with plain decimal tick labels (0.01, 0.1, 1) instead of 3x10^0."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0), numticks=12))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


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


# Long (81 lines) on purpose: one matplotlib figure, drawn panel by panel.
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
    n = len(stages)
    fig, axes = plt.subplots(
        2, n, figsize=(3.2 * n, 7.2), squeeze=False, gridspec_kw={"height_ratios": [1.5, 1.0]}
    )
    # one common window for the top row, so the stages compare at the same scale and the
    # panels are not squeezed by a shared aspect
    allpts = np.concatenate([truth[np.searchsorted(rows, stages)].reshape(-1, 2)])
    lo, hi = allpts.min(axis=0) - 2.0, allpts.max(axis=0) + 2.0
    span = float(max(hi - lo))
    ctr = (lo + hi) / 2.0
    handles: dict[str, Any] = {}
    for c, r in enumerate(stages):
        i = int(np.flatnonzero(rows == r)[0])
        gt = truth[i]
        s, g = dnn.shape[r], dnn.sigma[r]
        for ax, zoom in ((axes[0, c], False), (axes[1, c], True)):
            (h,) = ax.plot(gt[:, 0], gt[:, 1], "o-", color="black", ms=3, lw=1)
            handles.setdefault("truth", h)
            for label in _baseline_labels(preds):
                b = preds[label].shape[r]
                (h,) = ax.plot(b[:, 0], b[:, 1], ".--", color=_colour(label), ms=3, lw=1)
                handles.setdefault(label, h)
            (h,) = ax.plot(s[:, 0], s[:, 1], "x-", color=COLOURS["DNN"], ms=4, lw=1)
            handles.setdefault(LEGEND["DNN"] + ", 3σ ellipses", h)
            for (x, y), (sx, sy) in zip(s, g, strict=True):
                ax.add_patch(
                    Ellipse((x, y), 6 * sx, 6 * sy, fill=False, color=COLOURS["DNN"], lw=0.8)
                )
            ax.set_aspect("equal", adjustable="box")
            ax.grid(alpha=0.3)
            if zoom:
                # centred between the true and the estimated tip, wide enough for the tip's
                # ellipse and both points
                centre = (gt[-1] + s[-1]) / 2.0
                half = max(
                    0.5, 3.5 * float(np.max(g[-1])), 0.75 * float(np.linalg.norm(s[-1] - gt[-1]))
                )
                half *= 1.25
                ax.set_xlim(centre[0] - half, centre[0] + half)
                ax.set_ylim(centre[1] - half, centre[1] + half)
                ax.set_title(
                    f"tip zoom: DNN-DSE tip error {np.linalg.norm(s[-1] - gt[-1]):.3f} mm",
                    fontsize=8,
                )
            else:
                ax.set_xlim(ctr[0] - span / 2, ctr[0] + span / 2)
                ax.set_ylim(ctr[1] - span / 2, ctr[1] + span / 2)
                ax.set_title(f"t = {data.t[r]:.1f} s", fontsize=9)
            ax.set_xlabel("x (mm)")
            if c == 0:
                ax.set_ylabel("y (mm)")
    fig.legend(
        list(handles.values()),
        list(handles.keys()),
        loc="lower center",
        ncol=min(len(handles), 5),
        fontsize=8,
        frameon=False,
    )
    fig.suptitle(f"Fig. 5: estimated shapes at {n} bending stages, run {run}")
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    _savefig(fig, path)
    plt.close(fig)
    return run


# Long (97 lines) on purpose: one matplotlib figure, drawn panel by panel.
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
            if p is main:
                same = p.sigma.shape[1] == result.dnn.n_markers
                scale = interval_scale(
                    result.dnn if same else None, p.sigma[rows], data.features[rows]
                )
                u = omega * scale[:, col[0], comp]
                ax.fill_between(
                    t,
                    v - u,
                    v + u,
                    color=_colour(label),
                    alpha=0.35,
                    lw=0.6,
                    edgecolor=_colour(label),
                    label=f"{LEGEND.get(label, label)} ± ωσ (ω = {omega:.2f})",
                )
            ax.plot(t, v, color=_colour(label), lw=0.8, label=LEGEND.get(label, label))
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    # above the panel: inside it the legend covered the curves' start
    axes[0].legend(fontsize=7, ncol=5, loc="lower left", bbox_to_anchor=(0.0, 1.0), frameon=False)
    ax = axes[2]
    shade(ax)
    for label, p in preds.items():
        col = np.flatnonzero(p.markers == tip_idx + 1)
        if col.size:
            e = np.linalg.norm(p.shape[rows, col[0], :] - gt, axis=-1)
            ax.plot(t, e, color=_colour(label), lw=0.8, label=LEGEND.get(label, label))
    ax.set_ylabel("tip error (mm)")
    ax.set_yscale("log")
    _plain_log_axis(ax.yaxis)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4)
    ax = axes[3]
    shade(ax)
    held = result.dnn.config.warn_method == "distance_held"
    # the held warning is drawn on the per-frame distance it opens and holds
    method = "distance" if held else result.dnn.config.warn_method
    sc = result.scores.get(method) if result.scores and method != "sigma" else None
    if sc is not None:
        names = {
            "distance": "k-NN input distance",
            "combined": "warning score (σ, distance)",
            "knn_disagreement": "k-NN disagreement (mm)",
        }
        ax.plot(t, sc[rows], color=COLOURS["DNN"], lw=0.8, label=names.get(method, method))
        thr = result.dnn.warn_thresholds[method]
        ax.axhline(thr, color="red", ls="--", lw=1, label="warning threshold (default warning)")
        c_open = result.dnn.warn_thresholds.get("distance_open", thr) if held else thr
        if c_open > thr:
            ax.axhline(c_open, color="red", ls=":", lw=1, label="held warning's opening threshold")
        if held and "distance_held" in result.scores:
            on = result.scores["distance_held"][rows] > 0
            ax.fill_between(
                t,
                0,
                1,
                where=on,
                transform=ax.get_xaxis_transform(),
                color="red",
                alpha=0.12,
                lw=0,
                label="held warning on",
            )
        ax.set_yscale("log")
        _plain_log_axis(ax.yaxis)
        ax.set_ylabel(names.get(method, method))
    else:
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
    """Fig. 7: per-sample error vs uncertainty, 2-D histograms (log counts), test and OOD
    rows: the MC-dropout sigma (the paper's figure) and, in a second row, the score behind
    the default warning when that is not the sigma."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    data = result.data
    main = result.predictions.get("DNN") or result.predictions["DNN-TPE"]
    err = main.errors(data.shapes).max(axis=1)
    be = _log_bins(err, cfg.hist_bins)
    dnn = result.dnn
    rows = [
        (
            "MC-dropout σ (mm)",
            result.scores.get("mc", dnn.sample_sigma(main.sigma)),
            cfg.sigma_threshold_mm or dnn.sigma_threshold_mm,
            "σ threshold",
        )
    ]
    method = dnn.config.warn_method
    method = "distance" if method == "distance_held" else method  # per-frame part
    if method != "sigma" and method in result.scores:
        label = "warning score (σ and k-NN distance, each over its threshold)"
        if method == "distance":
            label = "k-NN input distance"
        elif method == "knn_disagreement":
            label = "k-NN disagreement (mm)"
        rows.append(
            (label, result.scores[method], dnn.warn_thresholds[method], "warning threshold")
        )
    fig, axes = plt.subplots(
        len(rows), 2, figsize=(11, 4.4 * len(rows)), sharey=True, squeeze=False
    )
    for r, (xlabel, score, thr, thr_label) in enumerate(rows):
        bs = _log_bins(np.asarray(score, dtype=float), cfg.hist_bins)
        for c, (split, title) in enumerate(
            (("test", "in-distribution (test)"), ("ood", "out-of-distribution"))
        ):
            ax = axes[r, c]
            m = data.split == split
            if m.any():
                h = ax.hist2d(score[m], err[m], bins=[bs, be], norm=LogNorm(), cmap="viridis")
                cb = fig.colorbar(h[3], ax=ax, label="samples")
                _plain_log_axis(cb.ax.yaxis)
            ax.axvline(thr, color="red", ls="--", lw=1, label=thr_label)
            ax.axhline(
                cfg.error_threshold_mm, color="orange", ls="--", lw=1, label="error threshold"
            )
            ax.set_xscale("log")
            ax.set_yscale("log")
            for axis in (ax.xaxis, ax.yaxis):
                _plain_log_axis(axis)
            ax.set_xlabel(xlabel)
            ax.set_title(f"{title}, n = {int(m.sum())}", fontsize=10)
            ax.grid(alpha=0.3, which="both")
        axes[r, 0].set_ylabel("sample error (mm, largest marker)")
        axes[r, 0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Fig. 7: DNN-DSE error vs its uncertainty")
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
    _plain_log_axis(ax.yaxis)
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (normalised outputs)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(
        f"training ({result.dnn.variant.upper()}, recipe {h.get('recipe', '?')}), "
        f"validation on held-out {h.get('split', {}).get('unit', '?')}s"
    )
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return True


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "–" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def _table_md(table: dict[str, Any], which: str) -> str:
    seen: list[str] = []
    for row in table.values():
        for k, v in row.items():
            if isinstance(v, dict) and k not in seen:
                seen.append(k)
    methods = [m for m in seen if not m.startswith("DNN")] + [
        m for m in ("DNN", "DNN-DSE") if m in seen
    ]
    shown = {m: m for m in methods}
    if which == "tip" and "DNN-DSE" in methods:
        shown["DNN"] = "DNN-TPE"
    elif which == "shape":
        shown["DNN"] = "DNN-DSE"
    head = "| experiment | n | " + " | ".join(
        f"{shown[m]} median | {shown[m]} max" for m in methods
    )
    head += " | paper DNN median | paper DNN max |"
    sep = "|" + "---|" * (2 + 2 * len(methods) + 2)
    lines = [head, sep]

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


# Long (84 lines) on purpose: index.md's sections in document order.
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
    mod = metrics["models"]
    tip_names = (
        "DNN = the TPE (tip-only) network, DNN-DSE = the tip marker of the shape network"
        if mod.get("tip_from") == "TPE model"
        else "DNN = the tip marker of the DSE (shape) network"
    )
    md = [
        "# gtkit evaluation report",
        "",
        f"Evaluated rows: {mod['n_eval_samples']} (test + ood); "
        f"OOD placements: {', '.join(mod['ood_experiments']) or 'none'}; "
        f"MC dropout K = {mod['k']}. Errors are Euclidean per marker (mm); "
        "max = the highest single-marker error; shape statistics pool all markers.",
        "",
        *_training_md(metrics),
        f"## Table I: tip error (mm); {tip_names}",
        "",
        _table_md(metrics["table_I_tip"], "tip"),
        "",
        "## Table II: shape error (mm), DNN = the DSE (shape) network",
        "",
        _table_md(metrics["table_II_shape"], "shape"),
        "",
        *_methods_md(metrics),
        "## Conformal intervals and the paper's σ statistics",
        "",
        _omega_sentence(u),
        "",
        *_coverage_md(metrics),
        "| rows | n | mean σ (mm) | mean error (mm) | Spearman (sample) | Spearman (marker) | "
        "coverage (markers) | coverage (pooled ω) | large errors | missed by σ threshold | confident & wrong | σ warnings |",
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
    md += ["", f"AUROC of the MC σ, OOD vs test: {_fmt(u['auroc_ood_vs_test'])}", ""]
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


def _omega_sentence(u: dict[str, Any]) -> str:
    """The conformal sentence, every number read from the metrics (smallest and largest
    per-marker omega with their markers, and the median)."""
    om = np.asarray(u["omega_markers"], dtype=float)
    lo, hi = int(np.nanargmin(om)), int(np.nanargmax(om))
    return (
        f"Split-conformal intervals u = ω·σ calibrated on held-out bends, target "
        f"{u['coverage_target']:.0%} of markers, mode {u['interval_mode']}: ω per marker "
        f"ranges from {om[lo]:.2f} (marker {lo + 1}) to {om[hi]:.2f} (marker {hi + 1}), "
        f"median {np.nanmedian(om):.2f}, tip {om[-1]:.2f}; pooled ω = {u['omega']:.3f}. "
        f"MC σ threshold = {u['sigma_threshold_mm']:.4f} mm; error threshold = "
        f"{u['error_threshold_mm']:.3f} mm. {u['per_sample_definition']}."
    )


def _training_md(metrics: dict[str, Any]) -> list[str]:
    mod = metrics["models"]
    search = mod.get("recipe_search") or []
    lines = ["## Training", ""]
    tr = mod.get("training", {})
    for variant, info in tr.items():
        split = info.get("split") or {}
        lines.append(
            f"* {variant.upper()}: hold-out by {split.get('unit', '?')} "
            f"({split.get('n_groups', '?')} groups; rows {split.get('rows', {})}), "
            f"{info.get('epochs_run')} epochs (best {info.get('best_epoch')})."
        )
    if mod.get("train_seconds") is not None:
        lines.append(
            f"* recipe `{mod.get('recipe')}`, {mod.get('ensemble_members', 1)} network(s), "
            f"trained in {mod['train_seconds']:.1f} s; warning score `{mod.get('warn_method')}`."
        )
    if len(search) > 1:
        lines += [
            "",
            "Recipe race on the held-out validation bends (successive halving: every recipe on "
            "half the race rows, the better half on all; the lowest validation median over a "
            "recipe's last 3 epochs in the last rung wins):",
            "",
            "| recipe | overrides | fit rows | val median (mm) | val RMSE (mm) | epochs | cut by budget |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in search:
            lines.append(
                f"| {r['recipe']}{' (chosen)' if r['recipe'] == mod.get('recipe') else ''} | "
                f"{r['overrides'] or '-'} | {r.get('fit_rows', '-')} | {_fmt(r['val_median_mm'])} | "
                f"{_fmt(r['val_rmse_mm'])} | {r['epochs_run']} | "
                f"{'yes' if r['stopped_by_budget'] else 'no'} |"
            )
    lines.append("")
    return lines


def _methods_md(metrics: dict[str, Any]) -> list[str]:
    um = metrics.get("uncertainty_methods")
    if not um:
        return []
    thr = um["error_threshold_mm"]
    lines = [
        "## Uncertainty methods side by side",
        "",
        f"A large error: the sample's largest marker error exceeds {thr:g} mm. Recall = share "
        "of large errors that warn; FPR = share of in-distribution test samples without a large "
        "error that warn; thresholds from the calibration bends. "
        f"Default warning (and `gtkit live`): **{um['default']}**.",
        "",
        "| score | AUROC OOD vs test | AUROC OOD in contact | Spearman test | Spearman OOD | "
        "recall, all (n) | recall, OOD | recall, test | FPR test | warnings OOD |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    default_row = um.get("default_score", um["default"])
    for name, r in um["methods"].items():
        label = um["labels"].get(name, name)
        lines.append(
            f"| {label}{' (default warning)' if name == default_row else ''} | "
            f"{_fmt(r['auroc_ood_vs_test'])} | {_fmt(r['auroc_ood_in_contact_vs_test'])} | "
            f"{_fmt(r['spearman_test'])} | "
            f"{_fmt(r['spearman_ood'])} | {_fmt(r['recall_large_all'])} ({r['n_large_all']}) | "
            f"{_fmt(r['recall_large_ood'])} | {_fmt(r['recall_large_test'])} | "
            f"{_fmt(r['fpr_test'])} | {_fmt(r['warning_rate_ood'])} |"
        )
    lines.append("")
    od = um.get("ood_detection")
    if od:
        lines += [
            f"OOD detection: gtkit's score for it is `{od['score']}` "
            f"({um['labels'].get(od['score'], od['score'])}; fixed in advance, the best-ranking "
            f"score on the validation rigs), AUROC OOD vs test "
            f"{_fmt(od['auroc_ood_vs_test'])} here (goal >= 0.85).",
            "",
        ]
    w = metrics.get("warning")
    if w:
        lines += [
            f"Warning `{w['method']}`: catches {_fmt(w['recall_large_error_all'])} of the "
            f"{w['n_large_error_all']} samples whose largest marker error exceeds "
            f"{w['error_threshold_mm']:g} mm, at {_fmt(w['false_positive_rate_test'])} false "
            "positives in distribution (goal: >= 0.8 at <= 0.05).",
            "",
        ]
        if w.get("false_alarm_rate_calib") is not None:
            lines += [
                f"On the calibration bends (held out of training, held in time order as "
                f"`gtkit live` would) it warned on {_fmt(w['false_alarm_rate_calib'])} of the "
                f"frames (its thresholds are set for at most {_fmt(w['false_alarm_target'])}).",
                "",
            ]
    if um.get("ood_in_contact_fraction") is not None:
        lines += [
            f"{um['ood_in_contact_fraction']:.0%} of the OOD rows are in contact with their "
            "obstacle; the rest are shapes the training bends also took (AUROC of those "
            "against the test rows: `auroc_ood_not_in_contact_vs_test` in metrics.json); a "
            "per-frame score that ranks every in-contact row first and the rest at chance "
            f"reaches {_fmt(um['auroc_bound_chance_before_contact'])}; `distance_recent` "
            "and `distance_held` carry a contact's novelty over the recent seconds of the run "
            "(causal); `distance_held` is 0 for every row without novelty, so those rows tie.",
            "",
        ]
    return lines


def _coverage_md(metrics: dict[str, Any]) -> list[str]:
    cov = metrics.get("coverage")
    if not cov:
        return []
    lines = [
        f"Coverage of the conformal intervals per experiment (target {cov['target']:.0%}):",
        "",
        "| experiment | split | n | coverage |",
        "|---|---|---|---|",
    ]
    for exp, r in cov["per_experiment"].items():
        lines.append(f"| {exp} | {r['split']} | {r['n_samples']} | {_fmt(r['coverage'])} |")
    for split, per in cov.get("per_marker", {}).items():
        v = np.asarray(per, dtype=float)
        lo, hi = int(np.argmin(v)), int(np.argmax(v))
        lines.append("")
        lines.append(
            f"Per marker ({split}): from {v[lo]:.3f} (marker {lo + 1}) to {v[hi]:.3f} "
            f"(marker {hi + 1}), tip {v[-1]:.3f}."
        )
    lines.append("")
    return lines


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
        methods: list[str] = []
        for row in table.values():
            for k, v in row.items():
                if isinstance(v, dict) and k not in methods:
                    methods.append(k)
        lines.append(f"{title} (median / max, mm):")
        lines.append(f"  {'experiment':<22}" + "".join(f"{m:>16}" for m in methods))
        order = list(REPORT_ORDER)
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
