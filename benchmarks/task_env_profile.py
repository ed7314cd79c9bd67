"""Where a task-env step spends its time: cProfile of the cpu preset's stage-1 env, every transform.

    python benchmarks/task_env_profile.py                 # N = 256, MuJoCo on one thread, 30 steps

Prints the CPU milliseconds per env step (all N envs) of MuJoCo's rollout, the env's own step and
observation, and each semloco function that takes ≥ 0.5 ms, by cumulative time (a function's
callees included), from a cProfile of ``--steps`` steps after 10 warm-up steps. cProfile adds its
own overhead to every Python call, so the parts sum to more than an unprofiled step.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
from dataclasses import replace

import torch

from _common import stepping_action
from semloco.rl.config import apply_overrides, preset
from semloco.rl.task import make_env


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--nthread", type=int, default=1, help="MuJoCo rollout threads")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    a = p.parse_args()
    if a.steps < 1:
        raise SystemExit("--steps must be >= 1")
    torch.set_num_threads(1)
    cfg = apply_overrides(preset(a.preset), a.overrides)
    task = cfg.stage_task(0)
    task = replace(task, env=replace(task.env, nthread=a.nthread))
    env = make_env(task)
    n = task.env.num_envs
    td = env.reset()
    for i in range(10):
        td["action"] = stepping_action(i, n)
        td = env.step_mdp(env.step(td))
    prof = cProfile.Profile()
    t = time.process_time()
    prof.enable()
    for i in range(a.steps):
        td["action"] = stepping_action(i, n)
        td = env.step_mdp(env.step(td))
    prof.disable()
    total = (time.process_time() - t) / a.steps * 1e3
    env.close()
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}
    rows = []
    for (path, line, name), (_, _, _, cum, _) in stats.items():
        ms = cum / a.steps * 1e3
        if ms < 0.5:
            continue
        if "semloco" in path:
            rows.append((ms, f"{path.split('semloco/')[-1]}:{line} {name}"))
        elif name == "rollout" and "mujoco" in path:
            rows.append((ms, "MuJoCo rollout"))
    print(f"preset {a.preset}, N = {n}, MuJoCo threads {a.nthread}: {total:.1f} CPU ms per step (profiled)")
    for ms, label in sorted(rows, reverse=True):
        print(f"{ms:7.2f} ms  {label}")


if __name__ == "__main__":
    main()
