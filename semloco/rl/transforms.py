"""TorchRL transforms that turn the raw Go2 state into observations, rewards and curricula.

Typical order in a ``Compose`` (see :func:`semloco.rl.task.make_env`)::

    VelocityCommand → GaitClock → TerrainMaps → FootholdPlanner → PolicyObservation
      → PrivilegedObservation → MultiplicativeReward → DensityCurriculumTransform

Each reads and writes named keys (:mod:`semloco.keys`, :mod:`semloco.rl.observation`), declares
its specs, and keeps its per-env state in buffers reset through the ``"_reset"`` mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from semloco import keys, robot
from semloco.geometry import MAP_SHAPE, world_to_heading
from semloco.planning.gait import split_behaviour, swing_height_reference, swing_height_reference_strict
from semloco.rl import observation as ob
from semloco.rl.commands import DensityConfig, DensityCurriculum, heading_velocity
from semloco.rl.rewards import RewardConfig, combine


def _reset_mask(tensordict: TensorDictBase | None, n: int) -> torch.Tensor:
    reset = None if tensordict is None else tensordict.get("_reset", None)
    return torch.ones(n, dtype=torch.bool) if reset is None else reset.reshape(n, -1).any(-1)


# ------------------------------------------------------------------------------ observations
@dataclass(frozen=True)
class ObservationConfig:
    """Scales and uniform noise of the policy observation (noise in the part's own units)."""

    command_scale: tuple[float, float, float] = (2.0, 2.0, 0.25)
    ang_vel_scale: float = 0.25
    joint_vel_scale: float = 0.05
    elevation_scale: float = 5.0
    """Elevation (m above the floor) × this; 0.2 m → 1."""
    elevation_clip: float = 0.3
    """Elevations above this are clipped (m) before scaling."""
    ang_vel_noise: float = 0.2
    gravity_noise: float = 0.05
    joint_pos_noise: float = 0.01
    joint_vel_noise: float = 1.5
    noise: bool = True
    """Add the noise above (training); False for evaluation and exact tests."""
    blind: bool = False
    """Zero the maps (the blind baseline)."""
    footholds: bool = False
    """Also write ``obs_footholds``: each foot's planned target relative to the foot and the safe
    flags (:data:`semloco.rl.observation.FOOTHOLD_PARTS`), for an actor built with
    ``NetworkConfig(foothold_inputs=True)``. Off in the paper's observation, which shows the
    policy the maps only."""
    foothold_scale: float = 5.0
    """Scale of the target-minus-foot offsets (m): 0.2 m → 1."""


class PolicyObservation(Transform):
    """Writes the policy's observation parts (each under its own key).

    Reads ``keys.COMMAND``, ``keys.BEHAVIOUR``, ``keys.BASE_ANG_VEL``, ``keys.PROJECTED_GRAVITY``,
    ``keys.JOINT_POS``, ``keys.JOINT_VEL``, ``keys.MAPS`` and the action; writes
    ``obs_command [N, 3]``, ``obs_behaviour [N, 13]``, ``obs_proprio [N, 54]`` (ω, g, q − q₀, q̇,
    a_{t-1}, a_{t-2}: O_t's proprioception without v̂) and ``obs_maps [N, 2, 30, 24]``. Keeps the
    last two actions per env.

    Example:
        >>> env = TransformedEnv(base, Compose(VelocityCommand(), GaitClock(), TerrainMaps(), PolicyObservation()))
        >>> td = env.reset()
        >>> td["obs_proprio"].shape, td["obs_maps"].shape
        (torch.Size([N, 54]), torch.Size([N, 2, 30, 24]))
    """

    def __init__(self, config: ObservationConfig = ObservationConfig(), *, generator: torch.Generator | None = None):
        super().__init__(
            in_keys=[keys.COMMAND, keys.BEHAVIOUR, keys.BASE_ANG_VEL, keys.PROJECTED_GRAVITY,
                     keys.JOINT_POS, keys.JOINT_VEL, keys.MAPS],
            out_keys=[ob.OBS_COMMAND, ob.OBS_BEHAVIOUR, ob.OBS_PROPRIO, ob.OBS_MAPS],
        )
        if config.footholds:
            self.in_keys = self.in_keys + [keys.FOOT_TARGET_WORLD, keys.FOOT_TARGET_SAFE, keys.FOOT_POS,
                                           keys.BASE_POSE]
            self.out_keys = self.out_keys + [ob.OBS_FOOTHOLDS]
        self.config = config
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.register_buffer("_default", robot.default_joint_pos())
        self.register_buffer("_command_scale", torch.tensor(config.command_scale))
        self.register_buffer("_actions", None)  # [N, 2, 12]: a_{t-1}, a_{t-2}

    def _noisy(self, x: torch.Tensor, amplitude: float) -> torch.Tensor:
        if not self.config.noise or amplitude == 0:
            return x
        return x + amplitude * (2 * torch.rand(x.shape, generator=self.generator) - 1)

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        n = td.batch_size[0]
        proprio = torch.cat([
            self._noisy(td.get(keys.BASE_ANG_VEL), cfg.ang_vel_noise) * cfg.ang_vel_scale,
            self._noisy(td.get(keys.PROJECTED_GRAVITY), cfg.gravity_noise),
            self._noisy(td.get(keys.JOINT_POS) - self._default, cfg.joint_pos_noise),
            self._noisy(td.get(keys.JOINT_VEL), cfg.joint_vel_noise) * cfg.joint_vel_scale,
            self._actions.reshape(n, 24),
        ], -1)
        td.set(ob.OBS_COMMAND, td.get(keys.COMMAND) * self._command_scale)
        td.set(ob.OBS_BEHAVIOUR, td.get(keys.BEHAVIOUR).clone())
        td.set(ob.OBS_PROPRIO, proprio)
        td.set(ob.OBS_MAPS, scale_maps(td.get(keys.MAPS), cfg))
        if cfg.footholds:
            pose = td.get(keys.BASE_POSE)
            offset = (world_to_heading(td.get(keys.FOOT_TARGET_WORLD), pose)
                      - world_to_heading(td.get(keys.FOOT_POS)[..., :2], pose))
            td.set(ob.OBS_FOOTHOLDS, torch.cat([offset.reshape(n, -1) * cfg.foothold_scale,
                                                td.get(keys.FOOT_TARGET_SAFE).float()], -1))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = tensordict_reset.batch_size[0]
        if self._actions is None or self._actions.shape[0] != n:
            self._actions = torch.zeros(n, 2, robot.NUM_JOINTS)
        self._actions[_reset_mask(tensordict, n)] = 0.0
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().to(self._actions)
        self._actions = torch.stack([action, self._actions[:, 0]], 1)
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        s, d = observation_spec.shape, observation_spec.device
        f = lambda *shape: Unbounded(shape=(*s, *shape), device=d, dtype=torch.float32)
        observation_spec[ob.OBS_COMMAND] = f(3)
        observation_spec[ob.OBS_BEHAVIOUR] = f(13)
        observation_spec[ob.OBS_PROPRIO] = f(ob.PROPRIO_ENV_DIM)
        observation_spec[ob.OBS_MAPS] = f(2, *MAP_SHAPE)
        if self.config.footholds:
            observation_spec[ob.OBS_FOOTHOLDS] = f(ob.FOOTHOLD_DIM)
        return observation_spec


def scale_maps(maps: torch.Tensor, config: ObservationConfig) -> torch.Tensor:
    """Maps ``[N, 2, 30, 24]`` as the network sees them: scaled, clipped elevation; semantic as is."""
    if config.blind:
        return torch.zeros_like(maps)
    out = maps.clone()  # one copy, the elevation channel scaled in place (a stack of the two took 1.3–1.6×)
    out[:, 0].clamp_(0.0, config.elevation_clip).mul_(config.elevation_scale)
    return out


class PrivilegedObservation(Transform):
    """The critic's extra inputs and the velocity estimator's label.

    Writes ``critic_state [N, 41]`` (true body-frame velocity, base height, planned footholds in the
    heading frame, their safe flags, foot contacts, swing schedule and progress, body contacts;
    layout :data:`semloco.rl.observation.CRITIC_STATE_PARTS`), ``critic_maps [N, 2, 30, 24]`` (the
    noiseless maps, ``keys.MAPS_TRUE``) and ``lin_vel_target [N, 3]`` (true body-frame velocity).

    Example:
        >>> td = env.reset()   # env = TransformedEnv(base, Compose(..., PrivilegedObservation()))
        >>> td["critic_state"].shape, td["lin_vel_target"].shape
        (torch.Size([N, 45]), torch.Size([N, 3]))
    """

    def __init__(self, config: ObservationConfig = ObservationConfig()):
        super().__init__(
            in_keys=[keys.BASE_LIN_VEL, keys.BASE_POS, keys.FOOT_TARGET, keys.FOOT_TARGET_SAFE,
                     keys.FOOT_CONTACT, keys.FOOT_SWING, keys.SWING_PROGRESS, keys.BODY_CONTACT, keys.MAPS_TRUE],
            out_keys=[ob.CRITIC_STATE, ob.CRITIC_MAPS, ob.LIN_VEL_TARGET],
        )
        self.config = config

    def _call(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        lin = td.get(keys.BASE_LIN_VEL)
        state = torch.cat([
            lin, td.get(keys.BASE_POS)[:, 2:3], td.get(keys.FOOT_TARGET).reshape(n, 8),
            td.get(keys.FOOT_TARGET_SAFE).float(), td.get(keys.FOOT_CONTACT).float(),
            td.get(keys.FOOT_SWING).float(), td.get(keys.SWING_PROGRESS), td.get(keys.BODY_CONTACT).float(),
        ], -1)
        td.set(ob.CRITIC_STATE, state)
        td.set(ob.CRITIC_MAPS, scale_maps(td.get(keys.MAPS_TRUE), ObservationConfig(blind=self.config.blind)))
        td.set(ob.LIN_VEL_TARGET, lin.clone())
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        s, d = observation_spec.shape, observation_spec.device
        f = lambda *shape: Unbounded(shape=(*s, *shape), device=d, dtype=torch.float32)
        observation_spec[ob.CRITIC_STATE] = f(ob.CRITIC_STATE_DIM)
        observation_spec[ob.CRITIC_MAPS] = f(2, *MAP_SHAPE)
        observation_spec[ob.LIN_VEL_TARGET] = f(3)
        return observation_spec


# ------------------------------------------------------------------------------ reward
TOUCHDOWN_AIR_STEPS = 2
"""A foot lands when it touches the floor after at least this many policy steps without (the
benchmark's footstep rule, ``min_air_steps``)."""
REWARD_TERMS = "reward_terms"
"""Nested key under which :class:`MultiplicativeReward` writes every term ``[N, 1]``."""


class MultiplicativeReward(Transform):
    """R = (Σ primary w·r)·exp(-c · Σ penalty w·cost), every term logged.

    Builds the per-step context of :data:`semloco.rl.rewards.CONTEXT_FIELDS` from the raw state,
    the gait schedule, the planner's targets and the action, evaluates each configured term,
    checks its shape (``[N]``), replaces non-finite values by 0 (counted in ``nan_counts``), and
    writes ``reward [N, 1]`` and ``("reward_terms", name) [N, 1]`` for each term (weighted),
    plus ``("reward_terms", "primary")`` and ``("reward_terms", "penalty")``.

    Example:
        >>> env = TransformedEnv(base, Compose(VelocityCommand(), GaitClock(), FootholdPlanner(), MultiplicativeReward()))
        >>> td = env.rollout(2)
        >>> td["next", "reward"].shape, td["next", "reward_terms", "foot_clearance_relu"].shape
        (torch.Size([N, 2, 1]), torch.Size([N, 2, 1]))
    """

    def __init__(self, config: RewardConfig = RewardConfig()):
        super().__init__(in_keys=[keys.FOOT_POS], out_keys=["reward"])
        self.config = config
        lo, hi = robot.joint_limits()
        self.register_buffer("_lower", lo)
        self.register_buffer("_upper", hi)
        self.register_buffer("_previous_action", None)
        self.register_buffer("_air_steps", None)   # [N, 4] steps each foot has been off the floor
        self.nan_counts = {name: 0 for name in config.term_names}

    def context(self, td: TensorDictBase, action: torch.Tensor,
                touchdown: torch.Tensor | None = None) -> "_Context":
        return _Context(td, action, self._previous_action, self._lower, self._upper,
                        self.config.clearance_margin, touchdown)

    def _touchdown(self, td: TensorDictBase) -> torch.Tensor:
        """Feet landing on this step, ``[N, 4]`` float, and the air-time update behind it."""
        contact = td.get(keys.FOOT_CONTACT).bool()
        if self._air_steps is None or self._air_steps.shape != contact.shape:
            self._air_steps = torch.zeros(contact.shape, dtype=torch.long)
        landed = contact & (self._air_steps >= TOUCHDOWN_AIR_STEPS)
        self._air_steps = torch.where(contact, torch.zeros_like(self._air_steps), self._air_steps + 1)
        return landed.float()

    def _clean(self, values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``values`` (term name → ``[N]``) with non-finite entries replaced by 0, counted in
        ``nan_counts[name]``. One test for the whole group: on a step without any (the rule), three
        operations instead of three per term."""
        if not values or bool(torch.isfinite(torch.stack(list(values.values()))).all()):
            return values
        out = {}
        for name, value in values.items():
            bad = ~torch.isfinite(value)
            self.nan_counts[name] += int(bad.sum())
            out[name] = torch.where(bad, torch.zeros_like(value), value)
        return out

    def _evaluate(self, ctx: "_Context", n: int, clean=None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The reward ``[N]`` and every weighted term; ``clean(values)`` replaces the non-finite
        values of a group's terms (name → ``[N]``; default :meth:`_clean`)."""
        clean = clean or self._clean
        primary, terms = weighted_sum(self.config.primary, ctx, n, clean)
        penalty, penalty_terms = weighted_sum(self.config.penalties, ctx, n, clean)
        terms.update(penalty_terms)
        terms["primary"], terms["penalty"] = primary, penalty
        return combine(primary, penalty, self.config.penalty_scale), terms

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        n = next_tensordict.batch_size[0]
        action = tensordict.get("action").detach().float()
        if self._previous_action is None or self._previous_action.shape[0] != n:
            self._previous_action = torch.zeros_like(action)
        reward, terms = self._evaluate(self.context(next_tensordict, action, self._touchdown(next_tensordict)), n)
        self._previous_action = action.clone()
        next_tensordict.set("reward", reward[:, None])
        next_tensordict.set(REWARD_TERMS, TensorDict({name: v[:, None] for name, v in terms.items()},
                                                     batch_size=next_tensordict.batch_size))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = tensordict_reset.batch_size[0]
        if self._previous_action is None or self._previous_action.shape[0] != n:
            self._previous_action = torch.zeros(n, robot.NUM_JOINTS)
        mask = _reset_mask(tensordict, n)
        self._previous_action[mask] = 0.0
        if self._air_steps is not None and self._air_steps.shape[0] == n:
            self._air_steps[mask] = 0                 # a reset robot stands: its first contact is no footstep
        for name in self.term_names:
            tensordict_reset.set((REWARD_TERMS, name), torch.zeros(n, 1))
        return tensordict_reset

    @property
    def term_names(self) -> tuple[str, ...]:
        return self.config.term_names + ("primary", "penalty")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        s, d = observation_spec.shape, observation_spec.device
        observation_spec[REWARD_TERMS] = Composite(
            {name: Unbounded(shape=(*s, 1), device=d, dtype=torch.float32) for name in self.term_names},
            shape=s, device=d)
        return observation_spec


def weighted_sum(group, ctx, n: int, clean) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Σ w · term over the reward terms ``group`` evaluated on ``ctx``, ``[N]``, and each weighted
    term; a term of weight 0 is not evaluated (its entry is zeros). ``clean(values)`` handles the
    non-finite values of the evaluated terms (name → ``[N]``, returns the same)."""
    values = {}
    for term in group:
        if term.weight != 0:
            value = term.function(*[ctx[i] for i in term.inputs], **term.params)
            if value.shape != (n,):
                raise ValueError(f"reward term {term.name} returned shape {tuple(value.shape)}, expected ({n},)")
            values[term.name] = value
    values = clean(values)
    acc, terms = torch.zeros(n), {}
    for term in group:
        if term.weight == 0:
            terms[term.name] = torch.zeros(n)
            continue
        terms[term.name] = term.weight * values[term.name]
        acc = acc + terms[term.name]
    return acc, terms


class _Context:
    """Lazily computed named tensors for the reward terms (each computed at most once)."""

    def __init__(self, td, action, previous_action, lower, upper, clearance_margin, touchdown=None):
        self.td, self.action, self.previous_action = td, action, previous_action
        self.lower, self.upper, self.margin = lower, upper, clearance_margin
        self._cache: dict[str, torch.Tensor] = {}
        if touchdown is not None:
            self._cache["touchdown"] = touchdown

    def _touchdown(self):
        raise KeyError("touchdown: the reward transform computes it while stepping (no step yet)")

    def __getitem__(self, name: str) -> torch.Tensor:
        if name not in self._cache:
            self._cache[name] = getattr(self, "_" + name)()
        return self._cache[name]

    def _velocity(self):
        if "_lin" not in self._cache:
            self._cache["_lin"], self._cache["_ang"] = heading_velocity(self.td)
        return self._cache["_lin"], self._cache["_ang"]

    def _lin_vel_xy(self): return self._velocity()[0]
    def _ang_vel_z(self): return self._velocity()[1]
    def _command_xy(self): return self.td.get(keys.COMMAND)[:, :2]
    def _command_z(self): return self.td.get(keys.COMMAND)[:, 2]
    def _foot_xy(self): return self.td.get(keys.FOOT_POS)[..., :2]
    def _target_xy(self): return self.td.get(keys.FOOT_TARGET_WORLD)
    def _swing(self): return self.td.get(keys.FOOT_SWING).float()
    def _swing_progress(self): return self.td.get(keys.SWING_PROGRESS)
    def _foot_height(self): return self.td.get(keys.FOOT_POS)[..., 2] - robot.FOOT_RADIUS
    def _swing_height(self): return split_behaviour(self.td.get(keys.BEHAVIOUR)).swing_height[:, None]
    def _clearance_reference(self):
        return swing_height_reference(self.td.get(keys.SWING_PROGRESS), self["swing_height"], self.margin)
    def _strict_reference(self):
        return swing_height_reference_strict(self.td.get(keys.SWING_PROGRESS), self["swing_height"])
    def _torque(self): return self.td.get(keys.JOINT_TORQUE)
    def _joint_vel(self): return self.td.get(keys.JOINT_VEL)
    def _joint_pos(self): return self.td.get(keys.JOINT_POS)
    def _joint_lower(self): return self.lower
    def _joint_upper(self): return self.upper
    def _action(self): return self.action
    def _previous_action(self): return self.previous_action
    def _body_contact(self): return self.td.get(keys.BODY_CONTACT)
    def _foot_contact(self): return self.td.get(keys.FOOT_CONTACT)
    def _foot_obstacle_contact(self): return self.td.get(keys.FOOT_OBSTACLE_CONTACT)
    def _base_height(self): return self.td.get(keys.BASE_POS)[:, 2]
    def _base_height_target(self): return split_behaviour(self.td.get(keys.BEHAVIOUR)).base_height
    def _projected_gravity(self): return self.td.get(keys.PROJECTED_GRAVITY)
    def _lin_vel_z(self): return self.td.get(keys.BASE_LIN_VEL)[:, 2]
    def _ang_vel_xy(self): return self.td.get(keys.BASE_ANG_VEL)[:, :2]
    def _foot_vel_xy(self): return self.td.get(keys.FOOT_VEL)[..., :2]


# ------------------------------------------------------------------------------ density curriculum
class DensityCurriculumTransform(Transform):
    """Raises each env's obstacle density as its velocity tracking improves.

    Accumulates per-env linear tracking ``exp(-‖v - v_cmd‖²/σ)`` over an episode; when the episode
    ends, :class:`semloco.rl.commands.DensityCurriculum` moves the env's level and the base env's
    density for its next layout is set (``Go2Env.set_density``). Writes nothing into the data.
    """

    def __init__(self, config: DensityConfig, num_envs: int):
        super().__init__(in_keys=[keys.BASE_LIN_VEL, keys.COMMAND], out_keys=[])
        self.config = config
        self.curriculum = DensityCurriculum(config, num_envs)
        self.register_buffer("_sum", torch.zeros(num_envs))
        self.register_buffer("_count", torch.zeros(num_envs))
        self._applied = False

    def _base(self):
        return self.parent.base_env

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if not self._applied:  # the first reset: layouts from now on follow the curriculum
            self._base().set_density(self.curriculum.density)
            self._applied = True
        mask = _reset_mask(tensordict, tensordict_reset.batch_size[0])
        self._sum[mask] = 0.0
        self._count[mask] = 0.0
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        lin, _ = heading_velocity(next_tensordict)
        err = (lin - next_tensordict.get(keys.COMMAND)[:, :2]).square().sum(-1)
        self._sum += torch.exp(-err / self.config.sigma)
        self._count += 1
        done = next_tensordict.get("done").reshape(-1)
        if done.any():
            self.curriculum.update(done, self._sum / self._count.clamp(min=1))
            self._base().set_density(self.curriculum.density)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return observation_spec
