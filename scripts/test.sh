#!/usr/bin/env bash
# Install semloco with its test extras (CPU torch, pinned) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q torch==2.13.0 -e ".[dev]"
python -m pytest -q "$@"
