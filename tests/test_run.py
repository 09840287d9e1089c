"""`gtkit run`: the main job end to end, incremental reruns, one config for every stage."""

from __future__ import annotations

import json
import shutil
import sys

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from pathlib import Path

from gtkit.cli import main
from gtkit.errors import ConfigError
from gtkit.workflow import STAGES, run

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"


def _status(res):
    return {s.name: s.status for s in res.stages}


def _sample_config_with(path: Path, **overrides: dict) -> Path:
    """The sample's gtkit.toml with ``overrides`` ({table: {key: value}}, dotted tables as
    "a.b") merged in, written to ``path`` (TOML scalars only, enough for these tests)."""
    cfg = tomllib.loads((SAMPLE / "gtkit.toml").read_text())
    for table, values in overrides.items():
        cfg.setdefault(table, {}).update(values)
    lines = []
    for table, values in cfg.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_first_run_executes_every_stage_and_writes_the_report(sample_results):
    out, res = sample_results
    assert set(_status(res).values()) == {"ran"}
    names = [s.name for s in res.stages]
    assert names[0] == "calibrate" and names[-1] == "evaluate"
    # The rendered clip is the one run whose markers come from extraction.
    assert "extract:base_left_01" in names
    assert (out / "extract" / "base_left_01" / "markers.parquet").is_file()
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    shape = metrics["table_II_shape"]
    assert {"freespace", "obstacles", "centre_left"} <= set(shape)
    assert shape["centre_left"]["ood"] is True and shape["freespace"]["ood"] is False
    for model in ("Lin", "Poly", "DNN"):
        assert 0 < shape["freespace"][model]["median"] < shape["freespace"][model]["max"]
    index = (out / "report" / "index.md").read_text()
    for fig in ("fig5_shapes.png", "fig6_tracking.png", "fig7_error_sigma.png"):
        assert f"]({fig})" in index and (out / "report" / fig).stat().st_size > 10_000
    assert any(r.startswith("Table II") for r in res.table_rows)


def test_config_used_is_saved_with_defaults_and_the_recordings_overrides(sample_results):
    out, _ = sample_results
    used = tomllib.loads((out / "gtkit.toml").read_text())
    assert set(used) >= {"calibrate", "extract", "dataset", "train", "evaluate", "run"}
    assert used["evaluate"]["tracking_run"] == "centre_left_01"  # from sample_data/gtkit.toml
    assert used["train"]["block_s"] == 60.0  # a default
    assert used["train"]["dropout"] == 0.3 and used["train"]["hidden"] == [512, 256]  # defaults
    assert used["calibrate"]["board"]["square_mm"] == 6.0  # from calib/board.json


def test_second_run_does_no_work_and_a_changed_parameter_reruns_only_downstream(
    sample_results, tmp_path
):
    out, _ = sample_results
    work = tmp_path / "results"
    shutil.copytree(out, work)
    again = run(SAMPLE, work, progress=False, log=lambda msg: None)
    assert set(_status(again).values()) == {"skipped"}
    assert again.table_rows  # the summary is still printed from the existing report

    cfg = _sample_config_with(tmp_path / "eval_only.toml", evaluate={"k": 20})
    res = run(SAMPLE, work, config=cfg, progress=False, log=lambda msg: None)
    status = _status(res)
    assert status.pop("evaluate") == "ran"
    assert set(status.values()) == {"skipped"}
    assert json.loads((work / "report" / "metrics.json").read_text())["models"]["k"] == 20

    cfg2 = _sample_config_with(
        tmp_path / "pairing.toml", evaluate={"k": 20}, **{"dataset.pairing": {"tolerance_s": 0.008}}
    )
    res = run(SAMPLE, work, config=cfg2, progress=False, log=lambda msg: None)
    status = _status(res)
    # A pairing parameter: the stages upstream of pairing skip, everything downstream reruns
    # (the table records its config, so its content changes).
    assert status["calibrate"] == "skipped" and status["extract:base_left_01"] == "skipped"
    assert status["pair"] == status["train"] == status["evaluate"] == "ran"


def test_force_reruns_a_stage(sample_results, tmp_path):
    out, _ = sample_results
    work = tmp_path / "results"
    shutil.copytree(out, work)
    res = run(SAMPLE, work, force=("calibrate",), progress=False, log=lambda msg: None)
    status = _status(res)
    assert status.pop("calibrate") == "ran"
    # A recalibration gives byte-identical stereo.yaml, so nothing downstream reruns.
    assert set(status.values()) == {"skipped"}


def test_unknown_config_key_is_a_one_line_error(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[train]\nepochz = 3\n")
    with pytest.raises(ConfigError, match=r"bad\.toml \[train\].*epochz"):
        run(SAMPLE, tmp_path / "r", config=cfg, progress=False)
    assert (
        main(
            [
                "run",
                str(SAMPLE),
                "--out",
                str(tmp_path / "r"),
                "--config",
                str(cfg),
                "--no-progress",
            ]
        )
        == 1
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "epochz" in err[0]


def test_missing_recording_is_a_clear_error(tmp_path):
    with pytest.raises(Exception, match="recording folder not found"):
        run(tmp_path / "nope", tmp_path / "r", progress=False)
    assert STAGES == ("calibrate", "extract", "pair", "train", "evaluate")
