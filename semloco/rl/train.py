"""Two-stage PPO training: ``python -m semloco.rl.train --preset smoke --out runs/smoke``.

Stage 1 trains among virtual obstacles (they exist only in the maps and the planner), stage 2
fine-tunes the stage-1 weights among rigid, denser and more varied ones. Each stage ends when
its env-step or wall-clock budget runs out (or, if configured, when the policy has converged).

Writes into ``--out``: ``metrics.csv`` (one row per iteration), the ``--logger`` outputs (default
``csv/`` and TensorBoard's ``tb/``; :mod:`semloco.rl.loggers`), checkpoints (``latest.pt`` every
``checkpoint_every`` iterations and every ``checkpoint_minutes``, ``<stage>.pt`` at each stage's
end; written atomically), ``learning_curves.png`` and ``summary.json``. ``--resume DIR/latest.pt``
continues a killed run exactly (same parameters as an uninterrupted run of the same seed;
``metrics.csv`` drops the rows after the checkpoint, so the curves continue); Ctrl-C (SIGINT) or
SIGTERM finishes the iteration in progress, saves ``latest.pt`` and exits (code 130 / 143).
``--hours H`` gives the whole run a wall-clock budget split over the stages.

Every input is checked before the work starts (overrides, the stages' configs, ``--out``, the
checkpoint); an input error is one line naming the flag or field, exit code 2.

Examples::

    python -m semloco.rl.train --preset smoke --out runs/smoke
    python -m semloco.rl.train --preset cpu --out runs/cpu --set stages.0.max_minutes=10
    python -m semloco.rl.train --preset cpu --ablation blind --out runs/blind
    python -m semloco.rl.train --resume runs/cpu/latest.pt
    python -m semloco.rl.train --resume runs/cpu/latest.pt --set stages.1.max_minutes=60
    python -m semloco.rl.train --preset smoke --logger wandb --out runs/smoke_wandb
    python -m semloco.rl.train --preset cpu-long --out runs/long --stop-after-hours 1.5   # then:
    python -m semloco.rl.train --resume runs/long/latest.pt --stop-after-hours 2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
import zipfile
from contextlib import contextmanager
from pathlib import Path

import torch
from tqdm import tqdm

from semloco.cli import Parser, input_errors, one_line, readable_file, writable_dir, writable_file
from semloco.rl.config import PRESETS, TrainConfig, apply_overrides, preset, resume_conflicts, validate
from semloco.rl.loggers import CSV_FIRST, DEFAULT_LOGGERS, RunLog, parse_loggers  # noqa: F401 (CSV_FIRST re-exported)
from semloco.rl.ppo import PPOTrainer, velocity_probe
from semloco.versions import package_versions

CHECKPOINT_FORMAT = 3
"""2: the cpu presets take 6 minibatch steps per update; a format-1 checkpoint of a preset that now
sets ``ppo.minibatch_steps`` trained every step of ``epochs × minibatches`` and is read with
``ppo.minibatch_steps=None`` put before its own overrides. 3: the cpu presets train the critic in a
process of its own (``ppo.critic_process``); an older checkpoint of a preset that now sets it
trained the critic in the learner and is read with ``ppo.critic_process=false`` put first
(:func:`upgrade_checkpoint`)."""
CHECKPOINT_KEYS = ("format", "preset", "overrides", "ablation", "seed", "stage", "trainer")
"""Keys every checkpoint holds (a slim copy too)."""
RESUME_KEYS = ("stage_elapsed_s", "total_iterations", "steps_before_stage", "summary")
"""Further keys a checkpoint needs to resume training."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def build_config(preset_name: str, overrides: list[str], ablation: str | None, seed: int | None) -> TrainConfig:
    from dataclasses import replace

    from semloco.rl.task import ABLATIONS

    cfg = preset(preset_name)
    if ablation is not None:
        if ablation not in ABLATIONS:
            raise ValueError(f"--ablation: {ablation!r} is not one of {', '.join(ABLATIONS)}")
        cfg = replace(cfg, ablation=ablation)
    if seed is not None:
        cfg = replace(cfg, seed=seed)
    return apply_overrides(cfg, overrides)


