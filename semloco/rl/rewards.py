"""Reward terms as small pure functions, and their configuration.

Each term is ``<quantity>_<kernel>``: tensors in (batch ``[N, ...]``), a ``[N]`` tensor out.
Primary terms are ≥ 0 rewards; penalty terms are ≥ 0 costs. :class:`MultiplicativeReward`
(``semloco.rl.transforms``) combines them as

    R = (w_vel · r_vel + w_sem · r_sem) · exp(-c · Σ_k w_k · cost_k),

so R ∈ [0, r_primary]: penalties scale the task reward down and never make it negative.
A term is configured as a :class:`RewardTerm` ``(function, weight, inputs, params)``; ``inputs``
name entries of the per-step context built by the transform (:data:`CONTEXT_FIELDS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch


# ------------------------------------------------------------------------------ primary terms
def lin_vel_xy_exp(lin_vel_xy: torch.Tensor, command_xy: torch.Tensor, sigma: float) -> torch.Tensor:
    """``exp(-‖v_xy - v_cmd‖² / σ)``; velocities ``[N, 2]`` heading frame (m/s), σ in (m/s)²."""
    return torch.exp(-(lin_vel_xy - command_xy).square().sum(-1) / sigma)


def ang_vel_z_exp(ang_vel_z: torch.Tensor, command_z: torch.Tensor, sigma: float) -> torch.Tensor:
    """``exp(-(ω_z - ω_cmd)² / σ)``; yaw rates ``[N]`` (rad/s), σ in (rad/s)²."""
    return torch.exp(-(ang_vel_z - command_z).square() / sigma)


def velocity_tracking_exp(lin_vel_xy, command_xy, ang_vel_z, command_z, sigma_lin: float,
                          sigma_ang: float) -> torch.Tensor:
    """r_vel of the paper: linear plus yaw tracking, each in [0, 1], so r_vel ∈ [0, 2]."""
    return lin_vel_xy_exp(lin_vel_xy, command_xy, sigma_lin) + ang_vel_z_exp(ang_vel_z, command_z, sigma_ang)


def foothold_tracking_exp(foot_xy: torch.Tensor, target_xy: torch.Tensor, swing: torch.Tensor,
                          sigma: float) -> torch.Tensor:
    """r_sem: ``Σ_i swing_i · exp(-‖p_foot,i - P_target,i‖² / σ)``.

    ``foot_xy``, ``target_xy`` ``[N, 4, 2]`` in one frame (world), ``swing`` ``[N, 4]`` (0/1), σ in m².
    """
    return (swing * torch.exp(-(foot_xy - target_xy).square().sum(-1) / sigma)).sum(-1)


def foothold_touchdown_exp(foot_xy: torch.Tensor, target_xy: torch.Tensor, touchdown: torch.Tensor,
                           sigma: float) -> torch.Tensor:
    """Σ_i touchdown_i · exp(-‖p_foot,i - P_target,i‖² / σ): paid once per footstep, on the step the
    foot lands, for where it landed (σ in m²; (2 cm)² makes a 2 cm miss worth e⁻¹ of a hit).

    ``foot_xy``, ``target_xy`` ``[N, 4, 2]`` world, ``touchdown`` ``[N, 4]`` (0/1).
    """
    return (touchdown * torch.exp(-(foot_xy - target_xy).square().sum(-1) / sigma)).sum(-1)


def foothold_late_swing_exp(foot_xy: torch.Tensor, target_xy: torch.Tensor, swing_progress: torch.Tensor,
                            sigma: float, start: float) -> torch.Tensor:
    """r_sem counted only from φ_swing ≥ ``start`` on: ``Σ_i 1[φ_i ≥ start] · exp(-‖p - P‖² / σ)``,
    the part of the swing where the foot should already be over its target (σ in m²)."""
    late = (swing_progress >= start).to(foot_xy.dtype)
    return (late * torch.exp(-(foot_xy - target_xy).square().sum(-1) / sigma)).sum(-1)


# ------------------------------------------------------------------------------ penalty terms
def foot_clearance_relu(foot_height: torch.Tensor, reference: torch.Tensor, swing: torch.Tensor) -> torch.Tensor:
    """``Σ_i swing_i · max(0, z_ref,i - z_i)²``: only a swing foot *below* its reference costs.

    Heights ``[N, 4]`` of the sole above the floor (m).
    """
    return (swing * torch.relu(reference - foot_height).square()).sum(-1)


def foot_height_l2(foot_height: torch.Tensor, reference: torch.Tensor, swing: torch.Tensor) -> torch.Tensor:
    """Strict tracking (the ablation): ``Σ_i swing_i · (z_i - z_ref,i)²`` (m²)."""
    return (swing * (foot_height - reference).square()).sum(-1)


def joint_torque_l2(torque: torch.Tensor) -> torch.Tensor:
    """``Σ τ²`` over the 12 joints (N²·m²)."""
    return torque.square().sum(-1)


def joint_vel_l2(joint_vel: torch.Tensor) -> torch.Tensor:
    """``Σ q̇²`` (rad²/s²)."""
    return joint_vel.square().sum(-1)


def joint_limit_relu(joint_pos: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                     soft_fraction: float) -> torch.Tensor:
    """How far joints stand inside the outer ``1 - soft_fraction`` of their range (rad), summed."""
    mid, half = 0.5 * (upper + lower), 0.5 * (upper - lower) * soft_fraction
    return torch.relu((joint_pos - mid).abs() - half).sum(-1)


def action_rate_l2(action: torch.Tensor, previous_action: torch.Tensor) -> torch.Tensor:
    """``Σ (a_t - a_{t-1})²``."""
    return (action - previous_action).square().sum(-1)


def body_contact_count(body_contact: torch.Tensor) -> torch.Tensor:
    """Number of non-foot parts (trunk, hips, thighs, calves) touching anything, ``[N, 13]`` → ``[N]``."""
    return body_contact.float().sum(-1)


def gait_contact_mismatch(foot_contact: torch.Tensor, swing: torch.Tensor) -> torch.Tensor:
    """Feet off the schedule: down while scheduled to swing or up while scheduled in stance."""
    return (foot_contact.float() - (1.0 - swing)).abs().sum(-1)


def base_height_l2(base_height: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``(z - h_target)²`` (m²)."""
    return (base_height - target).square()


