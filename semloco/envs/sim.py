"""Batched MuJoCo simulation of N Go2s through ``mujoco.rollout`` (C++ threads, no GIL).

Each env owns an ``MjModel`` copy of the same size signature: obstacles are static world boxes
whose pose and size live in that copy, and domain randomisation writes its physical parameters
there. Static world geoms were chosen over mocap bodies because they cost almost nothing in
MuJoCo's broad phase (they never collide with the floor or with each other, being on the same
body), while every mocap body adds a body to every step's kinematics and collision pass:
``benchmarks/obstacle_representation.py`` measures both on this model.

Movable obstacles (``obstacle_mode="movable"``) add a small pool of ``P`` free bodies, one box
each, to the model. A pool slot holds one of the env's obstacles while it is within reach of the
legs (its static geom is then parked) and is parked itself otherwise: no collisions (contype and
conaffinity 0), put back at rest far below the floor after every step (:meth:`BatchedSim.step`;
gravity compensation would keep it still too, but costs a fifth of the physics rate). Its size, mass, inertia and friction are written into
the env's model copy when it takes a box (:meth:`BatchedSim.activate`), its pose into the state.
Collision bits: floor and static obstacles contype 1 / conaffinity 2, robot 2 / 1, active free
boxes 4 / 7, so a free box touches the floor, the robot, the static obstacles and the other free
boxes, while static obstacles still never touch the floor or each other.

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
DYNAMIC_PREFIX = "dynamic_"
DYNAMIC_CONTYPE, DYNAMIC_CONAFFINITY = 4, 7
"""Collision bits of an active free box (see the module docstring)."""
DYNAMIC_SOLREF = (0.01, 1.0)
DYNAMIC_SOLIMP = (0.99, 0.99, 0.001, 0.5, 2.0)
"""Contact softness of a free box. MuJoCo scales a contact's softness by the inverse mass of what
it pushes, so a 7 g pen or a 0.2 kg phone pressed into the floor by a 15 kg robot sinks into it
under the defaults (solref 0.02, solimp dmax 0.95: centimetres for the pen, millimetres for the
phone); the stiffest stable time constant (two time steps) and an impedance of 0.99 keep it
within a millimetre."""
MIN_INERTIA_HALF = 0.01
"""Smallest half extent (m) counted in a free box's rotational inertia (see :meth:`BatchedSim.activate`)."""
PARKED_QPOS = np.array([0.0, 0.0, PARKED_Z, 1.0, 0.0, 0.0, 0.0])
"""Free-joint pose of a parked dynamic slot (far below the floor; it collides with nothing)."""
_SAMEFRAME_NONE = int(mujoco.mjtSameFrame.mjSAMEFRAME_NONE)