def save_checkpoint(path: Path, payload: dict) -> None:
    """``torch.save`` to a temp file, then rename: a reader never sees half a checkpoint, and a
    failed write leaves no temp file behind."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint with ``weights_only=True`` (no pickled code runs)."""
    return torch.load(path, map_location="cpu", weights_only=True)


class CheckpointError(ValueError):
    """A file given as a checkpoint is missing, unreadable, not ours, or of the wrong kind."""


def read_checkpoint(path: str | Path, flag: str = "--checkpoint", *, resume: bool = False) -> dict:
    """:func:`load_checkpoint` with every way a file can fail to be a checkpoint said in one line
    naming ``flag``: missing, a folder, not a torch file (text), truncated, a torch file that is not
    a semloco checkpoint, another format version, or (``resume``) a slim copy."""
    path = readable_file(path, flag)
    name = str(path)
    try:
        ck = load_checkpoint(path)
    except Exception as e:  # torch raises many types here: UnpicklingError, RuntimeError, EOFError, KeyError
        with open(path, "rb") as f:
            head = f.read(512)
        if head.startswith(b"PK\x03\x04") or zipfile.is_zipfile(path):  # a torch zip archive, cut short
            raise CheckpointError(f"{flag}: {name!r} could not be read: truncated or corrupt "
                                  f"({one_line(e)[:100]})") from None
        kind = "a text file" if head and all(b in b"\t\n\r" or 32 <= b < 127 for b in head) else "not a torch file"
        raise CheckpointError(f"{flag}: {name!r} is not a semloco checkpoint ({kind})") from None
    if not isinstance(ck, dict) or "format" not in ck or "trainer" not in ck:
        raise CheckpointError(f"{flag}: {name!r} is a torch file but not a semloco training checkpoint")
    if ck["format"] in (1, 2):
        ck = upgrade_checkpoint(ck)
    if ck["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{flag}: {name!r} has checkpoint format {ck['format']!r}; this semloco reads "
                              f"format {CHECKPOINT_FORMAT}")
    missing = [k for k in CHECKPOINT_KEYS if k not in ck]
    if missing:
        raise CheckpointError(f"{flag}: {name!r} is not a complete semloco checkpoint (no {', '.join(missing)})")
    if resume:
        if ck.get("slim"):
            raise CheckpointError(f"{flag}: {name!r} is a slim (weights-only) copy and cannot resume training; "
                                  f"resume from the run's latest.pt")
        missing = [k for k in RESUME_KEYS if k not in ck]
        if missing:
            raise CheckpointError(f"{flag}: {name!r} cannot resume training (no {', '.join(missing)})")
    return ck


def upgrade_checkpoint(ck: dict) -> dict:
    """A format-1 or format-2 checkpoint as format 3. Before format 2 no preset set
    ``ppo.minibatch_steps``, so a format-1 run of a preset that sets it now trained the whole
    schedule; before format 3 no preset set ``ppo.critic_process``, so an older run of a preset that
    sets it now trained the critic in the learner. Each is said by an override put before the
    run's own (which come after, and win). Other keys are unchanged; the file is not rewritten."""
    fmt = ck.get("format")
    if fmt not in (1, 2):
        raise ValueError(f"upgrade_checkpoint: expected a format-1 or format-2 checkpoint, got format {fmt!r}")
    try:
        ppo = preset(ck["preset"]).ppo
    except (KeyError, ValueError):  # no preset, or one that no longer exists: checkpoint_config says so
        ppo = None
    first = []
    if ppo is not None and ppo.critic_process:
        first.append("ppo.critic_process=false")
    if fmt == 1 and ppo is not None and ppo.minibatch_steps is not None:
        first.append("ppo.minibatch_steps=None")
    return {**ck, "format": CHECKPOINT_FORMAT, "overrides": first + list(ck.get("overrides", []))}


