"""Can one half of the envs' physics run beside the other half's transforms? (issue 13)

    python benchmarks/physics_overlap.py                 # cpu preset, stage 1, N = 256 in two halves
    python benchmarks/physics_overlap.py --steps 40 --rounds 7
    python benchmarks/physics_overlap.py --check         # the split step gives env.step's tensordicts

In the trainer's collection the transforms and the policy run in the main thread while MuJoCo's
second core waits, and MuJoCo's rollout waits for them in turn. A pipelined collector would step
two task envs of N/2 in turn: a worker thread runs one half's base-env step (MuJoCo's rollout on one
thread, which releases the GIL, and the env's own Python around it) while the main thread runs the
other half's transforms. This times three schedules of the same work, wall-clock ms per step of all
N envs, median of ``--rounds`` rounds that alternate the schedules, each round ``--steps`` steps:

* ``one env``: one task env of N with MuJoCo on two threads, base step then transforms (the
  collection as it is);
* ``halves in turn``: two task envs of N/2, MuJoCo on one thread each, one after the other;
* ``halves pipelined``: the same two, each half's base step in the worker thread beside the other
  half's transforms.

The actions are an open-loop trot (no policy: in a pipeline the policy's pass would join the
transforms' side), and envs whose episodes end are not reset, so only the timing means anything.
"""

from __future__ import annotations

import argparse
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import torch

from _common import add_task_env_arguments, load_average, machine, stepping_action, task_from_arguments
from semloco.rl.task import make_env


def base_step(env, td):
    """The base env's part of ``env.step(td)`` (TorchRL's ``TransformedEnv._step`` up to the transforms)."""
    td_in = env.transform.inv(td)
    nxt = env.base_env._step(td_in)
    env.base_env._complete_done(env.base_env.full_done_spec, nxt)
    return td_in, nxt


def finish_step(env, td_in, nxt, step: int):
    """The transforms' part of the step, then the next root tensordict with the next action."""
    nxt = env.transform._step(td_in, nxt)
    td_in.set("next", nxt)
    root = env.step_mdp(td_in)
    root["action"] = stepping_action(step, env.batch_size[0])
    return root


def one_env(env, td, start: int, steps: int):
    for i in range(start, start + steps):
        td = finish_step(env, *base_step(env, td), i + 1)
    return td


def halves_in_turn(envs, tds, start: int, steps: int):
    for i in range(start, start + steps):
        tds = [finish_step(env, *base_step(env, td), i + 1) for env, td in zip(envs, tds)]
    return tds


def halves_pipelined(envs, tds, start: int, steps: int, pool: ThreadPoolExecutor):
    """``steps`` steps of each half, as many as :func:`halves_in_turn` takes: B's physics runs half a
    step ahead of its transforms, so the first one runs alone (the pipeline's fill)."""
    (a, b), (td_a, td_b) = envs, tds
    pending_b = base_step(b, td_b)
    for i in range(start, start + steps):
        last = i == start + steps - 1
        physics_a = pool.submit(base_step, a, td_a)
        td_b = finish_step(b, *pending_b, i + 1)
        done_a = physics_a.result()
        physics_b = None if last else pool.submit(base_step, b, td_b)
        td_a = finish_step(a, *done_a, i + 1)
        if physics_b is not None:
            pending_b = physics_b.result()
    return [td_a, td_b]


def check_split_step(task, n: int = 8, steps: int = 12) -> None:
    """:func:`base_step` then :func:`finish_step` against ``env.step``: two envs of the same task and
    seed, the same actions, every entry equal at every step (raises otherwise)."""
    whole, split = (make_env(replace(task, env=replace(task.env, num_envs=n))) for _ in range(2))
    td_whole, td_split = whole.reset(), split.reset()
    for i in range(steps):
        td_whole["action"] = td_split["action"] = stepping_action(i, n)
        td_whole = whole.step_mdp(whole.step(td_whole))
        td_split = finish_step(split, *base_step(split, td_split), i + 1)
        keys = set(td_whole.keys(True, True)) - {"action"}
        if keys != set(td_split.keys(True, True)) - {"action"}:
            raise SystemExit(f"step {i}: the split step's keys differ from env.step's")
        differ = sorted(str(k) for k in keys if not torch.equal(td_whole[k], td_split[k]))
        if differ:
            raise SystemExit(f"step {i}: the split step differs from env.step in {differ}")
    for env in (whole, split):
        env.close()
    print(f"the split step equals env.step in every entry, {steps} steps of {n} envs")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_task_env_arguments(p)
    p.add_argument("--num-envs", type=int, default=256, help="N (even): the halves hold N/2 each")
    p.add_argument("--steps", type=int, default=30, help="steps per round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--check", action="store_true", help="only check that the split step equals env.step")
    a = p.parse_args()
    if a.num_envs < 2 or a.num_envs % 2:
        raise SystemExit(f"--num-envs: must be even and >= 2, got {a.num_envs}")
    if a.steps < 1 or a.rounds < 1:
        raise SystemExit("--steps and --rounds must be >= 1")
    torch.set_num_threads(1)
    cfg, task = task_from_arguments(a)
    if a.check:
        return check_split_step(task)

    def build(n, nthread):
        env = make_env(replace(task, env=replace(task.env, num_envs=n, nthread=nthread)))
        td = env.reset()
        td["action"] = stepping_action(0, n)
        return env, td

    whole, td_whole = build(a.num_envs, 2)
    halves = [build(a.num_envs // 2, 1) for _ in range(2)]
    envs, tds = [h[0] for h in halves], [h[1] for h in halves]
    pool = ThreadPoolExecutor(1, initializer=torch.set_num_threads, initargs=(1,))
    # warm-up: 10 steps of each
    td_whole = one_env(whole, td_whole, 0, 10)
    tds = halves_in_turn(envs, tds, 0, 10)
    tds = halves_pipelined(envs, tds, 10, 10, pool)
    ms = {"one env (MuJoCo on 2 threads)": [], "halves in turn (1 thread each)": [], "halves pipelined": []}
    step = 20
    for _ in range(a.rounds):
        t = time.perf_counter()
        td_whole = one_env(whole, td_whole, step, a.steps)
        ms["one env (MuJoCo on 2 threads)"].append(time.perf_counter() - t)
        t = time.perf_counter()
        tds = halves_in_turn(envs, tds, step, a.steps)
        ms["halves in turn (1 thread each)"].append(time.perf_counter() - t)
        t = time.perf_counter()
        tds = halves_pipelined(envs, tds, step, a.steps, pool)
        ms["halves pipelined"].append(time.perf_counter() - t)
        step += a.steps + 1
    pool.shutdown()
    for env in [whole, *envs]:
        env.close()
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"preset {a.preset}, stage {a.stage}, N = {a.num_envs} (halves of {a.num_envs // 2}); wall ms per step "
          f"of all N envs, median of {a.rounds} rounds of {a.steps} steps, the schedules alternating")
    base = statistics.median(ms["one env (MuJoCo on 2 threads)"])
    for name, v in ms.items():
        med = statistics.median(v)
        print(f"{name:<34} {1e3 * med / a.steps:8.2f} ms   {med / base:5.2f}× one env")


if __name__ == "__main__":
    main()
