"""Velocity commands with a grid-based adaptive curriculum, and the obstacle-density curriculum.

Grid curriculum (Margolis et al., walk-these-ways): each command dimension (v_x, v_y, ω_z) is
split into equal bins; every cell of the product grid has a sampling weight. Cells inside the
initial range start at 1, the rest at 0. A command is drawn by picking a cell ∝ weight, then a
point uniformly inside it. When an env finishes a command period with mean tracking above the
thresholds (0.8 of the maximum for linear, 0.7 for yaw), its cell and the neighbouring cells
gain weight (+0.2, capped at 1), so the reachable region grows outward from where the policy
already tracks well.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from semloco import keys
from semloco.geometry import rotate_2d


@dataclass(frozen=True)
class CommandConfig:
    """Command ranges, the grid and the resampling period."""

    ranges: tuple[tuple[float, float], ...] = ((-0.6, 1.0), (-0.4, 0.4), (-1.0, 1.0))
    """Full (low, high) of v_x (m/s), v_y (m/s), ω_z (rad/s)."""
    initial: tuple[tuple[float, float], ...] = ((0.0, 0.6), (-0.1, 0.1), (-0.2, 0.2))
    """Where the curriculum starts: cells overlapping this box get weight 1."""
    bins: tuple[int, int, int] = (16, 8, 10)
    """Bins per dimension."""
    resample_s: float = 10.0
    """Seconds between command draws (and at every reset)."""
    lin_threshold: float = 0.8
    """Mean linear tracking (of max 1) above which a cell grows."""
    ang_threshold: float = 0.7
    """Mean yaw tracking (of max 1) above which a cell grows."""
    step: float = 0.2
    """Weight added to a successful cell and its neighbours."""
    sigma_lin: float = 0.25
    """σ of the tracking measure exp(-err²/σ) used by the curriculum ((m/s)²)."""
    sigma_ang: float = 0.25
    """Same for yaw ((rad/s)²)."""
    curriculum: bool = True
    """False: draw uniformly over ``ranges`` forever."""
    fixed: tuple[float, float, float] | None = None
    """A constant command for every env (evaluation, tests); overrides everything else."""

    def __post_init__(self):
        if len(self.ranges) != 3 or len(self.initial) != 3 or len(self.bins) != 3:
            raise ValueError("ranges, initial and bins must each have 3 entries (v_x, v_y, omega_z)")
        for (lo, hi), (ilo, ihi), b, name in zip(self.ranges, self.initial, self.bins, ("v_x", "v_y", "omega_z")):
            if not lo < hi:
                raise ValueError(f"ranges[{name}]: low must be < high, got ({lo}, {hi})")
            if not (lo <= ilo <= ihi <= hi):
                raise ValueError(f"initial[{name}]: ({ilo}, {ihi}) must lie inside ({lo}, {hi})")
            if b < 1:
                raise ValueError(f"bins[{name}] must be >= 1")
        if not self.resample_s > 0:
            raise ValueError("resample_s must be > 0")


class GridCurriculum:
    """Sampling weights over the (v_x, v_y, ω_z) grid; see the module docstring."""

    def __init__(self, config: CommandConfig):
        self.config = config
        self.edges = [torch.linspace(lo, hi, b + 1) for (lo, hi), b in zip(config.ranges, config.bins)]
        centres = [0.5 * (e[1:] + e[:-1]) for e in self.edges]
        grid = torch.stack(torch.meshgrid(*centres, indexing="ij"), -1)  # [bx, by, bz, 3]
        self.centres = grid.reshape(-1, 3)
        self.widths = torch.tensor([(hi - lo) / b for (lo, hi), b in zip(config.ranges, config.bins)])
        lo = torch.tensor([r[0] for r in config.initial])
        hi = torch.tensor([r[1] for r in config.initial])
        half = 0.5 * self.widths
        inside = ((self.centres + half > lo) & (self.centres - half < hi)).all(-1)
        self.weights = inside.float()
        if not config.curriculum:
            self.weights = torch.ones_like(self.weights)
        self.index = torch.stack(torch.meshgrid(*[torch.arange(b) for b in config.bins], indexing="ij"),
                                 -1).reshape(-1, 3)

    def sample(self, n: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` commands ``[n, 3]`` and their cells ``[n]`` (``n = 0``: empty, the generator untouched)."""
        if n == 0:  # multinomial refuses zero samples (a reset whose mask selects no env)
            return self.centres[:0].clone(), torch.zeros(0, dtype=torch.long)
        cell = torch.multinomial(self.weights, n, replacement=True, generator=generator)
        u = torch.rand(n, 3, generator=generator) - 0.5
        return self.centres[cell] + u * self.widths, cell

    def update(self, cell: torch.Tensor, lin_tracking: torch.Tensor, ang_tracking: torch.Tensor) -> None:
        """Grow the cells ``cell [m]`` whose mean tracking passed both thresholds."""
        if not self.config.curriculum:
            return
        ok = (lin_tracking > self.config.lin_threshold) & (ang_tracking > self.config.ang_threshold)
        if not ok.any():
            return
        good = self.index[cell[ok]]  # [m, 3]
        near = ((self.index[None, :, :] - good[:, None, :]).abs() <= 1).all(-1).any(0)  # [cells]
        self.weights = torch.where(near, (self.weights + self.config.step).clamp(max=1.0), self.weights)

    def state_dict(self) -> dict:
        return {"weights": self.weights.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.weights = state["weights"].clone()

    @property
    def coverage(self) -> float:
        """Fraction of cells with positive weight."""
        return float((self.weights > 0).float().mean())

    def max_forward(self) -> float:
        """Largest v_x of any cell with positive weight (m/s)."""
        active = self.weights > 0
        return float((self.centres[active, 0] + 0.5 * self.widths[0]).max()) if active.any() else 0.0


class VelocityCommand(Transform):
    """Per-env velocity command ``keys.COMMAND [N, 3] = (v_x, v_y, ω_z)`` (heading frame).

    Drawn at reset and every ``resample_s`` from a :class:`GridCurriculum`; at the end of each
    period the env's mean tracking (from ``keys.BASE_LIN_VEL``, ``keys.BASE_ANG_VEL`` and
    ``keys.BASE_QUAT``, projected to the heading frame) grows its cell. Stateful: per-env command,
    cell, step counter and tracking sums, reset per env through the ``"_reset"`` mask.

    Example:
        >>> env = TransformedEnv(Go2Env(EnvConfig(num_envs=8)), VelocityCommand(CommandConfig()))
        >>> env.reset()["command"].shape
        torch.Size([8, 3])
    """

    def __init__(self, config: CommandConfig = CommandConfig(), *, policy_dt: float = 0.02,
                 generator: torch.Generator | None = None):
        super().__init__(in_keys=[keys.BASE_LIN_VEL, keys.BASE_ANG_VEL, keys.BASE_QUAT], out_keys=[keys.COMMAND])
        self.config = config
        self.curriculum = GridCurriculum(config)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.period = max(1, int(round(config.resample_s / policy_dt)))
        self.register_buffer("_command", None)
        self.register_buffer("_cell", None)
        self.register_buffer("_count", None)
        self.register_buffer("_lin_sum", None)
        self.register_buffer("_ang_sum", None)

    def _draw(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        if self.config.fixed is not None:
            return torch.tensor(self.config.fixed).expand(n, 3).clone(), torch.zeros(n, dtype=torch.long)
        return self.curriculum.sample(n, self.generator)

    def _close_period(self, mask: torch.Tensor) -> None:
        """Update the curriculum from envs ``mask`` whose period (or episode) ends now."""
        done = mask & (self._count > 0)
        if done.any() and self.config.fixed is None:
            c = self._count[done].float()
            self.curriculum.update(self._cell[done], self._lin_sum[done] / c, self._ang_sum[done] / c)
        self._count[mask] = 0
        self._lin_sum[mask] = 0.0
        self._ang_sum[mask] = 0.0
        cmd, cell = self._draw(int(mask.sum()))
        self._command[mask] = cmd.to(self._command)
        self._cell[mask] = cell

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = tensordict_reset.batch_size[0]
        if self._command is None or self._command.shape[0] != n:
            self._command = torch.zeros(n, 3)
            self._cell = torch.zeros(n, dtype=torch.long)
            self._count = torch.zeros(n, dtype=torch.long)
            self._lin_sum = torch.zeros(n)
            self._ang_sum = torch.zeros(n)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(n, dtype=torch.bool) if reset is None else reset.reshape(n)
        self._close_period(mask)
        return tensordict_reset.set(keys.COMMAND, self._command.clone())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._command is None:
            raise RuntimeError("VelocityCommand: reset the environment before stepping it")
        cfg = self.config
        lin, ang = heading_velocity(next_tensordict)
        self._lin_sum += torch.exp(-(lin - self._command[:, :2]).square().sum(-1) / cfg.sigma_lin)
        self._ang_sum += torch.exp(-(ang - self._command[:, 2]).square() / cfg.sigma_ang)
        self._count += 1
        due = self._count >= self.period
        if due.any():
            self._close_period(due)
        return next_tensordict.set(keys.COMMAND, self._command.clone())

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[keys.COMMAND] = Unbounded(shape=(*observation_spec.shape, 3),
                                                   device=observation_spec.device, dtype=torch.float32)
        return observation_spec

    def state_dict_extra(self) -> dict:
        return {"curriculum": self.curriculum.state_dict(), "generator": self.generator.get_state()}

    def load_state_dict_extra(self, state: dict) -> None:
        self.curriculum.load_state_dict(state["curriculum"])
        self.generator.set_state(state["generator"])


def heading_velocity(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """Base linear velocity in the heading frame ``[N, 2]`` and yaw rate ``[N]`` from the raw state.

    The body-frame velocity is rotated to world and back by yaw only, so it is the velocity the
    command (heading frame) speaks of even when the base pitches or rolls. The yaw is the env's
    ``keys.BASE_POSE`` entry where the tensordict has one (the reward, the command and the density
    curriculum each call this on every step): ``Go2Env`` computes it from the same quaternion by the
    same formula, so it must be the pose of ``keys.BASE_QUAT``; a transform that changes the
    quaternion (IMU noise, say) would have to change the pose as well.
    """
    from semloco.geometry import quat_rotate, quat_to_rpy

    quat = td.get(keys.BASE_QUAT)
    world = quat_rotate(quat, td.get(keys.BASE_LIN_VEL))
    pose = td.get(keys.BASE_POSE, None)
    yaw = quat_to_rpy(quat)[..., 2] if pose is None else pose[..., 2]
    lin = rotate_2d(world[..., :2], -yaw)
    ang_world = quat_rotate(quat, td.get(keys.BASE_ANG_VEL))
    return lin, ang_world[..., 2]


@dataclass(frozen=True)
class DensityConfig:
    """Obstacle-density curriculum: levels from ``start`` to ``maximum`` obstacles/m²."""

    start: float = 2.0
    maximum: float = 20.0
    levels: int = 10
    promote: float = 0.75
    """Episode-mean linear tracking above which an env moves one level up."""
    demote: float = 0.4
    """... below which it moves one level down."""
    sigma: float = 0.25
    """σ of the linear tracking measure exp(-‖v - v_cmd‖²/σ) the levels move by ((m/s)²); a smaller
    σ promotes only envs that keep their commanded speed among the obstacles."""
    enabled: bool = True

    def __post_init__(self):
        if not 0 <= self.start <= self.maximum:
            raise ValueError(f"density curriculum: need 0 <= start <= maximum, got {self.start}, {self.maximum}")
        if self.levels < 1:
            raise ValueError("density curriculum: levels must be >= 1")
        if not self.sigma > 0:
            raise ValueError("density curriculum: sigma must be > 0")


class DensityCurriculum:
    """Per-env density level, moved up or down at each episode end by the tracking it achieved."""

    def __init__(self, config: DensityConfig, num_envs: int):
        self.config = config
        self.values = torch.linspace(config.start, config.maximum, config.levels) if config.levels > 1 \
            else torch.tensor([config.maximum])
        self.level = torch.zeros(num_envs, dtype=torch.long)
        if not config.enabled:
            self.level[:] = config.levels - 1

    def update(self, done: torch.Tensor, lin_tracking: torch.Tensor) -> None:
        """Move envs ``done [N]`` with episode-mean tracking ``lin_tracking [N]``."""
        if not self.config.enabled:
            return
        up = done & (lin_tracking > self.config.promote)
        down = done & (lin_tracking < self.config.demote)
        self.level = (self.level + up.long() - down.long()).clamp(0, len(self.values) - 1)

    @property
    def density(self) -> torch.Tensor:
        return self.values[self.level]

    def state_dict(self) -> dict:
        return {"level": self.level.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.level = state["level"].clone()

