"""Alias kept for existing commands: ``python -m semloco.rl.evaluate`` runs the benchmark's CLI.

The benchmark lives in :mod:`semloco.benchmark` (protocol, runner, metrics, policies, reports,
video, CLI); :mod:`semloco.rl` holds training only.
"""

from __future__ import annotations

import sys

from semloco.benchmark.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    main(sys.argv[1:])
