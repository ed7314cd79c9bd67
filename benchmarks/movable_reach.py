"""How many obstacles the legs reach, and what each free body costs: the movable pool's size.

    python benchmarks/movable_reach.py                              # blind walk, rho 10 and 25
    python benchmarks/movable_reach.py --policy blind-walk --policy docs/checkpoints/cpu2_rigid.pt
    python benchmarks/movable_reach.py --physics-only

Part 1 runs the benchmark protocol (track, 0.4 m/s, movable obstacles) with a pool far larger than
needed (``--pool``) and records, on every policy step of every trial:

* how far the legs (foot, knee) moved since the previous step, and by how much that exceeds the
  travel predicted from their speed a step earlier (``|v| · 20 ms``): the reach margin must cover
  that excess, since the pool is refreshed once per policy step;
* how many obstacles lie within the foot radius, the predicted travel and each ``--margins`` of a
  lower leg (:func:`semloco.envs.movable.leg_box_distance`): the free bodies a pool of that reach
  needs;
* how many free bodies the env actually holds (the reach, plus the hysteresis band and the boxes
  still sliding), and the steps on which the robot touched a static obstacle (a box the pool
  missed) or an obstacle within reach found no free body.

Part 2 times raw ``mujoco.rollout`` (N robots trotting in place, K static boxes) with 0, 2, 4, ...
active free boxes resting beside the robot, each against the same model without free bodies,
interleaved in the same run: the physics cost of each body the pool holds.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

from _common import interleaved, machine, stepping_action
from semloco import keys, robot
from semloco.benchmark.policies import load_policy
from semloco.benchmark.protocol import Protocol, make_eval_env
from semloco.benchmark.runner import run_trials
from semloco.envs.movable import leg_box_distance
from semloco.envs.sim import BatchedSim


def quantiles(x: np.ndarray) -> str:
    if x.size == 0:
        return "—"
    q = np.quantile(x, [0.5, 0.99, 0.999])
    return f"{x.mean():6.2f} {q[0]:6.2f} {q[1]:6.2f} {q[2]:6.2f} {x.max():6.2f}"


def reach_stats(policy_spec: str, density: float, trials: int, num_envs: int, pool: int, margins: list[float],
                time_limit: float, nthread: int) -> dict:
    policy = load_policy(policy_spec)
    protocol = Protocol(densities=(density,), trials=trials, time_limit_s=time_limit, obstacle_mode="movable",
                        dynamic_slots=pool)
    env = make_eval_env(policy, protocol, density, min(num_envs, trials), nthread)
    base = env.base_env
    s = base.sim.sensors
    upto = robot.FOOT_RADIUS + max(margins) + 1e-3
    rec = {"foot": [], "miss": [], "held": [], "speed": [], "bottom": [], **{m: [] for m in margins}}
    prev = {}

    def on_step(td):
        foot = td.get(keys.FOOT_POS)
        last = base.sim._sensor_out[:, -1]
        knee = torch.from_numpy(last[:, s.knee_pos]).float().reshape(-1, 4, 3)
        speed = torch.maximum(td.get(keys.FOOT_VEL).norm(dim=-1),
                              torch.from_numpy(last[:, s.knee_vel]).float().reshape(-1, 4, 3).norm(dim=-1))
        predicted = speed * robot.POLICY_DT
        fresh = td.get(keys.STEP_COUNT)[:, 0] <= 1
        if prev:
            ok = ~fresh
            travel = torch.maximum((foot - prev["foot"]).norm(dim=-1), (knee - prev["knee"]).norm(dim=-1))
            rec["foot"].append(travel.amax(-1)[ok].numpy())
            rec["miss"].append((travel - prev["predicted"]).amax(-1)[ok].numpy())
        prev.update(foot=foot.clone(), knee=knee, predicted=predicted)
        o = base.obstacles
        d = leg_box_distance(foot, knee, o.aabb, base._slot_bottom, o.height, o.valid, upto=upto,
                             leg_margin=predicted)
        for m in margins:
            rec[m].append((d < robot.FOOT_RADIUS + m).sum(1).numpy())
        held = base._dyn_slot >= 0
        rec["held"].append(held.sum(1).numpy())
        _, qvel = base.sim.dynamic_pose()
        rec["speed"].append(np.where(held.numpy(), np.linalg.norm(qvel[..., :3], axis=-1), 0.0).max(1))
        bottom = torch.where(o.valid, base._slot_bottom, torch.zeros_like(base._slot_bottom))
        rec["bottom"].append(bottom.amin(1).numpy())

    records = run_trials(env, policy.module, protocol, torch.arange(trials), on_step=on_step)
    steps = int(records.policy_steps.sum())
    out = {k: np.concatenate(v) for k, v in rec.items()}
    out.update(policy=policy.name, density=density, trials=trials, steps=steps,
               overflow=int(base.dynamic_overflow.sum()), static_contacts=int(base.static_contact_steps.sum()),
               displaced=float(records.displaced.float().mean()), tipped=float(records.tipped.float().mean()),
               pool=base.num_dynamic)
    env.close()
    return out


def physics_rate(num_envs: int, num_obstacles: int, active: list[int], pool: int, nthread: int, rounds: int,
                 steps: int) -> list[tuple[int, float, float]]:
    """(active free boxes, static-model steps/s, movable-model steps/s) per entry of ``active``."""
    from semloco.envs.catalogue import class_table
    from semloco.envs.layout import sample_disk_layout

    g = torch.Generator().manual_seed(0)
    o = sample_disk_layout(torch.zeros(num_envs, 3), torch.full((num_envs,), num_obstacles / (np.pi * 1.35**2)),
                           num_obstacles, 1.35, class_table(), g, separate=True)

    def sims(p):
        sim = BatchedSim(num_envs, num_obstacles, rigid=True, nthread=nthread, decimation=4, dynamic_slots=p)
        h = o.height.double().numpy()
        sim.write_obstacles(np.arange(num_envs), o.xy.double().numpy(), o.half.double().numpy(), h,
                            o.cost.double().numpy(), o.valid.numpy())
        return sim

    static = sims(0)
    movable = sims(pool)
    default = np.array(robot.DEFAULT_JOINT_POS)
    counter = {"k": 0}

    def stepper(sim):
        def step():
            k = counter["k"]
            counter["k"] += 1
            sim.step(default + robot.ACTION_SCALE * stepping_action(k, num_envs).double().numpy())
        return step

    rows = []
    for a in active:
        # `a` boxes (4 x 3 x 1.5 cm, 0.2 kg) resting on a ring around each robot, clear of its feet.
        movable.state[:] = np.tile(movable.home_state(), (num_envs, 1))
        movable.park(np.repeat(np.arange(num_envs), pool), np.tile(np.arange(pool), num_envs))
        if a:
            env = np.repeat(np.arange(num_envs), a)
            slot = np.tile(np.arange(a), num_envs)
            ang = 2 * np.pi * slot / a
            pos = np.stack([0.45 * np.cos(ang), 0.32 * np.sin(ang), np.full_like(ang, 0.0075)], -1)
            quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(env), 1))
            movable.activate(env, slot, np.tile([0.02, 0.015, 0.0075], (len(env), 1)), np.full(len(env), 0.2),
                             np.full(len(env), 0.5), np.full(len(env), 0.5), pos, quat)
        static.state[:] = np.tile(static.home_state(), (num_envs, 1))
        for _ in range(5):
            stepper(static)()
            stepper(movable)()
        t_static, t_movable = interleaved(stepper(static), stepper(movable), rounds, steps)
        rows.append((a, num_envs / t_static, num_envs / t_movable))
    static.close()
    movable.close()
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", action="append", default=[], help="blind-walk (default) or a checkpoint")
    p.add_argument("--densities", type=float, nargs="+", default=[10.0, 25.0])
    p.add_argument("--trials", type=int, default=16)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--time-limit", type=float, default=20.0, help="seconds per trial")
    p.add_argument("--pool", type=int, default=32, help="free bodies per env while measuring")
    p.add_argument("--margins", type=float, nargs="+", default=[0.01, 0.02, 0.03, 0.04])
    p.add_argument("--nthread", type=int, default=None)
    p.add_argument("--physics-only", action="store_true")
    p.add_argument("--physics-envs", type=int, default=256)
    p.add_argument("--physics-obstacles", type=int, default=144, help="K static boxes (144: the disk at 25 /m²)")
    p.add_argument("--active", type=int, nargs="+", default=[0, 2, 4, 8, 12])
    p.add_argument("--physics-pool", type=int, default=12)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    a = p.parse_args()
    nthread = a.nthread if a.nthread is not None else (os.cpu_count() or 1)
    print(f"machine: {machine()}; rollout threads {nthread}")
    if not a.physics_only:
        print("\n1. Reach (per policy step of every trial; mean, median, p99, p99.9, max)")
        for spec in a.policy or ["blind-walk"]:
            for rho in a.densities:
                r = reach_stats(spec, rho, a.trials, a.num_envs, a.pool, a.margins, a.time_limit, nthread)
                print(f"\n{r['policy']}, rho = {rho:g}: {r['trials']} trials, {r['steps']} env-steps, "
                      f"measuring pool P = {r['pool']}")
                print(f"  {'':34} {'mean':>6} {'med':>6} {'p99':>6} {'p99.9':>6} {'max':>6}")
                print(f"  {'leg travel per step (cm)':34} {quantiles(100 * r['foot'])}")
                print(f"  {'travel beyond |v| dt (cm)':34} {quantiles(100 * r['miss'])}")
                for m in a.margins:
                    print(f"  {f'within r_foot + |v|dt + {100 * m:.0f} cm':34} {quantiles(r[m].astype(float))}")
                print(f"  {'free bodies held':34} {quantiles(r['held'].astype(float))}")
                print(f"  {'fastest free box (m/s)':34} {quantiles(r['speed'])}")
                low = np.quantile(1000 * r["bottom"], [0.0, 0.001, 0.01, 0.5]) if r["bottom"].size else [np.nan] * 4
                print(f"  {'lowest box bottom (mm): min, p0.1, p1, median':46} "
                      + " ".join(f"{v:6.2f}" for v in low))
                print(f"  overflow {r['overflow']} (obstacle-passes), static-obstacle contact steps "
                      f"{r['static_contacts']} of {r['steps']}; per trial: {r['displaced']:.1f} displaced, "
                      f"{r['tipped']:.2f} tipped")
    print(f"\n2. Physics: raw rollout, N = {a.physics_envs}, K = {a.physics_obstacles} static boxes, "
          f"P = {a.physics_pool} free-body slots")
    print(f"{'active':>7} {'static /s':>10} {'movable /s':>11} {'ratio':>6}")
    for act, rs, rm in physics_rate(a.physics_envs, a.physics_obstacles, a.active, a.physics_pool, nthread,
                                    a.rounds, a.steps):
        print(f"{act:>7} {rs:>10.0f} {rm:>11.0f} {rm / rs:>6.2f}", flush=True)


if __name__ == "__main__":
    main()
