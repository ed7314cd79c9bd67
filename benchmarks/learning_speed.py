"""Learning speed of stage 1: env steps (and training seconds) until the policy walks.

    python benchmarks/learning_speed.py --out runs/learning_speed.csv              # cpu preset, stage 1
    python benchmarks/learning_speed.py --set ppo.epochs=2 --steps 800000 --out runs/e2.csv

Trains stage 1 of a preset (``PPOTrainer`` iteration by iteration, as ``semloco.rl.train`` does)
and every ``--probe-every`` env steps walks fresh envs at a fixed 0.4 m/s command with the mean
action (:func:`semloco.rl.ppo.velocity_probe`, the probe ``train`` runs at a stage's end). Writes one
CSV row per probe: env steps, training seconds (probes excluded), probe speed and falls, and the
training metrics of the last iteration. The bar: speed ≥ 0.35 m/s with < 5 % falls.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import torch

from _common import load_average
from semloco.rl.config import apply_overrides, preset
from semloco.rl.ppo import PPOTrainer, velocity_probe


def main():
    a = arg_parser(__doc__, steps=1_200_000).parse_args()
    cfg, task = configure(a)
    trainer = PPOTrainer(task, cfg.ppo, cfg.networks, workers=cfg.workers, async_collection=cfg.async_collection)
    run(trainer, task, cfg, a)


def arg_parser(doc: str, *, steps: int) -> argparse.ArgumentParser:
    """The options of a learning-speed run (preset, seed, budget, probes, overrides, output)."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=steps, help="env steps to train")
    p.add_argument("--probe-every", type=int, default=100_000, help="env steps between probes")
    p.add_argument("--probe-seconds", type=float, default=10.0)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--out", type=Path, required=True, help="CSV of the probes")
    return p


def configure(a: argparse.Namespace):
    """The run's config and stage-1 task; sets torch's threads and seed as ``semloco.rl.train`` does."""
    cfg = apply_overrides(preset(a.preset), [f"seed={a.seed}"] + a.overrides)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    return cfg, cfg.stage_task(0)


def run(trainer: PPOTrainer, task, cfg, a: argparse.Namespace) -> None:
    """:func:`train_and_probe` with the parsed options; closes the trainer."""
    try:
        train_and_probe(trainer, task, a.out, steps=a.steps, probe_every=a.probe_every,
                        probe_seconds=a.probe_seconds, probe_envs=min(64, cfg.num_envs))
    finally:
        trainer.close()


def train_and_probe(trainer: PPOTrainer, task, out: Path, *, steps: int, probe_every: int, probe_seconds: float,
                    probe_envs: int) -> None:
    """Train ``trainer`` for ``steps`` env steps, probing its policy every ``probe_every`` (CSV at ``out``)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fields = ("env_steps", "train_s", "probe_forward_velocity", "probe_fall_rate", "forward_velocity", "command_vx",
              "fall_rate", "episode_return", "steps_per_s", "update_s", "approx_kl", "load_average",
              "staleness_kl", "importance_weight")  # the last two: asynchronous collection only
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        train_s, next_probe, m = 0.0, probe_every, {}
        while trainer.env_steps < steps:
            t = time.perf_counter()
            m = trainer.iteration()
            train_s += time.perf_counter() - t
            if trainer.env_steps >= next_probe or trainer.env_steps >= steps:
                next_probe += probe_every
                probe = velocity_probe(trainer.policy, task, num_envs=probe_envs, seconds=probe_seconds)
                row = {**m, **probe, "train_s": round(train_s, 1), "load_average": load_average(1)}
                w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()})
                f.flush()
                print(f"{trainer.env_steps:>9,} steps {train_s:7.0f} s: probe {probe['probe_forward_velocity']:.2f} m/s, "
                      f"falls {probe['probe_fall_rate']:.2f}; train vx {m['forward_velocity']:.2f}/{m['command_vx']:.2f}, "
                      f"{m['steps_per_s']:.0f} steps/s, load {load_average(1)}"
                      + (f", staleness KL {m['staleness_kl']:.4f}" if "staleness_kl" in m else ""), flush=True)


if __name__ == "__main__":
    main()
