"""Roll the env out and print its throughput: ``python -m semloco.envs [--num-envs 256] [--steps 200]``."""

from __future__ import annotations

import time

import torch
from tqdm import tqdm

from semloco import keys
from semloco.cli import Parser, check_int, input_errors
from semloco.envs import EnvConfig, Go2Env
from semloco.envs.config import OBSTACLE_MODES


def main(argv=None):
    p = Parser(prog="python -m semloco.envs", description=__doc__)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--mode", default="movable", choices=list(OBSTACLE_MODES))
    p.add_argument("--density", type=float, default=15.0)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    with input_errors(p):
        check_int("--steps", a.steps, 1)
        config = EnvConfig(num_envs=a.num_envs, obstacle_mode=a.mode, density=a.density, seed=a.seed)
    env = Go2Env(config)
    td = env.reset()
    t0 = time.perf_counter()
    falls = 0
    for _ in tqdm(range(a.steps), desc="rollout", unit="step"):
        td["action"] = 0.3 * torch.randn(a.num_envs, 12)
        td = env.step(td)
        falls += int(td["next", "terminated"].sum())
        td = env.step_mdp(td)
        done = td["done"].squeeze(-1)
        if done.any():
            td = env.reset(td.set("_reset", done[:, None]))
    dt = time.perf_counter() - t0
    print(f"{a.num_envs} envs × {a.steps} steps ({a.mode}, {a.density:g} obstacles/m², "
          f"K = {env.num_obstacles}): {a.num_envs * a.steps / dt:,.0f} policy-steps/s "
          f"({a.num_envs * a.steps * 4 / dt:,.0f} physics steps/s), {falls} falls under random actions; "
          f"mean base height {float(td[keys.BASE_POS][:, 2].mean()):.3f} m")
    env.close()


if __name__ == "__main__":
    main()
