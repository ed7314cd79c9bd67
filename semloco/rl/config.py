"""Training configuration: stages, presets and command-line overrides.

A :class:`TrainConfig` is a frozen tree of dataclasses. Presets (``smoke``, ``cpu``, ``paper``)
are functions returning one; ``--set a.b=value`` overrides rebuild it with
:func:`dataclasses.replace` (never mutation), coercing ``value`` to the field's type.
"""

from __future__ import annotations

import ast
import dataclasses
from dataclasses import dataclass, replace

from semloco.envs import EnvConfig
from semloco.envs.catalogue import CLASS_NAMES
from semloco.rl.commands import CommandConfig, DensityConfig
from semloco.rl.networks import NetworkConfig
from semloco.rl.ppo import PPOConfig
from semloco.rl.task import ABLATIONS, TaskConfig, ablate

STAGE1_CLASSES = ("cable", "smartphone", "power_bank", "tablet", "notebook", "small_box")
"""Stage 1 draws from fewer classes; stage 2 uses the whole catalogue ("more varied")."""


@dataclass(frozen=True)
class StageConfig:
    """One training stage."""

    name: str
    obstacle_mode: str
    """``"virtual"`` (stage 1), ``"movable"`` (stage 2: rigid bodies the robot can push) or
    ``"rigid"`` (immovable static boxes)."""
    density: DensityConfig
    """Obstacle-density curriculum of the stage."""
    obstacle_classes: tuple[str, ...] = CLASS_NAMES
    max_env_steps: int = 10_000_000
    """Budget in env steps (the stage ends at whichever budget runs out first)."""
    max_minutes: float = 60.0
    """Budget in wall-clock minutes."""
    stop_when_converged: bool = False
    """End early once forward tracking and falls meet ``converged_*`` for 10 iterations."""
    converged_velocity_ratio: float = 0.875
    """Mean forward velocity ≥ this × the mean commanded v_x."""
    converged_fall_rate: float = 0.05
    command_ranges: tuple[tuple[float, float], ...] | None = None
    """Command ranges of this stage (``CommandConfig.ranges``); None keeps the task's."""
    command_initial: tuple[tuple[float, float], ...] | None = None
    """Initial curriculum box of this stage (``CommandConfig.initial``); None keeps the task's."""


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run."""

    preset: str = "custom"
    seed: int = 0
    num_envs: int = 256
    nthread: int = 0
    """MuJoCo rollout threads (0: all cores)."""
    workers: int = 1
    """Collector processes (TorchRL ``MultiSyncCollector`` when > 1); they split ``num_envs``."""
    torch_threads: int = 0
    """Intra-op threads of torch for the networks (0: torch's default)."""
    task: TaskConfig = TaskConfig()
    ppo: PPOConfig = PPOConfig()
    networks: NetworkConfig = NetworkConfig()
    stages: tuple[StageConfig, ...] = ()
    ablation: str | None = None
    """One of :data:`semloco.rl.task.ABLATIONS`, or None for the full method."""
    checkpoint_every: int = 25
    """Iterations between checkpoints (one is also written at the end of every stage)."""
    probe_seconds: float = 10.0
    """At each stage's end, walk fresh envs at a fixed 0.4 m/s command for this long with the mean
    action and record the speed and falls (0 disables)."""
    device: str = "auto"
    """``"auto"`` (CUDA for the networks when present), ``"cpu"`` or ``"cuda"``."""

    def __post_init__(self):
        if self.ablation is not None and self.ablation not in ABLATIONS:
            raise ValueError(f"ablation: {self.ablation!r} is not one of {ABLATIONS}")
        if self.num_envs < 1:
            raise ValueError("num_envs must be >= 1")

    def stage_task(self, index: int) -> TaskConfig:
        """The task of stage ``index``, ablation applied."""
        import os

        st = self.stages[index]
        nthread = self.nthread or (os.cpu_count() or 1)
        env = replace(self.task.env, num_envs=self.num_envs, nthread=nthread, seed=self.seed + 101 * index,
                      obstacle_mode=st.obstacle_mode, obstacle_classes=st.obstacle_classes,
                      density=st.density.start if st.density.enabled else st.density.maximum,
                      max_density=st.density.maximum)
        command = self.task.command
        if st.command_ranges is not None:
            command = replace(command, ranges=tuple(map(tuple, st.command_ranges)))
        if st.command_initial is not None:
            command = replace(command, initial=tuple(map(tuple, st.command_initial)))
        task = replace(self.task, env=env, density=st.density, command=command, seed=self.seed + 7 * index)
        return ablate(task, self.ablation) if self.ablation else task

    def active_stages(self) -> list[int]:
        """Indices of the stages this run trains (``no-virtual-stage`` skips the virtual ones)."""
        idx = list(range(len(self.stages)))
        if self.ablation == "no-virtual-stage":
            idx = [i for i in idx if self.stages[i].obstacle_mode != "virtual"]
        return idx


def _stages(minutes1: float, minutes2: float, steps1: int, steps2: int, converge: bool) -> tuple[StageConfig, ...]:
    return (
        StageConfig("virtual", "virtual", DensityConfig(start=2.0, maximum=15.0, levels=8),
                    STAGE1_CLASSES, steps1, minutes1, stop_when_converged=converge),
        StageConfig("rigid", "movable", DensityConfig(start=5.0, maximum=25.0, levels=9),
                    CLASS_NAMES, steps2, minutes2),
    )


def preset(name: str) -> TrainConfig:
    """``smoke`` (about a minute on 2 cores), ``cpu`` (this kind of machine, about an hour) or
    ``paper`` (4096 envs as in the paper)."""
    if name == "smoke":
        return TrainConfig(
            preset="smoke", num_envs=64,
            ppo=PPOConfig(steps_per_env=16, epochs=3, minibatches=2),
            networks=NetworkConfig(actor_hidden=(128, 64), critic_hidden=(128, 64), estimator_hidden=(64, 32),
                                   map_channels=(4, 8), map_features=16),
            stages=_stages(1.0, 0.25, 150_000, 30_000, converge=False),
            task=TaskConfig(env=EnvConfig(episode_length_s=5.0),
                            command=CommandConfig(initial=((0.3, 0.5), (-0.05, 0.05), (-0.1, 0.1)))),
            checkpoint_every=10,
        )
    if name == "cpu":
        # Measured on 2 cores (benchmarks/train_throughput.py): with the paper's [512, 256, 128] MLPs
        # and a (8, 16) map encoder the PPO update of 6144 steps takes ~2.2× longer than with these
        # sizes, and the update, not the simulation, bounds the steps a 20-minute stage gets.
        return TrainConfig(
            preset="cpu", num_envs=256, torch_threads=1,
            ppo=PPOConfig(epochs=4),
            networks=NetworkConfig(actor_hidden=(256, 128, 64), critic_hidden=(256, 128, 64),
                                   map_channels=(4, 8), map_features=32),
            stages=_stages(20.0, 40.0, 50_000_000, 50_000_000, True),
        )
    if name == "paper":
        return TrainConfig(preset="paper", num_envs=4096, stages=_stages(90.0, 210.0, 2_000_000_000, 2_000_000_000, True))
    raise ValueError(f"unknown preset {name!r}; choose smoke, cpu or paper")


PRESETS = ("smoke", "cpu", "paper")


def apply_overrides(config, overrides: list[str]):
    """``["ppo.learning_rate=3e-4", "stages.0.max_minutes=5"]`` applied with ``replace``."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value")
        path, raw = item.split("=", 1)
        config = _replace_path(config, path.strip().split("."), raw.strip(), path)
    return config


def _replace_path(obj, path: list[str], raw: str, full: str):
    head, rest = path[0], path[1:]
    if isinstance(obj, tuple):
        try:
            i = int(head)
        except ValueError:
            raise ValueError(f"override {full!r}: {head!r} is not an index") from None
        items = list(obj)
        items[i] = _replace_path(items[i], rest, raw, full) if rest else _coerce(items[i], raw, full)
        return tuple(items)
    if not dataclasses.is_dataclass(obj) or head not in {f.name for f in dataclasses.fields(obj)}:
        names = [f.name for f in dataclasses.fields(obj)] if dataclasses.is_dataclass(obj) else []
        raise ValueError(f"override {full!r}: no field {head!r} (fields: {', '.join(names)})")
    current = getattr(obj, head)
    new = _replace_path(current, rest, raw, full) if rest else _coerce(current, raw, full)
    return replace(obj, **{head: new})


def _coerce(current, raw: str, full: str):
    if isinstance(current, bool):
        if raw.lower() in ("1", "true", "yes"):
            return True
        if raw.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"override {full!r}: expected a boolean")
    if isinstance(current, int) and not isinstance(current, bool):
        return int(float(raw))
    if isinstance(current, float):
        return float(raw)
    if current is None or isinstance(current, str):
        if raw == "None":
            return None
        if current is None and raw[:1] in "([{0123456789-.":
            try:
                return ast.literal_eval(raw)
            except (ValueError, SyntaxError):
                pass
        return raw
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        raise ValueError(f"override {full!r}: cannot parse {raw!r}") from None