def orientation_l2(projected_gravity: torch.Tensor) -> torch.Tensor:
    """``g_x² + g_y²`` of the body-frame gravity direction: 0 when level."""
    return projected_gravity[..., :2].square().sum(-1)


def lin_vel_z_l2(lin_vel_z: torch.Tensor) -> torch.Tensor:
    """Vertical base velocity squared (m²/s²)."""
    return lin_vel_z.square()


def ang_vel_xy_l2(ang_vel_xy: torch.Tensor) -> torch.Tensor:
    """Roll and pitch rates squared, summed (rad²/s²)."""
    return ang_vel_xy.square().sum(-1)


def foot_slip_l2(foot_vel_xy: torch.Tensor, foot_contact: torch.Tensor) -> torch.Tensor:
    """Horizontal speed² of feet on the ground, summed (m²/s²)."""
    return (foot_contact.float() * foot_vel_xy.square().sum(-1)).sum(-1)


def foot_obstacle_count(foot_obstacle_contact: torch.Tensor) -> torch.Tensor:
    """Feet touching an obstacle this step."""
    return foot_obstacle_contact.float().sum(-1)


# ------------------------------------------------------------------------------ configuration
CONTEXT_FIELDS: dict[str, str] = {
    "lin_vel_xy": "[N, 2] base linear velocity, heading frame (m/s)",
    "command_xy": "[N, 2] commanded (v_x, v_y) (m/s)",
    "ang_vel_z": "[N] base yaw rate (rad/s)",
    "command_z": "[N] commanded yaw rate (rad/s)",
    "foot_xy": "[N, 4, 2] foot positions, world (m)",
    "target_xy": "[N, 4, 2] planned footholds, world (m)",
    "swing": "[N, 4] scheduled swing (0/1)",
    "swing_progress": "[N, 4] φ_swing in [0, 1] (0 in stance)",
    "touchdown": "[N, 4] the foot landed on this step: floor contact after ≥ 2 steps without (0/1)",
    "foot_height": "[N, 4] sole height above the floor (m)",
    "clearance_reference": "[N, 4] z_ref = s·sqrt(sin(π φ)) + δz (m)",
    "strict_reference": "[N, 4] s·sin(π φ) (m)",
    "torque": "[N, 12] applied torques (N·m)",
    "joint_vel": "[N, 12] (rad/s)",
    "joint_pos": "[N, 12] (rad)",
    "joint_lower": "[12] lower joint limits (rad)",
    "joint_upper": "[12] upper joint limits (rad)",
    "action": "[N, 12] a_t",
    "previous_action": "[N, 12] a_{t-1}",
    "body_contact": "[N, 13] bool",
    "foot_contact": "[N, 4] bool",
    "foot_obstacle_contact": "[N, 4] bool",
    "base_height": "[N] base height above the floor (m)",
    "base_height_target": "[N] from the behaviour vector (m)",
    "projected_gravity": "[N, 3]",
    "lin_vel_z": "[N] (m/s)",
    "ang_vel_xy": "[N, 2] (rad/s)",
    "foot_vel_xy": "[N, 4, 2] world (m/s)",
}
"""Named tensors a reward term may read; the transform builds them once per step."""


