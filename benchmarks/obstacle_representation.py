"""How to hold K obstacles per env in MuJoCo: static world geoms vs mocap bodies.

    python benchmarks/obstacle_representation.py [--num-envs 256] [--counts 0 64 144 500]

Both variants place the same boxes (catalogue sizes, uniform over the 1.35 m layout disk, none under
the robot) and run raw ``mujoco.rollout`` of N robots trotting in place, so the difference is the
representation alone. Printed as policy-steps/s and as a ratio to the same model with no obstacles.
``semloco.envs`` uses static world geoms (with the mid phase off, see ``semloco/envs/sim.py``).
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import mujoco
import mujoco.rollout
import numpy as np
import torch

from _common import machine, stepping_action
from semloco import robot
from semloco.envs.catalogue import class_table
from semloco.envs.layout import sample_disk_layout
from semloco.envs.sim import STATE_SPEC, build_model


def build_mocap_model(k: int) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_file(str(robot.asset_path("scene.xml")))
    for i in range(k):
        b = spec.worldbody.add_body()
        b.name = f"mocap_obstacle_{i:03d}"
        b.mocap = True
        g = b.add_geom()
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [0.01, 0.01, 0.01]
        g.contype, g.conaffinity = 1, 2
    return spec.compile()


def layout(n: int, k: int):
    g = torch.Generator().manual_seed(0)
    density = torch.full((n,), k / (np.pi * 1.35**2))
    o = sample_disk_layout(torch.zeros(n, 3), density, max(k, 1), 1.35, class_table(), g)
    pos = torch.cat([o.xy, 0.5 * o.height[..., None]], -1).double().numpy()
    size = torch.cat([o.half, 0.5 * o.height[..., None]], -1).double().numpy()
    return pos[:, :k], size[:, :k]


def time_rollout(models, state, nthread: int, steps: int) -> float:
    m = models[0]
    pool = mujoco.rollout.Rollout(nthread=nthread)
    datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
    n = len(models)
    st = np.zeros((n, 4, state.shape[1]))
    sd = np.zeros((n, 4, m.nsensordata))
    default = np.array(robot.DEFAULT_JOINT_POS)
    state = state.copy()
    best = []
    for rep in range(3):
        t = time.perf_counter()
        for s in range(steps):
            ctrl = default + robot.ACTION_SCALE * stepping_action(s, n).double().numpy()
            ctrl = np.repeat(ctrl[:, None, :], 4, axis=1)
            pool.rollout(models, datas, state, ctrl, control_spec=mujoco.mjtState.mjSTATE_CTRL.value,
                         skip_checks=True, nstep=4, initial_warmstart=None, state=st, sensordata=sd,
                         chunk_size=None)
            state[:] = st[:, -1]
        best.append((time.perf_counter() - t) / steps)
    pool.close()
    return n / min(best)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--counts", type=int, nargs="+", default=[0, 64, 144, 500])
    p.add_argument("--nthread", type=int, default=None)
    p.add_argument("--steps", type=int, default=20)
    a = p.parse_args()
    nthread = a.nthread if a.nthread is not None else (os.cpu_count() or 1)
    print(f"machine: {machine()}; N = {a.num_envs}, rollout threads {nthread}")
    print(f"{'K':>5} {'static geoms /s':>16} {'mocap bodies /s':>16} {'static/K=0':>11} {'mocap/K=0':>10}")
    base = None
    for k in a.counts:
        pos, size = layout(a.num_envs, k)
        # Static world geoms, one MjModel copy per env.
        ms = build_model(k, rigid=True)
        first = ms.ngeom - k if k == 0 else mujoco.mj_name2id(ms, mujoco.mjtObj.mjOBJ_GEOM, "obstacle_000")
        models = [copy.copy(ms) for _ in range(a.num_envs)]
        for i, m in enumerate(models):
            if k:
                m.geom_pos[first:first + k] = pos[i]
                m.geom_size[first:first + k] = size[i]
                m.geom_rbound[first:first + k] = np.linalg.norm(size[i], axis=-1)
                m.geom_aabb[first:first + k, 3:] = size[i]
        d = mujoco.MjData(ms)
        mujoco.mj_resetDataKeyframe(ms, d, 0)
        s0 = np.zeros(mujoco.mj_stateSize(ms, STATE_SPEC))
        mujoco.mj_getState(ms, d, s0, STATE_SPEC)
        static = time_rollout(models, np.tile(s0, (a.num_envs, 1)), nthread, a.steps)
        # Mocap bodies: one shared model, positions in the state.
        mm = build_mocap_model(k)
        for i in range(k):
            mm.geom_size[mm.ngeom - k + i] = size[0, i]
        dm = mujoco.MjData(mm)
        mujoco.mj_resetDataKeyframe(mm, dm, 0)
        states = []
        for i in range(a.num_envs):
            if k:
                dm.mocap_pos[:] = pos[i]
            s = np.zeros(mujoco.mj_stateSize(mm, mujoco.mjtState.mjSTATE_FULLPHYSICS.value))
            mujoco.mj_getState(mm, dm, s, mujoco.mjtState.mjSTATE_FULLPHYSICS.value)
            states.append(s)
        mocap = time_rollout([mm] * a.num_envs, np.stack(states), nthread, a.steps)
        base = base or static
        print(f"{k:>5} {static:>16.0f} {mocap:>16.0f} {static / base:>11.2f} {mocap / base:>10.2f}", flush=True)


if __name__ == "__main__":
    main()
