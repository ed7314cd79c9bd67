"""``Go2Env``: N Unitree Go2s in MuJoCo as one batched TorchRL environment.

The env writes the raw state (keys in :mod:`semloco.keys`) and leaves observations and rewards to
transforms: its own ``reward`` is zero. One call to :meth:`step` applies the action as PD
position targets ``default + 0.25 · a`` (clipped to the joint ranges) and advances every env by
4 physics steps of 5 ms through MuJoCo's threaded rollout: a 50 Hz policy.

Raw state (``N`` envs, ``K`` obstacle slots; frames of :mod:`semloco.geometry`):

==========================  =================  ==================================================
key                         shape              meaning
==========================  =================  ==================================================
``base_pos``                [N, 3]             world position of the base (m)
``base_quat``               [N, 4]             world orientation (w, x, y, z)
``base_pose``               [N, 3]             planar pose (x, y, yaw), world
``base_lin_vel``            [N, 3]             body-frame linear velocity (m/s)
``base_ang_vel``            [N, 3]             body-frame angular velocity (rad/s)
``projected_gravity``       [N, 3]             gravity direction in the body frame
``joint_pos``/``joint_vel`` [N, 12]            rad, rad/s, order ``robot.JOINT_NAMES``
``joint_torque``            [N, 12]            applied actuator torque (N·m), last substep
``joint_target``            [N, 12]            PD target of the applied action (rad)
``foot_pos``/``foot_vel``   [N, 4, 3]          foot sphere centres, world (m, m/s)
``foot_contact``            [N, 4] bool        foot on the floor at the end of the step
``foot_obstacle_contact``   [N, 4] bool        rigid, movable: a MuJoCo contact with an obstacle
                                               during the step; virtual: the foot sphere overlaps
                                               a box
``body_contact``            [N, 13] bool       trunk, then hip/thigh/calf of each leg touched
                                               anything during the step (``robot.BODY_CONTACT_PARTS``)
``obstacle_*``              [N, K(, 4)]        the obstacle list: ``aabb`` world (x_min, y_min,
                                               x_max, y_max), ``height``, ``cost`` (fragility),
                                               ``label`` (semantic class), ``valid``
``obstacle_density``        [N, 1]             density of the env's layout (1/m²)
``step_count``              [N, 1] long        policy steps since reset
==========================  =================  ==================================================

Episodes end (``terminated``) on trunk contact, roll or pitch beyond ``max_tilt`` or a base below
``min_base_height``, and are ``truncated`` after ``episode_length_s``.

Movable obstacles (``obstacle_mode="movable"``, :mod:`semloco.envs.movable`): after every step the
obstacles within reach of the legs are handed to the env's pool of free bodies and those that
left it, at rest, go back to static geoms where they lie. ``obstacle_*`` always describe where the
obstacles are now: a pushed box's AABB moves, a tipped or turned one reports the footprint and
height of its rotated extents. :meth:`Go2Env.scene_harm` measures how much each env's scene was
disturbed since its reset.

Example:
    >>> from semloco.envs import Go2Env, EnvConfig
    >>> env = Go2Env(EnvConfig(num_envs=8, obstacle_mode="rigid", density=10.0, seed=0))
    >>> td = env.reset()
    >>> td["foot_pos"].shape, td["obstacle_aabb"].shape
    (torch.Size([8, 4, 3]), torch.Size([8, 58, 4]))
    >>> td = env.rand_step(td)
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from semloco import keys, robot
from semloco.envs.catalogue import SEMANTIC_CLASSES, class_table, semantic_class_physics
from semloco.envs.config import DomainRandomization, EnvConfig
from semloco.envs.layout import (Obstacles, recycle_disk, sample_disk_layout, sample_track_layout,
                                 stream_slots)
from semloco.envs.movable import (box_aabb, box_box_distance, box_extents, leg_box_distance, plan_swaps,
                                  tipped)
from semloco.envs.sim import BatchedSim
from semloco.geometry import projected_gravity, quat_rotate_inverse, quat_to_rpy, yaw_to_quat

__all__ = ["Go2Env", "EnvConfig", "DomainRandomization"]

REST_SPEED = 0.02
"""A free box slower than this (m/s) ..."""
REST_SPIN = 0.5
"""... and turning slower than this (rad/s) is at rest: it may go back to a static geom."""
PUSH_MARGIN = 0.01
"""A static box closer to a moving free box than that box's travel until the next pass plus this
(m) becomes a free body too (kicked boxes push boxes)."""
DISPLACED = 0.01
"""A box whose centre moved farther than this since its placement is displaced (m)."""


class Go2Env(EnvBase):
    """Batched Go2 environment; see the module docstring for its keys."""

    def __init__(self, config: EnvConfig = EnvConfig()):
        if not isinstance(config, EnvConfig):
            raise TypeError(f"config must be an EnvConfig, got {type(config).__name__}")
        self.config = config
        n, k = config.num_envs, config.num_obstacles
        super().__init__(device=config.device, batch_size=torch.Size([n]))
        self.num_envs, self.num_obstacles = n, k
        self.movable = config.obstacle_mode == "movable"
        self.num_dynamic = config.num_dynamic
        self.sim = BatchedSim(n, k, rigid=config.physical_obstacles, nthread=config.nthread,
                              decimation=robot.DECIMATION, dynamic_slots=self.num_dynamic)
        self._gen = torch.Generator()
        self._gen.manual_seed(config.seed)
        self._table = class_table(config.obstacle_classes)
        self._default = robot.default_joint_pos(torch.float64)
        lo, hi = robot.joint_limits(torch.float64)
        self._q_lo, self._q_hi = lo.numpy(), hi.numpy()
        self._home = torch.from_numpy(self.sim.home_state())
        # Per-env bookkeeping (CPU tensors).
        self.obstacles = Obstacles.empty(n, k)
        self.density = torch.full((n,), float(config.density))
        self.layout_index = torch.arange(n)
        self._slot_index = torch.full((n, k), -1, dtype=torch.long)
        self._track: Obstacles | None = None
        self._track_key: list[tuple[float, int] | None] = [None] * n
        self.stream_overflow = torch.zeros(n, dtype=torch.long)
        self._step_count = torch.zeros(n, dtype=torch.long)
        self._steps_since_refresh = 0
        self._prev_action = np.zeros((n, robot.NUM_JOINTS))
        self._joint_target = np.tile(self._default.numpy(), (n, 1))
        self._latency = torch.zeros(n, dtype=torch.bool)
        self._last_recycle_xy = torch.zeros(n, 2)
        self._last_contacts = {
            keys.FOOT_OBSTACLE_CONTACT: torch.zeros(n, 4, dtype=torch.bool),
            keys.BODY_CONTACT: torch.zeros(n, len(robot.BODY_CONTACT_PARTS), dtype=torch.bool),
        }
        # Movable mode: the pose of every obstacle of the layout ("records": the K slots on the disk,
        # the whole track layout on the track), the free body holding each slot, and counters.
        self._physics = semantic_class_physics()
        self._dyn_slot = torch.full((n, self.num_dynamic), -1, dtype=torch.long)
        self._rec: dict[str, torch.Tensor] | None = None
        self._slot_bottom = torch.zeros(n, k)
        self.dynamic_overflow = torch.zeros(n, dtype=torch.long)
        """Movable mode: obstacles found within reach with no free body left, summed over the
        episode's passes."""
        self.static_contact_steps = torch.zeros(n, dtype=torch.long)
        """Movable mode: steps of the episode on which the robot touched an obstacle that was a
        static geom (one the pool missed: for that step it was immovable)."""
        self.physics_failures = torch.zeros(n, dtype=torch.long)
        """Steps of the episode whose simulation diverged (MuJoCo reset the env to its initial
        pose); with movable obstacles the episode then terminates."""
        self._make_specs()

    # ------------------------------------------------------------------ public helpers
    @property
    def mj_model(self):
        """The compiled nominal ``mujoco.MjModel`` (before per-env obstacles and randomisation)."""
        return self.sim.nominal

    @property
    def models(self):
        """The N per-env ``MjModel`` copies (obstacles placed, randomised)."""
        return self.sim.models

    def set_density(self, density: torch.Tensor | float) -> None:
        """Obstacle density per env (1/m²), applied at each env's next reset."""
        d = torch.as_tensor(density, dtype=torch.float32).expand(self.num_envs).clone()
        if not torch.isfinite(d).all() or (d < 0).any():
            raise ValueError("density: must be finite and >= 0")
        cap = self.config.pool_density
        if (d > cap + 1e-6).any():
            raise ValueError(f"density: {float(d.max())} exceeds the pool's max_density {cap}")
        self.density = d

    def set_layout_index(self, index: torch.Tensor) -> None:
        """Track layout per env (``[N]`` long), applied at each env's next reset."""
        idx = torch.as_tensor(index, dtype=torch.long).expand(self.num_envs).clone()
        if (idx < 0).any():
            raise ValueError("layout index: must be >= 0")
        self.layout_index = idx

    def set_obstacles(self, env_mask: torch.Tensor, obstacles: Obstacles) -> None:
        """Replace the obstacle slots of envs ``env_mask [N]`` by ``obstacles`` (``[m, K]``) now.

        For hand-built scenes (tests, figures, custom evaluation). In the disk layout such
        obstacles are recycled like any other once the robot leaves them behind.
        """
        env_mask = torch.as_tensor(env_mask, dtype=torch.bool)
        m = int(env_mask.sum())
        if obstacles.valid.shape != (m, self.num_obstacles):
            raise ValueError(f"obstacles: expected leading shape ({m}, {self.num_obstacles}), "
                             f"got {tuple(obstacles.valid.shape)}")
        for name, t in (("xy", obstacles.xy), ("half", obstacles.half), ("height", obstacles.height),
                        ("cost", obstacles.cost)):
            if not torch.isfinite(t).all():
                raise ValueError(f"obstacles.{name}: non-finite values")
        if self.movable and self.config.layout == "track":
            raise ValueError("set_obstacles: a movable track env streams its own layout; use the disk layout")
        if self.movable:
            self._release_all(env_mask)
        self.obstacles.assign_envs(env_mask, obstacles)
        if self.movable:
            self._place_records(env_mask, torch.ones(m, self.num_obstacles, dtype=torch.bool), obstacles)
            self._slot_geometry(env_mask)
        self._write_obstacles(env_mask.nonzero().squeeze(1))
        if self.movable and self.num_dynamic > 0:
            self._swap(self.sim._sensor_out, env_mask)

    def free_bodies(self) -> torch.Tensor:
        """``[N, K]`` bool: the obstacle slots held by a free body now (movable mode; all False
        otherwise). The others are static geoms."""
        return self._held()

    def scene_harm(self, threshold: float = DISPLACED) -> dict[str, torch.Tensor]:
        """How much each env's scene was disturbed since its reset, ``[N]`` each.

        ``displaced``: obstacles whose centre moved more than ``threshold`` (m); ``displacement``:
        the sum of those centres' displacements (m); ``displaced_fragility``: the sum of their
        fragilities φ; ``tipped``: obstacles no longer on the face they were placed on
        (:func:`semloco.envs.movable.tipped`). Counted over the whole layout (the track's, or the
        disk's obstacles now in the pool); zero unless the obstacles are movable.
        """
        n = self.num_envs
        if not self.movable or self._rec is None:
            z = torch.zeros(n)
            return {"displaced": z.long(), "displacement": z, "displaced_fragility": z.clone(), "tipped": z.long()}
        rec = self._rec
        valid, cost = self._record_valid(), self._record_cost()
        moved = (rec["pos"] - rec["pos0"]).norm(dim=-1)
        disp = valid & (moved > threshold)
        return {
            "displaced": disp.sum(1),
            "displacement": torch.where(disp, moved, torch.zeros_like(moved)).sum(1),
            "displaced_fragility": torch.where(disp, cost, torch.zeros_like(cost)).sum(1),
            "tipped": (valid & tipped(rec["quat"])).sum(1),
        }

    # ------------------------------------------------------------------ full state (resume)
    _STATE_TENSORS = ("density", "layout_index", "_slot_index", "stream_overflow", "_step_count",
                      "_latency", "_last_recycle_xy", "_dyn_slot", "_slot_bottom", "dynamic_overflow",
                      "static_contact_steps", "physics_failures")

    def state_dict_full(self) -> dict:
        """Everything that evolves: physics state, obstacles, per-env model edits, counters and the
        generator, as tensors (loadable with ``torch.load(..., weights_only=True)``)."""
        sim = self.sim
        models = sim.models
        fb, bb, act = sim.floor_geom, sim.base_body, sim.actuator_ids
        out = {
            "sim_state": torch.from_numpy(sim.state.copy()),
            "sensor_last": torch.from_numpy(sim._sensor_out[:, -1].copy()),
            "prev_action": torch.from_numpy(self._prev_action.copy()),
            "joint_target": torch.from_numpy(self._joint_target.copy()),
            "steps_since_refresh": self._steps_since_refresh,
            "generator": self._gen.get_state(),
            "obstacles": {f: getattr(self.obstacles, f).clone() for f in _OBSTACLE_FIELDS},
            "physics": {
                "floor_friction": torch.tensor([m.geom_friction[fb, 0] for m in models]),
                "base_mass": torch.tensor([m.body_mass[bb] for m in models]),
                "base_ipos": torch.tensor(np.stack([m.body_ipos[bb] for m in models])),
                "gain": torch.tensor(np.stack([m.actuator_gainprm[act, 0] for m in models])),
                "bias": torch.tensor(np.stack([m.actuator_biasprm[act, :3] for m in models])),
                "force": torch.tensor(np.stack([m.actuator_forcerange[act] for m in models])),
            },
            "contacts": {k: (v.clone() if v is not None else torch.zeros(0)) for k, v in self._last_contacts.items()},
        }
        for name in self._STATE_TENSORS:
            out[name] = getattr(self, name).clone()
        if self._track is not None:
            out["track"] = {f: getattr(self._track, f).clone() for f in _OBSTACLE_FIELDS}
            out["track_key"] = [list(k) if k is not None else [] for k in self._track_key]
        if self._rec is not None:
            out["records"] = {name: t.clone() for name, t in self._rec.items()}
        return out

    def load_state_dict_full(self, state: dict) -> None:
        """Restore :meth:`state_dict_full` into an env built with the same config."""
        sim = self.sim
        sim.state[:] = state["sim_state"].numpy()
        sim._sensor_out[:, -1] = state["sensor_last"].numpy()
        self._prev_action = state["prev_action"].numpy().copy()
        self._joint_target = state["joint_target"].numpy().copy()
        self._steps_since_refresh = int(state["steps_since_refresh"])
        self._gen.set_state(state["generator"])
        for f in _OBSTACLE_FIELDS:
            setattr(self.obstacles, f, state["obstacles"][f].clone())
        for name in self._STATE_TENSORS:
            if name in state:  # states saved before movable obstacles lack the pool's tensors
                setattr(self, name, state[name].clone())
        if "track" in state:
            self._track = Obstacles(**{f: state["track"][f].clone() for f in _OBSTACLE_FIELDS})
            self._track_key = [tuple(k) if k else None for k in state["track_key"]]
        for k, v in state["contacts"].items():
            self._last_contacts[k] = v.clone() if v.numel() else None
        if "records" in state:
            self._rec = {name: t.clone() for name, t in state["records"].items()}
        phys = state["physics"]
        fb, bb, act = sim.floor_geom, sim.base_body, sim.actuator_ids
        for i, m in enumerate(sim.models):
            m.geom_friction[fb, 0] = float(phys["floor_friction"][i])
            m.body_mass[bb] = float(phys["base_mass"][i])
            m.body_ipos[bb] = phys["base_ipos"][i].numpy()
            m.actuator_gainprm[act, 0] = phys["gain"][i].numpy()
            m.actuator_biasprm[act, :3] = phys["bias"][i].numpy()
            m.actuator_forcerange[act] = phys["force"][i].numpy()
        self._write_obstacles(torch.arange(self.num_envs))
        if self.movable:  # the free bodies' poses came back with the state, their model parameters did not
            self.sim.park(*(t.numpy() for t in (self._dyn_slot < 0).nonzero(as_tuple=True)))
            sim.state[:] = state["sim_state"].numpy()
            nn, pp = (self._dyn_slot >= 0).nonzero(as_tuple=True)
            self._activate(nn, pp, self._dyn_slot[nn, pp], keep_state=True)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, k = self.num_envs, self.num_obstacles
        f = lambda *s: Unbounded(shape=(n, *s), dtype=torch.float32, device=self.device)
        b = lambda *s: Categorical(2, shape=(n, *s), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(
            {
                keys.BASE_POS: f(3), keys.BASE_QUAT: f(4), keys.BASE_POSE: f(3),
                keys.BASE_LIN_VEL: f(3), keys.BASE_ANG_VEL: f(3), keys.PROJECTED_GRAVITY: f(3),
                keys.JOINT_POS: f(12), keys.JOINT_VEL: f(12), keys.JOINT_TORQUE: f(12),
                keys.JOINT_TARGET: f(12),
                keys.FOOT_POS: f(4, 3), keys.FOOT_VEL: f(4, 3), keys.FOOT_CONTACT: b(4),
                keys.FOOT_OBSTACLE_CONTACT: b(4), keys.BODY_CONTACT: b(len(robot.BODY_CONTACT_PARTS)),
                keys.OBSTACLE_AABB: f(k, 4), keys.OBSTACLE_HEIGHT: f(k), keys.OBSTACLE_COST: f(k),
                keys.OBSTACLE_LABEL: Bounded(0, len(SEMANTIC_CLASSES) - 1, shape=(n, k), dtype=torch.long,
                                             device=self.device),
                keys.OBSTACLE_VALID: b(k), keys.DENSITY: f(1),
                keys.STEP_COUNT: Unbounded(shape=(n, 1), dtype=torch.long, device=self.device),
            },
            shape=(n,), device=self.device,
        )
        self.action_spec = Unbounded(shape=(n, robot.NUM_JOINTS), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {name: b(1) for name in ("done", "terminated", "truncated")}, shape=(n,), device=self.device
        )

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None):
        seed = 0 if seed is None else int(seed)
        self._gen.manual_seed(seed)
        return seed

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDict | None = None, **kwargs) -> TensorDict:
        n = self.num_envs
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(n).to("cpu", torch.bool)
        else:
            mask = torch.ones(n, dtype=torch.bool)
        ids = mask.nonzero().squeeze(1)
        if len(ids):
            self._reset_envs(mask, ids)
        # Not in place: the step before handed these tensors out, and the collector stores that
        # step after the resets it triggers.
        self._last_contacts = {name: None if v is None else  # virtual foot contacts: from the geometry
                               v.masked_fill(mask.reshape(n, *[1] * (v.dim() - 1)), False)
                               for name, v in self._last_contacts.items()}
        return self._observe(contacts=self._last_contacts, done=torch.zeros(n, dtype=torch.bool),
                             rows=None if mask.all() else mask)

    def _reset_envs(self, mask: torch.Tensor, ids: torch.Tensor) -> None:
        cfg, g, m = self.config, self._gen, len(ids)
        dr = cfg.domain_randomization
        if dr.changes_model:
            self._randomise_physics(ids.numpy(), dr)
        self._latency[mask] = torch.rand(m, generator=g) < dr.action_latency_prob
        # Start pose: the home keyframe at the env's origin, yawed, with joint noise.
        track = cfg.layout == "track"
        yaw = torch.zeros(m, dtype=torch.float64) if track else \
            (2 * torch.rand(m, generator=g, dtype=torch.float64) - 1) * cfg.init_yaw_range
        state = self._home.expand(m, -1).clone()
        qs = self.sim.qpos_slice.start
        state[:, qs + 3: qs + 7] = yaw_to_quat(yaw)
        qidx = torch.from_numpy(self.sim.qpos_index) + qs
        noise = (2 * torch.rand(m, robot.NUM_JOINTS, generator=g, dtype=torch.float64) - 1) * cfg.init_joint_noise
        state[:, qidx] += noise
        self.sim.state[ids.numpy()] = state.numpy()
        start_pose = torch.stack([state[:, qs], state[:, qs + 1], yaw], -1).float()
        # Obstacles.
        if cfg.obstacle_mode != "none" and self.num_obstacles > 0:
            if self.movable:
                self._release_all(mask)
            if track:
                self._reset_track(mask, ids, start_pose)
            else:
                fresh = sample_disk_layout(start_pose, self.density[mask], self.num_obstacles,
                                           cfg.layout_radius, self._table, g, separate=cfg.separate)
                self.obstacles.assign_envs(mask, fresh)
                if self.movable:
                    self._place_records(mask, torch.ones_like(fresh.valid), fresh)
                    self._slot_geometry(mask)
            self._write_obstacles(ids)
        self._last_recycle_xy[mask] = start_pose[:, :2]
        self._joint_target[ids.numpy()] = self._default.numpy()
        self.sim.forward(ids.numpy(), ctrl=self._joint_target[ids.numpy()])
        if self.movable and self.num_dynamic > 0:  # what the feet touch at the start is free already
            self._swap(self.sim._sensor_out, mask)
        self._step_count[mask] = 0
        for counter in (self.dynamic_overflow, self.static_contact_steps, self.physics_failures):
            counter[mask] = 0  # the pool's counters are per episode
        self._prev_action[ids.numpy()] = 0.0

    def _reset_track(self, mask: torch.Tensor, ids: torch.Tensor, start_pose: torch.Tensor) -> None:
        cfg = self.config
        tc = cfg.track
        cap = max(1, int(round(cfg.pool_density * tc.length * tc.width)))  # one empty slot at ρ = 0
        if self._track is None:
            self._track = Obstacles.empty(self.num_envs, cap)
        for i in ids.tolist():  # one layout per env, drawn from its own seeded generator
            key = (float(self.density[i]), int(self.layout_index[i]))
            if self._track_key[i] != key:
                lay = sample_track_layout(key[0], key[1], length=tc.length, width=tc.width,
                                          layout_seed=tc.layout_seed, start_clearance=tc.start_clearance,
                                          table=self._table, separate=cfg.separate)
                one = torch.zeros(self.num_envs, dtype=torch.bool)
                one[i] = True
                self._track.assign_envs(one, _pad(lay, cap))
                self._track_key[i] = key
        self._slot_index[mask] = -1
        if self.movable:  # every obstacle back where the layout put it
            self._place_records(mask, torch.ones_like(self._track.valid[mask]), self._track.index_envs(mask))
        self._stream(mask, start_pose[:, :2])

    def _stream(self, mask: torch.Tensor, robot_xy: torch.Tensor) -> torch.Tensor:
        """Refresh the slots of envs ``mask`` from their track layout; returns the changed mask."""
        tr = self._track
        layout_xy = self._rec["pos"][mask][..., :2] if self.movable else tr.xy[mask]
        pinned = self._held()[mask] if self.movable else None
        new_index, overflow = stream_slots(self._slot_index[mask], layout_xy, tr.valid[mask], robot_xy,
                                           self.config.layout_radius, pinned=pinned)
        changed = (new_index != self._slot_index[mask]).any(dim=1)
        self._slot_index[mask] = new_index
        self.stream_overflow[mask] += overflow
        self.obstacles.assign_envs(mask, tr.index_envs(mask).gather(new_index))
        if self.movable:
            self._slot_geometry(mask)
        full = torch.zeros(self.num_envs, dtype=torch.bool)
        full[mask.nonzero().squeeze(1)[changed]] = True
        return full

    def _randomise_physics(self, ids: np.ndarray, dr: DomainRandomization) -> None:
        g, m = self._gen, len(ids)
        u = lambda rng, *shape: (rng[0] + (rng[1] - rng[0]) * torch.rand(*shape, generator=g,
                                                                          dtype=torch.float64)).numpy()
        self.sim.write_physics(
            ids, floor_friction=u(dr.floor_friction, m), added_mass=u(dr.added_base_mass, m),
            com_offset=u(dr.com_offset, m, 3), kp_scale=u(dr.gain_scatter, m, 12),
            kd_scale=u(dr.gain_scatter, m, 12), strength=u(dr.motor_strength, m, 12),
        )

    def _write_obstacles(self, ids: torch.Tensor) -> None:
        if len(ids) == 0:
            return
        o = self.obstacles
        sel = lambda t: t[ids].numpy().astype(np.float64)  # noqa: E731
        if self.movable:
            pos, quat, size = self._slot_records(ids)
            visible = o.valid[ids] & ~self._held()[ids]
            self.sim.write_boxes(ids.numpy(), *(t.numpy().astype(np.float64) for t in (pos, quat, size)),
                                 sel(o.cost), visible.numpy())
            return
        self.sim.write_obstacles(ids.numpy(), sel(o.xy), sel(o.half), sel(o.height), sel(o.cost),
                                 o.valid[ids].numpy())

    # ------------------------------------------------------------------ movable obstacles
    def _rec_index(self) -> torch.Tensor:
        """``[N, K]`` record of each slot (its track-layout index; the slot itself on the disk)."""
        if self.config.layout == "track":
            return self._slot_index
        return torch.arange(self.num_obstacles).expand(self.num_envs, -1)

    def _record_valid(self) -> torch.Tensor:
        return self._track.valid if self.config.layout == "track" else self.obstacles.valid

    def _record_cost(self) -> torch.Tensor:
        return self._track.cost if self.config.layout == "track" else self.obstacles.cost

    def _held(self) -> torch.Tensor:
        """``[N, K]`` bool: the slot's obstacle is a free body now."""
        held = torch.zeros(self.num_envs, self.num_obstacles, dtype=torch.long)
        held.scatter_add_(1, self._dyn_slot.clamp_min(0), (self._dyn_slot >= 0).long())
        return held > 0

    def _place_records(self, mask: torch.Tensor, rows: torch.Tensor, o: Obstacles) -> None:
        """Records ``rows [m, R]`` of envs ``mask`` take the upright, freshly placed boxes of ``o``."""
        n, r = self.num_envs, o.valid.shape[1]
        if self._rec is None or self._rec["pos"].shape[1] != r:
            self._rec = {"pos": torch.zeros(n, r, 3), "quat": torch.zeros(n, r, 4), "size": torch.zeros(n, r, 3),
                         "pos0": torch.zeros(n, r, 3)}
            self._rec["quat"][..., 0] = 1.0
        hz = 0.5 * o.height[..., None]
        fresh = {"pos": torch.cat([o.xy, hz], -1), "size": torch.cat([o.half, hz], -1)}
        fresh["pos0"] = fresh["pos"]
        fresh["quat"] = torch.zeros(o.xy.shape[:-1] + (4,))
        fresh["quat"][..., 0] = 1.0
        for name, t in fresh.items():
            cur = self._rec[name][mask]
            self._rec[name][mask] = torch.where(rows[..., None], t, cur)

    def _slot_records(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pose and size ``[m, K, ...]`` of the obstacle in each slot of envs ``ids``."""
        ri = self._rec_index()[ids].clamp_min(0)
        g = lambda t: torch.gather(t[ids], 1, ri[..., None].expand(-1, -1, t.shape[-1]))  # noqa: E731
        return g(self._rec["pos"]), g(self._rec["quat"]), g(self._rec["size"])

    def _slot_geometry(self, mask: torch.Tensor) -> None:
        """The reported footprint, height and bottom of the slots of envs ``mask``, from the records."""
        ids = mask.nonzero().squeeze(1)
        pos, quat, size = self._slot_records(ids)
        xy, half, height = box_aabb(pos, quat, size)
        bottom = pos[..., 2] - box_extents(quat, size)[..., 2]
        o, valid = self.obstacles, self.obstacles.valid[ids]
        keep = lambda new, cur: torch.where(valid.reshape(valid.shape + (1,) * (new.dim() - 2)), new, cur)  # noqa
        o.xy[ids], o.half[ids] = keep(xy, o.xy[ids]), keep(half, o.half[ids])
        o.height[ids] = keep(height.clamp_min(0.0), o.height[ids])  # see _sync_dynamic
        self._slot_bottom[ids] = torch.where(valid, bottom, torch.zeros_like(bottom))

    def _release_all(self, mask: torch.Tensor) -> None:
        """Park every free body of envs ``mask`` (their boxes are about to be replaced)."""
        sub = self._dyn_slot.clone()
        sub[~mask] = -1
        nn, pp = (sub >= 0).nonzero(as_tuple=True)
        self.sim.park(nn.numpy(), pp.numpy())
        self._dyn_slot[mask] = -1

    def _activate(self, nn: torch.Tensor, pp: torch.Tensor, kk: torch.Tensor, keep_state: bool = False) -> None:
        """Free body ``pp[e]`` of env ``nn[e]`` takes the obstacle of slot ``kk[e]``, at its recorded pose."""
        if len(nn) == 0:
            return
        rr = self._rec_index()[nn, kk]
        size = self._rec["size"][nn, rr].double()
        label = self.obstacles.label[nn, kk]
        mass = self._physics["bulk_density"][label] * 8.0 * size.prod(-1)
        pos = None if keep_state else self._rec["pos"][nn, rr].double().numpy()
        quat = None if keep_state else self._rec["quat"][nn, rr].double().numpy()
        self.sim.activate(nn.numpy(), pp.numpy(), size.numpy(), mass.numpy(),
                          self._physics["friction"][label].numpy(), self.obstacles.cost[nn, kk].double().numpy(),
                          pos, quat)

    def _sync_dynamic(self, mask: torch.Tensor) -> None:
        """Copy the free bodies' poses into their records and slots (envs ``mask``)."""
        nn, pp = ((self._dyn_slot >= 0) & mask[:, None]).nonzero(as_tuple=True)
        if len(nn) == 0:
            return
        kk = self._dyn_slot[nn, pp]
        qpos, _ = self.sim.dynamic_pose()
        q = torch.from_numpy(qpos[nn.numpy(), pp.numpy()]).float()
        pos, quat = q[:, :3], q[:, 3:] / q[:, 3:].norm(dim=-1, keepdim=True)
        rr = self._rec_index()[nn, kk]
        self._rec["pos"][nn, rr] = pos
        self._rec["quat"][nn, rr] = quat
        size = self._rec["size"][nn, rr]
        xy, half, height = box_aabb(pos, quat, size)
        o = self.obstacles
        # A box pressed under a foot can dip into the floor for a step (soft contacts); what the
        # planner and the maps are told never has its top below the floor.
        o.xy[nn, kk], o.half[nn, kk], o.height[nn, kk] = xy, half, height.clamp_min(0.0)
        self._slot_bottom[nn, kk] = pos[:, 2] - box_extents(quat, size)[:, 2]

    def _swap(self, sensors: np.ndarray, mask: torch.Tensor | None = None) -> None:
        """One pass of the pool: obstacles within reach become free bodies, free bodies out of reach
        and at rest go back to static geoms where they lie (envs ``mask`` only, default all)."""
        cfg, s, n, o = self.config, self.sim.sensors, self.num_envs, self.obstacles
        last = sensors[:, -1]
        foot = torch.from_numpy(last[:, s.foot_pos]).float().reshape(n, 4, 3)
        knee = torch.from_numpy(last[:, s.knee_pos]).float().reshape(n, 4, 3)
        # How far each leg may travel before the next pass, from its speed now.
        norm = lambda cols: torch.linalg.vector_norm(torch.from_numpy(last[:, cols]).float().reshape(n, 4, 3), dim=-1)  # noqa
        speed = torch.maximum(norm(s.foot_vel), norm(s.knee_vel))
        reach = robot.FOOT_RADIUS + cfg.reach_margin
        release = reach + cfg.release_margin
        aabb = o.aabb
        dist = leg_box_distance(foot, knee, aabb, self._slot_bottom, o.height, o.valid, upto=release,
                                leg_margin=speed * robot.POLICY_DT)
        _, qvel = self.sim.dynamic_pose()
        v = torch.from_numpy(qvel).float()
        held = self._dyn_slot >= 0
        lin, spin = torch.linalg.vector_norm(v[..., :3], dim=-1), torch.linalg.vector_norm(v[..., 3:], dim=-1)
        at_rest = (lin < REST_SPEED) & (spin < REST_SPIN)
        moving = held & ~at_rest
        if moving.any():  # a box on the move pushes the boxes it reaches before the next pass
            mn, mp = moving.nonzero(as_tuple=True)
            mk = self._dyn_slot[mn, mp]
            size = self._rec["size"][mn, self._rec_index()[mn, mk]]
            travel = (lin[mn, mp] + spin[mn, mp] * torch.linalg.vector_norm(size, dim=-1)) * robot.POLICY_DT
            gap = box_box_distance(aabb[mn, mk][:, None, :], aabb[mn])[:, 0]                  # [E, K]
            gap = gap - travel[:, None] - PUSH_MARGIN + reach  # within reach: gap < travel + margin
            push = torch.full_like(dist, math.inf).scatter_reduce_(
                0, mn[:, None].expand_as(gap), gap, "amin", include_self=True)
            dist = torch.minimum(dist, torch.where(o.valid, push, torch.full_like(push, math.inf)))
        new, _, overflow = plan_swaps(self._dyn_slot, dist, at_rest, reach, release)
        if mask is not None:
            new = torch.where(mask[:, None], new, self._dyn_slot)
            overflow = torch.where(mask, overflow, torch.zeros_like(overflow))
        self.dynamic_overflow += overflow
        old = self._dyn_slot
        change = new != old
        if not change.any():
            return
        # Boxes leaving the pool become static geoms at their pose; boxes entering it leave theirs.
        out_n, out_p = (change & (old >= 0)).nonzero(as_tuple=True)
        in_n, in_p = (change & (new >= 0)).nonzero(as_tuple=True)
        out_k, in_k = old[out_n, out_p], new[in_n, in_p]
        self._dyn_slot = new
        if len(out_n):
            rr = self._rec_index()[out_n, out_k]
            f = lambda name: self._rec[name][out_n, rr].double().numpy()  # noqa: E731
            self.sim.write_box(out_n.numpy(), out_k.numpy(), f("pos"), f("quat"), f("size"),
                               o.cost[out_n, out_k].double().numpy(), np.ones(len(out_n), dtype=bool))
            gone = new[out_n, out_p] < 0
            self.sim.park(out_n[gone].numpy(), out_p[gone].numpy())
        if len(in_n):
            none = np.zeros(len(in_n))
            self.sim.write_box(in_n.numpy(), in_k.numpy(), none, none, none, none, np.zeros(len(in_n), dtype=bool))
            self._activate(in_n, in_p, in_k)

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDict) -> TensorDict:
        cfg, n = self.config, self.num_envs
        action = tensordict.get("action")
        if action.shape != (n, robot.NUM_JOINTS):
            raise ValueError(f"action: expected shape ({n}, {robot.NUM_JOINTS}), got {tuple(action.shape)}")
        a = action.detach().to("cpu", torch.float64).numpy()
        if not np.isfinite(a).all():
            bad = np.nonzero(~np.isfinite(a).all(axis=1))[0][:8].tolist()
            raise ValueError(f"action: non-finite values (NaN/inf) in envs {bad}")
        a = np.clip(a, -cfg.clip_actions, cfg.clip_actions)
        if self._latency.any():
            lat = self._latency.numpy()
            applied = np.where(lat[:, None], self._prev_action, a)
        else:
            applied = a
        self._prev_action = a
        target = np.clip(self._default.numpy() + robot.ACTION_SCALE * applied, self._q_lo, self._q_hi)
        self._joint_target = target
        self._maybe_push()
        _, sensors = self.sim.step(target)
        self._step_count += 1
        contacts = self._contacts(sensors)
        self._last_contacts = contacts
        diverged = torch.from_numpy(self.sim.diverged.copy())
        self.physics_failures += diverged
        if self.movable:
            self._sync_dynamic(~diverged)
            s = self.sim.sensors
            touched_static = ((sensors[:, :, s.robot_world] - sensors[:, :, s.robot_floor]) > 0.5).any(axis=(1, 2))
            self.static_contact_steps += torch.from_numpy(touched_static)
        # Obstacles: recycle (disk) or stream (track) every few steps.
        if cfg.obstacle_mode != "none" and self.num_obstacles > 0:
            self._steps_since_refresh += 1
            if self._steps_since_refresh >= cfg.recycle_interval:
                self._steps_since_refresh = 0
                self._refresh_obstacles()
            if self.movable and self.num_dynamic > 0:
                self._swap(sensors, ~diverged)
        # (static modes keep their published behaviour: a diverged env is counted, not ended)
        return self._observe(contacts=contacts, failed=diverged if self.movable else None)

    def _maybe_push(self) -> None:
        dr = self.config.domain_randomization
        if dr.push_interval_s <= 0 or dr.push_velocity <= 0:
            return
        every = max(1, int(round(dr.push_interval_s / robot.POLICY_DT)))
        due = ((self._step_count + 1) % every == 0).nonzero().squeeze(1)
        if len(due) == 0:
            return
        dv = (2 * torch.rand(len(due), 2, generator=self._gen, dtype=torch.float64) - 1) * dr.push_velocity
        vs = self.sim.qvel_slice.start
        self.sim.state[due.numpy(), vs:vs + 2] += dv.numpy()

    def _refresh_obstacles(self) -> None:
        cfg = self.config
        qpos = self.sim.qpos()
        xy = torch.from_numpy(qpos[:, 0:2]).float()
        if cfg.layout == "track":
            changed = self._stream(torch.ones(self.num_envs, dtype=torch.bool), xy)
        else:
            moved = xy - self._last_recycle_xy
            fresh, recycled = recycle_disk(self.obstacles, xy, moved, cfg.layout_radius, self._table, self._gen,
                                           separate=cfg.separate, pinned=self._held() if self.movable else None)
            self.obstacles = fresh
            changed = recycled.any(dim=1)
            if self.movable and changed.any():  # recycled boxes are placed upright on the floor
                self._place_records(changed, recycled[changed], fresh.index_envs(changed))
                self._slot_bottom[recycled] = 0.0
        self._last_recycle_xy = xy
        self._write_obstacles(changed.nonzero().squeeze(1))

    def _contacts(self, sensors: np.ndarray) -> dict[str, torch.Tensor]:
        s = self.sim.sensors
        if self.config.physical_obstacles:
            # Contacts with anything but the floor are obstacles (static world geoms or free boxes).
            touched = (sensors[:, :, s.foot_any] - sensors[:, :, s.foot_floor]) > 0.5
            foot_obstacle = torch.from_numpy(touched.any(axis=1))
        else:
            foot_obstacle = None  # virtual: geometric overlap, computed in _observe
        body = torch.from_numpy((sensors[:, :, s.body_any] > 0.5).any(axis=1))
        return {keys.FOOT_OBSTACLE_CONTACT: foot_obstacle, keys.BODY_CONTACT: body}

    # ------------------------------------------------------------------ observation
    def _observe(self, contacts: dict, done: torch.Tensor | None = None, failed: torch.Tensor | None = None,
                 rows: torch.Tensor | None = None) -> TensorDict:
        """The output TensorDict. ``done`` given (a reset): those flags and no reward; otherwise
        the step's terminations (and ``failed``, envs whose simulation diverged), truncations and
        the env's zero reward. ``rows [N]`` (bool; a partial reset): the envs whose output counts.
        The foot-box overlap test of virtual obstacles then runs for those only, the other rows
        read no overlap (TorchRL keeps those envs' last step over a reset's rows)."""
        cfg, n, sim = self.config, self.num_envs, self.sim
        qpos = torch.from_numpy(sim.qpos())
        qvel = torch.from_numpy(sim.qvel())
        sens = torch.from_numpy(sim._sensor_out[:, -1])
        quat = qpos[:, 3:7].float()
        pos = qpos[:, 0:3].float()
        rpy = quat_to_rpy(quat)
        lin_world = qvel[:, 0:3].float()
        foot_pos = sens[:, sim.sensors.foot_pos].float().reshape(n, 4, 3)
        o = self.obstacles
        foot_obstacle = contacts[keys.FOOT_OBSTACLE_CONTACT]
        if foot_obstacle is None and rows is not None:
            foot_obstacle = torch.zeros(foot_pos.shape[:2], dtype=torch.bool)
            foot_obstacle[rows] = _foot_overlaps(foot_pos[rows], o.index_envs(rows))
        elif foot_obstacle is None:
            foot_obstacle = _foot_overlaps(foot_pos, o)
        body_contact = contacts[keys.BODY_CONTACT]
        out = {
            keys.BASE_POS: pos,
            keys.BASE_QUAT: quat,
            keys.BASE_POSE: torch.stack([pos[:, 0], pos[:, 1], rpy[:, 2]], -1),
            keys.BASE_LIN_VEL: quat_rotate_inverse(quat, lin_world),
            keys.BASE_ANG_VEL: qvel[:, 3:6].float(),
            keys.PROJECTED_GRAVITY: projected_gravity(quat),
            keys.JOINT_POS: qpos[:, torch.from_numpy(sim.qpos_index)].float(),
            keys.JOINT_VEL: qvel[:, torch.from_numpy(sim.qvel_index)].float(),
            keys.JOINT_TORQUE: sens[:, sim.sensors.torque].float(),
            keys.JOINT_TARGET: torch.from_numpy(self._joint_target).float(),
            keys.FOOT_POS: foot_pos,
            keys.FOOT_VEL: sens[:, sim.sensors.foot_vel].float().reshape(n, 4, 3),
            keys.FOOT_CONTACT: sens[:, sim.sensors.foot_floor] > 0.5,
            keys.FOOT_OBSTACLE_CONTACT: foot_obstacle,
            keys.BODY_CONTACT: body_contact,
            keys.OBSTACLE_AABB: o.aabb,
            keys.OBSTACLE_HEIGHT: o.height.clone(),
            keys.OBSTACLE_COST: o.cost.clone(),
            keys.OBSTACLE_LABEL: o.label.clone(),
            keys.OBSTACLE_VALID: o.valid.clone(),
            keys.DENSITY: self.density[:, None].clone(),
            keys.STEP_COUNT: self._step_count[:, None].clone(),
        }
        if done is None:
            terminated = (rpy[:, 0].abs() > cfg.max_tilt) | (rpy[:, 1].abs() > cfg.max_tilt)
            terminated |= pos[:, 2] < cfg.min_base_height
            if cfg.terminate_on_trunk_contact:
                terminated |= body_contact[:, 0]
            if failed is not None:
                terminated |= failed
            truncated = (self._step_count >= cfg.episode_steps) & ~terminated
            out["reward"] = torch.zeros(n, 1)  # the env's own reward is zero (transforms write it)
        else:
            terminated = truncated = done
        out["terminated"] = terminated[:, None]
        out["truncated"] = truncated[:, None]
        out["done"] = (terminated | truncated)[:, None]
        td = TensorDict(out, batch_size=[n])
        return td if self.device == torch.device("cpu") else td.to(self.device)

    def close(self, *, raise_if_closed: bool = True):
        if hasattr(self, "sim"):
            self.sim.close()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:  # older signature
            super().close()


