"""Batched MuJoCo simulation of N Go2s through ``mujoco.rollout`` (C++ threads, no GIL).

Each env owns an ``MjModel`` copy of the same size signature: obstacles are static world boxes
whose pose and size live in that copy, and domain randomisation writes its physical parameters
there. Static world geoms were chosen over mocap bodies because they cost almost nothing in
MuJoCo's broad phase (they never collide with the floor or with each other, being on the same
body), while every mocap body adds a body to every step's kinematics and collision pass:
``benchmarks/obstacle_representation.py`` measures both on this model.

Contacts travel through the rollout as ``contact`` sensors (see ``assets/scene.xml``).
"""

from __future__ import annotations

import copy

import mujoco
import mujoco.rollout
import numpy as np

from semloco import robot
from semloco.envs.layout import PARKED_Z

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
"""State layout handed to and from the rollout: time, qpos, qvel (this model has no act)."""

OBSTACLE_PREFIX = "obstacle_"


def build_model(num_obstacles: int, rigid: bool) -> mujoco.MjModel:
    """Compile ``scene.xml`` with ``num_obstacles`` parked box slots in the world body.

    Rigid slots collide with the robot only (contype 1 / conaffinity 2, like the floor);
    virtual slots never collide.
    """
    spec = mujoco.MjSpec.from_file(str(robot.asset_path("scene.xml")))
    # The compiler builds a bounding-volume tree over the world body's geoms at their compile-time
    # poses; slots move after compilation, so that tree would hide them from the mid phase.
    # Without the mid phase every world geom is tested against each nearby robot body by its
    # bounding sphere, which stays exact and costs little for boxes this small.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    for k in range(num_obstacles):
        g = spec.worldbody.add_geom()
        g.name = f"{OBSTACLE_PREFIX}{k:03d}"
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [0.01, 0.01, 0.01]
        g.pos = [0.0, 0.0, PARKED_Z]
        g.contype = 1 if rigid else 0
        g.conaffinity = 2 if rigid else 0
        g.friction = [0.8, 0.005, 0.0001]
        g.rgba = [0.5, 0.5, 0.5, 1.0]
    return spec.compile()


def fragility_rgba(cost: np.ndarray) -> np.ndarray:
    """Colour of an obstacle by fragility: green (0) through yellow to red (1), ``[..., 4]``."""
    c = np.clip(cost, 0.0, 1.0)[..., None]
    green, yellow, red = np.array([0.2, 0.7, 0.3]), np.array([0.95, 0.8, 0.1]), np.array([0.85, 0.15, 0.1])
    rgb = np.where(c < 0.5, green + (yellow - green) * (2 * c), yellow + (red - yellow) * (2 * c - 1))
    return np.concatenate([rgb, np.ones_like(c)], axis=-1)


class SensorLayout:
    """Index arrays into ``sensordata`` for the quantities the env reads."""

    def __init__(self, model: mujoco.MjModel):
        def adr(name: str) -> slice:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
            if i < 0:
                raise KeyError(f"sensor {name!r} missing from the model")
            a = int(model.sensor_adr[i])
            return np.arange(a, a + int(model.sensor_dim[i]))

        cat = lambda names: np.concatenate([adr(n) for n in names])
        self.foot_pos = cat([f"{leg}_foot_pos" for leg in robot.LEGS])
        self.foot_vel = cat([f"{leg}_foot_vel" for leg in robot.LEGS])
        self.torque = cat([f"{a}_torque" for a in robot.ACTUATOR_NAMES])
        self.foot_floor = cat([f"{leg}_foot_floor" for leg in robot.LEGS])
        self.foot_any = cat([f"{leg}_foot_any" for leg in robot.LEGS])
        self.body_any = cat([f"{p}_any" for p in robot.BODY_CONTACT_PARTS])


