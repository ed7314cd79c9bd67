"""Go2 leg kinematics and centroidal momentum from the packaged MJCF (Pinocchio + CasADi).

The model is built with :func:`pinocchio.buildModelFromMJCF` from ``semloco/assets/go2.xml``,
the file the simulator loads, so the kinematic tree and the joint ranges have one source.

Frames and units: metres, radians. *Base frame* = the base link. A leg is
``hip (x axis) → thigh (y) → calf (y) → foot``; the foot point is the centre of the foot
sphere (the ``<LEG>_foot_site`` frame). Joint vectors are ``[..., 12]`` in the order of
:data:`semloco.robot.JOINT_NAMES`; per-foot quantities are ``[..., 4, ...]`` in the order of
:data:`semloco.robot.LEGS`.

Three ways to map a foot target to joint angles:

* :meth:`Go2Kinematics.inverse_kinematics`: the closed-form 3-DoF solution of each leg (every
  branch enumerated, the first inside the joint ranges kept), then a projected damped
  least-squares refinement on the joint box; batched in torch over any number of targets;
* :meth:`Go2Kinematics.inverse_kinematics_casadi`: one IPOPT problem per target, joint ranges as
  bounds and the knee-clearance constraints as inequalities; slow, the reference for the
  reachability boundary;
* :meth:`Go2Kinematics.reachable` wraps either into a reachability verdict with the residual
  and the margin to the nearest joint limit.

Knee clearance: with ``up`` the world vertical seen in the base frame, a solution must keep the
knee at least ``knee_clearance`` above its foot (``up·(knee − foot) ≥ knee_clearance``) and,
when the base height is known, the knee at least ``knee_floor_clearance`` above the floor.

Example::

    kin = Go2Kinematics()
    q = semloco.robot.default_joint_pos().expand(8, 12)
    feet = kin.foot_positions(q)                      # [8, 4, 3] base frame
    res = kin.reachable(feet)                         # targets in the base frame
    res.mask, res.joint_solution, res.residual, res.margin   # [8, 4], [8, 12], [8, 4], [8, 4]
    targets = kin.heading_targets_to_base(xy, base_height=0.27)   # ground footholds → base frame
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin
import torch

from semloco import robot
from semloco.geometry import quat_rotate

_LEG_JOINT_TYPES = ("JointModelRX", "JointModelRY", "JointModelRY")


@dataclass(frozen=True)
class ReachabilityResult:
    """Verdict of :meth:`Go2Kinematics.reachable` for targets ``[..., 4, 3]``."""

    mask: torch.Tensor
    """``[..., 4]`` bool: the leg reaches its target within tolerance, inside its joint ranges,
    with the knee-clearance constraints met."""
    joint_solution: torch.Tensor
    """``[..., 12]`` joint angles of the best solution found (rad), always inside the ranges."""
    residual: torch.Tensor
    """``[..., 4]`` distance from the foot at ``joint_solution`` to its target (m)."""
    margin: torch.Tensor
    """``[..., 4]`` distance of the leg's joints to their nearest range limit (rad, ≥ 0)."""
    knee_clearance: torch.Tensor
    """``[..., 4]`` smallest slack of the knee-clearance constraints at the solution (m);
    negative when violated."""


class _LegParams(NamedTuple):
    """Per-leg geometry (``[L, 3]`` each: one row per leg, or gathered per target)."""

    hip: torch.Tensor
    thigh: torch.Tensor
    knee: torch.Tensor
    foot: torch.Tensor
    lower: torch.Tensor
    upper: torch.Tensor
    default: torch.Tensor


@dataclass(frozen=True)
class IKResult:
    """Joint angles ``[..., 12]`` and per-foot residual distance ``[..., 4]`` (m)."""

    joint_pos: torch.Tensor
    residual: torch.Tensor


