"""Frames, rotations and the local map grid, shared by the env, the maps and the planner.

Frames (see DESIGN.md):

* **world**: z up, the env's own world (each env has its own, the robot starts near the origin);
* **body**: the base link;
* **heading**: the world rotated by the base yaw only, origin at the base position projected on
  the floor. Maps and footholds live in the heading frame. A base pose in the plane is written
  ``base_pose = (x, y, yaw)`` in world coordinates, shape ``[..., 3]``.

Quaternions are MuJoCo's ``(w, x, y, z)``.
"""

from __future__ import annotations

import torch

# ---------------------------------------------------------------------------- the map grid
MAP_SHAPE: tuple[int, int] = (30, 24)
"""Cells along heading-frame x (forward) and y (left)."""
MAP_RESOLUTION = 0.05
"""Cell size (m)."""
MAP_X_RANGE: tuple[float, float] = (-0.75, 0.75)
"""Heading-frame x extent of the map window (m); cells are sampled at their centres."""
MAP_Y_RANGE: tuple[float, float] = (-0.6, 0.6)
"""Heading-frame y extent of the map window (m)."""
MAP_CHANNELS: tuple[str, ...] = ("elevation", "semantic")
MAP_WINDOW_RADIUS = (MAP_X_RANGE[1] ** 2 + MAP_Y_RANGE[1] ** 2) ** 0.5
"""Radius of the circle around the base that contains the map window at any yaw (m)."""


def map_cell_centres(dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Heading-frame (x, y) of every map cell centre, ``[30, 24, 2]``, x-major.

    ``x_i = -0.725 + 0.05 i`` and ``y_j = -0.575 + 0.05 j``.
    """
    nx, ny = MAP_SHAPE
    xs = MAP_X_RANGE[0] + MAP_RESOLUTION * (torch.arange(nx, dtype=dtype, device=device) + 0.5)
    ys = MAP_Y_RANGE[0] + MAP_RESOLUTION * (torch.arange(ny, dtype=dtype, device=device) + 0.5)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


# ---------------------------------------------------------------------------- planar frames
def rotate_2d(xy: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotate points ``xy [..., 2]`` by ``yaw`` (broadcast against ``xy[..., 0]``)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1)


def heading_to_world(xy: torch.Tensor, base_pose: torch.Tensor) -> torch.Tensor:
    """Heading-frame points ``[..., P, 2]`` to world, for ``base_pose [..., 3]``."""
    yaw = base_pose[..., 2:3]
    return rotate_2d(xy, yaw) + base_pose[..., None, :2]


def world_to_heading(xy: torch.Tensor, base_pose: torch.Tensor) -> torch.Tensor:
    """World points ``[..., P, 2]`` to the heading frame of ``base_pose [..., 3]``."""
    yaw = base_pose[..., 2:3]
    return rotate_2d(xy - base_pose[..., None, :2], -yaw)


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``[-pi, pi)``."""
    return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi


# ---------------------------------------------------------------------------- quaternions
def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]`` (w, x, y, z)."""
    w, xyz = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v + w * t + torch.cross(xyz, t, dim=-1)


def quat_rotate_inverse(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate world vectors ``v [..., 3]`` into the frame of ``q`` (apply q⁻¹)."""
    w, xyz = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v - w * t + torch.cross(xyz, t, dim=-1)


def quat_to_rpy(q: torch.Tensor) -> torch.Tensor:
    """Roll, pitch, yaw (intrinsic z-y-x) of ``q [..., 4]`` → ``[..., 3]`` (rad)."""
    w, x, y, z = q.unbind(-1)
    roll = torch.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = torch.asin(torch.clamp(2 * (w * y - z * x), -1.0, 1.0))
    yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return torch.stack([roll, pitch, yaw], dim=-1)


def yaw_to_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Quaternion of a pure yaw rotation, ``[...]`` → ``[..., 4]``."""
    half = 0.5 * yaw
    zero = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zero, zero, torch.sin(half)], dim=-1)


def projected_gravity(q: torch.Tensor) -> torch.Tensor:
    """Unit gravity direction in the body frame, ``[..., 3]`` (``(0, 0, -1)`` when level)."""
    g = torch.zeros(q.shape[:-1] + (3,), dtype=q.dtype, device=q.device)
    g[..., 2] = -1.0
    return quat_rotate_inverse(q, g)
