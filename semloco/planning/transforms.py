"""TorchRL transforms that run the gait clock and the foothold planner every policy step.

Order in a ``Compose``: ``VelocityCommand`` (writes ``keys.COMMAND``) → :class:`GaitClock` →
:class:`FootholdPlanner` (after the map transform when the planner reads the maps).
Both transforms keep per-env state and reset it per env on partial resets (``"_reset"`` mask).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from semloco import keys
from semloco.geometry import MAP_SHAPE, heading_to_world, rotate_2d, world_to_heading
from semloco.planning.footholds import (
    DEFAULT_GRID_SIZE,
    DEFAULT_RESOLUTION,
    DEFAULT_SAFETY_MARGIN,
    DEFAULT_W_COLLISION,
    DEFAULT_W_X_BACKWARD,
    DEFAULT_W_X_FORWARD,
    DEFAULT_W_Y,
    ReachCheck,
    SwingCheck,
    _check_grid,
    elevation_above_ground,
    predict_base_pose,
    raibert_footholds,
    reach_vetoes,
    search_footholds,
    search_footholds_on_map,
    search_method,
)
from semloco.planning.gait import (
    BASE_HEIGHT_INDEX,
    BEHAVIOUR_DIM,
    DUTY_INDEX,
    FOOT_CLOCKS_SLICE,
    FREQUENCY_INDEX,
    STANCE_LENGTH_INDEX,
    STANCE_WIDTH_INDEX,
    SWING_HEIGHT_INDEX,
    BehaviourParams,
    advance_phase,
    check_behaviour_values,
    foot_clocks,
    foot_phases,
    nominal_footholds,
    split_behaviour,
    swing_mask,
    swing_progress,
    time_to_touchdown,
)
from semloco.planning.reach import load_reach_table
from semloco.robot import FOOT_RADIUS, NUM_LEGS, POLICY_DT

_SAMPLED_FIELDS = ("base_height", "swing_height", "frequency", "duty", "stance_width", "stance_length")


# ---------------------------------------------------------------------------- gait clock
@dataclass(frozen=True)
class BehaviourRanges:
    """Per-env sampling ranges ``(low, high)`` for behaviour parameters, drawn uniformly at reset.

    ``None`` keeps the field at its :class:`BehaviourParams` value. Phase offsets are not sampled:
    they choose the gait.
    """

    base_height: tuple[float, float] | None = None
    swing_height: tuple[float, float] | None = None
    frequency: tuple[float, float] | None = None
    duty: tuple[float, float] | None = None
    stance_width: tuple[float, float] | None = None
    stance_length: tuple[float, float] | None = None

    def __post_init__(self):
        for name in _SAMPLED_FIELDS:
            bounds = getattr(self, name)
            if bounds is None:
                continue
            if len(bounds) != 2 or bounds[0] > bounds[1]:
                raise ValueError(f"{name} range must be (low, high) with low <= high, got {bounds!r}")
            check_behaviour_values(**{name: float(bounds[0])})
            check_behaviour_values(**{name: float(bounds[1])})


@dataclass(frozen=True)
class GaitClockConfig:
    """Configuration of :class:`GaitClock`."""

    behaviour: BehaviourParams = BehaviourParams()
    """The gait when nothing is sampled (and the values of fields without a range)."""
    ranges: BehaviourRanges | None = None
    """Per-env sampling ranges at reset; ``None``: every env uses ``behaviour``."""
    random_initial_phase: bool = False
    """Start each reset env at a uniformly random gait phase instead of 0."""
    policy_dt: float = POLICY_DT
    """Seconds per env step (the phase advances by ``f · policy_dt``)."""

    def __post_init__(self):
        if not self.policy_dt > 0:
            raise ValueError(f"policy_dt must be > 0, got {self.policy_dt}")


class GaitClock(Transform):
    """Per-env gait clock: writes the behaviour vector and the contact schedule every step.

    State per env: the gait phase ``t`` and the behaviour parameters (fixed or sampled per env at
    reset). Each step ``t ← (t + f·dt) mod 1``; reset envs start at ``t = 0`` (or random) and get
    fresh parameters. Writes ``keys.BEHAVIOUR [N, 13]`` (B_t with the current foot clocks),
    ``keys.GAIT_PHASE [N, 1]``, ``keys.FOOT_PHASE [N, 4]``, ``keys.FOOT_SWING [N, 4]`` bool and
    ``keys.SWING_PROGRESS [N, 4]`` (φ_swing, 0 in stance). See :mod:`semloco.planning.gait`.

    Example:
        >>> env = TransformedEnv(base_env, Compose(command_transform, GaitClock()))
        >>> td = env.reset()
        >>> td["behaviour"].shape, td["foot_swing"].shape
        (torch.Size([N, 13]), torch.Size([N, 4]))
    """

    def __init__(self, config: GaitClockConfig = GaitClockConfig(), *,
                 generator: torch.Generator | None = None):
        super().__init__(in_keys=[], out_keys=[keys.BEHAVIOUR, keys.GAIT_PHASE, keys.FOOT_PHASE,
                                               keys.FOOT_SWING, keys.SWING_PROGRESS])
        self.config = config
        self.generator = generator
        self.register_buffer("_phase", None)       # [*batch]
        self.register_buffer("_behaviour", None)   # [*batch, 13], clock slots filled on output

    # -- state
    def _sample_behaviour(self, batch: torch.Size, device) -> torch.Tensor:
        nominal = self.config.behaviour.to_vector(device=device).expand(*batch, BEHAVIOUR_DIM).clone()
        ranges = self.config.ranges
        if ranges is not None:
            columns = {"base_height": BASE_HEIGHT_INDEX, "swing_height": SWING_HEIGHT_INDEX,
                       "frequency": FREQUENCY_INDEX, "duty": DUTY_INDEX,
                       "stance_width": STANCE_WIDTH_INDEX, "stance_length": STANCE_LENGTH_INDEX}
            for name in _SAMPLED_FIELDS:
                bounds = getattr(ranges, name)
                if bounds is None:
                    continue
                u = torch.rand(batch, generator=self.generator, device=device)
                nominal[..., columns[name]] = bounds[0] + (bounds[1] - bounds[0]) * u
        return nominal

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch, device = tensordict_reset.batch_size, tensordict_reset.device
        mask = _reset_mask(tensordict, batch, device)
        if self._phase is None or self._phase.shape != batch:
            self._phase = torch.zeros(batch, device=device)
            self._behaviour = self._sample_behaviour(batch, device)
            mask = torch.ones(batch, dtype=torch.bool, device=device)
        if self.config.random_initial_phase:
            fresh_phase = torch.rand(batch, generator=self.generator, device=device)
        else:
            fresh_phase = torch.zeros(batch, device=device)
        self._phase = torch.where(mask, fresh_phase, self._phase)
        self._behaviour = torch.where(mask[..., None], self._sample_behaviour(batch, device),
                                      self._behaviour)
        return self._call(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._phase is None:
            raise RuntimeError("GaitClock: reset the environment before stepping it")
        frequency = split_behaviour(self._behaviour).frequency
        self._phase = advance_phase(self._phase, frequency, self.config.policy_dt)
        return self._call(next_tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._phase is None:
            raise RuntimeError("GaitClock: reset the environment before using the transform")
        if next_tensordict.batch_size != self._phase.shape:
            raise ValueError(f"GaitClock holds state for batch {tuple(self._phase.shape)}, "
                             f"got a tensordict of batch {tuple(next_tensordict.batch_size)}")
        b = split_behaviour(self._behaviour)
        phases = foot_phases(self._phase, b.phase_offsets)
        behaviour = self._behaviour.clone()
        behaviour[..., FOOT_CLOCKS_SLICE] = foot_clocks(phases, b.duty)
        next_tensordict.set(keys.BEHAVIOUR, behaviour)
        next_tensordict.set(keys.GAIT_PHASE, self._phase[..., None].clone())
        next_tensordict.set(keys.FOOT_PHASE, phases)
        next_tensordict.set(keys.FOOT_SWING, swing_mask(phases, b.duty))
        next_tensordict.set(keys.SWING_PROGRESS, swing_progress(phases, b.duty))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape, device = observation_spec.shape, observation_spec.device
        observation_spec[keys.BEHAVIOUR] = Unbounded(shape=(*shape, BEHAVIOUR_DIM), device=device,
                                                     dtype=torch.float32)
        observation_spec[keys.GAIT_PHASE] = Bounded(0.0, 1.0, shape=(*shape, 1), device=device,
                                                    dtype=torch.float32)
        observation_spec[keys.FOOT_PHASE] = Bounded(0.0, 1.0, shape=(*shape, NUM_LEGS),
                                                    device=device, dtype=torch.float32)
        observation_spec[keys.FOOT_SWING] = Binary(n=NUM_LEGS, shape=(*shape, NUM_LEGS),
                                                   device=device, dtype=torch.bool)
        observation_spec[keys.SWING_PROGRESS] = Bounded(0.0, 1.0, shape=(*shape, NUM_LEGS),
                                                        device=device, dtype=torch.float32)
        return observation_spec


# ---------------------------------------------------------------------------- foothold planner
@dataclass(frozen=True)
class FootholdPlannerConfig:
    """Configuration of :class:`FootholdPlanner` (weights of J, grid, obstacle source, holding)."""

    grid_size: int = DEFAULT_GRID_SIZE
    """Candidates per side M (odd). 13 × 0.02 m spans ±0.12 m around the Raibert point (chosen
    with the margin by ``analysis/planner_margin.py``, ``docs/planning.md``)."""
    resolution: float = DEFAULT_RESOLUTION
    """Candidate spacing (m)."""
    w_x_forward: float = DEFAULT_W_X_FORWARD
    w_x_backward: float = DEFAULT_W_X_BACKWARD
    w_y: float = DEFAULT_W_Y
    w_collision: float = DEFAULT_W_COLLISION
    foot_radius: float = FOOT_RADIUS
    """Foot radius (m): every obstacle is dilated by it plus ``safety_margin``."""
    safety_margin: float = DEFAULT_SAFETY_MARGIN
    """Room for tracking error beyond the foot radius (m): a safe target lies at least
    ``foot_radius + safety_margin`` from every obstacle (the argmin of J sits on that boundary)."""
    step_height: float | None = None
    """Boxes taller than this (m) should not lie on a swing's straight way from its lift-off to the
    candidate (``footholds.SwingCheck``): the foot would have to clear them higher than the gait
    lifts. ``None`` (the default) checks landing points only, as the paper's planner does: the
    veto lowered the planned walk's C by under a point and cost it successes (``docs/planning.md``).
    Box obstacles only."""
    reach_veto: bool = True
    """Never choose a candidate the leg cannot reach, at touchdown (base at the behaviour's
    height, level) or at lift-off (after the stance time at the command): the reachable-region
    table of :mod:`semloco.planning.reach`."""
    source: Literal["boxes", "semantic_map", "elevation_map"] = "boxes"
    """Obstacles from ``keys.OBSTACLE_AABB`` (simulation truth), or from ``keys.MAPS``: the
    semantic channel (what a deployed robot has) or the elevation channel (the ablation)."""
    semantic_threshold: float = 0.1
    """Semantic cost above which a cell is an obstacle (every catalogue class costs ≥ 0.2)."""
    elevation_threshold: float = 0.02
    """Height above the ground (map median) above which a cell is an obstacle (m)."""
    map_pose_key: str | None = keys.MAP_POSE
    """Key of the world pose ``[N, 3]`` whose heading frame the maps are in (maps captured at an
    earlier pose: a held, delayed sensor frame). When the tensordict lacks it, or with ``None``,
    the maps are taken to be in the heading frame of the current ``keys.BASE_POSE``."""
    predict_touchdown: bool = True
    """Search at the base pose predicted for each foot's touchdown (command followed for the
    remaining time ``(1 - φ)/f``); ``False``: at the current pose."""
    freeze_progress: float = 0.7
    """φ_swing from which a swing foot's world target stops being re-planned, in (0, 1]."""

    def __post_init__(self):
        _check_grid(self.grid_size, self.resolution, self.w_x_forward, self.w_x_backward,
                    self.w_y, self.w_collision, self.foot_radius, self.safety_margin)
        if self.source not in ("boxes", "semantic_map", "elevation_map"):
            raise ValueError(f"source must be 'boxes', 'semantic_map' or 'elevation_map', "
                             f"got {self.source!r}")
        if not 0.0 < self.freeze_progress <= 1.0:
            raise ValueError(f"freeze_progress must lie in (0, 1], got {self.freeze_progress}")
        if self.step_height is not None and not (math.isfinite(self.step_height) and self.step_height >= 0):
            raise ValueError(f"step_height must be None or a finite value >= 0 (m), got {self.step_height}")

    def search_kwargs(self) -> dict:
        """Keyword arguments shared by the two search functions."""
        names = ("grid_size", "resolution", "w_x_forward", "w_x_backward", "w_y", "w_collision",
                 "foot_radius")
        kwargs = {f.name: getattr(self, f.name) for f in fields(self) if f.name in names}
        return {**kwargs, "margin": self.safety_margin}

    def reach_check(self, base_height: torch.Tensor, command: torch.Tensor,
                    stance_time: torch.Tensor) -> ReachCheck | None:
        """The search's reachability veto (None when ``reach_veto`` is off): touchdown at
        ``base_height [...]``, lift-off after ``command [..., 3]`` for ``stance_time [...]`` (s)."""
        if not self.reach_veto:
            return None
        liftoff = predict_base_pose(torch.zeros_like(command), command, stance_time)
        return ReachCheck(load_reach_table(), base_height, liftoff)


