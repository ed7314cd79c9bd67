"""Unitree Go2 constants: names, joint order, default pose, limits and control figures.

This module is the one place these live; the MJCF in ``semloco/assets/go2.xml`` is written to
match it and the tests check the two against each other and against Pinocchio's view of the
same file. Units: metres, radians, N·m, rad/s.

Order conventions:

* legs / feet: ``FL, FR, RL, RR``;
* joints: leg-major, ``(hip, thigh, calf)`` within a leg, i.e. joint ``3*leg + part``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import torch

LEGS: tuple[str, ...] = ("FL", "FR", "RL", "RR")
"""Leg (and foot) order used by every tensor with a leg axis."""

JOINT_PARTS: tuple[str, ...] = ("hip", "thigh", "calf")
"""Joint order within a leg: abduction (x axis), hip pitch (y), knee (y)."""

JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{part}_joint" for leg in LEGS for part in JOINT_PARTS)
ACTUATOR_NAMES: tuple[str, ...] = tuple(f"{leg}_{part}" for leg in LEGS for part in JOINT_PARTS)
FOOT_GEOMS: tuple[str, ...] = tuple(f"{leg}_foot_geom" for leg in LEGS)
FOOT_SITES: tuple[str, ...] = tuple(f"{leg}_foot_site" for leg in LEGS)
BASE_BODY = "base"
ROOT_JOINT = "root"
IMU_SITE = "imu"
FLOOR_GEOM = "floor"
HOME_KEY = "home"

NUM_LEGS = len(LEGS)
NUM_JOINTS = len(JOINT_NAMES)

LEG_SIGN_X: tuple[float, ...] = (1.0, 1.0, -1.0, -1.0)
"""+1 for front legs, -1 for rear legs."""
LEG_SIGN_Y: tuple[float, ...] = (1.0, -1.0, 1.0, -1.0)
"""+1 for left legs, -1 for right legs."""

HIP_OFFSET = (0.1934, 0.0465, 0.0)
"""Hip joint position in the base frame for the FL leg; other legs by the sign pattern (m)."""
THIGH_OFFSET_Y = 0.0955
"""Thigh joint lateral offset from the hip joint (m)."""
THIGH_LENGTH = 0.213
CALF_LENGTH = 0.213
FOOT_RADIUS = 0.022
"""Foot sphere radius (m). Foot positions everywhere are the sphere centre."""

# Non-foot parts that count as "body contact": trunk (with head), then per leg hip/thigh/calf.
BODY_CONTACT_PARTS: tuple[str, ...] = ("trunk",) + tuple(
    f"{leg}_{part}" for leg in LEGS for part in JOINT_PARTS
)

# Default (stand) joint angles of unitree_rl_gym's Go2 configuration.
_DEFAULT_BY_PART = {
    "FL": (0.1, 0.8, -1.5),
    "FR": (-0.1, 0.8, -1.5),
    "RL": (0.1, 1.0, -1.5),
    "RR": (-0.1, 1.0, -1.5),
}
DEFAULT_JOINT_POS: tuple[float, ...] = tuple(v for leg in LEGS for v in _DEFAULT_BY_PART[leg])

_HIP_RANGE = (-1.0472, 1.0472)
_THIGH_RANGE_FRONT = (-1.5708, 3.4907)
_THIGH_RANGE_REAR = (-0.5236, 4.5379)
_CALF_RANGE = (-2.7227, -0.83776)


def _leg_ranges(leg: str) -> tuple[tuple[float, float], ...]:
    thigh = _THIGH_RANGE_FRONT if leg[0] == "F" else _THIGH_RANGE_REAR
    return (_HIP_RANGE, thigh, _CALF_RANGE)


JOINT_RANGES: tuple[tuple[float, float], ...] = tuple(r for leg in LEGS for r in _leg_ranges(leg))
"""(lower, upper) position limit per joint (rad)."""

TORQUE_LIMITS: tuple[float, ...] = tuple(
    lim for _ in LEGS for lim in (23.7, 23.7, 45.43)
)
"""Peak torque per joint (N·m)."""
VELOCITY_LIMITS: tuple[float, ...] = tuple(lim for _ in LEGS for lim in (30.1, 30.1, 15.7))
"""Joint speed limit per joint (rad/s)."""

KP = 20.0
"""PD stiffness (N·m/rad), the paper's and unitree_rl_gym's."""
KD = 0.5
"""PD damping (N·m·s/rad)."""
ACTION_SCALE = 0.25
"""Joint target = default pose + ACTION_SCALE · action."""
PHYSICS_DT = 0.005
"""MuJoCo time step (s)."""
DECIMATION = 4
"""Physics steps per policy step: 4 × 5 ms → 50 Hz."""
POLICY_DT = PHYSICS_DT * DECIMATION


def asset_path(name: str = "go2.xml") -> Path:
    """Path of a packaged asset (``go2.xml`` the robot, ``scene.xml`` robot + floor + sensors)."""
    return Path(str(resources.files("semloco") / "assets" / name))


def default_joint_pos(dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Default stand pose as a ``[12]`` tensor."""
    return torch.tensor(DEFAULT_JOINT_POS, dtype=dtype, device=device)


def joint_limits(dtype: torch.dtype = torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lower, upper)`` joint position limits as two ``[12]`` tensors."""
    t = torch.tensor(JOINT_RANGES, dtype=dtype, device=device)
    return t[:, 0], t[:, 1]


def nominal_hip_xy(dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Hip joint (x, y) of each leg in the base frame, ``[4, 2]`` (m)."""
    sx = torch.tensor(LEG_SIGN_X, dtype=dtype, device=device)
    sy = torch.tensor(LEG_SIGN_Y, dtype=dtype, device=device)
    return torch.stack([HIP_OFFSET[0] * sx, HIP_OFFSET[1] * sy], dim=-1)
