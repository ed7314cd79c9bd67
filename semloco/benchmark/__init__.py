"""The paper's benchmark (Table I), in a package of its own.

One concern per module:

* :mod:`~semloco.benchmark.protocol`: the track, the command, the policy's env on it;
* :mod:`~semloco.benchmark.runner`: the batched trials and :func:`evaluate`;
* :mod:`~semloco.benchmark.metrics`: D, S, C, fragility-weighted C, intervals (pure functions);
* :mod:`~semloco.benchmark.policies`: built-in reference policies and trained checkpoints;
* :mod:`~semloco.benchmark.report`: the table, JSON/CSV/PNG files, merging separate runs;
* :mod:`~semloco.benchmark.video`: offscreen videos of trials;
* :mod:`~semloco.benchmark.cli`: ``python -m semloco.benchmark`` (alias ``python -m semloco.rl.evaluate``).

Example::

    from semloco.benchmark import Protocol, evaluate, load_policy
    result = evaluate([load_policy("blind-walk")], Protocol(densities=(10.0,), trials=20))
    result.summaries["blind-walk"]["10"]["C"]          # step collision rate (%)
"""

from __future__ import annotations

from semloco.benchmark.policies import BUILTIN_POLICIES, EvalPolicy, load_policy
from semloco.benchmark.protocol import (
           PAPER_DENSITIES,
           HeadingHold,
           Protocol,
           density_key,
           make_eval_env,
)
from semloco.benchmark.runner import Evaluation, evaluate, run_trials

__all__ = ["BUILTIN_POLICIES", "PAPER_DENSITIES", "EvalPolicy", "Evaluation", "HeadingHold", "Protocol",
           "density_key", "evaluate", "load_policy", "make_eval_env", "run_trials"]
