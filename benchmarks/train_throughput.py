"""Training throughput: collected policy-steps/s and PPO update time, beside the bare env.

    python benchmarks/train_throughput.py [--num-envs 256] [--preset cpu] [--iterations 4]

Prints, measured in this run on the same machine:

* bare ``Go2Env`` steps/s (zero-action stepping of the same env config, no transforms);
* the full task env (all transforms) stepped by hand with a zero policy;
* the TorchRL collector with the real policy network (what training collects);
* one PPO update (epochs × minibatches) of a batch;

and the ratios of each to the bare env, so the cost of every layer shows.
"""

from __future__ import annotations

import argparse
import time

import torch

from _common import machine, stepping_action
from semloco.envs import Go2Env
from semloco.rl.config import apply_overrides, preset
from semloco.rl.ppo import PPOTrainer
from semloco.rl.task import make_env


def rate(fn, steps: int, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    return n * steps / (time.perf_counter() - t)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--stage", type=int, default=0, help="0: virtual obstacles, 1: movable (stage 2)")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    a = p.parse_args()
    cfg = apply_overrides(preset(a.preset), [f"num_envs={a.num_envs}"] + a.overrides)
    task = cfg.stage_task(a.stage)
    n = a.num_envs
    print(f"machine: {machine()}")
    print(f"preset {a.preset}, stage {cfg.stages[a.stage].name}, N = {n}, density {task.env.density}, "
          f"K = {task.env.num_obstacles}, networks {cfg.networks.actor_hidden}")

    bare = Go2Env(task.env)
    td = bare.reset()
    k = {"i": 0}

    def bare_step():
        nonlocal td
        td["action"] = stepping_action(k["i"], n)
        k["i"] += 1
        td = bare.step_mdp(bare.step(td))

    r_bare = rate(bare_step, a.steps, n)
    bare.close()

    env = make_env(task)
    etd = env.reset()

    def task_step():
        nonlocal etd
        etd["action"] = stepping_action(k["i"], n)
        k["i"] += 1
        etd = env.step_mdp(env.step(etd))

    r_task = rate(task_step, a.steps, n)
    env.close()

    trainer = PPOTrainer(task, cfg.ppo, cfg.networks)
    collect, update = [], []
    for _ in range(a.iterations):
        m = trainer.iteration()
        collect.append(m["collect_steps_per_s"])
        update.append(m["update_s"])
    trainer.close()
    r_collect = sorted(collect)[len(collect) // 2]
    t_update = sorted(update)[len(update) // 2]
    batch = n * cfg.ppo.steps_per_env
    r_train = batch / (batch / r_collect + t_update)
    print(f"{'layer':<34} {'steps/s':>10} {'÷ bare env':>10}")
    print(f"{'bare Go2Env':<34} {r_bare:>10.0f} {1.0:>10.2f}")
    print(f"{'task env (all transforms)':<34} {r_task:>10.0f} {r_task / r_bare:>10.2f}")
    print(f"{'collector + policy network':<34} {r_collect:>10.0f} {r_collect / r_bare:>10.2f}")
    print(f"{'training (collect + update)':<34} {r_train:>10.0f} {r_train / r_bare:>10.2f}")
    print(f"PPO update of {batch} steps ({cfg.ppo.epochs} epochs × {cfg.ppo.minibatches} minibatches): "
          f"{t_update:.2f} s")


if __name__ == "__main__":
    main()