class FootholdPlanner(Transform):
    """Semantic-aware Raibert footholds for every foot, every step.

    Reads ``keys.COMMAND [N, 3]``, ``keys.BEHAVIOUR [N, 13]``, ``keys.FOOT_PHASE``,
    ``keys.FOOT_SWING``, ``keys.SWING_PROGRESS [N, 4]``, ``keys.BASE_POSE [N, 3]`` and either
    ``keys.OBSTACLE_AABB [N, K, 4]`` + ``keys.OBSTACLE_VALID [N, K]`` or ``keys.MAPS
    [N, 2, 30, 24]`` (with ``keys.MAP_POSE [N, 3]`` when present); writes ``keys.FOOT_TARGET [N, 4, 2]`` (current heading frame),
    ``keys.FOOT_TARGET_WORLD [N, 4, 2]``, ``keys.FOOT_TARGET_SAFE [N, 4]`` bool and
    ``keys.FOOT_RAIBERT_WORLD [N, 4, 2]``, the Raibert point each target was searched around
    (their distance is how far the planner moved the foothold to avoid something).

    Obstacles are fixed in the world while the base moves during a swing, so each foot is planned
    at its predicted touchdown pose and the target is kept in the world frame: a swing foot is
    re-planned every step until ``φ_swing ≥ freeze_progress``; from then on, and through the
    following stance, its world target stays fixed (it is the foothold the foot lands and stands
    on), until the next lift-off. Reset envs are planned afresh for every foot.

    ``_call`` (used by ``forward`` on stored data) plans without holding.

    Example:
        >>> env = TransformedEnv(base_env, Compose(command_transform, GaitClock(), FootholdPlanner()))
        >>> td = env.rollout(3)
        >>> td["next", "foot_target"].shape, td["next", "foot_target_safe"].dtype
        (torch.Size([N, 3, 4, 2]), torch.bool)
    """

    def __init__(self, config: FootholdPlannerConfig = FootholdPlannerConfig()):
        obstacle_keys = ([keys.OBSTACLE_AABB, keys.OBSTACLE_VALID] if config.source == "boxes"
                         else [keys.MAPS])
        super().__init__(
            in_keys=[keys.COMMAND, keys.BEHAVIOUR, keys.FOOT_PHASE, keys.FOOT_SWING,
                     keys.SWING_PROGRESS, keys.BASE_POSE, *obstacle_keys],
            out_keys=[keys.FOOT_TARGET, keys.FOOT_TARGET_WORLD, keys.FOOT_TARGET_SAFE,
                      keys.FOOT_RAIBERT_WORLD],
        )
        self.config = config
        self.register_buffer("_target_world", None)   # [*batch, 4, 2]
        self.register_buffer("_safe", None)           # [*batch, 4]
        self.register_buffer("_raibert_world", None)  # [*batch, 4, 2]
        self.register_buffer("_liftoff", None)        # [*batch, 4, 2] world, where each swing began
        self._veto_key: torch.Tensor | None = None      # [*batch, 3 + 9] command and gait of the cached veto
        self._veto: torch.Tensor | None = None          # [*batch, 4, M·M]
        self.register_buffer("_was_swing", None)      # [*batch, 4]

    # -- planning
    def plan(self, tensordict: TensorDictBase, liftoff_xy: torch.Tensor | None = None,
             rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Fresh world targets ``[*batch, 4, 2]``, safe flags ``[*batch, 4]`` and the world Raibert
        points ``[*batch, 4, 2]`` searched around, for every foot. ``liftoff_xy [*batch, 4, 2]``
        (world) is where each foot's swing starts, for the swing veto; default where the feet are.
        ``rows [*batch]`` (bool) plans only those envs of the batch, with the numbers the whole
        batch would give them: ``tensordict`` then holds just their rows, ``[M]``, and so do the
        results."""
        cfg = self.config
        base_pose = _get(tensordict, keys.BASE_POSE)
        command = _get(tensordict, keys.COMMAND).to(base_pose.dtype)
        b = split_behaviour(_get(tensordict, keys.BEHAVIOUR).to(base_pose.dtype))
        raibert = raibert_footholds(nominal_footholds(b.stance_width, b.stance_length), command,
                                    b.frequency, b.duty)
        if cfg.predict_touchdown:
            horizon = time_to_touchdown(_get(tensordict, keys.FOOT_PHASE).to(base_pose.dtype),
                                        b.frequency)
        else:
            horizon = torch.zeros(raibert.shape[:-1], dtype=base_pose.dtype, device=base_pose.device)
        touchdown = predict_base_pose(base_pose[..., None, :], command[..., None, :], horizon)
        vetoed = self._reach_vetoes(raibert, command, tensordict.get(keys.BEHAVIOUR).to(base_pose.dtype), b, rows)
        if cfg.source == "boxes":
            swing = None
            if cfg.step_height is not None and keys.FOOT_POS in tensordict.keys():
                start = tensordict.get(keys.FOOT_POS)[..., :2] if liftoff_xy is None else liftoff_xy
                swing = SwingCheck(start.to(base_pose.dtype), _get(tensordict, keys.OBSTACLE_HEIGHT),
                                   cfg.step_height)
            boxes = _get(tensordict, keys.OBSTACLE_AABB)
            # the whole batch's method: the two can differ by float rounding on a box edge
            method = "auto" if rows is None else search_method(rows.numel(), boxes.shape[-2], cfg.grid_size)
            result = search_footholds(raibert, touchdown, boxes, _get(tensordict, keys.OBSTACLE_VALID),
                                      vetoed=vetoed, swing=swing, method=method, **cfg.search_kwargs())
            world = touchdown[..., :2] + rotate_2d(result.target, touchdown[..., 2])
            return world, result.safe, touchdown[..., :2] + rotate_2d(raibert, touchdown[..., 2])
        maps = _get(tensordict, keys.MAPS).to(base_pose.dtype)
        if maps.shape[-3:] != (2, *MAP_SHAPE):
            raise ValueError(f"{keys.MAPS} must have shape [..., 2, {MAP_SHAPE[0]}, {MAP_SHAPE[1]}], "
                             f"got {tuple(maps.shape)}")
        if cfg.source == "semantic_map":
            grid_map, threshold = maps[..., 1, :, :], cfg.semantic_threshold
        else:
            grid_map, threshold = elevation_above_ground(maps[..., 0, :, :]), cfg.elevation_threshold
        map_pose = None if cfg.map_pose_key is None else tensordict.get(cfg.map_pose_key, None)
        map_pose = base_pose if map_pose is None else map_pose.to(base_pose.dtype)
        # Touchdown poses in the map's heading frame.
        relative = torch.cat([world_to_heading(touchdown[..., :2], map_pose),
                              touchdown[..., 2:] - map_pose[..., None, 2:]], dim=-1)
        result = search_footholds_on_map(raibert, grid_map, threshold=threshold,
                                         frame_pose=relative, vetoed=vetoed, **cfg.search_kwargs())
        in_map_frame = relative[..., :2] + rotate_2d(result.target, relative[..., 2])
        raibert_map = relative[..., :2] + rotate_2d(raibert, relative[..., 2])
        return heading_to_world(in_map_frame, map_pose), result.safe, heading_to_world(raibert_map, map_pose)

    def _reach_vetoes(self, raibert, command, behaviour, b, rows=None) -> torch.Tensor | None:
        """The search's reachability veto, recomputed only for the envs whose command or gait
        (behaviour without the foot clocks) changed since the last call: it depends on nothing
        else, and commands change once per command period while the veto is the costliest part
        of a planner step. With ``rows`` (bool, ``[*batch]``), the arguments hold those envs only,
        and so does the result; the cache of the whole batch keeps the other envs' entries."""
        if not self.config.reach_veto:
            return None
        gait = torch.cat([behaviour[..., :FOOT_CLOCKS_SLICE.start], behaviour[..., FOOT_CLOCKS_SLICE.stop:]], -1)
        key = torch.cat([command, gait], -1)
        if rows is None:
            cached = self._veto_key is not None and self._veto_key.shape == key.shape
            old_key = self._veto_key if cached else None
        else:
            cached = self._veto_key is not None and self._veto_key.shape == (*rows.shape, key.shape[-1])
            old_key = self._veto_key[rows] if cached else None
        changed = ~(key == old_key).all(-1) if cached else torch.ones(key.shape[:-1], dtype=torch.bool,
                                                                      device=key.device)
        if cached and not changed.any():
            return self._veto if rows is None else self._veto[rows]
        fresh_rows = changed.nonzero(as_tuple=True)
        reach = self.config.reach_check(b.base_height[fresh_rows], command[fresh_rows],
                                        (b.duty / b.frequency)[fresh_rows])
        fresh = reach_vetoes(raibert[fresh_rows], reach, grid_size=self.config.grid_size,
                             resolution=self.config.resolution)
        if rows is not None and not cached:  # no cache of the whole batch to keep: these rows only
            return fresh.reshape(*key.shape[:-1], NUM_LEGS, fresh.shape[-1])
        if not cached:
            self._veto = torch.zeros(*key.shape[:-1], NUM_LEGS, fresh.shape[-1], dtype=torch.bool,
                                     device=key.device)
        if rows is None:
            self._veto = self._veto.clone()
            self._veto[fresh_rows] = fresh
            self._veto_key = key.clone()
            return self._veto
        veto = self._veto[rows]  # advanced indexing: a copy
        veto[fresh_rows] = fresh
        self._veto, self._veto_key = self._veto.clone(), self._veto_key.clone()
        self._veto[rows] = veto
        self._veto_key[rows] = key
        return veto

    def _write(self, tensordict: TensorDictBase, world: torch.Tensor, safe: torch.Tensor,
               raibert: torch.Tensor):
        base_pose = tensordict.get(keys.BASE_POSE)
        tensordict.set(keys.FOOT_TARGET_WORLD, world.clone())
        tensordict.set(keys.FOOT_TARGET, world_to_heading(world, base_pose))
        tensordict.set(keys.FOOT_TARGET_SAFE, safe.clone())
        tensordict.set(keys.FOOT_RAIBERT_WORLD, raibert.clone())
        return tensordict

    # -- transform hooks
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict, *self.plan(next_tensordict))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plan on stored data (replay buffers, analysis): fresh targets, no holding."""
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        mask = _reset_mask(tensordict, batch, tensordict_reset.device)
        feet = tensordict_reset.get(keys.FOOT_POS, None)
        if self._target_world is None or self._target_world.shape[:-2] != batch:
            world, safe, raibert = self.plan(tensordict_reset)
            self._target_world, self._safe, self._raibert_world = world, safe, raibert
            self._liftoff = None if feet is None else feet[..., :2].clone()
            self._was_swing = _get(tensordict_reset, keys.FOOT_SWING).clone()
        else:
            # Only the reset envs are planned: the other rows of a reset's output are dropped (the
            # env keeps their last step), and a partial reset of a few envs is frequent in training.
            if mask.any():
                needed = [k for k in self._plan_keys() if k in tensordict_reset.keys()]
                world, safe, raibert = self.plan(tensordict_reset.select(*needed)[mask], rows=mask)
                self._target_world, self._safe, self._raibert_world = (
                    self._target_world.clone(), self._safe.clone(), self._raibert_world.clone())
                self._target_world[mask], self._safe[mask], self._raibert_world[mask] = world, safe, raibert
            if feet is not None and self._liftoff is not None:
                self._liftoff = torch.where(mask[..., None, None], feet[..., :2], self._liftoff)
            self._was_swing = torch.where(mask[..., None], _get(tensordict_reset, keys.FOOT_SWING),
                                          self._was_swing)
        return self._write(tensordict_reset, self._target_world, self._safe, self._raibert_world)

    def _plan_keys(self) -> list:
        """Every key :meth:`plan` may read."""
        extra = [keys.FOOT_POS, keys.OBSTACLE_HEIGHT]
        if self.config.map_pose_key is not None:
            extra.append(self.config.map_pose_key)
        return list(self.in_keys) + extra

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._target_world is None:
            raise RuntimeError("FootholdPlanner: reset the environment before stepping it")
        swing = _get(next_tensordict, keys.FOOT_SWING)
        feet = next_tensordict.get(keys.FOOT_POS, None)
        if feet is not None and self._liftoff is not None:
            # a swing starts where its foot is when the schedule lifts it; stance feet would start
            # where they stand
            self._liftoff = torch.where((swing & self._was_swing)[..., None], self._liftoff, feet[..., :2])
        self._was_swing = swing.clone()
        world, safe, raibert = self.plan(next_tensordict, self._liftoff)
        late = _get(next_tensordict, keys.SWING_PROGRESS) >= self.config.freeze_progress
        hold = ~swing | late
        self._target_world = torch.where(hold[..., None], self._target_world, world)
        self._safe = torch.where(hold, self._safe, safe)
        self._raibert_world = torch.where(hold[..., None], self._raibert_world, raibert)
        return self._write(next_tensordict, self._target_world, self._safe, self._raibert_world)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape, device = observation_spec.shape, observation_spec.device
        observation_spec[keys.FOOT_TARGET] = Unbounded(shape=(*shape, NUM_LEGS, 2), device=device,
                                                       dtype=torch.float32)
        observation_spec[keys.FOOT_TARGET_WORLD] = Unbounded(shape=(*shape, NUM_LEGS, 2),
                                                             device=device, dtype=torch.float32)
        observation_spec[keys.FOOT_TARGET_SAFE] = Binary(n=NUM_LEGS, shape=(*shape, NUM_LEGS),
                                                         device=device, dtype=torch.bool)
        observation_spec[keys.FOOT_RAIBERT_WORLD] = Unbounded(shape=(*shape, NUM_LEGS, 2),
                                                              device=device, dtype=torch.float32)
        return observation_spec


# ---------------------------------------------------------------------------- helpers
def _reset_mask(tensordict: TensorDictBase | None, batch: torch.Size, device) -> torch.Tensor:
    """Which envs are being reset, ``[*batch]`` bool (all when no ``"_reset"`` entry)."""
    reset = None if tensordict is None else tensordict.get("_reset", None)
    if reset is None:
        return torch.ones(batch, dtype=torch.bool, device=device)
    return reset.reshape(*batch, -1).any(-1).to(device)


def _get(tensordict: TensorDictBase, key: str) -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(f"FootholdPlanner needs {key!r} in the tensordict; put the transform that "
                       f"writes it (VelocityCommand, GaitClock, the map transform) before it")
    return value
