"""Where a task-env step spends its time: cProfile of the cpu preset's env, every transform.

    python benchmarks/task_env_profile.py                 # stage 1, N = 256, MuJoCo on one thread, 30 steps
    python benchmarks/task_env_profile.py --stage 1       # stage 2 (movable obstacles)
    python benchmarks/task_env_profile.py --ops           # also the torch operations per step, by part
    python benchmarks/task_env_profile.py --training      # wall clock of each part inside the trainer's collection

Prints the CPU milliseconds per env step (all N envs) of MuJoCo's rollout, the env's own step and
observation, and each semloco function that takes ≥ 0.5 ms, by cumulative time (a function's
callees included), from a cProfile of ``--steps`` steps after 10 warm-up steps. cProfile adds its
own overhead to every Python call, so the parts sum to more than an unprofiled step.

``--ops`` then counts the torch (ATen) operations each part dispatches per env step: the base env's
step (resets inside it included) and observation, and each transform's hooks. Views and scalar reads
count too, though they launch no kernel. On tensors of a few hundred numbers an operation costs
about as much to dispatch as to run, so the count says where fusing kernels could save time.

``--training`` instead times each part, unprofiled, inside the collection of a real trainer (the
preset's trainer and task, MuJoCo and torch on the preset's threads; ``--nthread`` does not apply): the base env's step and resets, each
transform's step and reset hooks, the rest of TorchRL's env step, the policy, and the collector's
own work. Wall-clock ms per env step, median over ``--batches`` training iterations after one
warm-up; the parts sum to the collection.
"""

from __future__ import annotations

import argparse
import cProfile
import collections
import pstats
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torchrl.envs import Transform

from _common import (add_task_env_arguments, step_open_loop, stepping_action, task_from_arguments, time_forward,
                     time_method)
from semloco.rl.task import make_env


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_task_env_arguments(p)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--ops", action="store_true", help="also count the torch operations per step, by part")
    p.add_argument("--training", action="store_true", help="time each part inside a trainer's collection instead")
    p.add_argument("--batches", type=int, default=5, help="--training: iterations timed after one warm-up")
    a = p.parse_args()
    if a.steps < 1 or a.batches < 1:
        raise SystemExit("--steps and --batches must be >= 1")
    torch.set_num_threads(1)
    cfg, task = task_from_arguments(a)
    if a.training:
        return print_training_parts(cfg, a)
    env = make_env(task)
    n = task.env.num_envs
    td = step_open_loop(env, env.reset(), n, 10)
    prof = cProfile.Profile()
    t = time.process_time()
    prof.enable()
    td = step_open_loop(env, td, n, a.steps)
    prof.disable()
    total = (time.process_time() - t) / a.steps * 1e3
    ops = count_operations(env, td, a.steps) if a.ops else None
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
    print(f"preset {a.preset}, stage {cfg.stages[a.stage].name} ({task.env.obstacle_mode}), N = {n}, "
          f"MuJoCo threads {a.nthread}: {total:.1f} CPU ms per step (profiled)")
    for ms, label in sorted(rows, reverse=True):
        print(f"{ms:7.2f} ms  {label}")
    if ops is not None:
        parts, sizes = ops
        print(f"\ntorch operations per env step ({sum(parts.values()):.0f} in all), by part:")
        for label, count in sorted(parts.items(), key=lambda kv: -kv[1]):
            print(f"{count:7.0f}  {label}")
        print("\nby their largest input: operations per step, ms per step inside them (wall clock, the "
              "count's own overhead of a few µs per operation included)")
        for label, count, ms in sizes:
            print(f"{count:7.0f} {ms:7.2f} ms  {label}")


SIZE_BINS = (1024, 16384, 262144)
"""Bins of an operation's largest input (elements): ≤ 1 k, ≤ 16 k, ≤ 256 k, more."""


class _OperationCounter(TorchDispatchMode):
    """Counts every ATen operation under the part named by ``self.part``, and by the size of its
    largest tensor input, with the wall-clock seconds spent inside the operations of each size."""

    def __init__(self):
        super().__init__()
        self.part = "env (TorchRL's step and step_mdp)"
        self.counts = collections.Counter()
        self.by_size = collections.Counter()
        self.seconds_by_size = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[self.part] += 1
        size = max((a.numel() for a in args if isinstance(a, torch.Tensor)), default=0)
        size_bin = sum(size > b for b in SIZE_BINS)
        t = time.perf_counter()
        out = func(*args, **(kwargs or {}))
        self.seconds_by_size[size_bin] += time.perf_counter() - t
        self.by_size[size_bin] += 1
        return out


