#!/usr/bin/env bash
# Install gtkit with its test extras into .venv, then run every test: the Rust core's unit
# tests (cargo test) and the Python suite (pytest).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh all,test
cargo test --locked --release -q
.venv/bin/python -m pytest tests
