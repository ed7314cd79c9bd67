"""The benchmark's protocol: the Table I track, its command and the policy's env on it.

:class:`Protocol` fixes everything a trial depends on (``docs/evaluation.md`` gives the reasons);
:func:`make_eval_env` builds a policy's env on the track, and :class:`HeadingHold` steers the
command the way an operator would down a corridor.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform

from semloco import keys
from semloco.benchmark.policies import EvalPolicy
from semloco.envs import EnvConfig
from semloco.envs.catalogue import CLASS_NAMES
from semloco.envs.config import DomainRandomization, TrackConfig
from semloco.geometry import wrap_angle
from semloco.rl.commands import CommandConfig, DensityConfig
from semloco.rl.task import TaskConfig, make_env
from semloco.rl.transforms import MultiplicativeReward, PrivilegedObservation

PAPER_DENSITIES = (10.0, 15.0, 20.0, 25.0)
EVAL_MODES = ("movable", "rigid", "virtual")
"""Obstacle modes a benchmark can run (``semloco.envs.EnvConfig.obstacle_mode``)."""


@dataclass(frozen=True)
class Protocol:
    """The evaluation protocol (module docstring)."""

    densities: tuple[float, ...] = PAPER_DENSITIES
    """Obstacle densities (obstacles per m²)."""
    trials: int = 500
    """Trials per density; trial i runs layout i."""
    forward_speed: float = 0.4
    """Commanded forward velocity (m/s)."""
    track_length: float = 10.0
    """Track length; a trial succeeds when the base reaches x = track_length (m)."""
    track_width: float = 2.0
    """Track width; the base leaving ``|y| ≤ width / 2`` fails the trial (m)."""
    time_limit_s: float = 50.0
    """Simulated seconds before a trial times out (a failure)."""
    obstacle_mode: str = "movable"
    """``"movable"`` (rigid bodies the robot can push away: the paper's evaluation), ``"rigid"``
    (immovable static boxes) or ``"virtual"``."""
    layout_seed: int = 0
    """Seed of the layout family."""
    dynamic_slots: int | None = None
    """Movable mode: free bodies per env (``EnvConfig.dynamic_slots``; None: the env's default for
    the density)."""
    separate_obstacles: bool | None = None
    """Layouts with their overlapping boxes moved apart (``EnvConfig.separate_obstacles``); None:
    yes for movable obstacles (free bodies cannot start inside each other), no otherwise (the
    layouts of the static tables). ``True`` with ``"rigid"`` gives static boxes on the movable
    layouts, which tells what the layouts change apart from what pushing changes."""
    heading_gain: float = 0.5
    """Yaw-rate command per radian of heading error (1/s); 0 commands ω_z = 0."""
    max_yaw_rate: float = 0.5
    """Bound of the heading-hold yaw-rate command (rad/s)."""
    lateral_gain: float = 0.5
    """Lateral-velocity command per metre off the track's centre line (1/s); 0 commands v_y = 0."""
    max_lateral_speed: float = 0.2
    """Bound of the lateral command (m/s)."""
    min_air_steps: int = 2
    """Shortest swing counted as a footstep (policy steps; :mod:`semloco.benchmark.metrics`)."""

    def __post_init__(self):
        if len(self.densities) == 0:
            raise ValueError("densities: give at least one density")
        for d in self.densities:
            if not (math.isfinite(d) and d >= 0):
                raise ValueError(f"densities: {d} is not a density >= 0 (obstacles per m²)")
        if len(set(density_key(d) for d in self.densities)) != len(self.densities):
            raise ValueError(f"densities: {self.densities} repeats a density")
        if not (isinstance(self.trials, int) and self.trials >= 1):
            raise ValueError(f"trials: must be an int >= 1, got {self.trials!r}")
        for name in ("forward_speed", "track_length", "track_width", "time_limit_s"):
            value = getattr(self, name)
            if not (_is_number(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
        if self.obstacle_mode not in EVAL_MODES:
            raise ValueError(f"obstacle_mode: {self.obstacle_mode!r} is not one of {EVAL_MODES}")
        for name in ("heading_gain", "max_yaw_rate", "lateral_gain", "max_lateral_speed"):
            value = getattr(self, name)
            if not (_is_number(value) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0 (0 turns the hold off), got {value!r}")
        if not isinstance(self.layout_seed, int) or isinstance(self.layout_seed, bool):
            raise ValueError(f"layout_seed: must be an int, got {self.layout_seed!r}")
        if self.min_air_steps < 1:
            raise ValueError(f"min_air_steps: must be >= 1, got {self.min_air_steps}")

    def env_config(self, density: float, num_envs: int, nthread: int | None = None, seed: int = 0) -> EnvConfig:
        """The track env of one density (density 0: a bare track). K (the obstacle slots) depends
        on the density only, so a trial's physics does not depend on which other densities or
        policies are evaluated."""
        return EnvConfig(
            num_envs=num_envs, seed=seed, nthread=(os.cpu_count() or 1) if nthread is None else nthread,
            episode_length_s=self.time_limit_s, obstacle_mode=self.obstacle_mode if density > 0 else "none",
            density=float(density),
            max_density=float(density), obstacle_classes=CLASS_NAMES, layout="track",
            track=TrackConfig(length=self.track_length, width=self.track_width, layout_seed=self.layout_seed),
            init_joint_noise=0.0, domain_randomization=DomainRandomization(),
            dynamic_slots=self.dynamic_slots if self.obstacle_mode == "movable" and density > 0 else None,
            separate_obstacles=self.separate_obstacles,
        )

    def task(self, policy_task: TaskConfig, density: float, num_envs: int, nthread: int | None = None,
             seed: int = 0) -> TaskConfig:
        """``policy_task`` (the policy's observation, maps, planner, gait) on this protocol's track."""
        env = replace(self.env_config(density, num_envs, nthread, seed), clip_actions=policy_task.env.clip_actions)
        gait = replace(policy_task.gait, ranges=None, random_initial_phase=False)
        return replace(policy_task, env=env, command=CommandConfig(fixed=(self.forward_speed, 0.0, 0.0)),
                       gait=gait, observation=replace(policy_task.observation, noise=False),
                       density=DensityConfig(enabled=False), seed=seed, slim_output=False)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def density_key(density: float) -> str:
    """The JSON key of a density: ``10.0 → "10"``, ``12.5 → "12.5"``."""
    return f"{float(density):g}"


# ------------------------------------------------------------------------------ heading hold
class HeadingHold(Transform):
    """Replaces the yaw-rate command by one that holds a world heading, and optionally the
    lateral command by one that holds the track's centre line.

    Reads ``keys.COMMAND [N, 3]`` and ``keys.BASE_POSE [N, 3]``; writes ``keys.COMMAND`` with
    ``ω_z = clip(gain · wrap(heading − yaw), ±max_rate)`` (rad/s) and, when ``lateral_gain > 0``,
    ``v_y = clip(−lateral_gain · d · cos(yaw − heading), ±max_lateral)`` (m/s, heading frame), ``d``
    the base's signed distance from the line through the origin along ``heading`` (m); ``v_x`` is
    unchanged (and ``v_y`` too when ``lateral_gain = 0``). Place it right after the transform that
    writes the command.

    Example:
        >>> env = TransformedEnv(base_env, Compose(VelocityCommand(CommandConfig(fixed=(0.4, 0, 0))),
        ...                                        HeadingHold(gain=0.5, max_rate=0.5)))
        >>> td = env.reset()
        >>> td["command"].shape           # [N, 3]; a base yawed by +0.2 rad gets ω_z = -0.1
        torch.Size([N, 3])
    """

    def __init__(self, gain: float = 0.5, max_rate: float = 0.5, heading: float = 0.0,
                 lateral_gain: float = 0.0, max_lateral: float = 0.2):
        for name, value in (("gain", gain), ("max_rate", max_rate), ("lateral_gain", lateral_gain),
                            ("max_lateral", max_lateral), ("heading", heading)):
            if not (math.isfinite(value) and (value >= 0 or name == "heading")):
                raise ValueError(f"{name}: must be a finite number{'' if name == 'heading' else ' >= 0'}, got {value}")
        super().__init__(in_keys=[keys.COMMAND, keys.BASE_POSE], out_keys=[keys.COMMAND])
        self.gain, self.max_rate, self.heading = float(gain), float(max_rate), float(heading)
        self.lateral_gain, self.max_lateral = float(lateral_gain), float(max_lateral)

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        command = tensordict.get(keys.COMMAND).clone()
        pose = tensordict.get(keys.BASE_POSE)
        yaw = pose[..., 2]
        rate = self.gain * wrap_angle(self.heading - yaw)
        command[..., 2] = rate.clamp(-self.max_rate, self.max_rate).to(command.dtype)
        if self.lateral_gain > 0:
            c, s = math.cos(self.heading), math.sin(self.heading)
            offset = -s * pose[..., 0] + c * pose[..., 1]  # signed distance left of the centre line
            v_y = -self.lateral_gain * offset * torch.cos(yaw - self.heading)
            command[..., 1] = v_y.clamp(-self.max_lateral, self.max_lateral).to(command.dtype)
        return tensordict.set(keys.COMMAND, command)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The same on stored data (stateless)."""
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if keys.COMMAND not in observation_spec.keys():
            raise KeyError(f"HeadingHold needs {keys.COMMAND!r} from an earlier transform (VelocityCommand)")
        return observation_spec


TRAINING_ONLY_TRANSFORMS = (PrivilegedObservation, MultiplicativeReward)
"""Transforms of the training chain whose outputs (critic inputs, reward) no policy reads."""


def make_eval_env(policy: EvalPolicy, protocol: Protocol, density: float, num_envs: int,
                  nthread: int | None = None, seed: int = 0) -> TransformedEnv:
    """The policy's transformed env on the protocol's track at ``density``: the training chain of
    :func:`semloco.rl.task.make_env` with :class:`HeadingHold` after the command, without
    :data:`TRAINING_ONLY_TRANSFORMS` (the env's own reward, zero, stays)."""
    env = make_env(protocol.task(policy.task, density, num_envs, nthread, seed))
    chain = env.transform
    for i in reversed(range(len(chain))):
        if isinstance(chain[i], TRAINING_ONLY_TRANSFORMS):
            chain.pop(i)
    if protocol.heading_gain > 0 or protocol.lateral_gain > 0:
        chain.insert(1, HeadingHold(protocol.heading_gain, protocol.max_yaw_rate,
                                    lateral_gain=protocol.lateral_gain, max_lateral=protocol.max_lateral_speed))
    return env


