#!/usr/bin/env bash
# Create .venv (if missing) and install gtkit into it, editable, building the Rust extension.
# Usage: scripts/setup.sh [EXTRAS]   default "all" (train, 3d, rerun, igtl); e.g. "all,test",
# or "none" for the lean core (calibrate, extract, pair, inspect PNG, live on an ONNX model).
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-all}"
# open3d (gtkit inspect) loads Debian's libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 libgomp1) >/dev/null \
      || echo "setup: warning: could not install libusb-1.0-0; gtkit inspect's 3-D files need it" >&2
  else
    echo "setup: warning: libusb-1.0-0 is missing (sudo apt-get install libusb-1.0-0); gtkit inspect's 3-D files need it" >&2
  fi
fi
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
rm -f gtkit/_gtkit*.so  # a stale extension would shadow the fresh build
if [ -n "$extras" ] && [ "$extras" != none ]; then
  .venv/bin/python -m pip install -q -e ".[$extras]"
else
  .venv/bin/python -m pip install -q -e .
fi
