"""A family of simulated rigs with randomised device parameters, for choosing defaults honestly.

One simulated rig is one set of physical constants; defaults tuned on it would be tuned to
those constants. :func:`draw_rig` draws a whole device per seed, every quantity within the
ranges of ``shared/rig-model.md`` (or a plausible manufacturing spread around them where the
paper gives one value):

* **stiffness profile**: base flexure thickness 0.5-0.7 mm, tip 0.3-0.5 mm, base joint stiffness
  x0.6-1.6, cable stiffness 6-14 N/mm, slack 0.1-0.4 mm, play slack + 0.02-0.15 mm;
* **notch pattern**: 24-30 joints, base pitch 1.2-1.45 mm, tip pitch 1.0-1.25 mm, notch
  fraction 0.35-0.65, tendon offset 2.0-2.4 mm;
* **FBG**: effective fibre offset 0.05-0.15 mm, a per-grating strain gain 0.8-1.2 (bonding),
  first grating at 3.5-6.5 mm, spacing 7-8.5 mm, grating length 2-4 mm, white noise 0.5-1 pm,
  drift 0.5-2 pm;
* **obstacles**: contact arc length base 5-8, centre 15-20, tip 28-32 mm, contact onset
  0.1-0.6 of the travel, two OOD placements drawn from the six;
* **size**: training bends drawn so the table has about ``train_rows`` rows (10 k-60 k).

Seeds are kept apart by role (:data:`VALIDATION_SEEDS` to tune on, :data:`TEST_SEEDS` only to
report), so a default chosen on the validation rigs is graded on devices it never saw.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..formats.vocab import PLACEMENTS

VALIDATION_SEEDS = (101, 102, 103)
TEST_SEEDS = (201, 202, 203)
ROWS_PER_BEND = 1000  # about one bend at the paper's mean speed, 15 Hz, with rests


@dataclass(frozen=True)
class RigDraw:
    """One drawn rig: the simulator overrides and the protocol facts.

    Attributes:
        seed: the draw's seed.
        config: a ``SimConfig`` override dict (``[mechanics]``, ``[fbg]``, ``[protocol]``).
        ood: the two placements held out of training.
        train_rows: the intended number of training rows.
    """

    seed: int
    config: dict[str, Any]
    ood: tuple[str, ...]
    train_rows: int


def draw_rig(seed: int, train_rows: int | None = None) -> RigDraw:
    """Draw one rig's device parameters (see the module doc for the ranges).

    Args:
        seed: seeds every draw.
        train_rows: intended training rows; None draws it log-uniformly in 10 k-60 k.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xFA417]))
    u = rng.uniform
    rows = int(train_rows if train_rows is not None else np.exp(u(np.log(1e4), np.log(6e4))))
    slack = u(0.1, 0.4)
    mechanics = {
        "n_joints": int(rng.integers(24, 31)),
        "pitch_base_mm": u(1.2, 1.45),
        "pitch_tip_mm": u(1.0, 1.25),
        "thickness_base_mm": u(0.5, 0.7),
        "thickness_tip_mm": u(0.3, 0.5),
        "joint_stiffness_base_nmm": 1000.0 * u(0.6, 1.6),
        "tendon_offset_mm": u(2.0, 2.4),
        "cable_stiffness_n_per_mm": u(6.0, 14.0),
        "cable_slack_mm": slack,
        "cable_play_mm": slack + u(0.02, 0.15),
        "notch_fraction": u(0.35, 0.65),
        # twice the default grid step: halves the cost of the shape tables, still far finer
        # than the shapes' curvature changes
        "grid_step_mm": 0.02,
    }
    first, glen = u(3.5, 6.5), u(2.0, 4.0)
    spacing = min(u(7.0, 8.5), (34.0 - glen / 2 - first) / 3)
    fbg = {
        "fibre_offset_mm": u(0.05, 0.15),
        "strain_gain": u(0.8, 1.2, (2, 4)).tolist(),
        "first_grating_mm": first,
        "spacing_mm": spacing,
        "grating_length_mm": glen,
        "white_noise_pm": u(0.5, 1.0),
        "drift_pm": u(0.5, 2.0),
    }
    ood = tuple(sorted(rng.choice(PLACEMENTS, size=2, replace=False).tolist()))
    # bends per experiment: freespace counts twice (both tendon sides), the OOD placements
    # get no training bends but keep their test bends
    n_train_units = 2 + len(PLACEMENTS) - len(ood)
    per = max(1, int(round(rows / ROWS_PER_BEND / n_train_units)))
    train_bends = [("freespace", per)] + [(p, per) for p in PLACEMENTS]
    test_bends = [("freespace", 1)] + [(p, 1) for p in PLACEMENTS]
    protocol = {
        "ood_placements": list(ood),
        "train_bends_paper": [list(t) for t in train_bends],
        "test_bends_paper": [list(t) for t in test_bends],
        "placement": {
            "s_contact_mm": [u(5.0, 8.0), u(15.0, 20.0), u(28.0, 32.0)],
            "onset_fraction": [u(0.2, 0.45), u(0.1, 0.25), u(0.35, 0.6)],
        },
    }
    config = {"mechanics": mechanics, "fbg": fbg, "protocol": protocol, "calib_pairs": 0}
    return RigDraw(seed=int(seed), config=config, ood=ood, train_rows=rows)


def family_table(
    seed: int,
    out_dir: str | os.PathLike[str],
    *,
    train_rows: int | None = None,
    progress: bool = False,
) -> Path:
    """Simulate rig ``seed`` (no rendering) and pair it into a training table.

    The recording goes to ``out_dir/rig_<seed>/`` and the table to
    ``out_dir/rig_<seed>.parquet`` (reused when it exists). Returns the table path.
    """
    from ..dataset.builder import DatasetConfig, SplitConfig, build_dataset
    from ..fbg.processing import ReferenceParams
    from .recording import simulate

    draw = draw_rig(seed, train_rows)
    root = Path(out_dir)
    table = root / f"rig_{seed}.parquet"
    if table.is_file():
        return table
    rec = root / f"rig_{seed}"
    if not (rec / "truth" / "recording.json").is_file():
        simulate(
            rec, preset="paper", seed=seed, render="none", config=draw.config, progress=progress
        )
    # every simulated run starts with rest_s = 4 s at zero cable: take the reference there
    # rather than detect it (the detector trips on a single noisy first sample at 1 pm noise)
    cfg = DatasetConfig(
        splits=SplitConfig(ood_experiments=draw.ood),
        reference=ReferenceParams(window_s=(0.0, 3.0)),
    )
    build_dataset(rec, table, config=cfg, progress=progress)
    return table
