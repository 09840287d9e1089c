"""Training schedules within a budget, and the recipe race on the user's own held-out bends.

Torch-free and free of imports from the rest of :mod:`gtkit.shape` (the training calls into it):

* :func:`planned_epochs` turns a budget of sample passes into an epoch count, so the same
  table trains the same way whatever the machine's load (the wall-clock cap is a safety net);
* :func:`lr_factor` is the learning-rate multiplier of a schedule at a point of that plan
  (cosine annealing to ``min_lr``: a short run still ends on a small step, where stopping a
  constant-rate run at the budget would keep the noise of its last large steps);
* :func:`successive_halving` races recipes on growing subsamples of the fit rows, keeping the
  better half at every rung (Jamieson & Talwalkar, AISTATS 2016), so a few candidates cost
  about two trainings on the largest rung's rows.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

SCHEDULES = ("cosine", "plateau", "constant")


def planned_epochs(n_rows: int, sample_passes: float, max_epochs: int, min_epochs: int = 5) -> int:
    """Epochs so that ``epochs * n_rows`` is about ``sample_passes`` (sample-gradient budget),
    clipped to ``[min(min_epochs, max_epochs), max_epochs]``. ``n_rows``: fit rows (>= 1)."""
    if n_rows < 1:
        raise ValueError(f"n_rows must be >= 1, got {n_rows}")
    e = int(round(float(sample_passes) / n_rows))
    return int(max(min(min_epochs, max_epochs), min(max_epochs, e)))


def lr_factor(schedule: str, progress: float, lr: float, min_lr: float) -> float:
    """Learning-rate multiplier (of ``lr``) at ``progress`` in [0, 1] of the planned training.

    ``cosine``: ``min_lr + (lr - min_lr) (1 + cos(pi p)) / 2`` over ``lr``; ``plateau`` and
    ``constant``: 1 (the plateau schedule acts on the validation loss, not on progress).
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if schedule != "cosine":
        return 1.0
    p = min(max(float(progress), 0.0), 1.0)
    floor = min(min_lr, lr) / lr
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * p))


def successive_halving(
    candidates: Sequence[str],
    rung_rows: Sequence[int],
    fit: Callable[[str, int], dict[str, Any]],
) -> tuple[str, list[dict[str, Any]]]:
    """Race ``candidates`` over rungs of growing size; the lower ``score`` wins.

    Args:
        candidates: recipe names, in a fixed order (ties go to the earlier one).
        rung_rows: fit rows per rung, increasing; the race stops early when one is left.
        fit: ``fit(name, rows) -> record`` trains one recipe on ``rows`` fit rows and returns
            a dict with at least ``score`` (lower is better, e.g. the validation median, mm).

    Returns:
        ``(winner, records)``: every record gets ``recipe``, ``rung`` and ``rows`` added, in
        the order they ran.
    """
    alive = list(candidates)
    if not alive:
        raise ValueError("no candidates to race")
    records: list[dict[str, Any]] = []
    for rung, rows in enumerate(rung_rows):
        if len(alive) == 1 and rung > 0:
            break
        scored = []
        for name in alive:
            rec = dict(fit(name, int(rows)))
            rec.update(recipe=name, rung=rung, rows=int(rows))
            records.append(rec)
            s = float(rec["score"])
            scored.append((s if math.isfinite(s) else math.inf, alive.index(name), name))
        scored.sort()
        alive = [name for _, _, name in scored[: _survivors(len(alive), rung, len(rung_rows))]]
    return alive[0], records


def _survivors(n_alive: int, rung: int, n_rungs: int) -> int:
    """How many candidates go on after ``rung``: the better half, one after the last rung."""
    return max(1, math.ceil(n_alive / 2)) if rung < n_rungs - 1 else 1


def race_rows(n_candidates: int, rung_rows: Sequence[int]) -> int:
    """Fit rows trained over the whole race of :func:`successive_halving` (candidates x rows,
    summed over the rungs it runs): the denominator of each training's share of the budget."""
    alive, total = n_candidates, 0
    for rung, rows in enumerate(rung_rows):
        if alive == 1 and rung > 0:
            break
        total += alive * int(rows)
        alive = _survivors(alive, rung, len(rung_rows))
    return total


def rung_sizes(n_fit: int, search_rows: int, rungs: int = 2) -> list[int]:
    """Fit rows per rung: halving down from ``min(n_fit, search_rows)``, smallest first."""
    top = int(min(n_fit, search_rows))
    return sorted({max(1, top // 2**i) for i in range(rungs)})
