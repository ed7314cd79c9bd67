"""What a partial reset costs in the task env, against one env step of the same run.

    python benchmarks/partial_reset.py                 # cpu preset, stage 1 chain, N = 256
    python benchmarks/partial_reset.py --stage 1       # stage 2: movable obstacles
    python benchmarks/partial_reset.py --rounds 20 --set num_envs=512

TorchRL's collector resets the envs that are done after every step in which any is, with one
``env.reset`` of the whole batch (its ``_reset`` mask naming them); every transform runs on that
reset, and the env keeps the other envs' last step. In training a few envs end at a time, so a
reset falls on a sizeable share of steps (the cpu-long run ended 3 to 12 episodes per
iteration of 24 steps). Prints the median CPU milliseconds (one torch thread, MuJoCo on
``--nthread`` threads) of one step, of a reset of m = 1 and 8 envs, and of a reset of all N, in
alternating rounds, each with its ratio to the step.
"""

from __future__ import annotations

import argparse
import time

import torch

from _common import add_task_env_arguments, machine, step_open_loop, stepping_action, task_from_arguments
from semloco.rl.task import make_env


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_task_env_arguments(p)
    p.add_argument("--rounds", type=int, default=12)
    a = p.parse_args()
    if a.rounds < 1:
        raise SystemExit("--rounds must be >= 1")
    torch.set_num_threads(1)
    cfg, task = task_from_arguments(a)
    n = task.env.num_envs
    env = make_env(task)
    td = step_open_loop(env, env.reset(), n, 10)
    sizes = [m for m in (1, 8) if m < n]
    times: dict[str, list[float]] = {"step": [], **{f"reset of {m}": [] for m in sizes}, f"reset of all {n}": []}
    g = torch.Generator().manual_seed(0)
    for r in range(a.rounds):
        td["action"] = stepping_action(10 + r, n)
        t = time.process_time()
        out = env.step(td)
        times["step"].append(time.process_time() - t)
        td = env.step_mdp(out)
        for m in sizes + [n]:
            mask = torch.zeros(n, 1, dtype=torch.bool)
            mask[torch.randperm(n, generator=g)[:m]] = True
            request = td.clone()
            request["_reset"] = mask
            t = time.process_time()
            td = env.reset(request)
            times[f"reset of {m}" if m < n else f"reset of all {n}"].append(time.process_time() - t)
    env.close()
    median = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    step = median(times["step"])
    print(f"machine: {machine()}")
    print(f"preset {a.preset}, stage {cfg.stages[a.stage].name} ({task.env.obstacle_mode}), N = {n}, MuJoCo threads {a.nthread}, "
          f"{a.rounds} rounds (CPU ms, median)")
    for name, xs in times.items():
        print(f"{name:<22} {median(xs) * 1e3:8.1f} ms {median(xs) / step:6.2f} × step")


if __name__ == "__main__":
    main()
