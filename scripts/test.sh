#!/usr/bin/env bash
# Install gtkit with its test extras into .venv, then check and test everything:
#   1. lint and types: cargo fmt, clippy (warnings are errors, with and without the Python
#      bindings), ruff check, ruff format, and mypy's stubtest of the compiled core's stub
#      (gtkit/_gtkit.pyi against gtkit._gtkit);
#   2. the Rust core's unit tests (cargo test) and the Python suite (pytest).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh all,test
echo "== lint"
cargo fmt --check
cargo clippy --locked --release --all-targets -q -- -D warnings
cargo clippy --locked --release --all-targets --features python -q -- -D warnings
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m mypy.stubtest gtkit._gtkit
echo "== tests"
cargo test --locked --release -q
.venv/bin/python -m pytest tests
