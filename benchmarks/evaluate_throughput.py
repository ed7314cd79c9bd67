"""Evaluation throughput: benchmark trials per second, beside the raw env step rate of the same batch.

    python benchmarks/evaluate_throughput.py                          # 500 trials at rho = 25, 250 envs
    python benchmarks/evaluate_throughput.py --trials 40 --num-envs 40 --policy stand

Runs the trials of one density exactly as ``python -m semloco.benchmark`` does (transform chain,
policy, footstep metrics, refilling envs as trials end), and, interleaved with it (one step in four,
off the evaluation's clock), steps a bare ``Go2Env`` of the same configuration and batch size
with the open-loop stepping action. The ratio of env steps per second (evaluation ÷ bare env,
idle envs of the last wave included) is the share of evaluation time spent in the env itself;
1 − ratio is the cost of the transforms (command, gait clock, maps, planner, observations), the
policy and the metrics. Trials per second depend on the policy: a trial lasts until
its robot finishes, fails or times out (50 s).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch
from _common import machine, stepping_action

from semloco.benchmark.policies import load_policy
from semloco.benchmark.protocol import Protocol, make_eval_env
from semloco.benchmark.runner import run_trials
from semloco.envs import Go2Env


class _InterleavedBareEnv:
    """``on_step`` hook: times each evaluation step (from one call to the next) and, every
    ``every`` calls, one step of a bare ``Go2Env`` of the same batch, outside the evaluation's
    clock, so that background load hits both alike."""

    def __init__(self, bare: Go2Env, every: int = 4):
        self.bare, self.every = bare, every
        self.td = bare.reset()
        self.calls = 0
        self.eval_s: list[float] = []
        self.bare_s: list[float] = []
        self._last: float | None = None

    def __call__(self, td) -> None:
        now = time.perf_counter()
        if self._last is not None:
            self.eval_s.append(now - self._last)
        if self.calls % self.every == 0:
            n = self.bare.num_envs
            t = time.perf_counter()
            self.td["action"] = stepping_action(len(self.bare_s), n)
            self.td = self.bare.step_mdp(self.bare.step(self.td))
            self.bare_s.append(time.perf_counter() - t)
        self.calls += 1
        self._last = time.perf_counter()


def measure(policy_spec: str, density: float, trials: int, num_envs: int, nthread: int, time_limit: float,
            obstacle_mode: str = Protocol.obstacle_mode) -> dict:
    protocol = Protocol(densities=(density,), trials=trials, time_limit_s=time_limit, obstacle_mode=obstacle_mode)
    policy = load_policy(policy_spec)
    n = min(num_envs, trials)
    env = make_eval_env(policy, protocol, density, n, nthread)
    bare = Go2Env(protocol.env_config(density, n, nthread))
    hook = _InterleavedBareEnv(bare)
    t = time.perf_counter()
    rec = run_trials(env, policy.module, protocol, torch.arange(trials), on_step=hook)
    total = time.perf_counter() - t
    env.close()
    bare.close()
    wall = total - sum(hook.bare_s)          # the evaluation's own time (reset included)
    steps = len(hook.eval_s)
    eval_rate = n * steps / sum(hook.eval_s)
    bare_rate = n * len(hook.bare_s) / sum(hook.bare_s)
    return {
        "policy": policy.name, "density": density, "trials": trials, "num_envs": n, "time_limit_s": time_limit,
        "wall_s": wall, "trials_per_s": trials / wall, "batched_steps": steps,
        "trial_steps": int(rec.policy_steps.sum()), "eval_env_steps_per_s": eval_rate,
        "bare_env_steps_per_s": bare_rate, "ratio": eval_rate / bare_rate,
        "busy_fraction": float(rec.policy_steps.sum()) / (n * steps),
        "paper_table_hours": 4 * 500 / (trials / wall) / 3600,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="blind-walk", help="stand, blind-walk or a checkpoint (default blind-walk)")
    p.add_argument("--density", type=float, default=25.0)
    p.add_argument("--trials", type=int, default=500)
    p.add_argument("--num-envs", type=int, default=250)
    p.add_argument("--time-limit", type=float, default=Protocol.time_limit_s)
    p.add_argument("--nthread", type=int, default=None, help="rollout threads (default: all cores)")
    p.add_argument("--json", type=str, default=None, help="also write the result to this file")
    p.add_argument("--obstacle-mode", default=Protocol.obstacle_mode, help="movable (default), rigid or virtual")
    a = p.parse_args()
    nthread = a.nthread if a.nthread is not None else (os.cpu_count() or 1)
    print(f"machine: {machine()}; rollout threads {nthread}")
    r = measure(a.policy, a.density, a.trials, a.num_envs, nthread, a.time_limit, a.obstacle_mode)
    print(f"{r['policy']}: {r['trials']} trials at rho = {r['density']:g} on {r['num_envs']} envs in {r['wall_s']:.1f} s")
    print(f"  trials/s             {r['trials_per_s']:10.2f}")
    print(f"  eval env steps/s     {r['eval_env_steps_per_s']:10.0f}   (busy {100 * r['busy_fraction']:.0f} % of env slots)")
    print(f"  bare env steps/s     {r['bare_env_steps_per_s']:10.0f}")
    print(f"  ratio eval / bare    {r['ratio']:10.2f}")
    print(f"  the paper's table (4 densities x 500 trials) for one policy at this rate: "
          f"{r['paper_table_hours']:.2f} h")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)


if __name__ == "__main__":
    main()