def build_model(num_obstacles: int, rigid: bool, dynamic_slots: int = 0) -> mujoco.MjModel:
    """Compile ``scene.xml`` with ``num_obstacles`` parked box slots in the world body.

    Rigid slots collide with the robot only (contype 1 / conaffinity 2, like the floor);
    virtual slots never collide. ``dynamic_slots > 0`` (movable obstacles, rigid slots) adds that
    many parked free boxes, knee-position sensors and the contact sensors that tell a touch of a
    static obstacle apart from one of a free box.
    """
    if dynamic_slots and not rigid:
        raise ValueError("dynamic_slots: free boxes need rigid (colliding) obstacle slots")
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
    for p in range(dynamic_slots):
        b = spec.worldbody.add_body()
        b.name = f"{DYNAMIC_PREFIX}{p:02d}"
        b.pos = PARKED_QPOS[:3].tolist()
        b.add_freejoint()
        g = b.add_geom()
        g.name = f"{DYNAMIC_PREFIX}{p:02d}_geom"
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [0.01, 0.01, 0.01]
        g.mass = 0.1
        g.contype = g.conaffinity = 0
        g.priority = 1  # its own friction and softness against the floor (foot: priority 1 too, mixed)
        g.friction = [0.5, 0.005, 0.0001]
        g.solref = list(DYNAMIC_SOLREF)
        g.solimp = list(DYNAMIC_SOLIMP)
        g.rgba = [0.5, 0.5, 0.5, 0.0]
    if dynamic_slots:
        def sensor(name, stype, objtype, objname, reftype=mujoco.mjtObj.mjOBJ_UNKNOWN, refname=""):
            sn = spec.add_sensor()
            sn.name, sn.type, sn.objtype, sn.objname = name, stype, objtype, objname
            sn.reftype, sn.refname = reftype, refname
            if stype == mujoco.mjtSensor.mjSENS_CONTACT:
                sn.intprm = [1, 0, 1]  # data="found", no reduction, one slot: the number of matches

        for leg in robot.LEGS:
            sensor(f"{leg}_knee_pos", mujoco.mjtSensor.mjSENS_FRAMEPOS, mujoco.mjtObj.mjOBJ_BODY, f"{leg}_calf")
            sensor(f"{leg}_knee_vel", mujoco.mjtSensor.mjSENS_FRAMELINVEL, mujoco.mjtObj.mjOBJ_BODY, f"{leg}_calf")
        contact, subtree = mujoco.mjtSensor.mjSENS_CONTACT, mujoco.mjtObj.mjOBJ_XBODY
        sensor("robot_world", contact, subtree, robot.BASE_BODY, mujoco.mjtObj.mjOBJ_BODY, "world")
        sensor("robot_floor", contact, subtree, robot.BASE_BODY, mujoco.mjtObj.mjOBJ_GEOM, robot.FLOOR_GEOM)
    m = spec.compile()
    if dynamic_slots:
        # The compiler marks geoms placed without rotation as sharing the body's orientation and then
        # ignores geom_quat; static obstacles of a movable layout can lie tipped or turned.
        first = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{OBSTACLE_PREFIX}000")
        m.geom_sameframe[first:first + num_obstacles] = _SAMEFRAME_NONE
    return m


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
        movable = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "robot_world") >= 0
        self.knee_pos = cat([f"{leg}_knee_pos" for leg in robot.LEGS]) if movable else None
        self.knee_vel = cat([f"{leg}_knee_vel" for leg in robot.LEGS]) if movable else None
        self.robot_world = adr("robot_world") if movable else None
        self.robot_floor = adr("robot_floor") if movable else None


