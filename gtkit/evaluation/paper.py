"""The paper's published numbers, shown beside ours in the report (Schwarz, Mehrfard et al.).

Kept apart from :mod:`.metrics` (which computes) and :mod:`.report` (which writes) so that both
read them without importing each other.
"""

from __future__ import annotations

#: The paper's DNN errors (mm; Tables I-II): shape median/max per group, tip median.
PAPER_DNN = {
    "shape": {
        "freespace": {"median": 0.031, "max": 1.021},
        "obstacles": {"median": 0.058, "max": 2.180},
    },
    "tip": {"freespace": {"median": 0.085}},
}