_OBSTACLE_FIELDS = ("xy", "half", "height", "label", "cost", "valid")


def _foot_overlaps(foot_pos: torch.Tensor, o: Obstacles) -> torch.Tensor:
    """Foot spheres ``[N, 4, 3]`` overlapping any valid box (``[0, height]`` tall), ``[N, 4]``."""
    lo = torch.cat([o.xy - o.half, torch.zeros_like(o.height)[..., None]], -1)  # [N, K, 3]
    hi = torch.cat([o.xy + o.half, o.height[..., None]], -1)
    p = foot_pos[:, :, None, :]
    nearest = torch.maximum(torch.minimum(p, hi[:, None]), lo[:, None])
    inside = ((p - nearest).square().sum(-1) < robot.FOOT_RADIUS**2) & o.valid[:, None, :]
    return inside.any(dim=-1)


def _pad(o: Obstacles, size: int) -> Obstacles:
    """Pad the slot axis of a ``[1, L]`` layout with empty slots to ``size``."""
    c = o.valid.shape[1]
    if c > size:
        raise ValueError(f"track layout holds {c} obstacles, more than its capacity {size}")
    out = Obstacles.empty(1, size)
    for name in ("xy", "half", "height", "label", "cost", "valid"):
        getattr(out, name)[:, :c] = getattr(o, name)
    return out
