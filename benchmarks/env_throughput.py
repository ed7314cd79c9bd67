"""Env policy-steps/s beside raw ``mujoco.rollout`` of the same per-env models, same run.

    python benchmarks/env_throughput.py                 # N ∈ {64, 256, 1024}, virtual/rigid, ρ ∈ {10, 25}
    python benchmarks/env_throughput.py --num-envs 256 --modes rigid --densities 25

The ratio env ÷ raw is the share of a step spent in physics: 1 − ratio is the cost of reading the
state back, building the TensorDict, recycling obstacles and the TorchRL step machinery.
The robot performs an open-loop trot in place, so contacts come and go as in training.
"""

from __future__ import annotations

import argparse
import json

import torch

from _common import interleaved, machine, stepping_action
from semloco.envs import EnvConfig, Go2Env


def measure(num_envs: int, mode: str, density: float, nthread: int, rounds: int, steps: int) -> dict:
    env = Go2Env(EnvConfig(num_envs=num_envs, obstacle_mode=mode, density=density, nthread=nthread, seed=0))
    td = env.reset()
    counter = {"k": 0}

    def env_step():
        nonlocal td
        td["action"] = stepping_action(counter["k"], num_envs)
        counter["k"] += 1
        td = env.step_mdp(env.step(td))

    target = env._joint_target.copy()

    def raw_step():
        env.sim.step(target)

    for _ in range(10):
        env_step()
    t_env, t_raw = interleaved(env_step, raw_step, rounds, steps)
    env.close()
    return {"num_envs": num_envs, "mode": mode, "density": density, "obstacles": env.num_obstacles,
            "env_steps_per_s": num_envs / t_env, "raw_steps_per_s": num_envs / t_raw, "ratio": t_raw / t_env}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--modes", nargs="+", default=["virtual", "rigid"])
    p.add_argument("--densities", type=float, nargs="+", default=[10.0, 25.0])
    p.add_argument("--nthread", type=int, default=None, help="rollout threads (default: all cores)")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--json", type=str, default=None, help="also write the rows to this file")
    a = p.parse_args()
    nthread = a.nthread if a.nthread is not None else (torch.get_num_threads() or 1)
    print(f"machine: {machine()}; rollout threads {nthread}")
    print(f"{'N':>6} {'mode':>8} {'rho':>5} {'K':>4} {'env steps/s':>12} {'raw steps/s':>12} {'ratio':>6}")
    rows = []
    for n in a.num_envs:
        for mode in a.modes:
            for rho in a.densities:
                r = measure(n, mode, rho, nthread, a.rounds, a.steps)
                rows.append(r)
                print(f"{n:>6} {mode:>8} {rho:>5.0f} {r['obstacles']:>4} {r['env_steps_per_s']:>12.0f} "
                      f"{r['raw_steps_per_s']:>12.0f} {r['ratio']:>6.2f}", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"machine": machine(), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
