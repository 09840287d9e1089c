#!/usr/bin/env bash
# Install gtkit with its test extras into .venv (created if missing), then run every test:
# the Rust core's unit tests (cargo test) and the Python suite (pytest).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test]"
cargo test --locked --release -q
.venv/bin/python -m pytest tests
