"""Specifications of the one configuration path (gtkit.config) and the CLI's flag vocabulary."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from gtkit.cli import build_parser, main
from gtkit.config import from_file, from_mapping, load_toml, section_of
from gtkit.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"


@pytest.fixture(scope="module")
def run_toml(tmp_path_factory) -> Path:
    """The configuration file ``gtkit run`` writes (``RESULTS/gtkit.toml``), defaults filled."""
    from gtkit.workflow import parse_config

    p = tmp_path_factory.mktemp("results") / "gtkit.toml"
    p.write_text(parse_config(SAMPLE, {}, "defaults").to_toml(), encoding="utf-8")
    return p


def one_line_error(capsys, argv: list[str]) -> str:
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err, err
    return err


@pytest.mark.parametrize(
    ("line", "key"),
    [('min_pairs = "six"', "min_pairs"), ('tangential = "no"', "tangential")],
)
def test_calibrate_config_refuses_wrong_types_naming_file_section_and_key(
    tmp_path, capsys, line, key
):
    cfg = tmp_path / "cal.toml"
    cfg.write_text(f"[calibrate]\n{line}\n")
    err = one_line_error(capsys, ["calibrate", str(tmp_path), "--config", str(cfg)])
    assert f"{cfg} [calibrate].{key}: expected" in err


def test_pipeline_config_refuses_the_same_calibrate_values():
    from gtkit.workflow import parse_config

    with pytest.raises(ConfigError, match=r"run\.toml \[calibrate\]\.min_pairs: expected"):
        parse_config(SAMPLE, {"calibrate": {"min_pairs": "six"}}, "run.toml")


def test_out_of_range_values_name_file_section_and_key(tmp_path):
    from gtkit.inspection.inspector import InspectParams

    cfg = tmp_path / "i.toml"
    cfg.write_text("[inspect]\nepipolar_samples = 1\n")
    with pytest.raises(ConfigError, match=r"i\.toml \[inspect\]: epipolar_samples must be >= 2"):
        InspectParams.from_file(cfg)


def test_inspect_dpi_is_refused_not_truncated(tmp_path):
    from gtkit.inspection.inspector import InspectParams

    cfg = tmp_path / "i.toml"
    cfg.write_text("dpi = 130.9\n")
    with pytest.raises(ConfigError, match=r"i\.toml\.dpi: expected an integer, got 130\.9"):
        InspectParams.from_file(cfg)
    cfg.write_text("dpi = 131\n")
    assert InspectParams.from_file(cfg).dpi == 131


def test_unknown_keys_are_refused_with_the_known_ones(tmp_path):
    from gtkit.dataset.builder import DatasetConfig

    cfg = tmp_path / "d.toml"
    cfg.write_text("[dataset]\nplnae = true\n")
    with pytest.raises(ConfigError, match=r"d\.toml \[dataset\]: unknown key 'plnae'"):
        DatasetConfig.from_file(cfg)


def test_every_stage_accepts_the_file_gtkit_run_writes(run_toml):
    from gtkit.calibration.pipeline import CalibrateOptions
    from gtkit.dataset.builder import DatasetConfig
    from gtkit.evaluation.metrics import EvalConfig
    from gtkit.extraction.params import ExtractParams
    from gtkit.inspection.inspector import InspectParams
    from gtkit.shape.network import TrainConfig
    from gtkit.workflow import RunOptions, load_run_config, parse_config

    doc = load_toml(run_toml)
    assert ExtractParams.from_file(run_toml) == from_mapping(ExtractParams, doc["extract"])
    assert DatasetConfig.from_file(run_toml).to_dict() == DatasetConfig().to_dict()
    assert EvalConfig.from_file(run_toml) == EvalConfig()
    assert TrainConfig.from_file(run_toml).variant == "dse"
    assert InspectParams.from_file(run_toml) == InspectParams()
    cal, where = section_of(doc, "calibrate", str(run_toml))
    cal.pop("board", None)
    assert from_mapping(CalibrateOptions, cal, where) == from_mapping(CalibrateOptions, cal)
    assert from_file(RunOptions, run_toml, "run") == RunOptions()
    data, source = load_run_config(SAMPLE, run_toml)  # and gtkit run reads it back
    assert (
        parse_config(SAMPLE, data, source).to_toml().split("\n", 1)[1]
        == run_toml.read_text(encoding="utf-8").split("\n", 1)[1]
    )


def test_pair_command_runs_on_the_file_gtkit_run_writes(run_toml, tmp_path, capsys):
    out = tmp_path / "dataset.parquet"
    assert main(["pair", str(SAMPLE), "--out", str(out), "--config", str(run_toml), "--quiet"]) == 0
    assert out.is_file()


def test_pair_table_is_an_alias_of_dataset(tmp_path):
    from gtkit.dataset.builder import DatasetConfig

    cfg = tmp_path / "g.toml"
    cfg.write_text("[pair]\nplane = true\n")
    assert DatasetConfig.from_file(cfg).plane is True
    cfg.write_text("[pair]\nplane = true\n[dataset]\nplane = false\n")
    with pytest.raises(ConfigError, match=r"\[dataset\] and \[pair\] are the same table"):
        DatasetConfig.from_file(cfg)


def test_renamed_keys_are_still_accepted_and_the_new_name_is_canonical():
    from gtkit.workflow import RunOptions

    assert from_mapping(RunOptions, {"threads": 2}) == RunOptions(num_threads=2)
    assert "threads" not in {f.name for f in dataclasses.fields(RunOptions)}
    with pytest.raises(ConfigError, match="'threads' and 'num_threads' are the same parameter"):
        from_mapping(RunOptions, {"threads": 2, "num_threads": 3})


@pytest.mark.parametrize(
    ("argv", "dest", "value"),
    [
        (["extract", "F", "--params", "p.toml"], "config", "p.toml"),
        (["extract", "F", "--threads", "3"], "num_threads", 3),
        (["calibrate", "D", "--threads", "3"], "num_threads", 3),
        (["run", "R", "--no-progress"], "quiet", True),
        (["simulate", "O", "--no-progress"], "quiet", True),
        (["live", "m.pt", "--source", "f.csv", "--quiet"], "no_json", True),
        (["inspect", "m.parquet", "--extract-params", "e.toml"], "extract_params", Path("e.toml")),
    ],
)
def test_old_flag_spellings_still_parse(argv, dest, value):
    assert getattr(build_parser().parse_args(argv), dest) == value


@pytest.mark.parametrize("command", ["extract", "calibrate", "run", "simulate", "inspect", "live"])
def test_help_shows_only_the_new_vocabulary(command, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    text = capsys.readouterr().out
    for old in ("--params", "--extract-params", "--no-progress", "--threads "):
        assert old not in text, (command, old)
