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
# With numba installed (the dev extras) the maps and the planner run semloco.native's kernels; their
# hand-computed tests run once more on the PyTorch path, the one a plain install takes.
if [ "$#" -eq 0 ] && python -c "import numba" 2>/dev/null; then
  SEMLOCO_NATIVE=0 python -m pytest -q tests/test_maps.py tests/test_planner.py tests/test_collisions.py \
    tests/test_terrain_maps_transform.py
fi
