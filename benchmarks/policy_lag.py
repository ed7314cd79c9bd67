"""Is the asynchronous trainer's slow learning the policy lag, or the collector processes?

    python benchmarks/policy_lag.py --seed 0 --out runs/lag_s0.csv              # lag 1, reweighted
    python benchmarks/policy_lag.py --seed 0 --set ppo.proximal=false --out runs/lag_np_s0.csv
    python benchmarks/policy_lag.py --seed 0 --lag 0 --out runs/lag0_s0.csv     # the control

Trains stage 1 of a preset like ``benchmarks/learning_speed.py`` (same probes, same CSV) with the
in-process synchronous collector, except that the collector's policy is a copy that lags the
learner by exactly one update: batch k + 1 is collected by the weights (and normalisers) the
learner had before update k, as if collection of the next batch had run beside the update. The
asynchronous collector lags by at most one update for part of each batch, so if this run learns as
fast as the synchronous trainer the lag is not what slows the asynchronous one; if it learns as
slowly, the lag is. ``ppo.proximal`` (default on) reweights the lagged batch to the learner's policy
as the asynchronous trainer does (:meth:`PPOTrainer._reweight_to_proximal`). ``--lag 0`` is the
control: the same copy and reweighting, with the copy given the learner's weights before each
collection, so the importance weights are 1 to float rounding; it should learn like the
synchronous trainer, or the reweighting path itself is at fault.
"""

from __future__ import annotations

import copy

from learning_speed import arg_parser, configure, run
from semloco.rl.ppo import PPOTrainer


class LaggedTrainer(PPOTrainer):
    """:class:`PPOTrainer` whose in-process collector acts with the learner's previous weights."""

    def __init__(self, *args, lag: int = 1, **kwargs):
        if lag not in (0, 1):
            raise ValueError(f"lag: 0 or 1 updates, got {lag}")
        self._acting, self.lag = None, lag
        super().__init__(*args, **kwargs)
        self.async_collection = True  # the update treats the batch as stale (reweighting, metrics)

    def _make_collector(self):
        learner = self.policy
        self._acting = copy.deepcopy(learner)
        self.policy = self._acting
        try:
            return super()._make_collector()
        finally:
            self.policy = learner

    def iteration(self):
        before = copy.deepcopy(self.policy.state_dict())  # the learner's weights before this update
        if self.lag == 0:
            self._acting.load_state_dict(before)
        metrics = super().iteration()
        if self.lag == 1:
            self._acting.load_state_dict(before)
        return metrics


def main():
    p = arg_parser(__doc__, steps=700_000)
    p.add_argument("--lag", type=int, default=1, choices=(0, 1), help="updates the acting policy lags")
    a = p.parse_args()
    cfg, task = configure(a)
    if cfg.workers != 1 or cfg.async_collection:
        raise SystemExit("policy_lag.py: the lag is made with the in-process collector; "
                         "--set workers / async_collection do not apply")
    run(LaggedTrainer(task, cfg.ppo, cfg.networks, lag=a.lag), task, cfg, a)


if __name__ == "__main__":
    main()
