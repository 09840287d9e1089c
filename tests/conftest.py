"""Shared fixtures: the main job run once on the shipped sample recording."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"


@pytest.fixture(scope="session")
def sample_results(tmp_path_factory):
    """``gtkit run sample_data`` into a temporary folder (about 20 s); returns (results, RunResult)."""
    from gtkit.workflow import run

    out = tmp_path_factory.mktemp("results")
    res = run(SAMPLE, out, progress=False, log=lambda msg: None)
    return out, res
