"""Which policy collected each step of an asynchronous batch.

    python benchmarks/async_staleness.py                  # cpu preset, stage 1, one collector process

Trains a few iterations with ``--workers 1 --async`` (TorchRL's ``MultiAsyncCollector``), keeps a
snapshot of the learner's policy after every update, and replays the log-probabilities stored with
each collected batch under the last three snapshots. Prints, for each of the batch's T steps, the
snapshot that reproduces them best (0 = the oldest of the three, 2 = the learner's policy when the
batch arrives) and the largest remaining difference, then the iteration's ``staleness_kl``: the
steps before the switch came from the policy one update behind the learner's.
"""

from __future__ import annotations

import argparse
import copy

import torch

from semloco.rl.config import apply_overrides, preset
from semloco.rl.ppo import PPOTrainer


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--envs", type=int, default=16, help="envs of each batch replayed")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    a = p.parse_args()
    if a.iterations < 2 or a.envs < 1:
        raise SystemExit("--iterations must be >= 2 and --envs >= 1")
    cfg = apply_overrides(preset(a.preset), a.overrides)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    trainer = PPOTrainer(cfg.stage_task(0), cfg.ppo, cfg.networks, workers=1, async_collection=True)
    key = trainer.loss.tensor_keys.sample_log_prob
    replay = copy.deepcopy(trainer.policy)
    snapshots = [copy.deepcopy(trainer.policy.state_dict())]
    batches = trainer._iterator

    class Replayed:
        def __next__(self):
            data = next(batches)
            part = data[: a.envs]
            errors = []
            for state in snapshots[-3:]:
                replay.load_state_dict(state)
                with torch.no_grad():
                    lp = replay.get_dist(part.select(*trainer.actor_net.in_keys).clone()).log_prob(part["action"])
                errors.append((lp - part[key]).abs().amax(0))  # [T]: worst env of each step
            errors = torch.stack(errors)
            best = errors.argmin(0).tolist()
            print(f"batch {len(snapshots)}: best snapshot per step {''.join(map(str, best))}, "
                  f"largest remaining |Δ log p| {float(errors.amin(0).max()):.3f}", flush=True)
            return data

    trainer._iterator = Replayed()
    try:
        for _ in range(a.iterations):
            m = trainer.iteration()
            snapshots.append(copy.deepcopy(trainer.policy.state_dict()))
            print(f"  learner waited {m['collect_s']:.2f} s, update {m['update_s']:.2f} s, "
                  f"staleness KL {m.get('staleness_kl', 0.0):.4f}, approx KL {m['approx_kl']:.4f}", flush=True)
    finally:
        trainer.close()


if __name__ == "__main__":
    main()