def checkpoint_config(ck: dict, flag: str = "--checkpoint") -> TrainConfig:
    """The config a checkpoint was trained with, rebuilt from its preset and overrides."""
    try:
        return build_config(ck["preset"], list(ck["overrides"]), ck["ablation"], ck["seed"])
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{flag}: the checkpoint's recorded config no longer builds ({one_line(e)})") from None


class Interrupted(Exception):
    """Training stopped by SIGINT/SIGTERM after saving the last finished iteration."""

    def __init__(self, signum: int, checkpoint: Path | None, iterations: int, saved: bool = True):
        self.signum, self.checkpoint, self.iterations = signum, checkpoint, iterations
        if checkpoint is None:
            what = "before the first iteration, nothing to save"
        elif saved:
            what = f"iteration {iterations} saved to {checkpoint}"
        else:
            what = f"{checkpoint} already holds iteration {iterations}"
        super().__init__(f"interrupted by {signal.Signals(signum).name}: {what}")


class _StopRequest:
    """SIGINT/SIGTERM handlers that ask the training loop to stop after the current iteration; a
    second signal stops at once (``KeyboardInterrupt``)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def _handle(self, signum, frame):
        if self.signum is not None:
            self.__exit__()
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: stopping after this iteration and saving latest.pt "
              f"(again to stop at once)", file=sys.stderr, flush=True)

    @contextmanager
    def children_ignore_sigint(self):
        """Collector processes started inside ignore SIGINT (a terminal's Ctrl-C reaches the whole
        process group; the main process then stops them in order)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, handler)


def check_run_folder(out: Path, flag: str = "--out") -> Path:
    """``out`` ready for a new run: writable and not holding an earlier run's checkpoint or metrics."""
    out = writable_dir(out, flag)
    held = [n for n in ("latest.pt", "metrics.csv") if (out / n).exists()]
    if held:
        raise ValueError(f"{flag}: {str(out)!r} already holds a run ({', '.join(held)}); continue it with "
                         f"--resume {out / 'latest.pt'} or choose another --out")
    return out


def train(cfg: TrainConfig, out: Path, *, resume: dict | None = None, overrides: list[str] = (),
          progress: bool = True, max_iterations: int | None = None, stop_after_s: float | None = None,
          loggers: tuple[str, ...] = DEFAULT_LOGGERS) -> dict:
    """Run (or continue) the stages of ``cfg``; returns the summary.

    ``max_iterations`` stops after that many iterations in total (for tests of resume);
    ``stop_after_s`` stops once this call has trained that many seconds (a run in pieces). Both
    leave ``latest.pt`` to continue from and return the summary so far. SIGINT or
    SIGTERM (in the main thread) saves ``latest.pt`` after the iteration in progress and raises
    :class:`Interrupted`. ``loggers``: names of :data:`semloco.rl.loggers.LOGGERS`.
    """
    out = Path(out)
    validate(cfg)
    if resume is None:
        check_run_folder(out)
    else:
        writable_dir(out, "--out")
    for stale in out.glob("*.pt.tmp"):  # left by a process killed while writing (SIGKILL)
        stale.unlink()
    deadline = None if stop_after_s is None else time.monotonic() + stop_after_s
    with _StopRequest() as stop:
        return _train(cfg, out, resume, list(overrides), progress, (max_iterations, deadline), loggers, stop)


def _train(cfg, out, resume, overrides, progress, limits, loggers, stop: _StopRequest) -> dict:
    device = resolve_device(cfg.device)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    log = RunLog(out, tuple(loggers), keep_rows=None if resume is None else int(resume["total_iterations"]),
                 state=None if resume is None else resume.get("loggers"))
    try:
        return _stages_loop(cfg, out, resume, overrides, progress, limits, log, stop, device)
    finally:
        log.close()


