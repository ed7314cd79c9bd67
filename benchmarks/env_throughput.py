"""Env policy-steps/s beside raw ``mujoco.rollout`` of the same per-env models, same run.

    python benchmarks/env_throughput.py                 # N ∈ {64, 256, 1024}, virtual/rigid/movable, ρ ∈ {10, 25}
    python benchmarks/env_throughput.py --num-envs 256 --modes rigid movable --densities 25

The ratio env ÷ raw is the share of a step spent in physics: 1 − ratio is the cost of reading the
state back, building the TensorDict, recycling obstacles and the TorchRL step machinery.
The robots walk forward at 0.4 m/s with the scripted blind walk (its open-loop joint targets are
tabulated before timing), so feet strike obstacles and the layouts recycle as in training;
``--in-place`` trots in place instead.

Movable rows (``P`` free bodies per env) also give ``÷ rigid``: the movable env's policy-steps/s
over those of the rigid (static) env of the same N and ρ, both walking the same scripted gait from
the same start, timed in alternating blocks after ``--warmup`` steps (by then the robots walk
through the clutter and push it about): the cost of obstacles that can be pushed. ``held`` is the
mean number of free bodies an env held while timed.
"""

from __future__ import annotations

import argparse
import json
import os

import torch

from _common import interleaved, machine, stepping_action
from semloco import keys
from semloco.envs import EnvConfig, Go2Env


def walk_table(steps: int, num_envs: int) -> torch.Tensor:
    """Scripted-walk actions for steps 0..steps-1 (the walk is open loop in the step count)."""
    from tensordict import TensorDict

    from semloco.scripted import ScriptedWalk

    walk = ScriptedWalk()
    rows = [walk(TensorDict({keys.STEP_COUNT: torch.full((1, 1), k)}, [1]))["action"][0] for k in range(steps)]
    return torch.stack(rows).float()[:, None, :].expand(-1, num_envs, -1)


def walker(env: Go2Env, table: torch.Tensor | None, total: int):
    """A step function walking ``env`` with the tabulated gait (or trotting in place)."""
    td = env.reset()
    counter = {"k": 0}

    def step():
        nonlocal td
        k = counter["k"]
        td["action"] = stepping_action(k, env.num_envs) if table is None else table[min(k, total)]
        counter["k"] += 1
        td = env.step_mdp(env.step(td))

    return step


def versus_rigid(num_envs: int, density: float, nthread: int, rounds: int, steps: int, warmup: int,
                 in_place: bool = False) -> tuple[float, float, float]:
    """(movable steps/s, rigid steps/s, mean free bodies held) of two envs timed in alternation."""
    envs = [Go2Env(EnvConfig(num_envs=num_envs, obstacle_mode=mode, density=density, nthread=nthread, seed=0,
                             init_yaw_range=0.0, init_joint_noise=0.0)) for mode in ("movable", "rigid")]
    total = warmup + 2 * rounds * steps
    table = None if in_place else walk_table(total + 1, num_envs)
    mov, rig = (walker(e, table, total) for e in envs)
    held = []

    def mov_step():
        mov()
        held.append(float(envs[0].free_bodies().sum(1).float().mean()))

    for _ in range(warmup):
        mov()
        rig()
    t_mov, t_rig = interleaved(mov_step, rig, rounds, steps)
    for e in envs:
        e.close()
    return num_envs / t_mov, num_envs / t_rig, sum(held) / len(held)


def measure(num_envs: int, mode: str, density: float, nthread: int, rounds: int, steps: int,
            in_place: bool = False) -> dict:
    env = Go2Env(EnvConfig(num_envs=num_envs, obstacle_mode=mode, density=density, nthread=nthread, seed=0,
                           init_yaw_range=0.0, init_joint_noise=0.0))
    td = env.reset()
    counter = {"k": 0}
    total = 10 + 2 * rounds * steps
    table = None if in_place else walk_table(total + 1, num_envs)

    def env_step():
        nonlocal td
        k = counter["k"]
        td["action"] = stepping_action(k, num_envs) if table is None else table[min(k, total)]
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
            "dynamic_slots": env.num_dynamic, "held": float(env.free_bodies().sum(1).float().mean()),
            "env_steps_per_s": num_envs / t_env, "raw_steps_per_s": num_envs / t_raw, "ratio": t_raw / t_env}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--modes", nargs="+", default=["virtual", "rigid", "movable"])
    p.add_argument("--densities", type=float, nargs="+", default=[10.0, 25.0])
    p.add_argument("--nthread", type=int, default=None, help="rollout threads (default: all cores)")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--json", type=str, default=None, help="also write the rows to this file")
    p.add_argument("--warmup", type=int, default=100, help="steps walked before the movable-vs-rigid timing")
    p.add_argument("--in-place", action="store_true", help="trot in place instead of walking forward")
    a = p.parse_args()
    nthread = a.nthread if a.nthread is not None else (os.cpu_count() or 1)
    print(f"machine: {machine()}; rollout threads {nthread}")
    print(f"{'N':>6} {'mode':>8} {'rho':>5} {'K':>4} {'P':>3} {'env steps/s':>12} {'raw steps/s':>12} {'ratio':>6}")
    rows = []
    for n in a.num_envs:
        for mode in a.modes:
            for rho in a.densities:
                r = measure(n, mode, rho, nthread, a.rounds, a.steps, a.in_place)
                rows.append(r)
                print(f"{n:>6} {mode:>8} {rho:>5.0f} {r['obstacles']:>4} {r['dynamic_slots']:>3} "
                      f"{r['env_steps_per_s']:>12.0f} {r['raw_steps_per_s']:>12.0f} {r['ratio']:>6.2f}", flush=True)
    if "movable" in a.modes:
        print(f"\nmovable vs rigid, both walking, timed in alternation after {a.warmup} steps")
        print(f"{'N':>6} {'rho':>5} {'P':>3} {'movable /s':>11} {'rigid /s':>9} {'÷ rigid':>8} {'held':>5}")
        for n in a.num_envs:
            for rho in a.densities:
                mv, rg, held = versus_rigid(n, rho, nthread, a.rounds, a.steps, a.warmup, a.in_place)
                p_ = EnvConfig(obstacle_mode="movable", density=rho).num_dynamic
                rows.append({"num_envs": n, "density": rho, "dynamic_slots": p_, "movable_steps_per_s": mv,
                             "rigid_steps_per_s": rg, "vs_rigid": mv / rg, "held": held})
                print(f"{n:>6} {rho:>5.0f} {p_:>3} {mv:>11.0f} {rg:>9.0f} {mv / rg:>8.2f} {held:>5.1f}", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"machine": machine(), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
