"""The vocabulary every gtkit file shares: experiment labels, stage names, status values.

Each list is declared here once; the simulator, the dataset builder, the model's synthetic table,
the evaluation and the report all read it from here (``docs/formats.md``).
"""

from __future__ import annotations

#: The free-space experiment (no obstacle), first in every table of results.
FREESPACE = "freespace"

#: The paper's obstacle placements: an obstacle at the base, centre or tip, left or right.
PLACEMENTS = (
    "base_left",
    "base_right",
    "centre_left",
    "centre_right",
    "tip_left",
    "tip_right",
)

#: Every experiment label a recording's ``run.json`` uses, in the paper's order.
EXPERIMENTS = (FREESPACE, *PLACEMENTS)

#: The group of every obstacle experiment in the report's tables.
OBSTACLES = "obstacles"

#: Row order of the report's per-experiment tables (unknown labels follow, sorted).
REPORT_ORDER = (FREESPACE, OBSTACLES, *PLACEMENTS)

#: The placements the paper holds out as out-of-distribution.
PAPER_OOD = ("base_left", "centre_left")

#: ``run.json`` ``split`` values.
SPLITS = ("train", "test")

#: The pipeline's stages in order, as ``gtkit run`` names them (``RESULTS/.stamps/<stage>.json``).
STAGES = ("calibrate", "extract", "pair", "train", "evaluate")

#: The TOML table of each stage (``pair`` is configured under ``[dataset]``; ``[pair]`` is
#: accepted as its alias).
STAGE_TABLES = {
    "calibrate": "calibrate",
    "extract": "extract",
    "pair": "dataset",
    "train": "train",
    "evaluate": "evaluate",
}

#: Status of one marker row of ``markers.parquet``.
MARKER_STATUSES = ("ok", "substituted")

#: Status of one frame of ``markers.frames.parquet``.
FRAME_STATUSES = ("ok", "substituted", "rejected")


def status_names() -> list[str]:
    """Frame status names indexed by the Rust core's status code (``_gtkit.status_names``)."""
    from .. import _gtkit

    return list(_gtkit.status_names())


def reason_names() -> list[str]:
    """Rejection reasons indexed by the Rust core's reason code (``""`` = not rejected)."""
    from .. import _gtkit

    return list(_gtkit.reason_names())


def source_names() -> list[str]:
    """Marker sources indexed by the Rust core's source code (how a marker was found)."""
    from .. import _gtkit

    return list(_gtkit.source_names())
