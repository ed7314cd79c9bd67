"""The scripted "blind-walk" gait: foot trajectories from the gait clock, joints by IK.

No learning and no perception: a reference policy for the benchmark and the analysis scripts,
open loop (it reads only the clock, the command and, optionally, the planner's footholds).
Each step, for each foot, the gait clock (:mod:`semloco.planning.gait`: four-beat walk, duty
0.75) says stance or swing:

* **stance** sweeps the foot backwards in a straight line under the hip, from its Raibert
  touchdown point ``P_td`` (:func:`semloco.planning.raibert_footholds`) to the mirrored lift-off
  point ``2·P_nom − P_td``, at the commanded velocity;
* **swing** carries it forwards from lift-off to ``P_td`` with a cosine horizontal profile and
  the √sin height profile ``s_feet·√sin(π φ_swing)`` of the swing-clearance reference.

Foot targets are in the base frame of a level base at ``base_height``; the closed-form leg IK of
:class:`semloco.kinematics.Go2Kinematics` turns them into joint angles. The Go2's PD servo
(kp 20, kd 0.5) is soft, so three feed-forward terms make the joints go where the IK says:

* ``weight_feedforward``: stance legs add ``Jᵀ f / kp`` so that the servo holds the robot's weight
  ``f`` (shared by the stance feet) at the IK posture instead of sagging under it;
* ``dynamics_feedforward``: ``(M q̈_d + kd q̇_d) / kp`` with each leg's joint-space inertia M, so
  that the servo tracks the trajectory instead of lagging it (plus a small ``phase_lead``);
* ``sway_gain``: the base shifts towards the support triangle of the three stance feet during
  each swing (a crawl's body sway), without which the walk tips towards its lifted foot.

The default gait was tuned on :class:`semloco.envs.Go2Env` (random search over these fields, then
local refinement, scored on speed error, drift, tilt, falls and body contacts at 0.4 m/s; see
``docs/kinematics.md``). The action is ``(q_target − default) / ACTION_SCALE``.

Everything is batched over envs (no Python loop over them).

Example::

    policy = ScriptedWalk()                      # TorchRL policy: reads step_count [, command]
    td = policy(env.reset())                     # writes "action" [N, 12]
    rollout = env.rollout(250, policy)

    # with the gait clock and the planner (the walk lands on the planned footholds):
    policy = ScriptedWalk(follow_planner=True)
    env = make_scripted_env(policy.config, EnvConfig(num_envs=8, density=15.0))
    rollout = env.rollout(250, policy)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from semloco import keys, robot
from semloco.geometry import heading_to_world, quat_rotate, quat_rotate_inverse, quat_to_rpy, rotate_2d, world_to_heading
from semloco.kinematics import Go2Kinematics
from semloco.planning import (
    WALK_DIAGONAL_SEQUENCE,
    corridor_height,
    BehaviourParams,
    foot_phases,
    nominal_footholds,
    predict_base_pose,
    raibert_footholds,
    swing_detour,
    swing_height_reference_strict,
    swing_mask,
    swing_progress,
    time_to_touchdown,
)

GRAVITY = 9.81


@dataclass(frozen=True)
class ScriptedWalkConfig:
    """Gait of :class:`ScriptedWalk` (m, s, Hz, rad, cycles)."""

    forward_speed: float = 0.4
    """v_x used when the input has no ``command`` (m/s)."""
    speed_gain: float = 0.7
    """The stance feet sweep at ``speed_gain ×`` the commanded velocity (+ ``forward_bias``)."""
    forward_bias: float = 0.14
    """Added to the commanded v_x of the sweep (m/s): swing feet brushing the floor push the
    robot back by about this much whatever the command."""
    frequency: float = 2.3
    """Gait frequency f (Hz)."""
    duty: float = 0.75
    """Stance fraction d of each foot's cycle."""
    phase_offsets: tuple[float, float, float] = WALK_DIAGONAL_SEQUENCE
    """Foot phase offsets (p, o, b) of :func:`semloco.planning.foot_phases`."""
    base_height: float = 0.30
    """Base height above the floor that the foot targets assume (m)."""
    swing_height: float = 0.07
    """Apex of the swing reference above the stance foot height, ``s_feet`` (m)."""
    swing_height_gain: float = 1.3
    """Scale of the commanded apex over ``swing_height``: the servo lifts the foot less."""
    stance_width: float = 0.365
    """Lateral distance between left and right nominal footholds (m)."""
    stance_length: float = 0.485
    """Longitudinal distance between front and rear nominal footholds (m)."""
    stance_x_offset: float = -0.035
    """Forward shift of all nominal footholds from the base origin (m)."""
    stance_depth: float = 0.007
    """Stance feet are aimed this far below the floor, preloading the contact (m)."""
    weight_feedforward: float = 0.7
    """Fraction of the robot's weight whose joint torques are fed forward through ``Jᵀ f / kp``."""
    dynamics_feedforward: float = 1.15
    """Fraction of ``(M·q̈_d + kd·q̇_d) / kp`` added to the targets (M: each leg's joint-space
    inertia at the default pose; q̇_d, q̈_d by central differences over one policy step)."""
    sway_gain: tuple[float, float] = (0.1, 0.3)
    """Fraction (along x, along y) of the way the base moves, each swing, towards the centroid of
    the three stance feet (0: no sway; 1: onto the centroid, a static crawl)."""
    sway_lead: float = 0.12
    """How early (cycles) the sway towards a swing's support triangle peaks, before mid-swing."""
    phase_lead: float = 0.055
    """The targets of phase ``t + phase_lead`` are sent at ``t`` (cycles)."""
    initial_phase: float = 0.0
    """Gait phase at step 0 when the phase comes from ``step_count``."""

    def __post_init__(self):
        for name in ("frequency", "base_height", "stance_width", "stance_length"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.duty < 1.0:
            raise ValueError(f"duty must lie in (0, 1), got {self.duty}")
        for name in ("swing_height", "swing_height_gain", "stance_depth", "weight_feedforward",
                     "dynamics_feedforward", "speed_gain"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if len(self.phase_offsets) != 3:
            raise ValueError(f"phase_offsets must hold 3 values, got {self.phase_offsets!r}")
        if len(self.sway_gain) != 2:
            raise ValueError(f"sway_gain must hold 2 values (x, y), got {self.sway_gain!r}")

    def behaviour(self) -> BehaviourParams:
        """The gait as the :class:`~semloco.planning.BehaviourParams` of the GaitClock, so that
        the clock and the planner run the same gait as this walk."""
        return BehaviourParams(base_height=self.base_height, swing_height=self.swing_height,
                               phase_offsets=self.phase_offsets, frequency=self.frequency,
                               duty=self.duty, stance_width=self.stance_width,
                               stance_length=self.stance_length)


class ScriptedWalk(TensorDictModuleBase):
    """The scripted walk as a TorchRL policy on a TensorDict ``[N]``.

    Reads ``gait_phase [N, 1]`` when present (the GaitClock's), else derives the phase from
    ``step_count [N, 1]``; reads ``command [N, 3]`` when present, else walks straight at
    ``config.forward_speed``. Writes ``action [N, 12]``.

    With ``follow_planner=True`` it also reads ``foot_target_world [N, 4, 2]``, ``foot_swing
    [N, 4]``, ``base_pose [N, 3]``, ``command`` and ``behaviour`` and lands each swing on the planner's foothold: the
    offset of the planned target from the planner's Raibert point (both in the heading frame of
    the predicted touchdown pose) is added to the swing's end, and kept for the stance that
    follows. That needs memory per env (the offset each foot stands on), reset where
    ``step_count`` is 0.

    Args:
        config: the gait.
        follow_planner: land on the planner's footholds instead of the Raibert points.
        kinematics: a :class:`Go2Kinematics` to share (built if omitted).
    """

    def __init__(self, config: ScriptedWalkConfig = ScriptedWalkConfig(), *,
                 follow_planner: bool = False, kinematics: Go2Kinematics | None = None):
        super().__init__()
        self.config = config
        self.follow_planner = follow_planner
        self.kin = kinematics if kinematics is not None else Go2Kinematics()
        self.in_keys = [keys.STEP_COUNT]
        if follow_planner:
            self.in_keys += [keys.FOOT_TARGET_WORLD, keys.FOOT_SWING, keys.BASE_POSE, keys.COMMAND,
                             keys.BEHAVIOUR]
        self.out_keys = ["action"]
        self.register_buffer("default_pos", robot.default_joint_pos(torch.float64), persistent=False)
        self.register_buffer("leg_inertia", self._leg_inertia(), persistent=False)
        self.register_buffer("leg_gravity", self._leg_gravity(), persistent=False)
        self._stand_offset: torch.Tensor | None = None   # [N, 4, 2] offset of the current stance
        self._swing_offset: torch.Tensor | None = None   # [N, 4, 2] offset the swing aims at
        self._was_swing: torch.Tensor | None = None      # [N, 4]

    swing_gravity_feedforward = False
    """Add each swing leg's own gravity torque (at the default pose, base level) to its targets."""

    def _leg_gravity(self) -> torch.Tensor:
        """Joint torques ``[4, 3]`` (N·m) that hold each leg's own weight at the default pose with
        the base level, from Pinocchio (without them the soft servo lets a swing leg sag)."""
        model, data = self.kin.model, self.kin.data
        q = pin.neutral(model)
        q[7:] = robot.DEFAULT_JOINT_POS
        return torch.tensor(pin.computeGeneralizedGravity(model, data, q)[6:], dtype=torch.float64).reshape(
            robot.NUM_LEGS, 3)

    def _leg_inertia(self) -> torch.Tensor:
        """Joint-space inertia of each leg at the default pose, ``[4, 3, 3]`` (kg·m², armature
        included), from Pinocchio's CRBA."""
        model, data = self.kin.model, self.kin.data
        q = pin.neutral(model)
        q[7:] = robot.DEFAULT_JOINT_POS
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        blocks = [mass[6 + 3 * i: 9 + 3 * i, 6 + 3 * i: 9 + 3 * i] for i in range(robot.NUM_LEGS)]
        return torch.tensor(np.array(blocks), dtype=torch.float64)

    # ------------------------------------------------------------------ pure parts
    def nominal_xy(self, dtype=torch.float64) -> torch.Tensor:
        """Nominal footholds ``[4, 2]`` relative to the base, heading frame (m)."""
        c = self.config
        sx = torch.tensor(robot.LEG_SIGN_X, dtype=dtype)
        sy = torch.tensor(robot.LEG_SIGN_Y, dtype=dtype)
        return torch.stack([0.5 * c.stance_length * sx + c.stance_x_offset,
                            0.5 * c.stance_width * sy], dim=-1)

    def sway_offset(self, foot_phase: torch.Tensor, feet_xy: torch.Tensor | None = None) -> torch.Tensor:
        """Base shift ``[N, 2]`` (heading frame, m) towards the support triangle of the swinging
        foot: ``gain · Σ_i w_i · (centroid of the feet j ≠ i)``, with ``w_i`` a raised-cosine window
        of half a cycle centred ``sway_lead`` before the middle of foot i's swing. Four windows a
        quarter cycle apart sum to one, so the shift glides from one triangle to the next.

        ``feet_xy [N, 4, 2]`` are the feet (heading frame, relative to the base); default the
        nominal stance, where the centroid of the other three feet is ``−P_i/3``."""
        c = self.config
        centre = 0.5 * (1.0 + c.duty) - c.sway_lead
        dist = torch.remainder(foot_phase - centre + 0.5, 1.0) - 0.5     # circular, [-0.5, 0.5)
        window = 0.5
        w = torch.where(dist.abs() < 0.5 * window,
                        0.5 + 0.5 * torch.cos(2 * torch.pi * dist / window), torch.zeros_like(dist))
        origin = torch.tensor([c.stance_x_offset, 0.0], dtype=foot_phase.dtype)
        feet = self.nominal_xy(foot_phase.dtype) if feet_xy is None else feet_xy.to(foot_phase.dtype)
        rel = feet - origin
        others = (rel.sum(-2, keepdim=True) - rel) / 3.0                   # centroid of the feet j ≠ i
        gain = torch.tensor(c.sway_gain, dtype=foot_phase.dtype)
        return gain * (w[..., None] * others).sum(-2)

    def foot_targets(self, gait_phase: torch.Tensor, command: torch.Tensor,
                     stand_offset: torch.Tensor | None = None,
                     swing_offset: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Base-frame foot targets ``[N, 4, 3]`` and swing flags ``[N, 4]`` at ``gait_phase [N]``
        for ``command [N, 3]``; ``stand_offset`` / ``swing_offset [N, 4, 2]`` shift the stance
        line and the swing's end from the Raibert-based ones (heading frame, m)."""
        c = self.config
        dtype = torch.float64
        t = torch.remainder(gait_phase.to(dtype) + c.phase_lead, 1.0)
        phi = foot_phases(t, torch.tensor(c.phase_offsets, dtype=dtype))  # [N, 4]
        swing = swing_mask(phi, c.duty)
        progress = swing_progress(phi, c.duty)
        nominal = self.nominal_xy(dtype).expand(phi.shape + (2,))
        sweep = c.speed_gain * command.to(dtype)
        sweep[..., 0] += c.forward_bias
        touchdown = raibert_footholds(nominal, sweep, c.frequency, c.duty)
        liftoff = 2 * nominal - touchdown
        zero = torch.zeros_like(touchdown)
        stand = zero if stand_offset is None else stand_offset.to(dtype)
        aim = zero if swing_offset is None else swing_offset.to(dtype)
        stance_s = (phi / c.duty).clamp(0, 1)[..., None]                  # 0 at touchdown → 1
        swing_s = (0.5 - 0.5 * torch.cos(torch.pi * progress))[..., None]  # 0 at lift-off → 1
        in_swing = (liftoff + stand) + (touchdown + aim - liftoff - stand) * swing_s
        in_stance = touchdown + stand + (liftoff - touchdown) * stance_s
        xy = torch.where(swing[..., None], in_swing, in_stance) - self.sway_offset(phi)[..., None, :]
        apex = c.swing_height * c.swing_height_gain
        lift = torch.where(swing, apex * torch.sqrt(swing_height_reference_strict(progress, 1.0)),
                           torch.full_like(progress, -c.stance_depth))
        z = robot.FOOT_RADIUS - c.base_height + lift
        return torch.cat([xy, z[..., None]], dim=-1), swing

    def joint_targets(self, gait_phase: torch.Tensor, command: torch.Tensor,
                      stand_offset: torch.Tensor | None = None,
                      swing_offset: torch.Tensor | None = None) -> torch.Tensor:
        """PD joint targets ``[N, 12]`` (rad) at ``gait_phase [N]`` for ``command [N, 3]``."""
        return self.servo_targets(lambda shift: self.foot_targets(gait_phase + shift, command, stand_offset,
                                                                  swing_offset))

    def servo_targets(self, targets_at) -> torch.Tensor:
        """PD joint targets ``[N, 12]`` (rad) for the base-frame foot targets of a gait:
        ``targets_at(shift)`` returns the targets ``[N, 4, 3]`` and swing flags ``[N, 4]`` at the
        gait phase ``t + shift`` (cycles); the neighbouring phases give the feed-forward terms."""
        c = self.config

        def pose(shift):
            targets, swing = targets_at(shift)
            ik = self.kin.inverse_kinematics(targets, q_init=self.default_pos, iterations=0)
            return ik.joint_pos.reshape(-1, robot.NUM_LEGS, 3), swing

        q, swing = pose(0.0)
        q_ff = q
        if c.dynamics_feedforward > 0:
            dt = robot.POLICY_DT
            q_next, _ = pose(c.frequency * dt)
            q_prev, _ = pose(-c.frequency * dt)
            qd = (q_next - q_prev) / (2 * dt)
            qdd = (q_next - 2 * q + q_prev) / dt**2
            torque = (self.leg_inertia.to(q) @ qdd[..., None])[..., 0] + robot.KD * qd
            q_ff = q_ff + c.dynamics_feedforward * torque / robot.KP
        if c.weight_feedforward > 0:
            stance = (~swing).to(q.dtype)
            share = stance / stance.sum(-1, keepdim=True).clamp_min(1.0)  # weight per stance foot
            force = torch.zeros(q.shape, dtype=q.dtype)
            force[..., 2] = -c.weight_feedforward * self.kin.total_mass * GRAVITY * share
            jac = self.kin.leg_jacobians(q.flatten(-2))                   # [N, 4, 3, 3]
            q_ff = q_ff + (jac.transpose(-1, -2) @ force[..., None])[..., 0] / robot.KP
        if self.swing_gravity_feedforward:
            q_ff = q_ff + swing[..., None].to(q.dtype) * self.leg_gravity.to(q) / robot.KP
        return torch.minimum(torch.maximum(q_ff.flatten(-2), self.kin.lower), self.kin.upper)

    def phase_from_steps(self, step_count: torch.Tensor) -> torch.Tensor:
        """Gait phase ``[N]`` after ``step_count [N, 1]`` policy steps."""
        c = self.config
        steps = step_count.reshape(-1).to(torch.float64)
        return torch.remainder(c.initial_phase + c.frequency * robot.POLICY_DT * steps, 1.0)

    # ------------------------------------------------------------------ planner following
    def planned_offset(self, tensordict: TensorDictBase, gait_phase: torch.Tensor) -> torch.Tensor:
        """Offset ``[N, 4, 2]`` of the planner's targets from its Raibert points, in the heading
        frame of each foot's predicted touchdown pose."""
        from semloco.planning import split_behaviour

        get = lambda k: tensordict.get(k).to(torch.float64)  # noqa: E731
        base_pose, command = get(keys.BASE_POSE), get(keys.COMMAND)
        b = split_behaviour(get(keys.BEHAVIOUR))
        phi = foot_phases(gait_phase.to(torch.float64), b.phase_offsets)
        touchdown_pose = predict_base_pose(base_pose[:, None, :], command[:, None, :],
                                           time_to_touchdown(phi, b.frequency))  # [N, 4, 3]
        target = world_to_heading(get(keys.FOOT_TARGET_WORLD)[:, :, None, :], touchdown_pose)[:, :, 0]
        raibert = raibert_footholds(nominal_footholds(b.stance_width, b.stance_length), command,
                                    b.frequency, b.duty)
        return target - raibert

    def _update_offsets(self, tensordict: TensorDictBase, gait_phase: torch.Tensor,
                        step_count: torch.Tensor | None) -> None:
        missing = [k for k in self.in_keys[1:] if k not in tensordict.keys()]
        if missing:
            raise KeyError(f"ScriptedWalk(follow_planner=True) needs {missing}: run it on an env "
                           f"with the GaitClock and FootholdPlanner transforms (make_scripted_env)")
        n = gait_phase.shape[0]
        offset = self.planned_offset(tensordict, gait_phase)
        t = torch.remainder(gait_phase.to(torch.float64) + self.config.phase_lead, 1.0)
        swing = swing_mask(foot_phases(t, torch.tensor(self.config.phase_offsets, dtype=torch.float64)),
                           self.config.duty)
        fresh = self._stand_offset is None or self._stand_offset.shape[0] != n
        if fresh:
            self._stand_offset, self._swing_offset = offset.clone(), offset.clone()
            self._was_swing = swing.clone()
            return
        if step_count is not None:  # envs that were reset start from the current plan
            new = (step_count.reshape(n) == 0)[:, None, None]
            self._stand_offset = torch.where(new, offset, self._stand_offset)
            self._swing_offset = torch.where(new, offset, self._swing_offset)
        landed = (self._was_swing & ~swing)[..., None]
        self._stand_offset = torch.where(landed, self._swing_offset, self._stand_offset)
        # the planner re-plans a foot from its scheduled lift-off, which lags this walk's
        # (phase_lead); before that its target is still the old foothold
        planning = swing & tensordict.get(keys.FOOT_SWING).reshape(n, robot.NUM_LEGS)
        self._swing_offset = torch.where(planning[..., None], offset, self._swing_offset)
        self._was_swing = swing.clone()

    # ------------------------------------------------------------------ TorchRL
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 1:
            raise ValueError(f"ScriptedWalk takes a tensordict of batch [N], got {tuple(tensordict.batch_size)}")
        n = tensordict.batch_size[0]
        step_count = tensordict.get(keys.STEP_COUNT) if keys.STEP_COUNT in tensordict.keys() else None
        if keys.GAIT_PHASE in tensordict.keys():
            phase = tensordict.get(keys.GAIT_PHASE).reshape(n).to(torch.float64)
        elif step_count is not None:
            phase = self.phase_from_steps(step_count)
        else:
            raise KeyError(f"ScriptedWalk needs {keys.GAIT_PHASE!r} or {keys.STEP_COUNT!r} in the input")
        if keys.COMMAND in tensordict.keys():
            command = tensordict.get(keys.COMMAND).reshape(n, 3).to(torch.float64)
        else:
            command = torch.zeros(n, 3, dtype=torch.float64)
            command[:, 0] = self.config.forward_speed
        if not torch.isfinite(phase).all() or not torch.isfinite(command).all():
            raise ValueError("ScriptedWalk: gait phase and command must be finite")
        stand = aim = None
        if self.follow_planner:
            self._update_offsets(tensordict, phase, step_count)
            stand, aim = self._stand_offset, self._swing_offset
        q = self.joint_targets(phase, command, stand, aim)
        action = (q - self.default_pos) / robot.ACTION_SCALE
        tensordict.set("action", action.to(torch.float32))
        return tensordict

    def options(self) -> dict:
        """The constructor's keyword options besides the gait and the kinematics."""
        return {"follow_planner": self.follow_planner}

    signature_version = 1
    """Bumped by hand when the walk's behaviour changes without its gait or options changing."""

    def signature(self) -> str:
        """What the walk does, as text: its class, version, gait and options (with the default
        kinematic model, two walks with the same signature act alike; the benchmark's cells of a
        built-in policy are keyed on it)."""
        return f"{type(self).__name__}/v{self.signature_version}({self.config!r}, {self.options()!r})"

    def with_config(self, **changes) -> "ScriptedWalk":
        """A copy with some gait fields changed (the kinematics are shared)."""
        return ScriptedWalk(replace(self.config, **changes), follow_planner=self.follow_planner,
                            kinematics=self.kin)


PLANNED_WALK_CONFIG = ScriptedWalkConfig(dynamics_feedforward=0.6)
"""The planned walk's gait: the scripted walk's, with less inertial feed-forward (with the swing
closed loop, 1.15 overshoots the targets; measured on flat ground at 0.4 m/s, ``docs/kinematics.md``)."""


class PlannedWalk(ScriptedWalk):
    """The scripted walk placing each swing foot, closed loop, on the planner's target.

    The model-based ceiling of the foothold planner: a controller that lands where it is told.
    Stance legs run the scripted walk's sweep from the point each foot actually landed on;
    every step, each swing foot's target is a point of a world-frame swing, from where the foot
    lifted off to the planner's target (``foot_target_world``; horizontal cosine profile, √sin
    height profile of apex ``swing_height · swing_height_gain``), expressed in the *measured*
    base frame (position and full orientation) and solved by leg IK. The feed-forward terms of
    :meth:`ScriptedWalk.servo_targets` see the same swing at the neighbouring phases with the base
    moved at its measured velocity; a swing leg also gets its own gravity torque fed forward, and
    ``swing_feedback ×`` the foot's current distance from its swing point is added to the aim (the
    soft servo's steady error). Until the planner starts the swing (its schedule lags this walk's
    ``phase_lead``) the swing aims at the open-loop touchdown point. The body sways towards the
    support the feet actually give (stance feet where they stand, swing feet where they will
    land), not the nominal one: with the planner's displaced footholds the nominal sway let 25 %
    of the track trials at ρ = 10 fall.

    **Detours.** A swing whose straight way crosses a box at least ``detour_height`` tall (the walk's
    sole clears about 8 cm at mid-swing) bends sideways around it: ``swing_detour`` gives the
    smaller of the left and right offsets that pass every such box with ``detour_clearance`` to
    spare beyond the foot radius, at most ``max_detour``, applied with a ``√sin`` profile over the
    horizontal progress (full at mid-swing, zero at both ends, so lift-off and landing points do not
    move; a box near either end is cleared by the smaller offset there, 0.77 of it a fifth of the
    way). The offset is recomputed every step from the lift-off point and the current target, so a
    target the planner moves mid-swing can move it too; boxes beside the straight way are not
    checked against the offset path. Measured on the virtual track (ρ = 10, 40 trials, ``analysis/collisions.py``): C 11.1 →
    7.4 % (swing collisions with boxes ≥ 8 cm tall 4.8 → 1.9 %), successes 95 → 82 %. Off with
    ``detour_height=None``.

    ``step_over=True`` raises each swing's apex over the tallest box on its straight way
    (:func:`semloco.planning.corridor_height`, + ``step_over_clearance``, at most ``max_apex``):
    measured on the track (virtual, ρ = 10, 20 trials) it lowered C from 11.7 to 10.1 % at the
    cost of 40 % of the successes (the soft servo's walk tips over on high steps), so it is off.

    Reads ``gait_phase`` or ``step_count``, ``command``, ``base_pos [N, 3]``, ``base_quat [N, 4]``,
    ``foot_pos [N, 4, 3]``, ``foot_target_world [N, 4, 2]`` and ``foot_swing [N, 4]``; writes
    ``action [N, 12]``. Keeps per env the lift-off points and the landing points of the feet,
    reset where ``step_count`` is 0.

    Example::

        policy = PlannedWalk()
        env = make_scripted_env(policy.config, EnvConfig(num_envs=8, density=15.0, obstacle_mode="virtual"))
        rollout = env.rollout(250, policy)
    """

    swing_gravity_feedforward = True
    signature_version = 2  # 2: swings detour around tall boxes

    def __init__(self, config: ScriptedWalkConfig = PLANNED_WALK_CONFIG, *,
                 kinematics: Go2Kinematics | None = None, swing_feedback: float = 0.7,
                 step_over: bool = False, step_over_clearance: float = 0.03, max_apex: float = 0.16,
                 detour_height: float | None = 0.06, detour_clearance: float = 0.02, max_detour: float = 0.12):
        super().__init__(config, kinematics=kinematics)
        if not swing_feedback >= 0:
            raise ValueError(f"swing_feedback must be >= 0, got {swing_feedback}")
        if not ((detour_height is None or detour_height >= 0) and detour_clearance >= 0 and max_detour >= 0):
            raise ValueError(f"detour_height (or None), detour_clearance and max_detour must be >= 0, got "
                             f"{detour_height}, {detour_clearance} and {max_detour}")
        self.detour_height = None if detour_height is None else float(detour_height)
        self.detour_clearance, self.max_detour = float(detour_clearance), float(max_detour)
        if not (step_over_clearance >= 0 and max_apex > 0):
            raise ValueError(f"step_over_clearance must be >= 0 and max_apex > 0, got "
                             f"{step_over_clearance} and {max_apex}")
        self.swing_feedback = float(swing_feedback)
        self.step_over = bool(step_over)
        self.step_over_clearance = float(step_over_clearance)
        self.max_apex = float(max_apex)
        self.in_keys = [keys.STEP_COUNT, keys.COMMAND, keys.BASE_POS, keys.BASE_QUAT, keys.BASE_LIN_VEL, keys.FOOT_POS,
                        keys.FOOT_TARGET_WORLD, keys.FOOT_RAIBERT_WORLD, keys.FOOT_SWING]
        self._liftoff: torch.Tensor | None = None      # [N, 4, 2] world xy where each swing began
        self._stand: torch.Tensor | None = None        # [N, 4, 2] planned offset of each stance
        self._walk_swing: torch.Tensor | None = None   # [N, 4] the walk's swing flags last step

    def options(self) -> dict:
        """The constructor's keyword options besides the gait and the kinematics."""
        return {"swing_feedback": self.swing_feedback, "step_over": self.step_over,
                "step_over_clearance": self.step_over_clearance, "max_apex": self.max_apex,
                "detour_height": self.detour_height, "detour_clearance": self.detour_clearance,
                "max_detour": self.max_detour}

    def with_config(self, **changes) -> "PlannedWalk":
        return PlannedWalk(replace(self.config, **changes), kinematics=self.kin, **self.options())

    def _phases(self, gait_phase: torch.Tensor) -> torch.Tensor:
        """The walk's own foot phases ``[N, 4]`` at ``gait_phase [N]`` (with the lead)."""
        c = self.config
        t = torch.remainder(gait_phase.to(torch.float64) + c.phase_lead, 1.0)
        return foot_phases(t, torch.tensor(c.phase_offsets, dtype=torch.float64))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 1:
            raise ValueError(f"PlannedWalk takes a tensordict of batch [N], got {tuple(tensordict.batch_size)}")
        missing = [k for k in self.in_keys[1:] if k not in tensordict.keys()]
        if missing:
            raise KeyError(f"PlannedWalk needs {missing}: run it on an env with the gait clock and the "
                           f"planner (make_scripted_env)")
        n = tensordict.batch_size[0]
        f64 = lambda k: tensordict.get(k).to(torch.float64)  # noqa: E731
        step_count = tensordict.get(keys.STEP_COUNT) if keys.STEP_COUNT in tensordict.keys() else None
        if keys.GAIT_PHASE in tensordict.keys():
            phase = f64(keys.GAIT_PHASE).reshape(n)
        elif step_count is not None:
            phase = self.phase_from_steps(step_count)
        else:
            raise KeyError(f"PlannedWalk needs {keys.GAIT_PHASE!r} or {keys.STEP_COUNT!r} in the input")
        command = f64(keys.COMMAND).reshape(n, 3)
        base_pos, quat = f64(keys.BASE_POS), f64(keys.BASE_QUAT)
        foot_xy = f64(keys.FOOT_POS)[..., :2]
        target_w = f64(keys.FOOT_TARGET_WORLD)
        offset_w = target_w - f64(keys.FOOT_RAIBERT_WORLD)
        for name, value in (("command", command), ("base_pos", base_pos), ("base_quat", quat),
                            ("foot_pos", foot_xy), ("foot_target_world", target_w), ("gait phase", phase)):
            if not torch.isfinite(value).all():
                raise ValueError(f"PlannedWalk: {name} must be finite")
        yaw = quat_to_rpy(quat)[:, 2]
        pose = torch.cat([base_pos[:, :2], yaw[:, None]], -1)
        swing = swing_mask(self._phases(phase), self.config.duty)
        # the planner's offset from its Raibert point, in the heading frame: the stance that
        # follows a landing runs the open-loop stance line shifted by it
        offset = rotate_2d(offset_w, -yaw[:, None])
        fresh = self._liftoff is None or self._liftoff.shape[0] != n
        if fresh:
            self._liftoff, self._stand, self._walk_swing = foot_xy.clone(), offset.clone(), swing.clone()
        elif step_count is not None:  # envs that were reset start from where their feet are
            new = (step_count.reshape(n) == 0)
            self._liftoff[new], self._stand[new], self._walk_swing[new] = foot_xy[new], offset[new], swing[new]
        lifting = swing & ~self._walk_swing
        landing = ~swing & self._walk_swing
        self._liftoff = torch.where(lifting[..., None], foot_xy, self._liftoff)
        self._stand = torch.where(landing[..., None], offset, self._stand)
        self._walk_swing = swing.clone()
        # the open-loop touchdown point, for swings the planner has not started yet
        touchdown = self.touchdown_points(command)                              # [N, 4, 2]
        planning = tensordict.get(keys.FOOT_SWING).reshape(n, robot.NUM_LEGS).bool()
        end_w = torch.where((planning & swing)[..., None], target_w, heading_to_world(touchdown, pose))
        stand = self._stand
        # the sway aims at the support the feet actually give: where the stance feet stand and
        # where the swing feet will land
        support = torch.where(swing[..., None], world_to_heading(end_w, pose), world_to_heading(foot_xy, pose))
        c = self.config
        apex = torch.full(swing.shape, c.swing_height * c.swing_height_gain, dtype=torch.float64)
        if self.step_over and keys.OBSTACLE_AABB in tensordict.keys():
            # lift the swing over the tallest box on its way (sole above its top by the clearance)
            tallest = corridor_height(self._liftoff, end_w, f64(keys.OBSTACLE_AABB), f64(keys.OBSTACLE_HEIGHT),
                                      tensordict.get(keys.OBSTACLE_VALID))
            apex = torch.maximum(apex, tallest + self.step_over_clearance)
            apex = apex.clamp_max(self.max_apex)
        detour = torch.zeros_like(end_w)
        if self.detour_height is not None and keys.OBSTACLE_AABB in tensordict.keys():
            detour = swing_detour(self._liftoff, end_w, f64(keys.OBSTACLE_AABB), f64(keys.OBSTACLE_HEIGHT),
                                  tensordict.get(keys.OBSTACLE_VALID), self.detour_height,
                                  robot.FOOT_RADIUS + self.detour_clearance, self.max_detour)   # [N, 4, 2]
        # the base's measured velocity (the sway included) moves it at the feed-forward's phases
        v_world = quat_rotate(quat, f64(keys.BASE_LIN_VEL))                      # [N, 3]
        phi = self._phases(phase)                                                # [N, 4], with the lead
        liftoff_point = 2 * self.nominal_xy(torch.float64) - touchdown            # the stance line's end
        stance_z = robot.FOOT_RADIUS - c.base_height - c.stance_depth

        def swing_points(shift):
            progress = ((phi + shift - c.duty) / (1.0 - c.duty)).clamp(0.0, 1.0)
            s_ = (0.5 - 0.5 * torch.cos(torch.pi * progress))[..., None]
            xy = self._liftoff + (end_w - self._liftoff) * s_ + detour * torch.sin(torch.pi * s_).clamp_min(0.0).sqrt()
            # ends as deep below the floor as the stance line starts: the foot lands on time
            z = (robot.FOOT_RADIUS - c.stance_depth * s_[..., 0]
                 + apex * torch.sqrt(swing_height_reference_strict(progress, 1.0)))
            return torch.cat([xy, z[..., None]], -1)                             # [N, 4, 3] world

        # the servo's steady error (a swing leg sags under its own weight): aim past the swing
        # point by a fraction of how far the foot is from it now
        correction = self.swing_feedback * (swing_points(0.0) - f64(keys.FOOT_POS))

        # Each foot keeps its current role (stance or swing) at the neighbouring phases of the
        # feed-forward, its progress clamped, so a role change never reads another step's points.
        def targets_at(shift):
            along = ((phi + shift) / c.duty).clamp(0.0, 1.0)[..., None]
            stance_xy = (touchdown + stand + (liftoff_point - touchdown) * along
                         - self.sway_offset(torch.remainder(phi + shift, 1.0), support)[..., None, :])
            stance = torch.cat([stance_xy, torch.full_like(stance_xy[..., :1], stance_z)], -1)
            world = swing_points(shift) + correction
            moved = base_pos + v_world * (shift / c.frequency)
            in_base = quat_rotate_inverse(quat[:, None].expand(-1, robot.NUM_LEGS, 4), world - moved[:, None])
            return torch.where(swing[..., None], in_base, stance), swing

        q = self.servo_targets(targets_at)
        action = (q - self.default_pos) / robot.ACTION_SCALE
        tensordict.set("action", action.to(torch.float32))
        return tensordict

    def touchdown_points(self, command: torch.Tensor) -> torch.Tensor:
        """The open-loop stance line's start ``[N, 4, 2]`` (heading frame, relative to the base)
        for ``command [N, 3]``: where :meth:`ScriptedWalk.foot_targets` puts a foot at touchdown."""
        c = self.config
        sweep = c.speed_gain * command.to(torch.float64)
        sweep[..., 0] += c.forward_bias
        nominal = self.nominal_xy(torch.float64).expand(command.shape[0], robot.NUM_LEGS, 2)
        return raibert_footholds(nominal, sweep, c.frequency, c.duty)


def make_scripted_env(config: ScriptedWalkConfig, env_config, command=(0.4, 0.0, 0.0), planner=None):
    """``Go2Env`` → fixed ``VelocityCommand`` → ``GaitClock`` (running ``config``'s gait) →
    ``FootholdPlanner``: the env a :class:`ScriptedWalk` (with or without ``follow_planner``)
    runs on, writing every key of the trajectory log (:mod:`semloco.trajlog`).

    Args:
        config: the walk's gait (the clock runs :meth:`ScriptedWalkConfig.behaviour`).
        env_config: a :class:`semloco.envs.EnvConfig`.
        command: the constant ``(v_x, v_y, ω_z)`` (m/s, rad/s).
        planner: a :class:`semloco.planning.FootholdPlannerConfig` (default: its defaults).
    """
    from torchrl.envs import Compose, TransformedEnv

    from semloco.envs import Go2Env
    from semloco.planning.transforms import (FootholdPlanner, FootholdPlannerConfig, GaitClock,
                                             GaitClockConfig)
    from semloco.rl.commands import CommandConfig, VelocityCommand

    planner = FootholdPlannerConfig() if planner is None else planner
    transforms = Compose(
        VelocityCommand(CommandConfig(fixed=tuple(float(v) for v in command))),
        GaitClock(GaitClockConfig(behaviour=config.behaviour())),
        FootholdPlanner(planner),
    )
    return TransformedEnv(Go2Env(env_config), transforms)


def record_scripted_walk(num_envs: int = 16, seconds: float = 8.0, *, density: float = 20.0,
                         follow_planner: bool = True, command=(0.4, 0.0, 0.0), seed: int = 0,
                         config: ScriptedWalkConfig = ScriptedWalkConfig(),
                         kinematics: Go2Kinematics | None = None, nthread: int | None = None):
    """Walk ``num_envs`` Go2s for ``seconds`` among virtual obstacles at ``density`` and return the
    log (:class:`semloco.trajlog.Trajectory`, ``[T + 1, N]`` with the reset state first).

    The env is :func:`make_scripted_env` (disk layout, random start yaw); envs that terminate are
    reset, the log's ``done`` marks where. Metadata: the policy, density, command and seed.
    """
    from semloco.envs import EnvConfig
    from semloco.trajlog import TrajectoryRecorder

    policy = ScriptedWalk(config, follow_planner=follow_planner, kinematics=kinematics)
    extra = {} if nthread is None else {"nthread": nthread}
    env = make_scripted_env(config, EnvConfig(num_envs=num_envs, obstacle_mode="virtual",
                                              density=float(density), seed=seed, **extra),
                            command=command)
    recorder = TrajectoryRecorder()
    td = env.reset()
    td.set("done", torch.zeros(num_envs, 1, dtype=torch.bool))
    recorder.append(td)
    for _ in range(int(round(seconds / robot.POLICY_DT))):
        td = env.step(policy(td)).get("next")
        recorder.append(td)
        done = td.get("done").reshape(-1)
        if done.any():  # partial reset: the other envs keep walking
            td.set("_reset", done[:, None].clone())
            td = env.reset(td)
    env.close()
    name = "scripted-walk" + ("+planner" if follow_planner else "")
    return recorder.to_trajectory(policy=name, density=float(density), command=list(command), seed=seed)
