"""Median seconds of a training iteration of a preset's trainer, in a process of its own.

    python benchmarks/iteration_time.py                    # cpu preset, stage 1, 12 iterations
    python benchmarks/iteration_time.py --iterations 20
    python benchmarks/iteration_time.py --set ppo.critic_process=true

Prints one line: the median wall-clock seconds of the whole iteration, of its collection and of
its update, over the iterations after the first two (warm-up). Meant to be run in turn for two
commits (the other one from a ``git worktree`` with ``PYTHONPATH`` set to it), pair by pair, as
``docs/figures/issue13/sixteenth_pass/iteration_ab.txt`` was:

    for i in $(seq 10); do (cd /tmp/base && PYTHONPATH=/tmp/base python benchmarks/iteration_time.py); \\
        python benchmarks/iteration_time.py; done
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from semloco.rl.config import apply_overrides, preset
from semloco.rl.ppo import PPOTrainer


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--iterations", type=int, default=12)
    p.add_argument("--set", dest="overrides", action="append", default=[], help="config overrides, as train's")
    a = p.parse_args()
    if a.iterations < 3:
        raise SystemExit("--iterations must be >= 3 (the first two are warm-up)")
    cfg = apply_overrides(preset(a.preset), a.overrides)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(0)
    trainer = PPOTrainer(cfg.stage_task(0), cfg.ppo, cfg.networks)
    rows = []
    try:
        for i in range(a.iterations):
            t = time.perf_counter()
            m = trainer.iteration()
            if i >= 2:
                rows.append((time.perf_counter() - t, m["collect_s"], m["update_s"]))
    finally:
        trainer.close()
    print("%.4f %.4f %.4f" % tuple(statistics.median(r[j] for r in rows) for j in range(3)))


if __name__ == "__main__":
    main()
