"""A digest of the parameters after a few PPO iterations, to check that a change leaves training
bit-identical: run it at two commits and compare the lines.

    python benchmarks/training_digest.py                           # cpu preset, stage 1, N = 64, 6 iterations
    python benchmarks/training_digest.py --stage 1 --iterations 8 --set task.map_source=sensor
    python benchmarks/training_digest.py --rollout 60 --num-envs 256    # the env alone, a reset every step
    PYTHONPATH=/path/to/other/checkout python benchmarks/training_digest.py   # the other commit

Seeds torch's global generator (the policy's samples) like the training entry point does and prints
the sha256 of every policy and value parameter after ``--iterations`` iterations, with the number
of episodes that ended on the way (each ended episode is a partial reset of the env).
``--rollout S`` instead steps the task env (full output, random actions) for S steps, resetting the
envs that ended and two random others after every step, and prints one sha256 over every key of
every step's and every reset's output.
"""

from __future__ import annotations

import argparse
import hashlib

from dataclasses import replace

import torch

from _common import add_task_env_arguments
from semloco import robot
from semloco.rl.config import apply_overrides, preset
from semloco.rl.ppo import PPOTrainer
from semloco.rl.task import make_env


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_task_env_arguments(p)  # --nthread: for --rollout only (the trainer keeps the preset's)
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rollout", type=int, default=0, metavar="S", help="digest an env rollout of S steps instead")
    a = p.parse_args()
    if a.iterations < 1 or a.rollout < 0:
        raise SystemExit("--iterations must be >= 1 and --rollout >= 0")
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    cfg = apply_overrides(preset(a.preset), [f"num_envs={a.num_envs}"] + a.overrides)
    if a.rollout:
        return rollout_digest(cfg, a)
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


def rollout_digest(cfg, a) -> None:
    task = cfg.stage_task(a.stage)
    task = replace(task, slim_output=False, env=replace(task.env, nthread=a.nthread))
    n = a.num_envs
    env = make_env(task)
    g = torch.Generator().manual_seed(a.seed)
    digest = hashlib.sha256()

    def absorb(td):
        for key in sorted(td.keys(True, True), key=str):
            value = td.get(key)
            if isinstance(value, torch.Tensor):
                digest.update(str(key).encode())
                digest.update(value.contiguous().numpy().tobytes())

    td = env.reset()
    resets = 0
    for _ in range(a.rollout):
        td["action"] = 0.3 * torch.randn(n, robot.NUM_JOINTS, generator=g)
        out = env.step(td)
        absorb(out["next"])
        td = env.step_mdp(out)
        mask = td["done"].reshape(n).clone()
        mask[torch.randint(0, n, (2,), generator=g)] = True
        resets += int(mask.sum())
        td["_reset"] = mask[:, None]
        td = env.reset(td)
        absorb(td)
    env.close()
    print(f"preset {a.preset}, stage {cfg.stages[a.stage].name}, N = {n}, {a.rollout} steps, "
          f"{resets} env resets: {digest.hexdigest()[:16]}")


if __name__ == "__main__":
    main()