@dataclass(frozen=True)
class RewardTerm:
    """One term: ``weight · function(*context[inputs], **params)``."""

    function: Callable[..., torch.Tensor]
    """A pure function returning ``[N]``."""
    weight: float
    """Multiplier (≥ 0). Primary: w in r_primary; penalty: w_k inside the exponential."""
    inputs: tuple[str, ...]
    """Context fields passed positionally (see :data:`CONTEXT_FIELDS`)."""
    params: dict = field(default_factory=dict)
    """Keyword arguments (σ, thresholds)."""

    def __post_init__(self):
        unknown = [i for i in self.inputs if i not in CONTEXT_FIELDS]
        if unknown:
            raise ValueError(f"RewardTerm {self.function.__name__}: unknown inputs {unknown}")
        if not self.weight >= 0:
            raise ValueError(f"RewardTerm {self.function.__name__}: weight must be >= 0, got {self.weight}")

    @property
    def name(self) -> str:
        return self.function.__name__


def _term(fn, weight, *inputs, **params) -> RewardTerm:
    return RewardTerm(fn, weight, tuple(inputs), dict(params))


def default_primary() -> tuple[RewardTerm, ...]:
    """The paper's r_primary (velocity tracking and r_sem over the swing), then two placement
    terms off by default (weight 0) that the avoidance experiments turn on: the touchdown
    reward and r_sem counted in the late swing only."""
    return (
        _term(velocity_tracking_exp, 1.0, "lin_vel_xy", "command_xy", "ang_vel_z", "command_z",
              sigma_lin=0.25, sigma_ang=0.25),
        _term(foothold_tracking_exp, 1.0, "foot_xy", "target_xy", "swing", sigma=0.01),
        _term(foothold_touchdown_exp, 0.0, "foot_xy", "target_xy", "touchdown", sigma=0.0004),
        _term(foothold_late_swing_exp, 0.0, "foot_xy", "target_xy", "swing_progress", sigma=0.0025, start=0.6),
    )


def default_penalties(strict_clearance: bool = False) -> tuple[RewardTerm, ...]:
    clearance = (_term(foot_height_l2, 20.0, "foot_height", "strict_reference", "swing") if strict_clearance
                 else _term(foot_clearance_relu, 20.0, "foot_height", "clearance_reference", "swing"))
    return (
        clearance,
        _term(gait_contact_mismatch, 0.1, "foot_contact", "swing"),
        _term(joint_torque_l2, 1e-4, "torque"),
        _term(joint_vel_l2, 1e-4, "joint_vel"),
        _term(joint_limit_relu, 1.0, "joint_pos", "joint_lower", "joint_upper", soft_fraction=0.9),
        _term(action_rate_l2, 0.005, "action", "previous_action"),
        _term(body_contact_count, 0.5, "body_contact"),
        _term(base_height_l2, 10.0, "base_height", "base_height_target"),
        _term(orientation_l2, 1.0, "projected_gravity"),
        _term(lin_vel_z_l2, 0.5, "lin_vel_z"),
        _term(ang_vel_xy_l2, 0.02, "ang_vel_xy"),
        _term(foot_slip_l2, 0.1, "foot_vel_xy", "foot_contact"),
        _term(foot_obstacle_count, 0.0, "foot_obstacle_contact"),
    )


@dataclass(frozen=True)
class RewardConfig:
    """The multiplicative reward of :class:`semloco.rl.transforms.MultiplicativeReward`."""

    primary: tuple[RewardTerm, ...] = field(default_factory=default_primary)
    """Task terms summed into r_primary (≥ 0)."""
    penalties: tuple[RewardTerm, ...] = field(default_factory=default_penalties)
    """Cost terms summed into Σ w_k c_k (≥ 0)."""
    penalty_scale: float = 1.0
    """c of ``exp(-c · Σ w_k c_k)``."""
    clearance_margin: float = 0.02
    """δz of the √sin clearance reference (m)."""

    def __post_init__(self):
        if not self.penalty_scale >= 0:
            raise ValueError(f"penalty_scale must be >= 0, got {self.penalty_scale}")
        names = [t.name for t in self.primary + self.penalties]
        if len(set(names)) != len(names):
            raise ValueError(f"reward term names must be unique, got {names}")

    @property
    def term_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.primary + self.penalties)

    def with_weight(self, name: str, weight: float) -> "RewardConfig":
        """A copy with term ``name``'s weight replaced."""
        from dataclasses import replace

        if name not in self.term_names:
            raise ValueError(f"no reward term {name!r}; terms: {', '.join(self.term_names)}")
        swap = lambda ts: tuple(replace(t, weight=weight) if t.name == name else t for t in ts)
        return replace(self, primary=swap(self.primary), penalties=swap(self.penalties))


def combine(primary: torch.Tensor, penalty: torch.Tensor, penalty_scale: float) -> torch.Tensor:
    """``r_primary · exp(-c · penalty)`` for ``[N]`` tensors (penalty ≥ 0)."""
    return primary * torch.exp(-penalty_scale * penalty)