def _attribute(counter: _OperationCounter, obj, method: str, part: str) -> None:
    inner = getattr(obj, method)

    def counted(*args, **kwargs):
        outer, counter.part = counter.part, part
        try:
            return inner(*args, **kwargs)
        finally:
            counter.part = outer
    setattr(obj, method, counted)  # on this instance only: the benchmark's own env


def count_operations(env, td, steps: int) -> tuple[dict[str, float], list[tuple[str, float, float]]]:
    """ATen operations per env step of ``env`` (a task env), by the part that dispatched them, and
    by size: ``(label, operations per step, ms per step inside them)`` per bin of :data:`SIZE_BINS`."""
    counter = _OperationCounter()
    base = env.base_env
    _attribute(counter, base, "_step", "base env: step (physics call, state)")
    _attribute(counter, base, "_observe", "base env: observation")
    _attribute(counter, base, "_reset", "base env: resets")
    for i, t in enumerate(env.transform):
        for hook in ("_step", "_call", "_reset"):
            if getattr(type(t), hook) is not getattr(Transform, hook):  # its own or a parent's override
                _attribute(counter, t, hook, f"transform {i}: {type(t).__name__}")
    n = env.batch_size[0]
    actions = [stepping_action(i, n) for i in range(steps)]  # made outside the count
    with counter:
        for action in actions:
            td["action"] = action
            td = env.step_mdp(env.step(td))
    labels = [f"<= {b // 1024} k elements" for b in SIZE_BINS] + [f"> {SIZE_BINS[-1] // 1024} k elements"]
    sizes = [(label, counter.by_size[i] / steps, 1e3 * counter.seconds_by_size[i] / steps)
             for i, label in enumerate(labels)]
    return {part: count / steps for part, count in counter.counts.items()}, sizes



def print_training_parts(cfg, a) -> None:
    """Wall-clock ms per env step of each part of a real trainer's collection (``--training``)."""
    from semloco.rl.ppo import PPOTrainer

    task = cfg.stage_task(a.stage)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    trainer = PPOTrainer(task, cfg.ppo, cfg.networks)
    if trainer.env is None:
        raise SystemExit("--training needs the in-process collector (workers = 1)")
    env, seconds = trainer.env, {}
    time_method(env, "step_and_maybe_reset", seconds, "env")
    time_method(env.base_env, "_step", seconds, "base env: step")
    time_method(env.base_env, "_reset", seconds, "base env: resets")
    for i, t in enumerate(env.transform):
        time_method(t, "_step", seconds, f"transform {i}: {type(t).__name__}, step")
        time_method(t, "_reset", seconds, f"transform {i}: {type(t).__name__}, resets")
    time_forward(trainer.collector.policy, seconds, "policy")  # the module the collector runs
    rows = []
    steps = cfg.ppo.steps_per_env
    for i in range(a.batches + 1):
        seconds.clear()
        m = trainer.iteration()
        if i == 0:
            continue
        row = {k: v / steps * 1e3 for k, v in seconds.items()}
        inner = sum(v for k, v in row.items() if k.startswith(("base env", "transform")))
        row["TorchRL's env step and resets (the rest)"] = row.pop("env") - inner
        row["collector (the rest)"] = m["collect_s"] / steps * 1e3 - row["TorchRL's env step and resets (the rest)"] \
            - inner - row["policy"]
        rows.append(row)
    trainer.close()
    keys_ = list(dict.fromkeys(k for row in rows for k in row))  # a reset may first come in a later iteration
    med = {k: sorted(r.get(k, 0.0) for r in rows)[len(rows) // 2] for k in keys_}
    print(f"preset {a.preset}, stage {cfg.stages[a.stage].name}, N = {task.env.num_envs}, MuJoCo threads "
          f"{task.env.nthread}: wall-clock ms per env step inside the trainer's collection (median of "
          f"{a.batches} iterations; collection {sum(med.values()):.1f} ms per step)")
    for k in keys_:
        print(f"{med[k]:7.2f} ms  {k}")
    transforms = sum(v for k, v in med.items() if k.startswith("transform"))
    print(f"{transforms:7.2f} ms  all transforms")


if __name__ == "__main__":
    main()