def _rot_x(angle: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    x, y, z = v.unbind(-1)
    return torch.stack([x, c * y - s * z, s * y + c * z], dim=-1)


def _rot_y(angle: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    x, y, z = v.unbind(-1)
    return torch.stack([c * x + s * z, y, -s * x + c * z], dim=-1)


def rpy_to_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` of roll-pitch-yaw ``[..., 3]``, ``R = Rz·Ry·Rx``.

    The convention of :func:`semloco.geometry.quat_to_rpy`.
    """
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    return torch.stack(
        [
            torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            torch.stack([-sp, cp * sr, cp * cr], -1),
        ],
        dim=-2,
    )


class Go2Kinematics:
    """Foot kinematics, leg IK and centroidal momentum of the Go2.

    Args:
        mjcf_path: robot MJCF (default: the packaged ``go2.xml``).
        dtype: float dtype of the torch computations (results are cast back to the input's
            float dtype).
    """

    def __init__(self, mjcf_path: str | Path | None = None, dtype: torch.dtype = torch.float64):
        path = Path(mjcf_path) if mjcf_path is not None else robot.asset_path("go2.xml")
        self.model = pin.buildModelFromMJCF(str(path))
        self.data = self.model.createData()
        self.dtype = dtype
        self._check_structure()
        m = self.model
        hip, thigh, knee, foot = [], [], [], []
        self._leg_joint_ids: list[tuple[int, int, int]] = []
        self.foot_frame_ids: tuple[int, ...] = tuple(m.getFrameId(s) for s in robot.FOOT_SITES)
        for leg, fid in zip(robot.LEGS, self.foot_frame_ids):
            ids = tuple(m.getJointId(f"{leg}_{part}_joint") for part in robot.JOINT_PARTS)
            self._leg_joint_ids.append(ids)
            hip.append(m.jointPlacements[ids[0]].translation)
            thigh.append(m.jointPlacements[ids[1]].translation)
            knee.append(m.jointPlacements[ids[2]].translation)
            foot.append(m.frames[fid].placement.translation)
        as_t = lambda rows: torch.tensor(np.array(rows), dtype=dtype)
        self.hip_offset = as_t(hip)
        """``[4, 3]`` hip (abduction) joint position in the base frame."""
        self.thigh_offset = as_t(thigh)
        """``[4, 3]`` thigh joint position in the hip frame."""
        self.knee_offset = as_t(knee)
        """``[4, 3]`` knee (calf) joint position in the thigh frame."""
        self.foot_offset = as_t(foot)
        """``[4, 3]`` foot centre in the calf frame."""
        lo = np.array(m.lowerPositionLimit[7:], dtype=float)
        hi = np.array(m.upperPositionLimit[7:], dtype=float)
        self.lower = torch.tensor(lo, dtype=dtype)
        """``[12]`` lower joint limits (rad) as Pinocchio read them from the MJCF."""
        self.upper = torch.tensor(hi, dtype=dtype)
        """``[12]`` upper joint limits (rad)."""
        self.total_mass = float(sum(inertia.mass for inertia in m.inertias))
        self._leg_params = _LegParams(
            self.hip_offset, self.thigh_offset, self.knee_offset, self.foot_offset,
            self.lower.reshape(robot.NUM_LEGS, 3), self.upper.reshape(robot.NUM_LEGS, 3),
            robot.default_joint_pos(dtype).reshape(robot.NUM_LEGS, 3))
        self._casadi_solvers = None

    # ------------------------------------------------------------------ model checks
    def _check_structure(self) -> None:
        m = self.model
        if m.nq != 7 + robot.NUM_JOINTS or m.joints[1].shortname() != "JointModelFreeFlyer":
            raise ValueError("the MJCF must have a free-flyer root and 12 leg joints")
        for j, name in enumerate(robot.JOINT_NAMES):
            jid = m.getJointId(name)
            if jid != j + 2 or m.idx_qs[jid] != 7 + j:
                raise ValueError(f"joint {name} is not at position {j} of the configuration")
            part = j % 3
            if m.joints[jid].shortname() != _LEG_JOINT_TYPES[part]:
                raise ValueError(f"joint {name} must be {_LEG_JOINT_TYPES[part]} for the leg IK")
            if not np.allclose(m.jointPlacements[jid].rotation, np.eye(3)):
                raise ValueError(f"joint {name} has a rotated placement; the leg IK assumes none")
        for site in robot.FOOT_SITES:
            if not m.existFrame(site):
                raise ValueError(f"the MJCF has no frame {site}")

    # ------------------------------------------------------------------ input checks
    def _as_joint_pos(self, q, name: str = "q") -> torch.Tensor:
        q = torch.as_tensor(q)
        if q.ndim < 1 or q.shape[-1] != robot.NUM_JOINTS:
            raise ValueError(f"{name} must have shape [..., 12], got {tuple(q.shape)}")
        if not torch.isfinite(q).all():
            raise ValueError(f"{name} contains NaN or inf")
        return q

    def _as_targets(self, targets, name: str = "foot_targets") -> torch.Tensor:
        t = torch.as_tensor(targets)
        if t.ndim < 2 or t.shape[-2:] != (robot.NUM_LEGS, 3):
            raise ValueError(f"{name} must have shape [..., 4, 3], got {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise ValueError(f"{name} contains NaN or inf")
        return t

    @staticmethod
    def _out_dtype(t: torch.Tensor) -> torch.dtype:
        return t.dtype if t.is_floating_point() else torch.get_default_dtype()

    # ------------------------------------------------------------------ forward kinematics
    def _legs(self, index: torch.Tensor | None = None) -> _LegParams:
        """Leg geometry and ranges, ``[4, 3]`` each, or gathered per row for legs ``index [M]``."""
        p = self._leg_params
        return p if index is None else _LegParams(*(t[index] for t in p))

    def _leg_points(self, q: torch.Tensor, p: _LegParams | None = None) -> tuple[torch.Tensor, ...]:
        """Thigh joint, knee and foot positions ``[..., 4, 3]`` (base frame) of ``q [..., 4, 3]``
        (or of rows ``q [M, 3]`` with gathered parameters ``p``)."""
        p = self._leg_params if p is None else p
        a, t, c = q.unbind(-1)
        hip = p.hip.to(q)
        thigh_in_hip = p.thigh.to(q).expand(q.shape)
        knee_in_thigh = p.knee.to(q).expand(q.shape)
        foot_in_calf = p.foot.to(q).expand(q.shape)
        thigh_joint = hip + _rot_x(a, thigh_in_hip)
        knee = hip + _rot_x(a, thigh_in_hip + _rot_y(t, knee_in_thigh))
        foot = hip + _rot_x(a, thigh_in_hip + _rot_y(t, knee_in_thigh + _rot_y(c, foot_in_calf)))
        return thigh_joint, knee, foot

    def foot_positions(self, q) -> torch.Tensor:
        """Foot centres in the base frame: ``q [..., 12]`` (rad) → ``[..., 4, 3]`` (m)."""
        q = self._as_joint_pos(q)
        out = self._out_dtype(q)
        legs = q.to(self.dtype).reshape(q.shape[:-1] + (robot.NUM_LEGS, 3))
        return self._leg_points(legs)[2].to(out)

    def knee_positions(self, q) -> torch.Tensor:
        """Knee (calf joint) positions in the base frame, ``[..., 12]`` → ``[..., 4, 3]`` (m)."""
        q = self._as_joint_pos(q)
        out = self._out_dtype(q)
        legs = q.to(self.dtype).reshape(q.shape[:-1] + (robot.NUM_LEGS, 3))
        return self._leg_points(legs)[1].to(out)

    def leg_jacobians(self, q) -> torch.Tensor:
        """∂ foot_i / ∂ q_leg_i in the base frame, ``q [..., 12]`` → ``[..., 4, 3, 3]``.

        Entry ``[..., i, :, k]`` is the foot velocity of leg ``i`` per unit rate of its joint ``k``
        (hip, thigh, calf); a foot does not depend on the other legs' joints.
        """
        q = self._as_joint_pos(q)
        out = self._out_dtype(q)
        legs = q.to(self.dtype).reshape(q.shape[:-1] + (robot.NUM_LEGS, 3))
        return self._leg_jacobians(legs).to(out)

    def _leg_jacobians(self, legs: torch.Tensor, p: _LegParams | None = None) -> torch.Tensor:
        p = self._leg_params if p is None else p
        thigh_joint, knee, foot = self._leg_points(legs, p)
        hip = p.hip.to(legs).expand(foot.shape)
        ex = torch.zeros_like(foot)
        ex[..., 0] = 1.0
        ey = torch.zeros_like(foot)
        ey[..., 1] = 1.0
        pitch_axis = _rot_x(legs[..., 0], ey)  # thigh and calf axes after the abduction
        cols = [
            torch.cross(ex, foot - hip, dim=-1),
            torch.cross(pitch_axis, foot - thigh_joint, dim=-1),
            torch.cross(pitch_axis, foot - knee, dim=-1),
        ]
        return torch.stack(cols, dim=-1)

    def foot_positions_pinocchio(self, q) -> torch.Tensor:
        """Reference foot FK through Pinocchio's C++ (one call per configuration), same contract
        as :meth:`foot_positions`."""
        q = self._as_joint_pos(q)
        flat = q.reshape(-1, robot.NUM_JOINTS).to(torch.float64).numpy()
        out = np.empty((flat.shape[0], robot.NUM_LEGS, 3))
        qfull = pin.neutral(self.model)
        for n, qj in enumerate(flat):
            qfull[7:] = qj
            pin.framesForwardKinematics(self.model, self.data, qfull)
            for i, fid in enumerate(self.foot_frame_ids):
                out[n, i] = self.data.oMf[fid].translation
        return torch.from_numpy(out).reshape(q.shape[:-1] + (robot.NUM_LEGS, 3)).to(self._out_dtype(q))

    def leg_jacobians_pinocchio(self, q) -> torch.Tensor:
        """Reference leg Jacobians from :func:`pinocchio.computeFrameJacobian`, same contract as
        :meth:`leg_jacobians`."""
        q = self._as_joint_pos(q)
        flat = q.reshape(-1, robot.NUM_JOINTS).to(torch.float64).numpy()
        out = np.empty((flat.shape[0], robot.NUM_LEGS, 3, 3))
        qfull = pin.neutral(self.model)
        for n, qj in enumerate(flat):
            qfull[7:] = qj
            pin.computeJointJacobians(self.model, self.data, qfull)
            pin.updateFramePlacements(self.model, self.data)
            for i, fid in enumerate(self.foot_frame_ids):
                jac = pin.getFrameJacobian(
                    self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
                )
                out[n, i] = jac[:3, 6 + 3 * i : 9 + 3 * i]
        return torch.from_numpy(out).reshape(q.shape[:-1] + (robot.NUM_LEGS, 3, 3)).to(self._out_dtype(q))

    # ------------------------------------------------------------------ frames for targets
    def heading_targets_to_base(self, foothold_xy, base_height, base_rpy=0.0,
                                foot_height: float = robot.FOOT_RADIUS) -> torch.Tensor:
        """Ground footholds in the heading frame → foot-centre targets in the base frame.

        Args:
            foothold_xy: ``[..., 4, 2]`` heading-frame (x, y) of each foot (m).
            base_height: base height above the floor, scalar or ``[...]`` (m).
            base_rpy: base roll, pitch (yaw ignored: the heading frame follows it), scalar 0 or
                ``[..., 3]`` (rad).
            foot_height: height of the foot centre above the floor (m); default the foot radius.

        Returns:
            ``[..., 4, 3]`` targets in the base frame, for :meth:`reachable`.
        """
        xy = torch.as_tensor(foothold_xy)
        if xy.ndim < 2 or xy.shape[-2:] != (robot.NUM_LEGS, 2):
            raise ValueError(f"foothold_xy must have shape [..., 4, 2], got {tuple(xy.shape)}")
        dtype = self._out_dtype(xy)
        xy = xy.to(self.dtype)
        batch = xy.shape[:-2]
        h = torch.as_tensor(base_height, dtype=self.dtype)
        rpy = self._as_rpy(base_rpy, batch)
        rpy = torch.cat([rpy[..., :2], torch.zeros_like(rpy[..., 2:])], dim=-1)
        if not (torch.isfinite(xy).all() and torch.isfinite(h).all()):
            raise ValueError("foothold_xy and base_height must be finite")
        if (h <= 0).any():
            raise ValueError("base_height must be positive")
        h = h.expand(batch) if h.ndim == 0 else h
        z = (foot_height - h)[..., None].expand(xy.shape[:-1])
        rel = torch.cat([xy, z[..., None]], dim=-1)  # heading frame, relative to the base
        rot = rpy_to_matrix(rpy)  # base orientation in the heading frame
        return torch.einsum("...ji,...lj->...li", rot, rel).to(dtype)

    def _as_rpy(self, base_rpy, batch) -> torch.Tensor:
        rpy = torch.as_tensor(base_rpy, dtype=self.dtype)
        if rpy.ndim == 0:
            rpy = rpy.expand(3)
        if rpy.shape[-1] != 3:
            raise ValueError(f"base_rpy must be a scalar or have shape [..., 3], got {tuple(rpy.shape)}")
        if not torch.isfinite(rpy).all():
            raise ValueError("base_rpy contains NaN or inf")
        return rpy.expand(tuple(batch) + (3,)) if rpy.ndim == 1 else rpy

    def _up_vector(self, base_rpy, batch) -> torch.Tensor:
        """World vertical in the base frame, ``[..., 1, 3]`` broadcastable against legs."""
        rot = rpy_to_matrix(self._as_rpy(base_rpy, batch))
        return rot[..., 2, :][..., None, :]

    # ------------------------------------------------------------------ inverse kinematics
    def _analytic_leg_ik(self, target: torch.Tensor, p: _LegParams | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """Closed-form leg IK, both abduction branches: ``target [..., 4, 3]`` (base frame) →
        candidates ``[2, ..., 4, 3]`` and a ``[2, ..., 4]`` flag (exact, inside the ranges)."""
        p = self._leg_params if p is None else p
        rel = target - p.hip.to(target)
        dy = p.thigh[..., 1].to(target)  # signed lateral offset of the thigh joint
        l1 = -p.knee[..., 2].to(target)
        fx, l2 = p.foot[..., 0].to(target), -p.foot[..., 2].to(target)
        l2e = torch.sqrt(fx * fx + l2 * l2)
        calf_bend = torch.atan2(fx, l2)  # the foot sits slightly behind the calf axis
        lower, upper = p.lower.to(target), p.upper.to(target)
        ry, rz = rel[..., 1], rel[..., 2]
        plane_sq = ry * ry + rz * rz - dy * dy
        exists = plane_sq >= 0
        sols, oks = [], []
        for sign in (-1.0, 1.0):  # foot below (usual) or above the thigh joint
            zp = sign * torch.sqrt(plane_sq.clamp_min(0))
            a = torch.atan2(rz, ry) - torch.atan2(zp, dy)
            xp = rel[..., 0]
            d_sq = xp * xp + zp * zp
            cos_knee = (d_sq - l1 * l1 - l2e * l2e) / (2 * l1 * l2e)
            ok = exists & (cos_knee.abs() <= 1)
            c = calf_bend - torch.acos(cos_knee.clamp(-1, 1))  # knee folds backwards (c < 0)
            u_x = -l2e * torch.sin(c - calf_bend)
            u_z = -l1 - l2e * torch.cos(c - calf_bend)
            t = torch.atan2(xp, zp) - torch.atan2(u_x, u_z)
            q = torch.stack([a, t, c], dim=-1)
            # bring each angle into [lower, lower + 2π) so the range test sees its representative
            q = lower + torch.remainder(q - lower, 2 * math.pi)
            ok = ok & ((q <= upper + 1e-9).all(-1))
            sols.append(q)
            oks.append(ok)
        return torch.stack(sols), torch.stack(oks)

    def _dls_refine(self, legs, target, iterations: int, damping: float, p: _LegParams | None = None):
        p = self._leg_params if p is None else p
        lower, upper = p.lower.to(target), p.upper.to(target)
        eye = torch.eye(3, dtype=target.dtype)
        def dls_step(jac, err):
            jjt = jac @ jac.transpose(-1, -2) + (damping**2) * eye
            return (jac.transpose(-1, -2) @ torch.linalg.solve(jjt, err[..., None]))[..., 0]

        for _ in range(iterations):
            err = target - self._leg_points(legs, p)[2]
            jac = self._leg_jacobians(legs, p)
            step = dls_step(jac, err)
            # joints pinned at a limit and pushed outwards leave the step (active set), so the
            # free joints still move towards the target instead of stalling at the box corner
            pinned = ((legs <= lower + 1e-12) & (step < 0)) | ((legs >= upper - 1e-12) & (step > 0))
            step = torch.where(pinned.any(-1, keepdim=True),
                               dls_step(jac * (~pinned)[..., None, :], err), step)
            legs = torch.minimum(torch.maximum(legs + step, lower), upper)
        residual = (target - self._leg_points(legs, p)[2]).norm(dim=-1)
        return legs, residual

    def _closest_approach(self, target, iterations: int, p: _LegParams | None = None):
        """Projected DLS from three seeds (both closed-form branches clamped to the ranges, and
        the default pose); the nearest approach per leg wins. ``[..., 4, 3]`` (or rows ``[M, 3]``
        with gathered ``p``) → legs, residual."""
        p = self._leg_params if p is None else p
        lower, upper = p.lower.to(target), p.upper.to(target)
        sols, _ = self._analytic_leg_ik(target, p)
        default = p.default.to(target).expand(target.shape)
        seeds = torch.stack([
            torch.where(torch.isfinite(s).all(-1, keepdim=True),
                        torch.minimum(torch.maximum(s, lower), upper), default)
            for s in sols
        ] + [default])
        legs, residual = self._dls_refine(seeds, target.expand(seeds.shape), iterations, 1e-3, p)
        best = residual.argmin(0)
        legs = torch.gather(legs, 0, best[None, ..., None].expand((1,) + legs.shape[1:]))[0]
        return legs, torch.gather(residual, 0, best[None])[0]

    def inverse_kinematics(self, foot_targets, q_init=None, iterations: int = 30,
                           damping: float = 1e-3) -> IKResult:
        """Leg IK under the joint ranges, batched: ``foot_targets [..., 4, 3]`` (base frame).

        Each leg starts from its closed-form solution: of the branches inside the ranges, the
        one nearer ``q_init`` when given, else the one with the foot below the thigh joint (the
        standing posture); when no branch is in range, the clamped closed form, or ``q_init`` /
        the default pose when the target is out of the leg's sphere. It then takes ``iterations`` projected
        damped least-squares steps ``Δq = Jᵀ(JJᵀ + λ²I)⁻¹ e`` clipped to the ranges. Targets out of
        reach end at a local closest approach, reported by the residual. Knee clearance is not
        imposed here (see :meth:`reachable`).
        """
        targets = self._as_targets(foot_targets)
        out = self._out_dtype(targets)
        target = targets.to(self.dtype)
        legs, _ = self._initial_solution(target, q_init)
        legs, residual = self._dls_refine(legs, target, iterations, damping)
        return IKResult(legs.flatten(-2).to(out), residual.to(out))

    def _initial_solution(self, target, q_init=None, up=None, base_height=None,
                          knee_clearance: float = 0.0, knee_floor_clearance: float = 0.0):
        """Best closed-form branch per leg (inside ranges, constraints met if given), else a seed."""
        batch = target.shape[:-2]
        lower = self.lower.to(target).reshape(robot.NUM_LEGS, 3)
        upper = self.upper.to(target).reshape(robot.NUM_LEGS, 3)
        if q_init is None:
            seed = robot.default_joint_pos(self.dtype).reshape(robot.NUM_LEGS, 3).expand(batch + (4, 3))
        else:
            seed = self._as_joint_pos(q_init, "q_init").to(self.dtype)
            seed = seed.reshape(seed.shape[:-1] + (4, 3)).expand(batch + (4, 3))
        sols, oks = self._analytic_leg_ik(target)
        if up is not None:
            for b in range(2):
                oks[b] = oks[b] & (self._clearance(sols[b], up, base_height, knee_clearance,
                                                   knee_floor_clearance) >= -1e-9)
        clamped = torch.minimum(torch.maximum(sols[0], lower), upper)
        fallback = torch.where(torch.isfinite(clamped).all(-1, keepdim=True), clamped, seed)
        first = oks[0]
        if q_init is not None:  # both branches valid: keep the one nearer the initial guess
            dist = (sols - seed).abs().sum(-1)
            first = oks[0] & ~(oks[1] & (dist[1] < dist[0]))
        legs = torch.where(oks[1][..., None], sols[1], fallback)
        legs = torch.where(first[..., None], sols[0], legs)
        return legs, oks[0] | oks[1]

    def _clearance(self, legs, up, base_height, knee_clearance, knee_floor_clearance):
        _, knee, foot = self._leg_points(legs)
        slack = ((knee - foot) * up).sum(-1) - knee_clearance
        if base_height is not None:
            floor = (knee * up).sum(-1) + base_height[..., None] - knee_floor_clearance
            slack = torch.minimum(slack, floor)
        return slack

    def _margin(self, legs):
        lower = self.lower.to(legs).reshape(robot.NUM_LEGS, 3)
        upper = self.upper.to(legs).reshape(robot.NUM_LEGS, 3)
        return torch.minimum(legs - lower, upper - legs).amin(-1)

    def reachable(self, foot_targets, base_height=None, base_rpy=0.0, *, method: str = "dls",
                  tolerance: float = 1e-3, knee_clearance: float = 0.0,
                  knee_floor_clearance: float = 0.02, iterations: int = 30) -> ReachabilityResult:
        """Whether each leg reaches its target, inside its joint ranges, knees clear.

        Args:
            foot_targets: ``[..., 4, 3]`` foot-centre targets in the **base frame** (m). For
                ground footholds in the heading frame use :meth:`heading_targets_to_base` first.
            base_height: base height above the floor, scalar or ``[...]`` (m); when given, the
                knee must also stay ``knee_floor_clearance`` above the floor.
            base_rpy: base roll/pitch/yaw, scalar 0 or ``[..., 3]`` (rad); only roll and pitch
                matter (they set which way is up for the knee constraints).
            method: ``"dls"`` (closed form + damped least squares, batched), ``"closed_form"``
                (closed form only: the targets it misses are not refined, so one out of reach by
                less than ``tolerance`` counts as unreachable, and their residual is that of the
                clamped closed form; the fastest, for dense grids) or ``"casadi"`` (IPOPT per
                target, the exact reference; slow).
            tolerance: largest residual (m) that still counts as reached.
            knee_clearance: least height of the knee above its foot (m).
            knee_floor_clearance: least height of the knee above the floor (m).
            iterations: damped least-squares steps (``"dls"`` only).
        """
        targets = self._as_targets(foot_targets)
        out = self._out_dtype(targets)
        target = targets.to(self.dtype)
        batch = target.shape[:-2]
        up = self._up_vector(base_rpy, batch)
        height = None
        if base_height is not None:
            height = torch.as_tensor(base_height, dtype=self.dtype)
            if not torch.isfinite(height).all():
                raise ValueError("base_height contains NaN or inf")
            height = height.expand(batch) if height.ndim == 0 else height
            if height.shape != batch:
                raise ValueError(f"base_height must be a scalar or have shape {tuple(batch)}")
        if method in ("dls", "closed_form"):
            legs, exact = self._initial_solution(target, None, up, height, knee_clearance,
                                                 knee_floor_clearance)
            residual = (target - self._leg_points(legs)[2]).norm(dim=-1)
            # an exact closed-form branch is kept as is; only the others need the search
            rest = ~exact
            if rest.any() and method == "dls":  # the hard targets, as rows with their leg's geometry
                leg_index = torch.arange(robot.NUM_LEGS).expand(rest.shape)[rest]
                refined, refined_residual = self._closest_approach(
                    target[rest], iterations, self._legs(leg_index))
                legs, residual = legs.clone(), residual.clone()
                legs[rest] = refined
                residual[rest] = refined_residual
        elif method == "casadi":
            legs, residual = self._casadi_solve(target, up, height, knee_clearance,
                                                knee_floor_clearance)
        else:
            raise ValueError(f"method must be 'dls', 'closed_form' or 'casadi', got {method!r}")
        clearance = self._clearance(legs, up, height, knee_clearance, knee_floor_clearance)
        margin = self._margin(legs)
        mask = (residual <= tolerance) & (clearance >= -1e-6) & (margin >= -1e-9)
        return ReachabilityResult(
            mask=mask,
            joint_solution=legs.flatten(-2).to(out),
            residual=residual.to(out),
            margin=margin.clamp_min(0).to(out),
            knee_clearance=clearance.to(out),
        )

    # ------------------------------------------------------------------ CasADi / IPOPT
    def _build_casadi_solvers(self):
        import casadi as ca

        solvers = []
        for i in range(robot.NUM_LEGS):
            q = ca.SX.sym("q", 3)
            p = ca.SX.sym("p", 8)  # target (3), up (3), base height, knee_clearance
            target, up, height, knee_min = p[0:3], p[3:6], p[6], p[7]

            def rx(a, v):
                return ca.vertcat(v[0], ca.cos(a) * v[1] - ca.sin(a) * v[2],
                                  ca.sin(a) * v[1] + ca.cos(a) * v[2])

            def ry(a, v):
                return ca.vertcat(ca.cos(a) * v[0] + ca.sin(a) * v[2], v[1],
                                  -ca.sin(a) * v[0] + ca.cos(a) * v[2])

            hip = ca.DM(self.hip_offset[i].tolist())
            thigh = ca.DM(self.thigh_offset[i].tolist())
            knee_off = ca.DM(self.knee_offset[i].tolist())
            foot_off = ca.DM(self.foot_offset[i].tolist())
            knee = hip + rx(q[0], thigh + ry(q[1], knee_off))
            foot = hip + rx(q[0], thigh + ry(q[1], knee_off + ry(q[2], foot_off)))
            err = foot - target
            g = ca.vertcat(ca.dot(up, knee - foot) - knee_min, ca.dot(up, knee) + height)
            nlp = {"x": q, "p": p, "f": ca.dot(err, err), "g": g}
            opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                    "ipopt.tol": 1e-12, "ipopt.max_iter": 200}
            solvers.append(ca.nlpsol(f"leg_ik_{robot.LEGS[i]}", "ipopt", nlp, opts))
        return solvers

    def _casadi_solve(self, target, up, height, knee_clearance, knee_floor_clearance):
        if self._casadi_solvers is None:
            self._casadi_solvers = self._build_casadi_solvers()
        batch = target.shape[:-2]
        flat_t = target.reshape(-1, robot.NUM_LEGS, 3).numpy()
        flat_up = up.expand(batch + (1, 3)).reshape(-1, 3).numpy()
        if height is None:
            flat_h = np.full(flat_t.shape[0], 1e3)  # floor constraint switched off
        else:
            flat_h = height.reshape(-1).numpy() - knee_floor_clearance
        lower = self.lower.reshape(4, 3).numpy()
        upper = self.upper.reshape(4, 3).numpy()
        default = np.array(robot.DEFAULT_JOINT_POS).reshape(4, 3)
        seeds_all, _ = self._analytic_leg_ik(target)
        seeds_all = seeds_all.reshape(2, -1, robot.NUM_LEGS, 3).numpy()
        legs = np.empty_like(flat_t)
        residual = np.empty(flat_t.shape[:2])
        for n in range(flat_t.shape[0]):
            params_tail = np.concatenate([flat_up[n], [flat_h[n], knee_clearance]])
            for i, solver in enumerate(self._casadi_solvers):
                params = np.concatenate([flat_t[n, i], params_tail])
                best_q, best_f = None, np.inf
                seeds = [default[i]] + [s[n, i] for s in seeds_all if np.isfinite(s[n, i]).all()]
                for seed in seeds:
                    sol = solver(x0=np.clip(seed, lower[i], upper[i]), p=params, lbx=lower[i],
                                 ubx=upper[i], lbg=0.0, ubg=np.inf)
                    qs = np.clip(np.array(sol["x"]).reshape(3), lower[i], upper[i])
                    g = np.array(sol["g"]).reshape(-1)
                    f = float(sol["f"]) if (g >= -1e-7).all() else np.inf
                    if f < best_f or best_q is None:
                        best_q, best_f = qs, f
                    if best_f < 1e-14:
                        break
                legs[n, i] = best_q
        legs_t = torch.from_numpy(legs).reshape(batch + (robot.NUM_LEGS, 3)).to(self.dtype)
        residual = (target - self._leg_points(legs_t)[2]).norm(dim=-1)
        return legs_t, residual

    def inverse_kinematics_casadi(self, foot_targets, base_height=None, base_rpy=0.0,
                                  knee_clearance: float = 0.0,
                                  knee_floor_clearance: float = 0.02) -> IKResult:
        """Leg IK by IPOPT, one problem per target: min ‖foot(q) − target‖² over the joint box,
        subject to the knee-clearance constraints (see :meth:`reachable`). ``[..., 4, 3]`` base
        frame → joints ``[..., 12]``, residual ``[..., 4]``."""
        targets = self._as_targets(foot_targets)
        out = self._out_dtype(targets)
        target = targets.to(self.dtype)
        batch = target.shape[:-2]
        height = None
        if base_height is not None:
            height = torch.as_tensor(base_height, dtype=self.dtype).expand(batch)
        legs, residual = self._casadi_solve(target, self._up_vector(base_rpy, batch), height,
                                            knee_clearance, knee_floor_clearance)
        return IKResult(legs.flatten(-2).to(out), residual.to(out))

    # ------------------------------------------------------------------ centroidal dynamics
    def _configurations(self, base_pos, base_quat, joint_pos):
        base_pos = torch.as_tensor(base_pos, dtype=torch.float64)
        base_quat = torch.as_tensor(base_quat, dtype=torch.float64)
        joint_pos = self._as_joint_pos(joint_pos, "joint_pos").to(torch.float64)
        batch = joint_pos.shape[:-1]
        if base_pos.shape != batch + (3,) or base_quat.shape != batch + (4,):
            raise ValueError(
                f"base_pos must be {tuple(batch) + (3,)} and base_quat {tuple(batch) + (4,)}, got "
                f"{tuple(base_pos.shape)} and {tuple(base_quat.shape)}"
            )
        quat_xyzw = base_quat[..., [1, 2, 3, 0]]
        quat_xyzw = quat_xyzw / quat_xyzw.norm(dim=-1, keepdim=True)
        q = torch.cat([base_pos, quat_xyzw, joint_pos], dim=-1)
        if not torch.isfinite(q).all():
            raise ValueError("base pose or joint_pos contains NaN or inf")
        return q.reshape(-1, self.model.nq).numpy(), batch

    def centroidal_momentum(self, base_pos, base_quat, joint_pos, base_lin_vel, base_ang_vel,
                            joint_vel) -> torch.Tensor:
        """Centroidal momentum ``h_G = [m·v_com, L_com]`` ``[..., 6]`` (world axes, about the CoM).

        Args follow the env's raw state (:mod:`semloco.keys`): ``base_pos [..., 3]`` world,
        ``base_quat [..., 4]`` (w, x, y, z), ``joint_pos [..., 12]``, ``base_lin_vel`` and
        ``base_ang_vel [..., 3]`` in the **body** frame, ``joint_vel [..., 12]``. Computed by
        :func:`pinocchio.computeCentroidalMomentum`, one call per sample.
        """
        q, batch = self._configurations(base_pos, base_quat, joint_pos)
        v = torch.cat(
            [torch.as_tensor(x, dtype=torch.float64) for x in (base_lin_vel, base_ang_vel, joint_vel)],
            dim=-1,
        )
        if v.shape != batch + (self.model.nv,):
            raise ValueError(f"velocities must total {self.model.nv} per sample, got {tuple(v.shape)}")
        v = v.reshape(-1, self.model.nv).numpy()
        out = np.empty((q.shape[0], 6))
        for n in range(q.shape[0]):
            hg = pin.computeCentroidalMomentum(self.model, self.data, q[n], v[n])
            out[n, :3] = hg.linear
            out[n, 3:] = hg.angular
        return torch.from_numpy(out).reshape(batch + (6,))

    def centroidal_inertia(self, base_pos, base_quat, joint_pos) -> tuple[torch.Tensor, torch.Tensor]:
        """Composite rigid-body inertia about the CoM ``[..., 3, 3]`` (world axes, kg·m²) and the
        CoM position ``[..., 3]`` (world), from :func:`pinocchio.ccrba`."""
        q, batch = self._configurations(base_pos, base_quat, joint_pos)
        inertia = np.empty((q.shape[0], 3, 3))
        com = np.empty((q.shape[0], 3))
        zero_v = np.zeros(self.model.nv)
        for n in range(q.shape[0]):
            pin.ccrba(self.model, self.data, q[n], zero_v)
            inertia[n] = self.data.Ig.inertia
            com[n] = self.data.com[0]
        return (torch.from_numpy(inertia).reshape(batch + (3, 3)),
                torch.from_numpy(com).reshape(batch + (3,)))

    def world_foot_positions(self, base_pos, base_quat, joint_pos) -> torch.Tensor:
        """Foot centres in the world, ``[..., 4, 3]``, from the base pose and joint angles."""
        feet = self.foot_positions(joint_pos).to(torch.float64)
        quat = torch.as_tensor(base_quat, dtype=torch.float64)[..., None, :].expand(feet.shape[:-1] + (4,))
        return quat_rotate(quat, feet) + torch.as_tensor(base_pos, dtype=torch.float64)[..., None, :]