class BatchedSim:
    """N MuJoCo Go2s stepped together.

    Attributes:
        nominal: the compiled nominal model (before any per-env change).
        models: the N per-env copies handed to the rollout.
        state: ``[N, nstate]`` float64 current full-physics state.
    """

    def __init__(self, num_envs: int, num_obstacles: int, rigid: bool, nthread: int, decimation: int,
                 dynamic_slots: int = 0):
        self.num_envs = num_envs
        self.num_obstacles = num_obstacles
        self.dynamic_slots = dynamic_slots
        self.decimation = decimation
        self.nominal = build_model(num_obstacles, rigid, dynamic_slots)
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
        # Dynamic slots: body, geom, first dof, and their free joint's columns in the state vector.
        self.dyn_body = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{DYNAMIC_PREFIX}{p:02d}")
                                  for p in range(dynamic_slots)], dtype=np.int64)
        self.dyn_geom = m.body_geomadr[self.dyn_body] if dynamic_slots else np.zeros(0, np.int64)
        self.dyn_dof = m.body_dofadr[self.dyn_body] if dynamic_slots else np.zeros(0, np.int64)
        qadr = m.jnt_qposadr[m.body_jntadr[self.dyn_body]] if dynamic_slots else np.zeros(0, np.int64)
        self.dyn_qpos_cols = (self.qpos_slice.start + qadr[:, None] + np.arange(7)).astype(np.int64)  # [P, 7]
        self.dyn_qvel_cols = (self.qvel_slice.start + self.dyn_dof[:, None] + np.arange(6)).astype(np.int64)
        self.parked = np.ones((num_envs, dynamic_slots), dtype=bool)
        """``[N, P]`` dynamic slots holding no box."""
        self.diverged = np.zeros(num_envs, dtype=bool)
        """``[N]`` envs whose simulation diverged in the last step (MuJoCo reset them to qpos0)."""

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
        last substep's state. ``mj_step`` evaluates the sensors before it integrates, so substep
        ``i``'s sensor data describe the state before that substep: the last row lags
        ``self.state`` by one physics step (positions and velocities; contacts and actuator forces
        are those acting during the substep).
        """
        self._control[:] = ctrl[:, None, :]
        time_before = self.state[:, 0].copy()
        self._pool.rollout(
            self.models, self._datas, self.state, self._control,
            control_spec=mujoco.mjtState.mjSTATE_CTRL.value, skip_checks=True, nstep=self.decimation,
            initial_warmstart=None, state=self._state_out, sensordata=self._sensor_out, chunk_size=None,
        )
        self.state[:] = self._state_out[:, -1]
        # MuJoCo resets an env whose accelerations diverged to its model's qpos0 (time 0) and goes on.
        advanced = self.state[:, 0] - time_before
        self.diverged = (advanced < 0.5 * self.decimation * self.nominal.opt.timestep) | \
            ~np.isfinite(self.state).all(axis=1)
        if self.dynamic_slots:  # parked free bodies fell a little: put them back at rest
            park = self.parked[:, :, None]
            q, v = self.state[:, self.dyn_qpos_cols], self.state[:, self.dyn_qvel_cols]
            self.state[:, self.dyn_qpos_cols] = np.where(park, PARKED_QPOS, q)
            self.state[:, self.dyn_qvel_cols] = np.where(park, 0.0, v)
        return self._state_out, self._sensor_out

    def forward(self, env_ids: np.ndarray, ctrl: np.ndarray | None = None) -> None:
        """Recompute the sensor data of envs ``env_ids`` for their current state (after a reset),
        so that the last substep's sensors of a reset env describe its start state. ``ctrl
        [len(env_ids), nu]`` is what their actuators are set to (the state holds no controls;
        default zeros), which the actuator-force sensors read."""
        d = self._datas[0]
        for row, i in enumerate(env_ids):
            m = self.models[i]
            mujoco.mj_setState(m, d, self.state[i], STATE_SPEC)
            # d last held another env's step (which one depends on the rollout's threads)
            d.ctrl[:] = 0.0 if ctrl is None else ctrl[row]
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

    def write_boxes(self, env_ids: np.ndarray, pos: np.ndarray, quat: np.ndarray, size: np.ndarray,
                    cost: np.ndarray, visible: np.ndarray) -> None:
        """Place the static slots of envs ``env_ids`` as posed boxes (movable mode): centres
        ``pos [m, K, 3]``, orientations ``quat [m, K, 4]``, half extents ``size [m, K, 3]``; slots
        not ``visible [m, K]`` (empty, or held by a dynamic slot) are parked."""
        if self.num_obstacles == 0 or len(env_ids) == 0:
            return
        pos = np.where(visible[..., None], pos, np.array([0.0, 0.0, PARKED_Z]))
        size = np.where(visible[..., None], size, 0.01)
        quat = np.where(visible[..., None], quat, np.array([1.0, 0.0, 0.0, 0.0]))
        rbound = np.linalg.norm(size, axis=-1)
        aabb = np.concatenate([np.zeros_like(size), size], axis=-1)
        rgba = fragility_rgba(cost)
        rgba[..., 3] = np.where(visible, 1.0, 0.0)
        sl = slice(self.first_obstacle_geom, self.first_obstacle_geom + self.num_obstacles)
        for row, i in enumerate(env_ids):
            m = self.models[i]
            m.geom_pos[sl] = pos[row]
            m.geom_quat[sl] = quat[row]
            m.geom_size[sl] = size[row]
            m.geom_rbound[sl] = rbound[row]
            m.geom_aabb[sl] = aabb[row]
            m.geom_rgba[sl] = rgba[row]

    def write_box(self, env: np.ndarray, slot: np.ndarray, pos: np.ndarray, quat: np.ndarray, size: np.ndarray,
                  cost: np.ndarray, visible: np.ndarray) -> None:
        """One static slot per event: ``slot[e]`` of env ``env[e]`` (arrays ``[E, ...]``), as
        :meth:`write_boxes`."""
        if len(env) == 0:
            return
        rgba = fragility_rgba(cost)
        for e in range(len(env)):
            m = self.models[env[e]]
            g = self.first_obstacle_geom + slot[e]
            if visible[e]:
                m.geom_pos[g], m.geom_quat[g], m.geom_size[g] = pos[e], quat[e], size[e]
                m.geom_rbound[g] = np.linalg.norm(size[e])
                m.geom_aabb[g, 3:] = size[e]
                m.geom_rgba[g] = rgba[e]
            else:
                m.geom_pos[g] = (0.0, 0.0, PARKED_Z)
                m.geom_rgba[g, 3] = 0.0

    def activate(self, env: np.ndarray, slot: np.ndarray, size: np.ndarray, mass: np.ndarray, friction: np.ndarray,
                 cost: np.ndarray, pos: np.ndarray | None = None, quat: np.ndarray | None = None) -> None:
        """Dynamic slot ``slot[e]`` of env ``env[e]`` takes a solid box of half extents ``size [E, 3]``,
        ``mass [E]`` (kg) and floor ``friction [E]``, at rest at ``pos [E, 3]``, ``quat [E, 4]``
        (world; None keeps the state as it is, when restoring a checkpoint)."""
        if len(env) == 0:
            return
        size = np.asarray(size, np.float64)
        # Rotational inertia as if no half extent were below MIN_INERTIA_HALF: a 6 mm cable spun about
        # its axis has ~1e-7 kg m² and a graze of a foot sets it spinning until the solver diverges.
        s2 = np.maximum(size, MIN_INERTIA_HALF) ** 2
        inertia = mass[:, None] / 3.0 * np.stack([s2[:, 1] + s2[:, 2], s2[:, 0] + s2[:, 2], s2[:, 0] + s2[:, 1]], -1)
        rbound = np.linalg.norm(size, axis=-1)
        rgba = fragility_rgba(cost)
        inv_rot = np.mean(1.0 / inertia, axis=-1)
        for e in range(len(env)):
            m = self.models[env[e]]
            b, g, d = self.dyn_body[slot[e]], self.dyn_geom[slot[e]], self.dyn_dof[slot[e]]
            m.geom_size[g] = size[e]
            m.geom_rbound[g] = rbound[e]
            m.geom_aabb[g, 3:] = size[e]
            m.geom_friction[g, 0] = friction[e]
            m.geom_rgba[g] = rgba[e]
            m.geom_contype[g] = m.body_contype[b] = DYNAMIC_CONTYPE
            m.geom_conaffinity[g] = m.body_conaffinity[b] = DYNAMIC_CONAFFINITY
            # Mass and the quantities MuJoCo derives from it at compile time (mj_setConst).
            m.body_mass[b] = m.body_subtreemass[b] = mass[e]
            m.body_inertia[b] = inertia[e]
            m.body_invweight0[b] = (1.0 / mass[e], inv_rot[e])
            m.dof_M0[d:d + 3] = mass[e]
            m.dof_M0[d + 3:d + 6] = inertia[e]
            m.dof_invweight0[d:d + 3] = 1.0 / mass[e]
            m.dof_invweight0[d + 3:d + 6] = inv_rot[e]
            m.dof_length[d + 3:d + 6] = rbound[e]
        if pos is not None:
            self.state[env[:, None], self.dyn_qpos_cols[slot]] = np.concatenate([pos, quat], -1)
            self.state[env[:, None], self.dyn_qvel_cols[slot]] = 0.0
        self._unpark(env, slot)

    def park(self, env: np.ndarray, slot: np.ndarray) -> None:
        """Dynamic slot ``slot[e]`` of env ``env[e]`` gives up its box: no collisions, at rest far
        below the floor."""
        if len(env) == 0:
            return
        for e in range(len(env)):
            m = self.models[env[e]]
            b, g = self.dyn_body[slot[e]], self.dyn_geom[slot[e]]
            m.geom_contype[g] = m.body_contype[b] = 0
            m.geom_conaffinity[g] = m.body_conaffinity[b] = 0
            m.geom_rgba[g, 3] = 0.0
        self.state[env[:, None], self.dyn_qpos_cols[slot]] = PARKED_QPOS
        self.state[env[:, None], self.dyn_qvel_cols[slot]] = 0.0
        self.parked[env, slot] = True

    def _unpark(self, env: np.ndarray, slot: np.ndarray) -> None:
        self.parked[env, slot] = False

    def dynamic_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Free-joint pose ``[N, P, 7]`` (position, quaternion w x y z) and velocity ``[N, P, 6]``
        (linear world, angular local) of every dynamic slot."""
        return self.state[:, self.dyn_qpos_cols], self.state[:, self.dyn_qvel_cols]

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
