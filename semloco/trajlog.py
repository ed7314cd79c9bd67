"""Trajectory logs: batched rollouts saved as NPZ, read back by the analysis scripts.

Format (version 1). One ``.npz`` file holding one array per key, every array ``[T, N, ...]``
(``T`` policy steps, ``N`` envs), plus ``__metadata__``, a JSON string with
``{"format": "semloco-trajectory", "version": 1, "dt": <s>, "keys": {key: description}, ...}``
and whatever metadata the writer added (policy name, density, seed...).

============================  =============  ======================================================
key                           shape          meaning
============================  =============  ======================================================
``time``                      [T, N]         seconds since the env's episode began
``base_pos``                  [T, N, 3]      world (m)
``base_quat``                 [T, N, 4]      world, (w, x, y, z)
``base_lin_vel``              [T, N, 3]      body frame (m/s)
``base_ang_vel``              [T, N, 3]      body frame (rad/s)
``joint_pos``                 [T, N, 12]     rad, order of semloco.robot.JOINT_NAMES
``joint_vel``                 [T, N, 12]     rad/s
``foot_pos``                  [T, N, 4, 3]   world, foot sphere centres (m)
``foot_contact``              [T, N, 4]      bool, foot on the floor
``command``                   [T, N, 3]      (v_x, v_y, ω_z) heading frame
``foot_swing``                [T, N, 4]      bool, scheduled swing
``swing_progress``            [T, N, 4]      φ_swing in [0, 1]
``behaviour``                 [T, N, 13]     B_t
``foot_target_world``         [T, N, 4, 2]   planned footholds, world (m)
``near_obstacle_aabb``        [T, N, M, 4]   the M obstacles nearest the base, world footprints (m)
============================  =============  ======================================================

The first nine (``time`` and the raw state) are required; the planner keys are present when the
env ran the gait clock and planner transforms. Optional keys recorded when present:
``foot_target`` (heading frame), ``foot_phase``, ``gait_phase``, ``foot_target_safe``,
``base_pose``, ``joint_torque``, ``joint_target``, ``foot_obstacle_contact``, ``body_contact``,
``obstacle_density``, ``action``, ``done``, ``terminated``, ``truncated``, ``foot_raibert_world``
(the Raibert point each target was searched around); any other ``[T, N, ...]`` array may be added
by name. When the state holds the env's obstacles, the recorder also logs the ``M`` nearest the
base (``near_obstacle_aabb``, ``near_obstacle_height``, ``near_obstacle_cost``,
``near_obstacle_valid``; :func:`nearest_obstacles`), enough to tell what each foot touched or
came near without logging every slot of a large pool. ``done`` at step t means the env was reset after t, so
step t + 1 starts a new episode.

Example::

    recorder = TrajectoryRecorder()
    td = env.reset()
    recorder.append(td)
    for _ in range(250):
        td = env.step(policy(td))
        recorder.append(td["next"], action=td["action"])
        td = step_mdp(td)
    recorder.save("run.npz", policy="blind-walk")
    log = load_trajectory("run.npz")
    log["base_pos"].shape        # [251, N, 3]
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from semloco import keys
from semloco.planning.gait import BEHAVIOUR_DIM
from semloco.robot import BODY_CONTACT_PARTS, NUM_JOINTS, NUM_LEGS, POLICY_DT

FORMAT_NAME = "semloco-trajectory"
FORMAT_VERSION = 1
TIME = "time"
ACTION = "action"
DONE = "done"

REQUIRED_KEYS: dict[str, tuple[tuple[int, ...], str]] = {
    TIME: ((), "seconds since the env's episode began"),
    keys.BASE_POS: ((3,), "base position, world (m)"),
    keys.BASE_QUAT: ((4,), "base orientation, world, (w, x, y, z)"),
    keys.BASE_LIN_VEL: ((3,), "base linear velocity, body frame (m/s)"),
    keys.BASE_ANG_VEL: ((3,), "base angular velocity, body frame (rad/s)"),
    keys.JOINT_POS: ((NUM_JOINTS,), "joint angles (rad)"),
    keys.JOINT_VEL: ((NUM_JOINTS,), "joint velocities (rad/s)"),
    keys.FOOT_POS: ((NUM_LEGS, 3), "foot sphere centres, world (m)"),
    keys.FOOT_CONTACT: ((NUM_LEGS,), "foot touches the floor (bool)"),
}
"""Keys every log holds: ``{key: (trailing shape, description)}``."""

PLANNER_KEYS: dict[str, tuple[tuple[int, ...], str]] = {
    keys.COMMAND: ((3,), "velocity command (v_x, v_y, omega_z), heading frame"),
    keys.FOOT_SWING: ((NUM_LEGS,), "scheduled swing (bool)"),
    keys.SWING_PROGRESS: ((NUM_LEGS,), "normalised swing progress phi_swing in [0, 1]"),
    keys.BEHAVIOUR: ((BEHAVIOUR_DIM,), "behaviour parameters B_t"),
    keys.FOOT_TARGET_WORLD: ((NUM_LEGS, 2), "planned footholds, world (m)"),
}
"""Keys written by the gait-clock / planner transforms, logged when the env has them."""

OPTIONAL_KEYS: dict[str, tuple[tuple[int, ...], str]] = {
    keys.FOOT_TARGET: ((NUM_LEGS, 2), "planned footholds, heading frame (m)"),
    keys.FOOT_PHASE: ((NUM_LEGS,), "per-foot phase in [0, 1)"),
    keys.GAIT_PHASE: ((1,), "gait phase in [0, 1)"),
    keys.FOOT_TARGET_SAFE: ((NUM_LEGS,), "a collision-free candidate existed (bool)"),
    keys.BASE_POSE: ((3,), "planar base pose (x, y, yaw), world"),
    keys.JOINT_TORQUE: ((NUM_JOINTS,), "applied joint torques (N m)"),
    keys.JOINT_TARGET: ((NUM_JOINTS,), "PD targets (rad)"),
    keys.FOOT_OBSTACLE_CONTACT: ((NUM_LEGS,), "foot touched an obstacle this step (bool)"),
    keys.BODY_CONTACT: ((len(BODY_CONTACT_PARTS),), "non-foot part touched anything this step (bool)"),
    keys.DENSITY: ((1,), "obstacles per m^2 of the layout"),
    keys.FOOT_RAIBERT_WORLD: ((NUM_LEGS, 2), "Raibert point of each planned foothold, world (m)"),
    ACTION: ((NUM_JOINTS,), "action that led to this state"),
    DONE: ((1,), "the episode ended at this step (bool)"),
    "terminated": ((1,), "terminated at this step (bool)"),
    "truncated": ((1,), "truncated at this step (bool)"),
}
"""Further standard keys, logged when present."""

NEAR_AABB = "near_obstacle_aabb"
NEAR_HEIGHT = "near_obstacle_height"
NEAR_COST = "near_obstacle_cost"
NEAR_VALID = "near_obstacle_valid"
NEAR_OBSTACLE_KEYS: dict[str, tuple[tuple[int | None, ...], str]] = {
    NEAR_AABB: ((None, 4), "the obstacles nearest the base: world footprints (x_min, y_min, x_max, y_max) (m)"),
    NEAR_HEIGHT: ((None,), "their top heights above the floor (m)"),
    NEAR_COST: ((None,), "their fragility in [0, 1]"),
    NEAR_VALID: ((None,), "the entry holds an obstacle (bool)"),
}
"""Obstacles near the robot, ``M`` per step (``None``: any size)."""
DEFAULT_NEAR_OBSTACLES = 24
"""Obstacles logged per step: at 25 obstacles/m² the 24 nearest lie within ~0.55 m of the base,
beyond every foot and foothold."""

STANDARD_KEYS = {**REQUIRED_KEYS, **PLANNER_KEYS, **OPTIONAL_KEYS, **NEAR_OBSTACLE_KEYS}


class Trajectory:
    """A loaded log: ``data`` is a :class:`~tensordict.TensorDict` with ``batch_size [T, N]``.

    ``log[key]`` gives the tensor; ``metadata`` the JSON metadata; ``dt`` the policy step (s).
    """

    def __init__(self, data: TensorDictBase, metadata: dict):
        self.data = data
        self.metadata = metadata

    @property
    def dt(self) -> float:
        return float(self.metadata.get("dt", POLICY_DT))

    @property
    def num_steps(self) -> int:
        return int(self.data.batch_size[0])

    @property
    def num_envs(self) -> int:
        return int(self.data.batch_size[1])

    def __getitem__(self, key: str) -> torch.Tensor:
        if key not in self.data.keys():
            raise KeyError(f"the trajectory log has no {key!r}; it holds {sorted(self.data.keys())}")
        return self.data[key]

    def __contains__(self, key: str) -> bool:
        return key in self.data.keys()

    def keys(self) -> list[str]:
        return sorted(self.data.keys())

    def save(self, path: str | Path) -> Path:
        """Write this log (its arrays and its own metadata) with :func:`save_trajectory`."""
        own = {k: v for k, v in self.metadata.items() if k not in ("format", "version", "dt", "keys")}
        return save_trajectory(path, self.data, dt=self.dt, **own)

    def require(self, *names: str, why: str = "") -> None:
        """Raise ``KeyError`` naming every missing key (and ``why`` they are needed)."""
        missing = [n for n in names if n not in self]
        if missing:
            raise KeyError(f"the trajectory log lacks {missing}{': ' + why if why else ''}")

    def episode_mask(self) -> torch.Tensor:
        """``[T, N]`` bool: step t belongs to the same episode as step 0 of its env (no ``done``
        at any earlier step)."""
        if DONE not in self:
            return torch.ones(self.data.batch_size, dtype=torch.bool)
        done = self[DONE].reshape(self.num_steps, self.num_envs).bool()
        ended_before = torch.cumsum(done.int(), 0) - done.int()
        return ended_before == 0


def _check_arrays(arrays: Mapping[str, torch.Tensor]) -> tuple[int, int]:
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"a trajectory needs {missing} (required keys: {list(REQUIRED_KEYS)})")
    t_n = tuple(arrays[TIME].shape[:2])
    if len(t_n) != 2:
        raise ValueError(f"time must have shape [T, N], got {tuple(arrays[TIME].shape)}")
    for k, v in arrays.items():
        if tuple(v.shape[:2]) != t_n:
            raise ValueError(f"{k} has shape {tuple(v.shape)}; every array must start with [T, N] = {t_n}")
        if k in STANDARD_KEYS and not _shape_matches(tuple(v.shape[2:]), STANDARD_KEYS[k][0]):
            dims = ", ".join("M" if d is None else str(d) for d in STANDARD_KEYS[k][0])
            raise ValueError(f"{k} must have shape [T, N, {dims}], got {tuple(v.shape)}")
    return t_n


def _shape_matches(shape: tuple[int, ...], spec: tuple[int | None, ...]) -> bool:
    return len(shape) == len(spec) and all(d is None or d == s for s, d in zip(shape, spec))


def nearest_obstacles(state: TensorDictBase, count: int = DEFAULT_NEAR_OBSTACLES) -> dict[str, torch.Tensor]:
    """The ``count`` valid obstacles nearest each env's base (horizontal distance to the
    footprint), from the env's ``obstacle_*`` entries ``[N, K, ...]``: ``{NEAR_AABB: [N, M, 4],
    NEAR_HEIGHT, NEAR_COST: [N, M], NEAR_VALID: [N, M] bool}``, nearest first, padded with
    invalid entries (zeros) when an env has fewer."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    aabb, valid = state.get(keys.OBSTACLE_AABB), state.get(keys.OBSTACLE_VALID).bool()
    n, k = valid.shape
    base = state.get(keys.BASE_POS)[:, None, :2].to(aabb.dtype)
    gap = (base - torch.maximum(torch.minimum(base, aabb[..., 2:]), aabb[..., :2])).norm(dim=-1)
    gap = torch.where(valid, gap, torch.full_like(gap, torch.inf))
    m = min(count, k)
    order = gap.topk(m, dim=-1, largest=False).indices                                # [N, m]
    picked_valid = valid.gather(1, order)
    out = {
        NEAR_AABB: aabb.gather(1, order[..., None].expand(n, m, 4)),
        NEAR_HEIGHT: state.get(keys.OBSTACLE_HEIGHT).gather(1, order),
        NEAR_COST: state.get(keys.OBSTACLE_COST).gather(1, order),
        NEAR_VALID: picked_valid,
    }
    out = {name: torch.where(picked_valid.view(n, m, *([1] * (v.ndim - 2))), v, torch.zeros_like(v))
           for name, v in out.items()}
    if m < count:  # a pool smaller than count: pad
        out = {name: torch.cat([v, torch.zeros(n, count - m, *v.shape[2:], dtype=v.dtype)], 1)
               for name, v in out.items()}
    return out


