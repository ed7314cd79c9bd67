"""The locomotion task: the Go2 env with its transform chain, configured in one typed dataclass.

``make_env(TaskConfig(...))`` returns a ``TransformedEnv``::

    Go2Env → VelocityCommand → GaitClock → TerrainMaps → FootholdPlanner → PolicyObservation
      → PrivilegedObservation → MultiplicativeReward → DensityCurriculumTransform → ExcludeTransform

The last transform drops the raw state (obstacle lists, foot positions, ...) from what the env
returns, so that a collector stores only what the learner reads (:data:`LEARNER_KEYS`).
Ablations of the paper are functions of a config (:func:`ablate`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torchrl.envs import Compose, ExcludeTransform, TransformedEnv

from semloco import keys
from semloco.envs import EnvConfig, Go2Env
from semloco.perception import SensorConfig, TerrainMaps
from semloco.planning.transforms import FootholdPlanner, FootholdPlannerConfig, GaitClock, GaitClockConfig
from semloco.rl import observation as ob
from semloco.rl.commands import CommandConfig, DensityConfig, VelocityCommand
from semloco.rl.rewards import RewardConfig, default_penalties
from semloco.rl.transforms import (DensityCurriculumTransform, MultiplicativeReward, ObservationConfig,
                                   PolicyObservation, PrivilegedObservation)

ABLATIONS = ("blind", "no-virtual-stage", "strict-clearance", "no-semantic")

LEARNER_KEYS = (
    ob.OBS_COMMAND, ob.OBS_BEHAVIOUR, ob.OBS_PROPRIO, ob.OBS_MAPS, ob.OBS_FOOTHOLDS, ob.CRITIC_STATE, ob.CRITIC_MAPS,
    ob.LIN_VEL_TARGET, keys.COMMAND, keys.FOOT_OBSTACLE_CONTACT, keys.BODY_CONTACT, keys.FOOT_SWING,
    keys.DENSITY, "reward_terms",
)
"""What the env returns besides reward/done flags: observations, labels and logging data."""


@dataclass(frozen=True)
class TaskConfig:
    """Everything that defines the task an agent is trained or evaluated on."""

    env: EnvConfig = EnvConfig()
    command: CommandConfig = CommandConfig()
    gait: GaitClockConfig = GaitClockConfig()
    planner: FootholdPlannerConfig = FootholdPlannerConfig()
    map_source: str = "true"
    """``"true"`` (ground-truth maps) or ``"sensor"`` (noise model + semantic fusion)."""
    map_modality: str = "both"
    """``"both"``, ``"elevation"`` (no semantic channel) or ``"semantic"``."""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    observation: ObservationConfig = ObservationConfig()
    reward: RewardConfig = field(default_factory=RewardConfig)
    density: DensityConfig = DensityConfig(enabled=False)
    """Obstacle-density curriculum (disabled: every env uses ``env.density``)."""
    seed: int = 0
    """Seed of the transforms' generators (commands, noise, behaviour sampling)."""
    slim_output: bool = True
    """Drop the raw state from the env's output (keep :data:`LEARNER_KEYS`)."""


def make_env(task: TaskConfig) -> TransformedEnv:
    """Build the transformed env of ``task``."""
    env_cfg = task.env
    if task.density.enabled:
        env_cfg = replace(env_cfg, density=task.density.start,
                          max_density=max(task.density.maximum, env_cfg.density))
    base = Go2Env(env_cfg)
    gen = lambda k: torch.Generator().manual_seed(task.seed * 1000 + k)  # noqa: E731
    transforms = [
        VelocityCommand(task.command, generator=gen(1)),
        GaitClock(task.gait, generator=gen(2)),
        TerrainMaps(source=task.map_source, modality=task.map_modality, sensor=task.sensor,
                    map_pose_key=keys.MAP_POSE),  # the planner reads held/delayed frames in their own pose
        FootholdPlanner(task.planner),
        PolicyObservation(task.observation, generator=gen(3)),
        PrivilegedObservation(task.observation),
        MultiplicativeReward(task.reward),
    ]
    if task.density.enabled:
        transforms.append(DensityCurriculumTransform(task.density, env_cfg.num_envs))
    env = TransformedEnv(base, Compose(*transforms))
    if task.slim_output:
        keep = set(LEARNER_KEYS) | {"reward", "done", "terminated", "truncated"}
        drop = [k for k in env.observation_spec.keys(True, True)
                if (k if isinstance(k, str) else k[0]) not in keep]
        env.append_transform(ExcludeTransform(*drop))
    return env


def ablate(task: TaskConfig, name: str) -> TaskConfig:
    """The task of one of the paper's ablations (``no-virtual-stage`` changes the schedule only)."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; choose from {ABLATIONS}")
    if name == "blind":
        return replace(task, observation=replace(task.observation, blind=True),
                       reward=task.reward.with_weight("foothold_tracking_exp", 0.0))
    if name == "strict-clearance":
        return replace(task, reward=replace(task.reward, penalties=default_penalties(strict_clearance=True)))
    if name == "no-semantic":
        return replace(task, map_modality="elevation", planner=replace(task.planner, source="elevation_map"))
    return task
