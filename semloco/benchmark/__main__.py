"""``python -m semloco.benchmark``: the benchmark's command line (:mod:`semloco.benchmark.cli`)."""

import sys

from semloco.benchmark.cli import main

main(sys.argv[1:])
