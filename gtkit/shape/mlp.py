"""The torch MLP (``F -> 512 -> 256 -> 2M``, ReLU, dropout), MC-dropout passes, and the loop that
fits one network.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..formats.table import TableData
from .race import lr_factor, planned_epochs
from .recipes import _RANGE_FLOOR, TrainConfig

# --------------------------------------------------------------------------------------------
# the network


def _build_mlp(n_in: int, hidden: tuple[int, ...], n_out: int, dropout: float) -> Any:
    import torch.nn as nn

    layers: list[Any] = []
    width = n_in
    for h in hidden:
        layers += [nn.Linear(width, int(h)), nn.ReLU(), nn.Dropout(dropout)]
        width = int(h)
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


def _linear_weights(net: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ``(W (out, in), b (out,))`` float32 pairs of the network's Linear layers, in order."""
    import torch.nn as nn

    return [
        (
            m.weight.detach().cpu().numpy().astype(np.float32),
            m.bias.detach().cpu().numpy().astype(np.float32),
        )
        for m in net
        if isinstance(m, nn.Linear)
    ]


def mc_forward_torch(
    weights: list[tuple[Any, Any]], x: Any, k: int, p: float, generator: Any, chunk: int = 64
) -> tuple[Any, Any]:
    """Monte-Carlo dropout through a ReLU MLP in torch, all K passes in one batched call.

    The first layer's pre-activation does not depend on the dropout masks (dropout acts on its
    output), so it is computed once per sample and only expanded to the K passes afterwards.

    Args:
        weights: ``[(W (out, in), b (out,))]`` float32 tensors, the last pair the output layer.
        x: ``(N, F)`` float32 tensor, normalised inputs.
        k: number of passes K.
        p: dropout probability; kept units are scaled by ``1 / (1 - p)`` (inverted dropout).
        generator: a ``torch.Generator`` for the masks.
        chunk: samples per batched call (bounds memory at ``chunk * K * width`` floats).

    Returns:
        ``(mean (N, O), std (N, O))`` float32 tensors, std with the 1/K normalisation (Eq. 4).
    """
    import torch

    keep = 1.0 - p
    means, stds = [], []
    with torch.inference_mode():
        for i0 in range(0, x.shape[0], chunk):
            xb = x[i0 : i0 + chunk]
            nb = xb.shape[0]
            w0, b0 = weights[0]
            h = torch.relu(torch.addmm(b0, xb, w0.T))  # (nb, H1), shared by all passes
            h = h.unsqueeze(1).expand(nb, k, h.shape[1]).reshape(nb * k, -1)
            for w, b in weights[1:]:
                if p > 0:
                    mask = torch.empty_like(h).bernoulli_(keep, generator=generator)
                    h = h * mask * (1.0 / keep)
                h = torch.addmm(b, h, w.T)
                if w is not weights[-1][0]:
                    h = torch.relu(h)
            y = h.reshape(nb, k, -1)
            means.append(y.mean(1))
            stds.append(y.std(1, correction=0))
    return torch.cat(means), torch.cat(stds)


def _rust_kernel() -> Any:
    """The compiled MC-dropout kernel class ``gtkit._gtkit.McDropoutMlp``, or None if absent."""
    try:
        from .. import _gtkit
    except ImportError:
        return None
    return getattr(_gtkit, "McDropoutMlp", None)