def _to_numpy(v) -> np.ndarray:
    t = torch.as_tensor(v).detach().cpu()
    if t.dtype == torch.bool:
        return t.numpy()
    if t.is_floating_point():
        return t.to(torch.float32).numpy()
    return t.to(torch.int64).numpy()


def save_trajectory(path: str | Path, data: Mapping[str, torch.Tensor] | TensorDictBase,
                    dt: float = POLICY_DT, **metadata) -> Path:
    """Write a log of arrays ``[T, N, ...]`` (a mapping or a TensorDict) to ``path`` (``.npz``).

    Floats are stored as float32, integers as int64, flags as bool. ``metadata`` must be
    JSON-serialisable. Returns the path written.
    """
    if isinstance(data, TensorDictBase):
        data = {k: data.get(k) for k in data.keys(include_nested=False, leaves_only=True)}
    arrays = {k: torch.as_tensor(v) for k, v in data.items()}
    _check_arrays(arrays)
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path must end in .npz, got {str(path)!r}")
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "dt": float(dt),
            "keys": {k: STANDARD_KEYS[k][1] if k in STANDARD_KEYS else "user array" for k in arrays}}
    meta.update(metadata)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, __metadata__=np.array(json.dumps(meta)),
                        **{k: _to_numpy(v) for k, v in arrays.items()})
    return path


