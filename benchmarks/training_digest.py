"""A digest of the parameters after a few PPO iterations, to check that a change leaves training
bit-identical: run it at two commits and compare the lines.

    python benchmarks/training_digest.py                           # cpu preset, stage 1, N = 64, 6 iterations
    python benchmarks/training_digest.py --stage 1 --iterations 8 --set task.map_source=sensor
    PYTHONPATH=/path/to/other/checkout python benchmarks/training_digest.py   # the other commit

Seeds torch's global generator (the policy's samples) like the training entry point does and prints
the sha256 of every policy and value parameter after ``--iterations`` iterations, with the number
of episodes that ended on the way (each ended episode is a partial reset of the env).
"""

from __future__ import annotations

import argparse
import hashlib

import torch

from semloco.rl.config import apply_overrides, preset
from semloco.rl.ppo import PPOTrainer


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--stage", type=int, default=0)
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    a = p.parse_args()
    if a.iterations < 1:
        raise SystemExit("--iterations must be >= 1")
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    cfg = apply_overrides(preset(a.preset), [f"num_envs={a.num_envs}"] + a.overrides)
    trainer = PPOTrainer(cfg.stage_task(a.stage), cfg.ppo, cfg.networks)
    episodes = 0.0
    for _ in range(a.iterations):
        episodes += trainer.iteration().get("episodes", 0.0)
    trainer.close()
    digest = hashlib.sha256()
    for module in (trainer.policy, trainer.value):
        for name, tensor in sorted(module.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    print(f"preset {a.preset}, stage {cfg.stages[a.stage].name}, N = {a.num_envs}, {a.iterations} iterations, "
          f"{episodes:.0f} episodes ended: {digest.hexdigest()[:16]}")


if __name__ == "__main__":
    main()