CONVERGED_ITERATIONS = 10
"""A stage with ``stop_when_converged`` ends after this many iterations in a row meet its test."""


def _stages_loop(cfg, out, resume, overrides, progress, limits, log, stop, device) -> dict:
    """The stages from ``resume``'s (or the first); ``limits``: ``(max_iterations, deadline)`` (None: none)."""
    max_iterations, deadline = limits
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
    elapsed_before = _elapsed_before(resume) if resume else 0.0  # training seconds of the finished stages
    for pos in range(start_pos, len(stages)):
        si = stages[pos]
        st = cfg.stages[si]
        task = cfg.stage_task(si)
        with stop.children_ignore_sigint():
            trainer = PPOTrainer(task, cfg.ppo, cfg.networks, device=device, actor=actor, critic=critic,
                                 log_std=log_std, workers=cfg.workers, async_collection=cfg.async_collection)
        elapsed = 0.0
        good = 0  # iterations in a row that met the convergence test
        finished = False  # resumed from the checkpoint written at this stage's end
        if resume is not None and pos == start_pos:
            trainer.load_state_dict(resume["trainer"])
            elapsed = resume["stage_elapsed_s"]
            good = resume.get("converged_iterations", 0)
            finished = resume.get("stage_done", False)
        budget = cfg.stage_budget_s(si, elapsed_before)
        last_save = time.monotonic()

        def save(path, stage_done=False):
            nonlocal last_save
            _checkpoint(path, cfg, overrides, si, trainer, elapsed, summary, total_iters, steps_before,
                        elapsed_before, log, good, stage_done)
            if path.name == "latest.pt":  # a snapshot is no checkpoint to resume from: it keeps the clock
                last_save = time.monotonic()

        # Resumed at the stage's end with nothing left to train (larger limits train on): its probe
        # and summary are in the checkpoint, and the networks go on to the next stage.
        done = finished and ((st.stop_when_converged and good >= CONVERGED_ITERATIONS)
                             or not (trainer.env_steps < st.max_env_steps and elapsed < budget))
        bar = tqdm(total=st.max_env_steps, initial=trainer.env_steps, unit="step", unit_scale=True,
                   desc=f"stage {pos + 1}/{len(stages)} {st.name}", disable=not progress or done,
                   dynamic_ncols=True)
        first_iteration = trainer.iterations  # > 0 when resumed: nothing new to save before it moves
        last = {}
        interrupted = False
        sps = None
        while not done and trainer.env_steps < st.max_env_steps and elapsed < budget:
            if stop.signum is not None:
                break
            if (max_iterations is not None and total_iters >= max_iterations) or \
                    (deadline is not None and time.monotonic() >= deadline):
                interrupted = True
                break
            t = time.perf_counter()
            m = trainer.iteration()
            dt = time.perf_counter() - t
            elapsed += dt
            total_iters += 1
            row = {"stage": st.name, "time_s": elapsed, "env_steps_total": steps_before + trainer.env_steps, **m}
            log.write(row)
            last = row
            # The ETAs use the rate of whole iterations (bookkeeping included), the clock of the budgets.
            rate = trainer.frames_per_batch / dt
            sps = rate if sps is None else 0.9 * sps + 0.1 * rate
            eta = run_eta_s(cfg, stages[pos:], trainer.env_steps, elapsed, elapsed_before, sps)
            bar.total = stage_steps_expected(st.max_env_steps, trainer.env_steps, elapsed, budget, sps,
                                             trainer.frames_per_batch)
            bar.update(trainer.frames_per_batch)
            bar.set_postfix({"sps": f"{m['steps_per_s']:.0f}", "R": f"{m['reward']:.3f}",
                             "vx": f"{m['forward_velocity']:.2f}/{m['command_vx']:.2f}",
                             "falls": f"{m.get('fall_rate', float('nan')):.2f}",
                             "run ETA": tqdm.format_interval(eta)}, refresh=False)
            if st.stop_when_converged:
                ok = (m["forward_velocity"] >= st.converged_velocity_ratio * m["command_vx"]
                      and m.get("fall_rate", 1.0) <= st.converged_fall_rate
                      and (not st.density.enabled or m.get("density_mean", 0.0) >= 0.8 * st.density.maximum))
                good = good + 1 if ok else 0
                if good >= CONVERGED_ITERATIONS:
                    break
            if trainer.iterations % cfg.checkpoint_every == 0 or \
                    (cfg.checkpoint_minutes and time.monotonic() - last_save >= 60 * cfg.checkpoint_minutes):
                save(out / "latest.pt")
            every = cfg.snapshot_every_steps
            if every > 0 and trainer.env_steps // every > (trainer.env_steps - trainer.frames_per_batch) // every:
                snapshot = out / "snapshots" / f"{st.name}_{trainer.env_steps:09d}.pt"
                snapshot.parent.mkdir(exist_ok=True)
                save(snapshot)
                slim_checkpoint(snapshot, snapshot)
        bar.close()
        if stop.signum is not None:  # SIGINT/SIGTERM: keep the last finished iteration
            path, new = out / "latest.pt", trainer.iterations > first_iteration
            if new:
                save(path)
            trainer.close()
            raise Interrupted(stop.signum, path if path.exists() else None, total_iters, saved=new)
        if interrupted:  # stopped mid-stage (tests of resume, a piece of a run): leave a checkpoint
            save(out / "latest.pt")
            trainer.close()
            return summary
        if not done:
            probe = (velocity_probe(trainer.policy, task, num_envs=min(64, cfg.num_envs), seconds=cfg.probe_seconds)
                     if cfg.probe_seconds > 0 else {})
            summary["stages"][st.name] = {
                **probe,
                "iterations": trainer.iterations, "env_steps": trainer.env_steps, "wall_s": round(elapsed, 1),
                "forward_velocity": last.get("forward_velocity"), "command_vx": last.get("command_vx"),
                "fall_rate": last.get("fall_rate"), "episode_return": last.get("episode_return"),
                "steps_per_s": last.get("steps_per_s"), "budget_s": round(budget, 1),
            }
            save(out / f"{st.name}.pt", stage_done=True)
            save(out / "latest.pt", stage_done=True)
        actor, critic = trainer.actor_net, trainer.critic_net
        log_std = trainer.log_std_param.detach().clone()
        steps_before += trainer.env_steps
        elapsed_before += elapsed
        trainer.close()
        resume = None
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    try:
        from semloco.rl.curves import plot_learning_curves

        plot_learning_curves(out / "metrics.csv", out / "learning_curves.png")
    except Exception as e:  # a figure must never lose a finished run
        print(f"learning curves not drawn: {e}", file=sys.stderr)
    return summary


