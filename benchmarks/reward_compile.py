"""What ``torch.compile`` of the multiplicative reward would save per task-env step.

    python benchmarks/reward_compile.py            # cpu preset, stage 1, N = 256, 1 torch thread

The reward (:class:`semloco.rl.transforms.MultiplicativeReward`) dispatches about 300 small torch
operations per env step, the kind that compiled code fuses. Its term loop skips the clean-up of a
term when no value is non-finite (``if bad.any()``), a data-dependent branch that splits a compiled
graph, so this script times the same loop with a branchless clean-up (it always runs, as
``torch.where``; ``MultiplicativeReward._evaluate(..., clean=...)``) eager and compiled, beside the transform's own eager evaluation, on the context of
one real step (a trot in place after 10 warm-up steps). It prints the compile time, the largest
difference from the eager reward and the three times per step in alternating blocks (median), with
the ratios against the transform's own evaluation measured in the same run, and the share of a
whole task-env step (timed in the same run) that compiling would save.
"""

from __future__ import annotations

import argparse
import functools
import time

import torch

from _common import interleaved, load_average, machine, step_open_loop
from semloco.rl.config import preset
from semloco.rl.task import make_env
from semloco.rl.transforms import MultiplicativeReward


def branchless_clean(values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The terms' non-finite values replaced by 0 on every call (no branch on the data, no count)."""
    return {name: torch.where(torch.isfinite(v), v, torch.zeros_like(v)) for name, v in values.items()}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--calls", type=int, default=200, help="calls per timed block")
    a = p.parse_args()
    if a.rounds < 1 or a.calls < 1:
        raise SystemExit("--rounds and --calls must be >= 1")
    torch.set_num_threads(1)
    task = preset(a.preset).stage_task(0)
    env = make_env(task)
    n = task.env.num_envs
    reward = next(t for t in env.transform if isinstance(t, MultiplicativeReward))

    captured = {}
    own_evaluate = reward._evaluate

    def capture(ctx, n_envs):
        captured.update(td=ctx.td.clone(), action=ctx.action.clone(), touchdown=ctx["touchdown"].clone())
        return own_evaluate(ctx, n_envs)

    td = step_open_loop(env, env.reset(), n, 10)
    reward._evaluate = capture
    step_open_loop(env, td, n, 1, start=10)
    reward._evaluate = own_evaluate
    state = {"td": td, "step": 11}

    def env_step():
        state["td"] = step_open_loop(env, state["td"], n, 1, start=state["step"])
        state["step"] += 1

    def context():
        return reward.context(captured["td"], captured["action"], captured["touchdown"])

    branchless_evaluate = functools.partial(own_evaluate, clean=branchless_clean)
    compiled = torch.compile(branchless_evaluate, dynamic=False)
    t = time.perf_counter()
    out_compiled = compiled(context(), n)[0]
    compile_s = time.perf_counter() - t
    out_eager = own_evaluate(context(), n)[0]

    own = lambda: own_evaluate(context(), n)
    branchless = lambda: branchless_evaluate(context(), n)
    fused = lambda: compiled(context(), n)
    t_own, t_branchless = interleaved(own, branchless, a.rounds, a.calls)
    t_own_2, t_fused = interleaved(own, fused, a.rounds, a.calls)
    t_step, _ = interleaved(env_step, lambda: None, a.rounds, 10)
    env.close()
    print(f"machine: {machine()}")
    print(f"preset {a.preset}, stage 1, N = {n}; load average {load_average()}")
    print(f"compile {compile_s:.1f} s; largest |compiled - eager| reward {float((out_compiled - out_eager).abs().max()):.2e}")
    print("reward evaluation per env step (median of alternating blocks, wall clock):")
    print(f"  the transform's own (eager)   {t_own * 1e3:6.3f} ms  1.00")
    print(f"  branchless, eager             {t_branchless * 1e3:6.3f} ms  {t_branchless / t_own:.2f}")
    print(f"  branchless, compiled          {t_fused * 1e3:6.3f} ms  {t_fused / t_own_2:.2f}")
    print(f"one task-env step (all transforms, the reward's own evaluation included): {t_step * 1e3:.1f} ms; "
          f"compiling would save {(t_own_2 - t_fused) / t_step:.1%} of it")


if __name__ == "__main__":
    main()
