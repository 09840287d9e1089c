"""The README is executable: every ```bash and ```python block runs, or says why it cannot.

Blocks run in document order, each in a fresh process, in one empty working folder that holds
only a link to ``sample_data/`` (so they share files, never shell or interpreter state). The
``gtkit`` they call is this checkout's (a shim on PATH runs ``python -m gtkit``).

Markers, an HTML comment on the line before a fence (blank lines between are allowed):

* ``<!-- readme-test: skip: REASON -->``: illustrative only (needs hardware or a network, takes
  minutes); the reason is required.
* ``<!-- readme-test: file PATH -->``: the block's text is written to PATH in the working folder
  (configuration files that later blocks use).

Fences in other languages (```text, ```console, ```toml, ...) are not run; every fence must name
a language so a command cannot hide in an unlabelled block. TOML blocks must parse, and a TOML
block of ``gtkit run`` tables must be a valid run configuration.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RUN_LANGS = {"bash": "bash", "sh": "bash", "shell": "bash", "zsh": "bash"}
RUN_LANGS |= {"python": "python", "py": "python", "python3": "python"}
BLOCK_TIMEOUT_S = 300
HOW_TO_MARK = (
    "If the block cannot run in a test (hardware, network, minutes), put "
    "`<!-- readme-test: skip: REASON -->` on the line before its fence; a shell transcript can "
    "use ```console instead."
)

_FENCE = re.compile(r"^ {0,3}(?P<fence>`{3,}|~{3,})(?P<info>.*)$")
_MARKER = re.compile(r"^\s*<!--\s*readme-test:\s*(?P<body>.*?)\s*-->\s*$")


@dataclass(frozen=True)
class Block:
    line: int  # 1-based line of the opening fence
    lang: str  # first word of the info string, lower case ("" when none)
    code: str
    marker: str | None  # the readme-test marker's body, or None

    @property
    def runner(self) -> str | None:
        return RUN_LANGS.get(self.lang)

    @property
    def action(self) -> str:
        """``run``, ``skip``, ``file`` or ``none`` (a fence in a language that is not run)."""
        if self.marker is not None:
            return self.marker.split(":")[0].split()[0] if self.marker.split() else ""
        return "run" if self.runner else "none"

    @property
    def label(self) -> str:
        return f"README.md:{self.line} ```{self.lang or '(no language)'}"


def parse_blocks(text: str) -> list[Block]:
    """Fenced code blocks of a CommonMark document, with the marker before each."""
    lines = text.splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m or (m["fence"][0] == "`" and "`" in m["info"]):
            i += 1
            continue
        fence = m["fence"]
        lang = (m["info"].strip().split() or [""])[0].lower()
        j = i + 1
        while j < len(lines):
            close = lines[j].strip()
            if close.startswith(fence[0] * len(fence)) and not close.strip(fence[0]):
                break
            j += 1
        k = i - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        mk = _MARKER.match(lines[k]) if k >= 0 else None
        blocks.append(
            Block(i + 1, lang, "\n".join(lines[i + 1 : j]) + "\n", mk["body"] if mk else None)
        )
        i = j + 1
    return blocks


BLOCKS = parse_blocks(README.read_text(encoding="utf-8"))
RUNNABLE = [b for b in BLOCKS if b.action in ("run", "file")]


@dataclass
class Outcome:
    rc: int
    stdout: str
    stderr: str
    seconds: float


def _run_block(block: Block, work: Path, env: dict[str, str]) -> Outcome:
    if block.action == "file":
        rel = block.marker.split(None, 1)[1].strip() if len(block.marker.split()) > 1 else ""
        if not rel or Path(rel).is_absolute() or ".." in Path(rel).parts:
            return Outcome(1, "", f"bad file marker {block.marker!r}: give a relative PATH", 0.0)
        dest = work / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(block.code, encoding="utf-8")
        return Outcome(0, "", "", 0.0)
    if block.runner == "bash":
        cmd = ["bash", "-euo", "pipefail", "-c", block.code]
    else:
        script = work / f".readme_block_{block.line}.py"
        script.write_text(block.code, encoding="utf-8")
        cmd = [sys.executable, str(script)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(
            cmd, cwd=work, env=env, capture_output=True, text=True, timeout=BLOCK_TIMEOUT_S
        )
        rc, out, err = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        rc, out, err = -9, str(exc.stdout or ""), f"timed out after {BLOCK_TIMEOUT_S} s"
    return Outcome(rc, out, err, time.perf_counter() - t0)


@pytest.fixture(scope="session")
def readme_run(tmp_path_factory) -> tuple[Path, dict[int, Outcome]]:
    """Every runnable block, in document order, in one fresh working folder."""
    work = tmp_path_factory.mktemp("readme")
    (work / "sample_data").symlink_to(ROOT / "sample_data", target_is_directory=True)
    bindir = tmp_path_factory.mktemp("readme_bin")
    shim = bindir / "gtkit"
    shim.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m gtkit "$@"\n')
    shim.chmod(0o755)
    py = bindir / "python"
    py.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} "$@"\n')
    py.chmod(0o755)
    env = dict(os.environ)
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = str(ROOT) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
    )
    env["MPLBACKEND"] = "Agg"
    outcomes = {b.line: _run_block(b, work, env) for b in RUNNABLE}
    return work, outcomes


def test_every_fenced_block_is_run_or_marked_with_a_reason():
    problems = []
    for b in BLOCKS:
        if not b.lang:
            problems.append(
                f"{b.label}: a fence needs a language (```bash, ```python, ```text ...)"
            )
        elif b.marker is not None and b.action not in ("skip", "file"):
            problems.append(
                f"{b.label}: unknown marker <!-- readme-test: {b.marker} --> "
                "(known: 'skip: REASON', 'file PATH')"
            )
        elif b.action == "skip":
            reason = b.marker.split(":", 1)[1].strip() if ":" in b.marker else ""
            if len(reason) < 10:
                problems.append(
                    f"{b.label}: 'skip' needs a reason: <!-- readme-test: skip: WHY -->"
                )
    assert not problems, "\n".join(problems)
    # The walkthrough the design card promises is run, not just shown.
    runs = [b for b in BLOCKS if b.action == "run"]
    exact = (
        r"^gtkit calibrate calib/ --square [\d.]+(\s+#.*)?$",
        r"^gtkit extract frames/ --out markers\.parquet(\s+#.*)?$",
    )
    for line in exact:
        assert any(re.search(line, b.code, re.M) for b in runs if b.runner == "bash"), line
    assert any(
        all(
            k in b.code
            for k in ("build_dataset(", "TrainConfig(", "train(", "ShapeEstimator.load(")
        )
        and ".predict(" in b.code
        for b in runs
        if b.runner == "python"
    )


@pytest.mark.parametrize("block", RUNNABLE, ids=[b.label for b in RUNNABLE])
def test_readme_block_runs(readme_run, block):
    work, outcomes = readme_run
    o = outcomes[block.line]
    if o.rc != 0:
        tail = "\n".join((o.stderr or o.stdout).strip().splitlines()[-25:])
        earlier = [b.label for b in RUNNABLE if b.line < block.line and outcomes[b.line].rc != 0]
        pytest.fail(
            f"{block.label} block failed (exit {o.rc}) in {work}:\n{block.code}"
            f"--- output (last lines) ---\n{tail}\n---\n"
            + (
                f"Earlier blocks failed too (fix them first): {', '.join(earlier)}\n"
                if earlier
                else ""
            )
            + "Fix the block or the code it documents. "
            + HOW_TO_MARK,
            pytrace=False,
        )


def test_toml_blocks_parse_and_run_configs_are_valid():
    import tomllib

    from gtkit.workflow import STAGES, parse_config

    stage_tables = {*STAGES, "dataset", "train_tpe", "run"}
    for b in BLOCKS:
        if b.lang != "toml":
            continue
        try:
            data = tomllib.loads(b.code)
        except tomllib.TOMLDecodeError as exc:
            pytest.fail(f"{b.label}: not valid TOML ({exc})", pytrace=False)
        if data and set(data) <= stage_tables:
            parse_config(ROOT / "sample_data", data, b.label)


def test_inline_gtkit_commands_name_real_subcommands_and_options():
    from gtkit.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    text = README.read_text(encoding="utf-8")
    spans = re.findall(r"`([^`\n]+)`", text)
    checked, problems = 0, []
    for span in spans:
        words = span.split()
        if len(words) < 2 or words[0] != "gtkit" or words[1].startswith("-"):
            continue
        name = words[1]
        if name not in sub.choices:
            problems.append(f"`{span}`: no subcommand {name!r}")
            continue
        known = sub.choices[name]._option_string_actions
        for w in words[2:]:
            flag = w.strip("[]|()").split("=")[0]
            if flag.startswith("--") and flag not in known:
                problems.append(f"`{span}`: gtkit {name} has no option {flag}")
        checked += 1
    for script in re.findall(r"`python (benchmarks/\S+\.py)", text):
        if not (ROOT / script).is_file():
            problems.append(f"{script}: named in the README, not in the repository")
    for mod in re.findall(r"`python -m (gtkit[\w.]*)", text):
        import importlib.util

        if importlib.util.find_spec(mod) is None:
            problems.append(f"python -m {mod}: no such module")
    assert not problems, "\n".join(problems)
    assert checked >= 10  # the pipeline table alone names every stage


def test_own_rig_walkthrough_runs_from_an_empty_folder(readme_run):
    """Calibrate with only the square size, extract with no --calib, then the README's training
    snippet: outputs checked against the simulator's truth beside the sample."""
    import pyarrow.parquet as pq

    from gtkit.camera import load_stereo
    from gtkit.shape.network import ShapeEstimator

    work, outcomes = readme_run
    rig = work / "my_rig"
    failed = [b.label for b in RUNNABLE if outcomes[b.line].rc != 0]
    assert not failed, f"README blocks failed (see test_readme_block_runs): {failed}"

    calib = load_stereo(rig / "stereo.yaml")
    board = calib.extras["board"]
    assert (board["cols"], board["rows"], board["square_mm"]) == (9, 6, 6.0)
    assert calib.extras["board_source"].startswith("detected: chessboard 9x6")
    truth = load_stereo(ROOT / "sample_data" / "truth" / "stereo.yaml")
    assert calib.baseline_mm == pytest.approx(truth.baseline_mm, rel=5e-3)

    said = [o.stdout for b in RUNNABLE if (o := outcomes[b.line]).stdout]
    assert any("chessboard 9x6 inner corners detected" in s for s in said)
    assert any(
        f"calibration: {Path('../stereo.yaml')} (found; --calib not given)" in s for s in said
    )

    # The markers (from frames/, no --calib) match the true markers of the rendered run.
    def xyz(path: Path) -> dict[tuple[str, int], np.ndarray]:
        t = pq.read_table(path)
        keys = zip(t["frame"].to_pylist(), t["marker"].to_pylist(), strict=True)
        return dict(zip(keys, np.column_stack([t[c].to_numpy() for c in "xyz"]), strict=True))

    got = xyz(rig / "run_01" / "markers.parquet")
    true = xyz(ROOT / "sample_data" / "truth" / "base_left_01" / "markers.parquet")
    frames = sorted({f for f, _ in got})
    assert len(frames) == 16 and len(got) == 16 * 30
    err = np.array([[got[(f, k)] - true[(f, k)] for k in range(1, 31)] for f in frames])
    # Absolute: the estimated cameras sit ~0.2 mm from the true ones. Relative to marker 1
    # (what the training table holds) that offset cancels.
    assert np.median(np.linalg.norm(err, axis=2)) < 0.5
    rel = err - err[:, :1]
    assert np.median(np.linalg.norm(rel, axis=2)) < 0.05 and np.abs(rel).max() < 0.2

    from gtkit.dataset.builder import feature_columns, target_columns

    table = pq.read_table(rig / "dataset.parquet")
    assert table.num_rows == 16 and set(table.column("split").to_pylist()) == {"train"}
    x = np.column_stack([table[c].to_numpy() for c in feature_columns(table)])
    y = np.column_stack([table[c].to_numpy() for c in target_columns(table)])
    y = y.reshape(len(x), 2, -1).transpose(0, 2, 1)
    shape, sigma = ShapeEstimator.load(rig / "model.pt").predict(x, seed=0)
    assert shape.shape == sigma.shape == (16, 30, 2) and np.isfinite(shape).all()
    assert (sigma > 0).all()
    # The tip moves ~1.2 mm over the clip: the network follows it, a constant shape would not.
    tip_err = np.sqrt(((shape[:, -1] - y[:, -1]) ** 2).sum(axis=1).mean())
    tip_spread = np.sqrt(((y[:, -1] - y[:, -1].mean(axis=0)) ** 2).sum(axis=1).mean())
    assert tip_err < 0.5 * tip_spread
