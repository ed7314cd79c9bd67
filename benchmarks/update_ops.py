"""The PPO update's CPU time by ATen operation: which kernels one update of the cpu preset runs.

    python benchmarks/update_ops.py                     # cpu preset, stage 1, 1 torch thread
    python benchmarks/update_ops.py --networks paper    # the paper's network sizes
    python benchmarks/update_ops.py --rows 40           # the 40 most expensive operations

Builds the preset's trainer, collects one batch, computes its advantages, runs one warm-up update
and then one update under ``torch.profiler`` (the critic in the learner's thread, so that the
profile sees every operation; ``ppo.critic_beside_actor`` only moves half of them to a second
thread). Prints each operation's self CPU time and share, then the same time in groups: oneDNN's
convolutions (the encoders' forward passes, their weight gradients, and the one convolution of
each sub-pixel input gradient), matrix products (the linear layers and their gradients), ELU and
its gradient, the rest of the sub-pixel input gradient (``pixel_shuffle`` and the padding),
indexing and copies (the minibatch gathers among them), and the rest. The profiled total is the
sum of the operations' self times, with the profiler's own cost in it; the unprofiled update
beside it is the process's CPU time of another update of the same batch. The two differ by what
the profiler adds and by how much the machine's speed moves between two updates.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import torch
from torch.profiler import ProfilerActivity, profile

from _common import LEARNER_CRITIC, load_average, machine
from semloco.rl.config import apply_overrides, preset
from semloco.rl.networks import NetworkConfig
from semloco.rl.ppo import PPOTrainer

GROUPS = {
    "convolutions (oneDNN: forward, weight grad, sub-pixel)": ("aten::mkldnn_convolution",
                                                               "aten::convolution_backward"),
    "matrix products (linear layers)": ("aten::mm", "aten::addmm", "aten::bmm"),
    "ELU and its gradient": ("aten::elu", "aten::elu_backward"),
    "sub-pixel input gradient: pixel_shuffle, padding": ("aten::pixel_shuffle", "aten::constant_pad_nd"),
    "indexing and copies": ("aten::index_select", "aten::copy_", "aten::cat", "aten::clone", "aten::fill_"),
}
WIDTH = 56


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--networks", choices=("preset", "paper"), default="preset")
    p.add_argument("--stage", type=int, default=0, help="0: stage 1 (virtual obstacles), 1: stage 2")
    p.add_argument("--rows", type=int, default=20, help="operations listed, most expensive first")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    a = p.parse_args()
    if a.rows < 1:
        p.error("--rows must be >= 1")
    cfg = apply_overrides(preset(a.preset), [LEARNER_CRITIC] + a.overrides)  # the update of the learner's critic
    torch.set_num_threads(cfg.torch_threads or torch.get_num_threads())
    networks = cfg.networks if a.networks == "preset" else NetworkConfig()
    ppo = replace(cfg.ppo, critic_beside_actor=False)
    trainer = PPOTrainer(cfg.stage_task(a.stage), ppo, networks)
    try:
        data = next(trainer._iterator).copy()
        data["next", "reward"] = data["next", "reward"] * ppo.reward_scale
        trainer._advantage(data)
        flat = data.reshape(-1)
        trainer._update(flat)  # warm-up: oneDNN builds its kernels on the first call
        t = time.process_time()  # all threads: with several torch threads the work is not only here
        trainer._update(flat)
        unprofiled = time.process_time() - t
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            trainer._update(flat)
    finally:
        trainer.close()
    events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    total = sum(e.self_cpu_time_total for e in events)  # µs
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"preset {cfg.preset}, stage {a.stage + 1}, networks {networks.actor_hidden} {networks.map_channels}, one update of "
          f"{flat.shape[0]} steps ({ppo.schedule()}), critic in the learner's thread")
    print(f"update: {unprofiled:.3f} CPU s unprofiled, {total / 1e6:.3f} s of operations profiled")
    print(f"{'operation':<{WIDTH}} {'calls':>6} {'self ms':>9} {'share':>6}")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:a.rows]:
        print(f"{e.key[:WIDTH]:<{WIDTH}} {e.count:>6} {e.self_cpu_time_total / 1e3:>9.1f} "
              f"{e.self_cpu_time_total / total:>6.1%}")
    print(f"\n{'group':<{WIDTH}} {'self ms':>16} {'share':>6}")
    grouped = 0.0
    for name, ops in GROUPS.items():
        us = sum(e.self_cpu_time_total for e in events if e.key in ops)
        grouped += us
        print(f"{name:<{WIDTH}} {us / 1e3:>16.1f} {us / total:>6.1%}")
    rest = total - grouped
    print(f"{'the rest (autograd, loss arithmetic, optimiser)':<{WIDTH}} {rest / 1e3:>16.1f} "
          f"{rest / total:>6.1%}")


if __name__ == "__main__":
    main()