def load_trajectory(path: str | Path) -> Trajectory:
    """Read a log written by :func:`save_trajectory` → :class:`Trajectory`."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as npz:
        if "__metadata__" not in npz.files:
            raise ValueError(f"{path} is not a semloco trajectory log (no __metadata__)")
        meta = json.loads(str(npz["__metadata__"]))
        if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
            raise ValueError(f"{path}: unsupported log format {meta.get('format')!r} "
                             f"version {meta.get('version')!r}")
        arrays = {k: torch.from_numpy(npz[k].copy()) for k in npz.files if k != "__metadata__"}
    t_n = _check_arrays(arrays)
    return Trajectory(TensorDict(arrays, batch_size=list(t_n)), meta)


class TrajectoryRecorder:
    """Collects env states step by step and writes them with :func:`save_trajectory`.

    Args:
        extra_keys: further keys of the state TensorDicts to record (each ``[N, ...]``).
        dt: policy step (s), for ``time`` when the states carry no ``step_count``.
        near_obstacles: obstacles nearest the base logged per step when the states hold the
            env's obstacles (:func:`nearest_obstacles`); 0 logs none.

    Every standard key (see the module docstring) found in the first state appended is
    recorded at every step; a later state missing one raises ``KeyError``.
    """

    def __init__(self, extra_keys: tuple[str, ...] = (), dt: float = POLICY_DT,
                 near_obstacles: int = DEFAULT_NEAR_OBSTACLES):
        if near_obstacles < 0:
            raise ValueError(f"near_obstacles must be >= 0, got {near_obstacles}")
        self.extra_keys = tuple(extra_keys)
        self.dt = float(dt)
        self.near_obstacles = int(near_obstacles)
        self._with_obstacles = False
        self._keys: tuple[str, ...] | None = None
        self._frames: dict[str, list[torch.Tensor]] = {}
        self._steps = 0

    def __len__(self) -> int:
        return self._steps

    def append(self, state: TensorDictBase, action: torch.Tensor | None = None) -> None:
        """Record one step: ``state`` is the env's state TensorDict ``[N]`` (the reset output or
        ``td["next"]`` after a step); ``action [N, 12]`` optionally the action that led to it."""
        if self._keys is None:
            missing = [k for k in REQUIRED_KEYS if k != TIME and k not in state.keys()]
            if missing:
                raise KeyError(f"the state lacks {missing}: record the env's raw state TensorDict")
            present = [k for k in STANDARD_KEYS if k not in (TIME, ACTION) and k in state.keys()]
            self._keys = tuple(present) + tuple(k for k in self.extra_keys if k not in present)
            self._frames = {k: [] for k in (TIME,) + self._keys}
            self._with_obstacles = (self.near_obstacles > 0 and keys.OBSTACLE_AABB in state.keys()
                                    and NEAR_AABB not in self._keys)
            if self._with_obstacles:
                self._frames.update({k: [] for k in NEAR_OBSTACLE_KEYS})
            self._with_action = action is not None
            if self._with_action:
                self._frames[ACTION] = []
        n = state.batch_size[0]
        for k in self._keys:
            if k not in state.keys():
                raise KeyError(f"state at step {self._steps} lacks {k!r}, recorded from step 0")
            self._frames[k].append(state.get(k).detach().cpu().clone())
        if self._with_obstacles:
            for k, v in nearest_obstacles(state, self.near_obstacles).items():
                self._frames[k].append(v.detach().cpu())
        if keys.STEP_COUNT in state.keys():
            time = state.get(keys.STEP_COUNT).reshape(n).to(torch.float64) * self.dt
        else:
            time = torch.full((n,), self._steps * self.dt, dtype=torch.float64)
        self._frames[TIME].append(time)
        if self._with_action:
            if action is None:
                raise ValueError(f"action missing at step {self._steps}; the first step had one")
            self._frames[ACTION].append(torch.as_tensor(action).detach().cpu().clone())
        elif action is not None:
            raise ValueError("action given but the first step had none")
        self._steps += 1

    def arrays(self) -> dict[str, torch.Tensor]:
        """The recorded arrays, each ``[T, N, ...]``."""
        if self._steps == 0:
            raise ValueError("nothing recorded yet")
        return {k: torch.stack(v) for k, v in self._frames.items()}

    def to_trajectory(self, **metadata) -> Trajectory:
        """The recording as a :class:`Trajectory` without touching the disk."""
        arrays = self.arrays()
        t_n = _check_arrays(arrays)
        meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "dt": self.dt, **metadata}
        return Trajectory(TensorDict(arrays, batch_size=list(t_n)), meta)

    def save(self, path: str | Path, **metadata) -> Path:
        """Write the recording to ``path`` (``.npz``) with ``metadata``."""
        return save_trajectory(path, self.arrays(), dt=self.dt, **metadata)
