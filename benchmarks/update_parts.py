"""The PPO update's parts on one collected batch, for each critic fraction, and the actor's loss
against its network alone.

    python benchmarks/update_parts.py                          # critic fractions 1, 0.5, 0.25
    python benchmarks/update_parts.py --fractions 1 --set ppo.critic_beside_actor=false

For each ``ppo.critic_fraction`` given, builds the cpu preset's trainer (stage 1, N = 256, one
torch thread, the same seed, so every trainer collects the same first batch), computes that
batch's advantages, and runs ``PPOTrainer._update`` on it ``--reps`` times (a fresh copy of the
batch each time, made outside the timing). Prints the median update's wall clock and its
``Stopwatch`` parts: the minibatch copies, the actor's loss (the learner's thread), its backward
pass, the wait for the critic's thread and the optimiser step; what the parts leave out is the
loop's own work (the critic's submission, the logged statistics).

Then, on one minibatch of that batch, the actor's TorchRL loss with its backward pass against the
actor network's own forward + backward on the same rows (thread CPU ms, median of ``--reps``
interleaved calls): what TorchRL's loss adds to the network.
"""

from __future__ import annotations

import argparse
import time

import torch

from _common import LEARNER_CRITIC, interleaved_thread_ms, load_average, machine
from semloco.rl.ppo import PPOTrainer, Stopwatch
from semloco.rl.train import build_config

PARTS = ("minibatch", "loss", "backward", "critic_wait", "critic", "optimizer")


def collected_batch(trainer: PPOTrainer):
    """The trainer's next batch with its advantages, flat, as ``_update`` takes it."""
    data = next(trainer._iterator).copy()
    data["next", "reward"] = data["next", "reward"] * trainer.ppo.reward_scale
    trainer._advantage(data)
    return data.reshape(-1)


def update_parts(trainer: PPOTrainer, flat, reps: int) -> tuple[float, dict[str, float]]:
    """The median of ``reps`` updates: its wall clock and its parts' seconds."""
    runs = []
    for _ in range(reps):
        batch, watch = flat.clone(), Stopwatch()
        t = time.perf_counter()
        trainer._update(batch, watch)
        runs.append((time.perf_counter() - t, dict(watch.seconds)))
    runs.sort(key=lambda run: run[0])
    return runs[len(runs) // 2]


def loss_against_network(trainer: PPOTrainer, flat, reps: int) -> tuple[float, float]:
    """Thread CPU ms of the actor's loss + backward and of the network's own pass, one minibatch."""
    mb = flat.shape[0] // trainer.ppo.minibatches
    rows = torch.randperm(flat.shape[0], generator=torch.Generator().manual_seed(0))[:mb]
    batch = flat.select(*trainer._loss_keys, strict=False).apply(lambda x: x.index_select(0, rows),
                                                                 batch_size=[mb])
    loss = trainer._make_loss(critic=False)
    net = trainer.actor_net
    inputs = [batch.get(key) for key in net.in_keys]

    def loss_pass():
        trainer.optimizer.zero_grad(set_to_none=True)
        out = loss(batch)
        (out["loss_objective"] + out["loss_entropy"] + out["loss_estimator"]).backward()

    def network_pass():
        trainer.optimizer.zero_grad(set_to_none=True)
        loc, v_hat, _ = net.forward_with_features(*inputs)
        (loc.square().sum() + v_hat.square().sum()).backward()
    for call in (loss_pass, network_pass):
        call()
    ms = interleaved_thread_ms({"loss": loss_pass, "network": network_pass}, reps)
    return ms["loss"], ms["network"]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fractions", type=float, nargs="+", default=[1.0, 0.5, 0.25],
                   help="ppo.critic_fraction of each trainer")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    a = p.parse_args()
    if a.reps < 1:
        p.error("--reps must be >= 1")
    if any(not 0 < f <= 1 for f in a.fractions):
        p.error("--fractions must lie in (0, 1]")
    torch.set_num_threads(1)
    print(f"machine: {machine()}; load average {load_average()}")
    if a.overrides:
        print("overrides: " + " ".join(a.overrides))
    print(f"{'fraction':>8} {'update s':>9} " + " ".join(f"{part:>11}" for part in PARTS) + f" {'unlisted':>9}")
    last = None
    for fraction in a.fractions:
        cfg = build_config("cpu", [LEARNER_CRITIC, f"ppo.critic_fraction={fraction}", *a.overrides], None, 0)
        trainer = PPOTrainer(cfg.stage_task(0), cfg.ppo, cfg.networks)
        try:
            flat = collected_batch(trainer)
            total, parts = update_parts(trainer, flat, a.reps)
            print(f"{fraction:>8.2f} {total:>9.3f} " + " ".join(f"{parts.get(part, 0.0):>11.3f}" for part in PARTS)
                  + f" {total - sum(parts.values()):>9.3f}")
            if fraction == a.fractions[-1]:
                last = loss_against_network(trainer, flat, 3 * a.reps)
        finally:
            trainer.close()
    loss_ms, network_ms = last
    print(f"one minibatch: the actor's TorchRL loss + backward {loss_ms:.2f} ms, the actor network's own "
          f"forward + backward {network_ms:.2f} ms ({loss_ms / network_ms:.2f}×; thread CPU, median of "
          f"{3 * a.reps})")


if __name__ == "__main__":
    main()
