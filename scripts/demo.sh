#!/usr/bin/env bash
# Install gtkit into .venv and run the main job on the shipped sample recording:
# calibrate -> extract -> pair -> train -> evaluate; the report lands in results/report/index.md.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/gtkit run sample_data --out results "$@"
