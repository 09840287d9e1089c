"""Splits of the table's ``train`` rows in whole groups: bends, hold-out groups, roles."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..formats.table import TableData
from .recipes import TrainConfig


def bend_labels(data: TableData, halves: bool = False, min_rows: int = 15) -> np.ndarray:
    """Number the bends of every run: ``(N,)`` int, -1 for rows at rest between bends.

    A bend is a maximal stretch of rows whose chord (tip distance from marker 1, longest when
    the CDM is straight) is shorter than the run's longest by more than 10 % of the run's
    largest shortening; stretches under ``min_rows`` rows are noise and count as rest. Rest
    rows then join the nearest bend in time, so every row belongs to a bend of its run. With
    ``halves`` each bend is split at its largest excursion into its loading and unloading
    sweep. Labels are unique over the table and numbered in (run, time) order.
    """
    labels = np.full(len(data.t), -1, dtype=np.int64)
    nxt = 0
    for r in sorted(np.unique(data.run).tolist()):
        idx = np.flatnonzero(data.run == r)
        idx = idx[np.argsort(data.t[idx], kind="stable")]
        chord = np.linalg.norm(data.shapes[idx, -1, :], axis=1)
        d = float(chord.max()) - chord
        moving = d > 0.1 * max(float(d.max()), 1e-9)
        lab = np.full(len(idx), -1, dtype=np.int64)
        starts = np.flatnonzero(moving & ~np.concatenate([[False], moving[:-1]]))
        k = 0
        for s0 in starts:
            e = s0
            while e + 1 < len(idx) and moving[e + 1]:
                e += 1
            if e + 1 - s0 < min_rows:
                continue
            lab[s0 : e + 1] = k
            if halves and e > s0:
                peak = s0 + int(np.argmax(d[s0 : e + 1]))
                lab[s0 : e + 1] = 2 * k
                lab[peak + 1 : e + 1] = 2 * k + 1
            k += 1
        if (lab < 0).all():
            lab[:] = 0
        else:
            # rest rows join the nearest moving row's bend (ties: the earlier one)
            mv = np.flatnonzero(lab >= 0)
            pos = np.searchsorted(mv, np.arange(len(idx)))
            left = mv[np.clip(pos - 1, 0, len(mv) - 1)]
            right = mv[np.clip(pos, 0, len(mv) - 1)]
            near = np.where(
                np.abs(np.arange(len(idx)) - left) <= np.abs(right - np.arange(len(idx))),
                left,
                right,
            )
            lab = np.where(lab >= 0, lab, lab[near])
        _, lab = np.unique(lab, return_inverse=True)
        labels[idx] = lab + nxt
        nxt += int(lab.max()) + 1
    return labels


def holdout_groups(data: TableData, config: TrainConfig) -> tuple[np.ndarray, str]:
    """Assign every row to a hold-out group; returns ``(group id (N,) int, unit name)``.

    Groups are whole bends (or their loading/unloading sweeps on tables with few bends),
    whole runs or contiguous ``block_s`` blocks of one run (see :class:`TrainConfig`); ids are
    numbered in sorted (run, time) order so they are stable.
    """
    unit = config.holdout_unit
    if unit in ("auto", "bend"):
        gid = bend_labels(data)
        if int(gid.max()) + 1 >= config.min_bends_for_whole:
            return gid, "bend"
        return bend_labels(data, halves=True), "half-bend"
    if unit == "run":
        _, gid = np.unique(data.run, return_inverse=True)
        return gid.astype(np.int64), "run"
    runs = np.unique(data.run)
    keys = np.empty(len(data.t), dtype=object)
    for r in runs:
        m = data.run == r
        block = np.floor((data.t[m] - data.t[m].min()) / config.block_s).astype(np.int64)
        keys[m] = [f"{r}\x00{b:09d}" for b in block]
    _, gid = np.unique(keys.astype(str), return_inverse=True)
    return gid.astype(np.int64), f"block:{config.block_s:g}s"


def split_roles(data: TableData, config: TrainConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """Split the ``train`` rows into fit / val / calib by whole groups (seeded).

    Returns ``(role (N,) str array with "fit"|"val"|"calib"|"" (not a train row), info)``.
    Raises :class:`ConfigError` when there are too few groups to hold any out.
    """
    is_train = data.split == "train"
    if not is_train.any():
        raise InputError(f"{data.source}: no rows with split == 'train'")
    train = data.subset(is_train)
    gid, unit = holdout_groups(train, config)
    n_groups = int(gid.max()) + 1
    if n_groups < 3:
        raise ConfigError(
            f"{data.source}: only {n_groups} hold-out group(s) ({unit}) in the training rows; "
            "need >= 3 (lower block_s or use holdout_unit='block')"
        )
    rng = np.random.default_rng(config.seed)
    # stratified by experiment: groups are taken round-robin over the experiments (each
    # experiment's groups and the experiments' order shuffled), so val and calib each see as
    # many placements as their size allows, as the test runs do
    exp_of_group = np.empty(n_groups, dtype=object)
    exp_of_group[gid] = train.experiment
    per_exp = [
        rng.permutation(np.flatnonzero(exp_of_group == e)).tolist()
        for e in rng.permutation(sorted(set(exp_of_group.tolist())))
    ]
    order = []
    while any(per_exp):
        for q in per_exp:
            if q:
                order.append(q.pop(0))
    order = np.asarray(order, dtype=np.int64)
    sizes = np.bincount(gid, minlength=n_groups)
    n = len(gid)
    role_of_group = np.full(n_groups, "fit", dtype=object)
    pos = 0
    for name, frac in (("val", config.val_fraction), ("calib", config.calib_fraction)):
        goal, acc = frac * n, 0
        # whole groups until the next one would overshoot the goal by more than half its size;
        # at least one group per role and at least one left over for fitting
        while pos < n_groups - 1:
            size = sizes[order[pos]]
            if acc > 0 and acc + size / 2 > goal:
                break
            role_of_group[order[pos]] = name
            acc += size
            pos += 1
    role_train = role_of_group[gid].astype(str)
    if not (role_train == "fit").any():
        raise ConfigError(f"{data.source}: no training rows left to fit after the hold-out")
    role = np.full(len(data.t), "", dtype=object)
    role[is_train] = role_train
    info = {
        "unit": unit,
        "n_groups": n_groups,
        "rows": {r: int((role_train == r).sum()) for r in ("fit", "val", "calib")},
    }
    return role.astype(str), info
