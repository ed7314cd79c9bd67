#!/usr/bin/env bash
# Install semloco with its test extras at the tested versions (constraints.txt; torch is the
# pinned CPU build) into the current Python environment and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
# Offscreen rendering for the video test: EGL from Debian when the machine lacks it (best effort;
# without it that one test skips and says why).
if ! ldconfig -p 2>/dev/null | grep -q libEGL.so.1 && command -v apt-get >/dev/null; then
  (apt-get install -y -qq libegl1 libgl1-mesa-dri >/dev/null 2>&1 || true)
fi
python -m pip install -q -c constraints.txt -e ".[dev]"
python -m pytest -q "$@"