class BatchedSim:
    """N MuJoCo Go2s stepped together.

    Attributes:
        nominal: the compiled nominal model (before any per-env change).
        models: the N per-env copies handed to the rollout.
        state: ``[N, nstate]`` float64 current full-physics state.
    """

    def __init__(self, num_envs: int, num_obstacles: int, rigid: bool, nthread: int, decimation: int):
        self.num_envs = num_envs
        self.num_obstacles = num_obstacles
        self.decimation = decimation
        self.nominal = build_model(num_obstacles, rigid)
        m = self.nominal
        self.models = [copy.copy(m) for _ in range(num_envs)]
        self.nthread = nthread
        self._pool = mujoco.rollout.Rollout(nthread=nthread)
        self._datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
        self.nstate = mujoco.mj_stateSize(m, STATE_SPEC)
        self.sensors = SensorLayout(m)
        # World-body geoms come first in MuJoCo's geom order, so the slots follow the floor.
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{OBSTACLE_PREFIX}{k:03d}")
               for k in range(num_obstacles)]
        self.first_obstacle_geom = ids[0] if ids else m.ngeom
        if ids != list(range(self.first_obstacle_geom, self.first_obstacle_geom + num_obstacles)):
            raise RuntimeError("obstacle slots are not contiguous in the compiled model")
        self.floor_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, robot.FLOOR_GEOM)
        self.base_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.BASE_BODY)
        self.actuator_ids = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in robot.ACTUATOR_NAMES]
        )
        # Index of each robot joint's position/velocity in qpos/qvel, in semloco.robot order.
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in robot.JOINT_NAMES]
        self.qpos_index = np.array([m.jnt_qposadr[j] for j in jids])
        self.qvel_index = np.array([m.jnt_dofadr[j] for j in jids])
        # State layout: [time, qpos (nq), qvel (nv)].
        self.qpos_slice = slice(1, 1 + m.nq)
        self.qvel_slice = slice(1 + m.nq, 1 + m.nq + m.nv)
        self.state = np.tile(self.home_state(), (num_envs, 1))
        self._control = np.zeros((num_envs, decimation, m.nu))
        self._state_out = np.zeros((num_envs, decimation, self.nstate))
        self._sensor_out = np.zeros((num_envs, decimation, m.nsensordata))
        self._nominal_gain = m.actuator_gainprm[:, 0].copy()
        self._nominal_bias = m.actuator_biasprm[:, :3].copy()
        self._nominal_force = m.actuator_forcerange.copy()
        self._nominal_friction = m.geom_friction[self.floor_geom].copy()
        self._nominal_mass = float(m.body_mass[self.base_body])
        self._nominal_ipos = m.body_ipos[self.base_body].copy()

    # ------------------------------------------------------------------ state
    def home_state(self) -> np.ndarray:
        """Full-physics state of the ``home`` keyframe, ``[nstate]``."""
        m = self.nominal
        d = mujoco.MjData(m)
        key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, robot.HOME_KEY)
        mujoco.mj_resetDataKeyframe(m, d, key)
        s = np.zeros(self.nstate)
        mujoco.mj_getState(m, d, s, STATE_SPEC)
        return s

    def qpos(self) -> np.ndarray:
        return self.state[:, self.qpos_slice]

    def qvel(self) -> np.ndarray:
        return self.state[:, self.qvel_slice]

    # ------------------------------------------------------------------ stepping
    def step(self, ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance every env by ``decimation`` physics steps holding ``ctrl [N, nu]``.

        Returns views of the per-substep states ``[N, decimation, nstate]`` and sensor data
        ``[N, decimation, nsensordata]`` (overwritten by the next call); ``self.state`` becomes the
        last substep's state.
        """
        self._control[:] = ctrl[:, None, :]
        self._pool.rollout(
            self.models, self._datas, self.state, self._control,
            control_spec=mujoco.mjtState.mjSTATE_CTRL.value, skip_checks=True, nstep=self.decimation,
            initial_warmstart=None, state=self._state_out, sensordata=self._sensor_out, chunk_size=None,
        )
        self.state[:] = self._state_out[:, -1]
        return self._state_out, self._sensor_out

    def forward(self, env_ids: np.ndarray) -> None:
        """Recompute the sensor data of envs ``env_ids`` for their current state (after a reset),
        so that every read of the last substep's sensors sees the state it describes."""
        d = self._datas[0]
        for i in env_ids:
            m = self.models[i]
            mujoco.mj_setState(m, d, self.state[i], STATE_SPEC)
            mujoco.mj_forward(m, d)
            self._sensor_out[i, -1] = d.sensordata

    # ------------------------------------------------------------------ per-env model edits
    def write_obstacles(self, env_ids: np.ndarray, xy: np.ndarray, half: np.ndarray, height: np.ndarray,
                        cost: np.ndarray, valid: np.ndarray) -> None:
        """Place the obstacle slots of envs ``env_ids`` (arrays ``[len(env_ids), K, ...]``)."""
        if self.num_obstacles == 0 or len(env_ids) == 0:
            return
        hz = 0.5 * height
        pos = np.concatenate([xy, hz[..., None]], axis=-1)
        size = np.concatenate([half, hz[..., None]], axis=-1)
        pos = np.where(valid[..., None], pos, np.array([0.0, 0.0, PARKED_Z]))
        size = np.where(valid[..., None], size, 0.01)
        rbound = np.linalg.norm(size, axis=-1)
        aabb = np.concatenate([np.zeros_like(size), size], axis=-1)
        rgba = fragility_rgba(cost)
        rgba[..., 3] = np.where(valid, 1.0, 0.0)
        sl = slice(self.first_obstacle_geom, self.first_obstacle_geom + self.num_obstacles)
        for row, i in enumerate(env_ids):
            m = self.models[i]
            m.geom_pos[sl] = pos[row]
            m.geom_size[sl] = size[row]
            m.geom_rbound[sl] = rbound[row]
            m.geom_aabb[sl] = aabb[row]
            m.geom_rgba[sl] = rgba[row]

    def write_physics(self, env_ids: np.ndarray, floor_friction: np.ndarray, added_mass: np.ndarray,
                      com_offset: np.ndarray, kp_scale: np.ndarray, kd_scale: np.ndarray,
                      strength: np.ndarray) -> None:
        """Domain randomisation of envs ``env_ids``: floor friction ``[n]``, base mass ``[n]``,
        CoM offset ``[n, 3]``, per-joint kp/kd scale ``[n, 12]``, torque-limit scale ``[n, 12]``."""
        act = self.actuator_ids
        for row, i in enumerate(env_ids):
            m = self.models[i]
            m.geom_friction[self.floor_geom, 0] = floor_friction[row]
            m.body_mass[self.base_body] = self._nominal_mass + added_mass[row]
            m.body_ipos[self.base_body] = self._nominal_ipos + com_offset[row]
            kp = self._nominal_gain[act] * kp_scale[row]
            m.actuator_gainprm[act, 0] = kp
            m.actuator_biasprm[act, 1] = -kp
            m.actuator_biasprm[act, 2] = self._nominal_bias[act, 2] * kd_scale[row]
            m.actuator_forcerange[act] = self._nominal_force[act] * strength[row][:, None]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None
