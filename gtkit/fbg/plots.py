"""Quick-look plot of a run: the corrected FBG signals over time with the tip angle beneath
(the layout of the paper's Fig. 6, left panel)."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from ..io import atomic_path

__all__ = ["plot_run_signals"]


def plot_run_signals(
    out: str | os.PathLike[str],
    t_fbg: np.ndarray,
    features: np.ndarray,
    columns: Sequence[str],
    t_cam: np.ndarray | None = None,
    tip_angle_deg: np.ndarray | None = None,
    *,
    title: str = "",
    unit: str = "nm",
) -> None:
    """Write a PNG: the F*G corrected signals (top) and the tip angle (bottom) on a shared time axis.

    Args:
        out: PNG path (written atomically).
        t_fbg: ``(M,)`` s, FBG sample times on the camera clock.
        features: ``(M, F*G)`` corrected features (``unit``).
        columns: the F*G feature names (``dl_ch{c}_p{g}``): colour by grating, line style by fibre.
        t_cam: ``(N,)`` s, frame times; tip_angle_deg: ``(N,)`` deg. Omitted: one panel only.
        title: figure title.
        unit: unit of the features, for the axis label.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = float(np.nanmin(t_fbg)) if np.size(t_fbg) else 0.0
    two = t_cam is not None and tip_angle_deg is not None
    fig, axes = plt.subplots(
        2 if two else 1,
        1,
        figsize=(10, 6 if two else 3.6),
        sharex=True,
        squeeze=False,
        gridspec_kw={"height_ratios": [2, 1]} if two else None,
    )
    ax = axes[0, 0]
    gratings = sorted({c.rsplit("_p", 1)[-1] for c in columns}, key=int)
    cmap = plt.get_cmap("viridis")
    styles = ["-", "--", ":", "-."]
    F = np.asarray(features)
    for j, name in enumerate(columns):
        fibre, grating = name.removeprefix("dl_ch").split("_p")
        colour = cmap(gratings.index(grating) / max(1, len(gratings) - 1) * 0.85)
        ax.plot(
            np.asarray(t_fbg) - t0,
            F[:, j],
            styles[(int(fibre) - 1) % 4],
            color=colour,
            lw=1.0,
            label=name.removeprefix("dl_"),
        )
    label = {"nm": "Δλ (nm)", "1": "Δλ/λ_B", "ustrain": "strain (µε)"}.get(unit, unit)
    ax.set_ylabel(f"mode-corrected {label}")
    ax.axhline(0.0, color="0.6", lw=0.5)
    # Outside the axes: at full bend the traces fill the panel's corners.
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    if two:
        ax2 = axes[1, 0]
        ax2.plot(np.asarray(t_cam) - t0, tip_angle_deg, color="tab:red", lw=1.2)
        ax2.set_ylabel("tip angle (deg)")
        ax2.grid(alpha=0.3)
        ax2.set_xlabel("time (s)")
    else:
        ax.set_xlabel("time (s)")
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