def _checkpoint(path, cfg, overrides, stage, trainer, elapsed, summary, total_iters, steps_before, elapsed_before,
                log, converged_iterations=0, stage_done=False):
    """``stage_done``: written at the stage's end (probe and summary done); a resume from it goes on
    with the next stage. ``converged_iterations``: the convergence test's count of iterations in a row."""
    save_checkpoint(path, {
        "format": CHECKPOINT_FORMAT, "preset": cfg.preset, "overrides": list(overrides),
        "ablation": cfg.ablation, "seed": cfg.seed, "stage": stage, "stage_elapsed_s": elapsed,
        "stage_done": stage_done, "converged_iterations": converged_iterations,
        "total_iterations": total_iters, "steps_before_stage": steps_before,
        "elapsed_before_stage_s": elapsed_before,
        "summary": json.loads(json.dumps(summary)), "trainer": trainer.state_dict(), "loggers": log.state(),
    })


def _elapsed_before(ck: dict) -> float:
    """Training seconds of the stages a checkpoint's run had finished (older checkpoints: from its summary)."""
    if "elapsed_before_stage_s" in ck:
        return float(ck["elapsed_before_stage_s"])
    return float(sum(s.get("wall_s", 0.0) for s in ck["summary"].get("stages", {}).values()))


def run_eta_s(cfg: TrainConfig, stages: list[int], env_steps: int, elapsed: float, elapsed_before: float,
              steps_per_s: float) -> float:
    """Seconds the run still needs at ``steps_per_s``: the rest of the current stage ``stages[0]``
    (``env_steps`` done, ``elapsed`` s trained) and then every later stage, each ending at its step
    or time budget, whichever comes first (a stage that converges early ends sooner)."""
    if not steps_per_s > 0:
        return float("nan")
    first = cfg.stages[stages[0]]
    t = elapsed_before + elapsed + max(0.0, min(cfg.stage_budget_s(stages[0], elapsed_before) - elapsed,
                                                 (first.max_env_steps - env_steps) / steps_per_s))
    for i in stages[1:]:
        t += min(cfg.stage_budget_s(i, t), cfg.stages[i].max_env_steps / steps_per_s)
    return t - elapsed_before - elapsed