def _target_normalisation(y: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Offset and scale ``(2M,)`` so that ``(y - offset) / scale`` is O(1)."""
    lo, hi = y.min(axis=0), y.max(axis=0)
    mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    if mode == "none":
        return np.zeros_like(mid), np.ones_like(mid)
    if mode == "global":
        s = max(float(half.max()), _RANGE_FLOOR)
        return mid, np.full_like(mid, s)
    if mode == "standard":
        sd = y.std(axis=0)
        return y.mean(axis=0), np.where(sd > _RANGE_FLOOR, sd, 1.0)
    return mid, np.where(half > _RANGE_FLOOR, half, 1.0)


def _rows_with_bad_values(data: TableData) -> np.ndarray:
    return ~(np.isfinite(data.features).all(axis=1) & np.isfinite(data.shapes).all(axis=(1, 2)))


@dataclass
class _Fitted:
    """One trained network: best weights, per-epoch history, validation scores."""

    state: dict[str, Any]
    history: dict[str, Any]
    val_median_mm: float
    val_rmse_mm: float
    seconds: float
    stopped_by_budget: bool


# Long (about 140 lines) on purpose: one epoch loop whose schedule, early stopping, budget
# and progress bar share its state; split, each piece would take and return all of it.
def _fit_network(
    cfg: TrainConfig,
    xf: Any,
    yf: Any,
    xv: Any,
    yv: Any,
    y_scale: np.ndarray,
    seed: int,
    time_limit_s: float | None,
    desc: str,
    progress: bool,
    min_epochs: int = 1,
) -> _Fitted:
    """Adam on the MSE of normalised outputs with early stopping on the validation bends.

    ``xf (n, F)``, ``yf (n, 2M)``, ``xv``, ``yv``: float32 tensors, normalised. Returns the
    weights of the epoch with the lowest validation MSE (deterministic net, dropout off).
    ``time_limit_s`` stops training only after ``min_epochs`` epochs.
    """
    import time

    import torch

    from ..progress import tqdm

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = _build_mlp(xf.shape[1], tuple(cfg.hidden), yf.shape[1], cfg.dropout)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = (
        torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, factor=0.5, patience=cfg.lr_patience, min_lr=cfg.min_lr
        )
        if cfg.lr_patience > 0 and cfg.lr_schedule == "plateau"
        else None
    )
    loss_fn = torch.nn.MSELoss()
    scale = torch.from_numpy(y_scale.astype(np.float32))
    best_val, best_epoch, best_state = float("inf"), -1, None
    best_med, best_rmse = float("nan"), float("nan")
    hist: dict[str, list[float]] = {
        "train_loss": [],
        "val_loss": [],
        "val_rmse_mm": [],
        "val_median_mm": [],
        "lr": [],
    }
    n_fit = xf.shape[0]
    m = yf.shape[1] // 2
    # A small table (a short recording) would get one or two Adam steps per epoch at the
    # paper-scale batch size, so early stopping would end training before it converged: keep at
    # least min_steps_per_epoch steps (the batch never drops below 32 samples).
    batch_size = int(min(cfg.batch_size, max(32, n_fit // max(1, cfg.min_steps_per_epoch))))
    n_epochs = (
        planned_epochs(n_fit, cfg.train_samples, cfg.max_epochs)
        if cfg.lr_schedule == "cosine"
        else cfg.max_epochs
    )
    bar = tqdm(
        range(n_epochs),
        desc=desc,
        unit="epoch",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    by_budget = False
    try:
        for epoch in bar:
            if cfg.lr_schedule == "cosine":
                # progress by epochs (reproducible); by elapsed time only once the epochs so
                # far project past the wall-clock cap, so a cut run still ends annealed
                done = epoch / n_epochs
                el = time.perf_counter() - t0
                if time_limit_s is not None and epoch > 0 and el / epoch * n_epochs > time_limit_s:
                    done = max(done, el / time_limit_s)
                for g in opt.param_groups:
                    g["lr"] = cfg.lr * lr_factor("cosine", done, cfg.lr, cfg.min_lr)
            net.train()
            perm = torch.randperm(n_fit, generator=gen)
            total = 0.0
            for i0 in range(0, n_fit, batch_size):
                b = perm[i0 : i0 + batch_size]
                opt.zero_grad(set_to_none=True)
                loss = loss_fn(net(xf[b]), yf[b])
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(b)
            net.eval()
            with torch.inference_mode():
                err = net(xv) - yv
                vloss = float(torch.mean(err**2))
                e_mm = err * scale
                vrmse = float(torch.sqrt(torch.mean(e_mm**2)))
            hist["train_loss"].append(total / n_fit)
            hist["val_loss"].append(vloss)
            hist["val_rmse_mm"].append(vrmse)
            with torch.inference_mode():
                med = float(torch.median(torch.sqrt(e_mm[:, :m] ** 2 + e_mm[:, m:] ** 2)))
            hist["val_median_mm"].append(med)
            hist["lr"].append(opt.param_groups[0]["lr"])
            if sched is not None:
                sched.step(vloss)
            # relative improvement threshold: float noise must not reset the patience counter
            if vloss < best_val * (1.0 - 1e-4):
                best_val, best_epoch, best_rmse = vloss, epoch, vrmse
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
                with torch.inference_mode():
                    e2 = torch.sqrt(e_mm[:, :m] ** 2 + e_mm[:, m:] ** 2)
                    best_med = float(torch.median(e2))
            bar.set_postfix(loss=f"{total / n_fit:.2e}", val_mm=f"{vrmse:.4f}", best=best_epoch)
            # a cosine run goes to its planned end: stopped by patience while its rate is
            # still high, it keeps a worse best epoch than the annealed end reaches
            if cfg.lr_schedule != "cosine" and epoch - best_epoch >= cfg.patience:
                break
            if (
                time_limit_s is not None
                and epoch + 1 >= min_epochs
                and time.perf_counter() - t0 > time_limit_s
            ):
                by_budget = True
                break
    finally:
        bar.close()
    assert best_state is not None
    history: dict[str, Any] = {
        **hist,
        "best_epoch": best_epoch,
        "epochs_run": len(hist["train_loss"]),
        "best_val_loss": best_val,
        "batch_size_used": batch_size,
        "epochs_planned": n_epochs,
        "lr_schedule": cfg.lr_schedule,
    }
    return _Fitted(best_state, history, best_med, best_rmse, time.perf_counter() - t0, by_budget)
