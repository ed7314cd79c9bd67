"""Two-stage PPO training: ``python -m semloco.rl.train --preset smoke --out runs/smoke``.

Stage 1 trains among virtual obstacles (they exist only in the maps and the planner), stage 2
fine-tunes the stage-1 weights among rigid, denser and more varied ones. Each stage ends when
its env-step or wall-clock budget runs out (or, if configured, when the policy has converged).

Writes into ``--out``: ``metrics.csv`` (one row per iteration), TensorBoard events (``tb/``),
checkpoints (``latest.pt`` every ``checkpoint_every`` iterations, ``<stage>.pt`` at each stage's
end; written atomically), ``learning_curves.png`` and ``summary.json``. ``--resume DIR/latest.pt``
continues a killed run exactly (same parameters as an uninterrupted run of the same seed).

Examples::

    python -m semloco.rl.train --preset smoke --out runs/smoke
    python -m semloco.rl.train --preset cpu --out runs/cpu --set stages.0.max_minutes=10
    python -m semloco.rl.train --preset cpu --ablation blind --out runs/blind
    python -m semloco.rl.train --resume runs/cpu/latest.pt
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from semloco.rl.config import PRESETS, TrainConfig, apply_overrides, preset
from semloco.rl.networks import Actor, Critic
from semloco.rl.ppo import PPOTrainer, velocity_probe
from semloco.versions import package_versions

CHECKPOINT_FORMAT = 1
CSV_FIRST = ("stage", "iteration", "env_steps", "time_s", "episode_return", "episode_length", "fall_rate",
             "forward_velocity", "command_vx", "reward")


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def build_config(preset_name: str, overrides: list[str], ablation: str | None, seed: int | None) -> TrainConfig:
    from dataclasses import replace

    cfg = preset(preset_name)
    if ablation is not None:
        cfg = replace(cfg, ablation=ablation)
    if seed is not None:
        cfg = replace(cfg, seed=seed)
    return apply_overrides(cfg, overrides)


def save_checkpoint(path: Path, payload: dict) -> None:
    """``torch.save`` to a temp file, then rename: a reader never sees half a checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint with ``weights_only=True`` (no pickled code runs)."""
    return torch.load(path, map_location="cpu", weights_only=True)


class MetricsLog:
    """metrics.csv (fixed header from the first row) and TensorBoard."""

    def __init__(self, out: Path, resume: bool):
        from torch.utils.tensorboard import SummaryWriter

        self.path = out / "metrics.csv"
        self.header: list[str] | None = None
        if resume and self.path.exists():
            with open(self.path) as f:
                self.header = next(csv.reader(f), None)
        self.writer = SummaryWriter(str(out / "tb"))

    def write(self, row: dict) -> None:
        if self.header is None:
            rest = sorted(k for k in row if k not in CSV_FIRST)
            self.header = list(CSV_FIRST) + rest
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(self.header)
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k, "")) for k in self.header])
        step = int(row["env_steps_total"]) if "env_steps_total" in row else int(row["env_steps"])
        for k, v in row.items():
            if isinstance(v, (int, float)) and math.isfinite(float(v)) and k not in ("iteration",):
                self.writer.add_scalar(k, float(v), step)

    def close(self):
        self.writer.close()


def _fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def train(cfg: TrainConfig, out: Path, *, resume: dict | None = None, overrides: list[str] = (),
          progress: bool = True, max_iterations: int | None = None) -> dict:
    """Run (or continue) the stages of ``cfg``; returns the summary.

    ``max_iterations`` stops after that many iterations in total (for tests of resume).
    """
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    log = MetricsLog(out, resume is not None)
    stages = cfg.active_stages()
    start_pos = 0 if resume is None else stages.index(resume["stage"])
    actor = critic = log_std = None
    summary = dict(resume["summary"]) if resume else {"preset": cfg.preset, "ablation": cfg.ablation,
                                                         "device": str(device), "stages": {}}
    versions = package_versions()
    if summary.get("versions", versions) != versions:  # resumed on another stack: keep both
        summary["versions_before_resume"] = summary["versions"]
    summary["versions"] = versions
    total_iters = resume["total_iterations"] if resume else 0
    steps_before = resume["steps_before_stage"] if resume else 0
    for pos in range(start_pos, len(stages)):
        si = stages[pos]
        st = cfg.stages[si]
        task = cfg.stage_task(si)
        trainer = PPOTrainer(task, cfg.ppo, cfg.networks, device=device, actor=actor, critic=critic,
                             log_std=log_std, workers=cfg.workers)
        elapsed = 0.0
        if resume is not None and pos == start_pos:
            trainer.load_state_dict(resume["trainer"])
            elapsed = resume["stage_elapsed_s"]
        bar = tqdm(total=st.max_env_steps, initial=trainer.env_steps, unit="step", unit_scale=True,
                   desc=f"stage {st.name}", disable=not progress, dynamic_ncols=True)
        good = 0
        last = {}
        interrupted = False
        while trainer.env_steps < st.max_env_steps and elapsed < 60 * st.max_minutes:
            if max_iterations is not None and total_iters >= max_iterations:
                interrupted = True
                break
            t = time.perf_counter()
            m = trainer.iteration()
            elapsed += time.perf_counter() - t
            total_iters += 1
            row = {"stage": st.name, "time_s": elapsed, "env_steps_total": steps_before + trainer.env_steps, **m}
            log.write(row)
            last = row
            bar.update(trainer.frames_per_batch)
            bar.set_postfix({"sps": f"{m['steps_per_s']:.0f}", "R": f"{m['reward']:.3f}",
                             "vx": f"{m['forward_velocity']:.2f}/{m['command_vx']:.2f}",
                             "falls": f"{m.get('fall_rate', float('nan')):.2f}"}, refresh=False)
            if st.stop_when_converged:
                ok = (m["forward_velocity"] >= st.converged_velocity_ratio * m["command_vx"]
                      and m.get("fall_rate", 1.0) <= st.converged_fall_rate
                      and (not st.density.enabled or m.get("density_mean", 0.0) >= 0.8 * st.density.maximum))
                good = good + 1 if ok else 0
                if good >= 10:
                    break
            if trainer.iterations % cfg.checkpoint_every == 0:
                _checkpoint(out / "latest.pt", cfg, overrides, si, trainer, elapsed, summary, total_iters, steps_before)
            every = cfg.snapshot_every_steps
            if every > 0 and trainer.env_steps // every > (trainer.env_steps - trainer.frames_per_batch) // every:
                snapshot = out / "snapshots" / f"{st.name}_{trainer.env_steps:09d}.pt"
                snapshot.parent.mkdir(exist_ok=True)
                _checkpoint(snapshot, cfg, overrides, si, trainer, elapsed, summary, total_iters, steps_before)
                slim_checkpoint(snapshot, snapshot)
        bar.close()
        if interrupted:  # stopped mid-stage (tests of resume): leave a checkpoint to continue from
            _checkpoint(out / "latest.pt", cfg, overrides, si, trainer, elapsed, summary, total_iters, steps_before)
            trainer.close()
            log.close()
            return summary
        probe = (velocity_probe(trainer.policy, task, num_envs=min(64, cfg.num_envs), seconds=cfg.probe_seconds)
                 if cfg.probe_seconds > 0 else {})
        summary["stages"][st.name] = {
            **probe,
            "iterations": trainer.iterations, "env_steps": trainer.env_steps, "wall_s": round(elapsed, 1),
            "forward_velocity": last.get("forward_velocity"), "command_vx": last.get("command_vx"),
            "fall_rate": last.get("fall_rate"), "episode_return": last.get("episode_return"),
            "steps_per_s": last.get("steps_per_s"),
        }
        _checkpoint(out / f"{st.name}.pt", cfg, overrides, si, trainer, elapsed, summary, total_iters, steps_before)
        _checkpoint(out / "latest.pt", cfg, overrides, si, trainer, elapsed, summary, total_iters, steps_before)
        actor, critic = trainer.actor_net, trainer.critic_net
        log_std = trainer.log_std_param.detach().clone()
        steps_before += trainer.env_steps
        trainer.close()
        resume = None
    log.close()
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    try:
        from semloco.rl.curves import plot_learning_curves

        plot_learning_curves(out / "metrics.csv", out / "learning_curves.png")
    except Exception as e:  # a figure must never lose a finished run
        print(f"learning curves not drawn: {e}", file=sys.stderr)
    return summary


def _checkpoint(path, cfg, overrides, stage, trainer, elapsed, summary, total_iters, steps_before):
    save_checkpoint(path, {
        "format": CHECKPOINT_FORMAT, "preset": cfg.preset, "overrides": list(overrides),
        "ablation": cfg.ablation, "seed": cfg.seed, "stage": stage, "stage_elapsed_s": elapsed,
        "total_iterations": total_iters, "steps_before_stage": steps_before,
        "summary": json.loads(json.dumps(summary)), "trainer": trainer.state_dict(),
    })


def slim_checkpoint(source: str | Path, target: str | Path) -> Path:
    """Copy a checkpoint keeping only what evaluation and export read (config, stage, networks and
    the policy's std): a few hundred kB instead of the full training state. It cannot resume."""
    ck = load_checkpoint(source)
    keep = ("actor", "critic", "policy", "iterations", "env_steps")
    ck["trainer"] = {k: ck["trainer"][k] for k in keep}
    ck["slim"] = True
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(target, ck)
    return target


def print_summary(summary: dict) -> None:
    print(f"\nsummary ({summary['preset']}, ablation {summary['ablation']}, device {summary['device']}):")
    print(f"{'stage':>8} {'iters':>6} {'env steps':>11} {'wall s':>8} {'v_x':>6} {'cmd':>6} {'falls':>6} {'return':>8}"
          f"  | probe at 0.4 m/s: {'v_x':>5} {'falls':>5}")
    for name, s in summary["stages"].items():
        f = lambda v, w, p: f"{v:>{w}.{p}f}" if isinstance(v, (int, float)) else f"{'-':>{w}}"  # noqa: E731
        print(f"{name:>8} {s['iterations']:>6} {s['env_steps']:>11,} {s['wall_s']:>8.0f} {f(s['forward_velocity'], 6, 2)} "
              f"{f(s['command_vx'], 6, 2)} {f(s['fall_rate'], 6, 2)} {f(s['episode_return'], 8, 2)}"
              f"  |                   {f(s.get('probe_forward_velocity'), 5, 2)} {f(s.get('probe_fall_rate'), 5, 2)}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=PRESETS, default="smoke")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<preset>)")
    p.add_argument("--ablation", default=None, help="blind, no-virtual-stage, strict-clearance or no-semantic")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. ppo.learning_rate=3e-4 or stages.0.max_minutes=5")
    p.add_argument("--resume", type=Path, default=None, help="continue from a checkpoint (its config is reused)")
    p.add_argument("--workers", type=int, default=None, help="collector processes (splits --set num_envs)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--slim", nargs=2, metavar=("CHECKPOINT", "OUT"), default=None,
                   help="write a weights-only copy of a checkpoint (for evaluation/export) and exit")
    a = p.parse_args(argv)
    if a.slim:
        print(slim_checkpoint(*a.slim))
        return
    resume = None
    if a.resume is not None:
        resume = load_checkpoint(a.resume)
        if resume.get("format") != CHECKPOINT_FORMAT:
            raise SystemExit(f"{a.resume}: not a semloco training checkpoint")
        if resume.get("slim"):
            raise SystemExit(f"{a.resume}: a slim (weights-only) checkpoint cannot resume training")
        cfg = build_config(resume["preset"], resume["overrides"], resume["ablation"], resume["seed"])
        out = a.out or a.resume.parent
        overrides = resume["overrides"]
    else:
        overrides = a.overrides + ([f"workers={a.workers}"] if a.workers else [])
        cfg = build_config(a.preset, overrides, a.ablation, a.seed)
        out = a.out or Path("runs") / a.preset
    summary = train(cfg, out, resume=resume, overrides=overrides, progress=not a.no_progress)
    print_summary(summary)
    print(f"outputs in {out}/ (metrics.csv, tb/, *.pt, learning_curves.png, summary.json)")


if __name__ == "__main__":
    main()