def stage_steps_expected(max_env_steps: int, env_steps: int, elapsed: float, budget_s: float,
                         steps_per_s: float | None, batch: int = 1) -> int:
    """Env steps the stage will have at its end: ``max_env_steps``, or fewer when its time budget
    (``budget_s``, ``elapsed`` s trained) runs out first at ``steps_per_s``. The stage trains whole
    batches of ``batch`` steps while time is left, so the budget's share rounds up to a batch. The
    progress bar's total: its percentage and ETA follow whichever limit ends the stage."""
    if steps_per_s is None or not steps_per_s > 0 or not math.isfinite(budget_s):
        return max_env_steps
    by_time = env_steps + batch * math.ceil(max(0.0, budget_s - elapsed) * steps_per_s / batch)
    return max(env_steps, min(max_env_steps, by_time))


def slim_checkpoint(source: str | Path, target: str | Path) -> Path:
    """Copy a checkpoint keeping only what evaluation and export read (config, stage, networks and
    the policy's std): a few hundred kB instead of the full training state. It cannot resume."""
    ck = read_checkpoint(source, "--slim")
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
    p = Parser(prog="python -m semloco.rl.train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=PRESETS, default=None, help="smoke (default), cpu, cpu-long, cpu-avoid or paper")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default runs/<preset>; with --resume, the checkpoint's folder)")
    p.add_argument("--ablation", default=None, help="blind, no-virtual-stage, strict-clearance or no-semantic")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. ppo.learning_rate=3e-4 or stages.0.max_minutes=5 "
                        "(values parse strictly for the field's type; tuples as Python literals)")
    p.add_argument("--resume", type=Path, default=None,
                   help="continue from a checkpoint with its own config; --set may change budgets, "
                        "threads and stages not yet started, anything else is refused")
    p.add_argument("--workers", type=int, default=None, help="collector processes (splits --set num_envs)")
    p.add_argument("--async", dest="async_collection", action="store_true",
                   help="collector processes collect the next batch while the learner updates")
    p.add_argument("--hours", type=float, default=None,
                   help="wall-clock budget of the whole run, split over the stages (replaces their max_minutes)")
    p.add_argument("--stop-after-hours", type=float, default=None, metavar="H",
                   help="end this invocation after H hours of training with latest.pt (continue with --resume)")
    p.add_argument("--logger", default=",".join(DEFAULT_LOGGERS), metavar="NAMES",
                   help="comma-separated: csv, tensorboard, wandb, mlflow, or none (default csv,tensorboard); "
                        "metrics.csv is always written")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--slim", nargs=2, type=Path, metavar=("CHECKPOINT", "OUT"), default=None,
                   help="write a weights-only copy of a checkpoint (for evaluation/export) and exit")
    a = p.parse_args(argv)
    with input_errors(p):
        if a.slim:
            read_checkpoint(a.slim[0], "--slim")
            writable_file(a.slim[1], "--slim OUT", (".pt",))
        else:
            run = _prepare_run(a)
    if a.slim:
        print(slim_checkpoint(*a.slim))
        return None
    cfg, out, resume, overrides, loggers = run
    stop_after = 3600 * a.stop_after_hours if a.stop_after_hours else None
    try:
        summary = train(cfg, out, resume=resume, overrides=overrides, progress=not a.no_progress,
                        stop_after_s=stop_after, loggers=loggers)
    except Interrupted as e:
        hint = f"; continue with --resume {e.checkpoint}" if e.checkpoint else ""
        print(f"{e}{hint}", file=sys.stderr)
        raise SystemExit(128 + e.signum) from None
    if len(summary["stages"]) < len(cfg.active_stages()):
        print(f"stopped after {a.stop_after_hours} h; continue with --resume {out / 'latest.pt'}")
        return summary
    print_summary(summary)
    print(f"outputs in {out}/ (metrics.csv, {', '.join(f'{n}/' for n in _logger_dirs(loggers))}*.pt, "
          f"learning_curves.png, summary.json)")
    return summary


def _logger_dirs(loggers):
    return [{"csv": "csv", "tensorboard": "tb", "wandb": "wandb", "mlflow": "mlruns"}[n] for n in loggers]


def _prepare_run(a):
    """Everything ``main`` needs, checked before any work: ``(cfg, out, resume, overrides, loggers)``."""
    loggers = parse_loggers(a.logger)
    if a.workers is not None and a.workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {a.workers}")
    for flag, value in (("--hours", a.hours), ("--stop-after-hours", a.stop_after_hours)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flag}: must be a number of hours > 0, got {value}")
    new = list(a.overrides) + ([f"workers={a.workers}"] if a.workers is not None else []) \
        + (["async_collection=true"] if a.async_collection else []) + ([f"hours={a.hours}"] if a.hours else [])
    if a.resume is None:
        cfg = validate(build_config(a.preset or "smoke", new, a.ablation, a.seed))
        out = check_run_folder(a.out or Path("runs") / cfg.preset)
        return cfg, out, None, new, loggers
    resume = read_checkpoint(a.resume, "--resume", resume=True)
    before = checkpoint_config(resume, "--resume")
    refused = [f"{flag} {value} (the checkpoint has {have!r})"
               for flag, value, have in (("--preset", a.preset, resume["preset"]),
                                         ("--ablation", a.ablation, resume["ablation"]),
                                         ("--seed", a.seed, resume["seed"]))
               if value is not None and value != have]
    if refused:
        raise ValueError(f"--resume: a resumed run keeps its checkpoint's settings; refused: {'; '.join(refused)}")
    try:
        after = build_config(resume["preset"], list(resume["overrides"]) + new, resume["ablation"], resume["seed"])
    except ValueError as e:
        raise ValueError(f"--set: {one_line(e)}") from None
    conflicts = resume_conflicts(before, after, int(resume["stage"]))
    if conflicts:
        raise ValueError(f"--resume: these fields would change what the checkpoint holds and cannot apply to "
                         f"it: {', '.join(conflicts)} (only budgets, stopping rules, threads, checkpoint_every, "
                         f"probe_seconds and stages not started yet may change); start a new run instead")
    validate(after)
    out = writable_dir(a.out or a.resume.parent, "--out")
    source = a.resume.parent / "metrics.csv"
    if out.resolve() != a.resume.parent.resolve() and source.exists() and not (out / "metrics.csv").exists():
        (out / "metrics.csv").write_bytes(source.read_bytes())  # the new folder continues the run's table
    return after, out, resume, list(resume["overrides"]) + new, loggers


if __name__ == "__main__":
    main()
