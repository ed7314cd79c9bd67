"""Map sampling and the sensor + fusion pipeline beside the env step time, same run.

    python benchmarks/maps.py                       # N = 256, K = 64, 1 torch thread
    python benchmarks/maps.py --num-envs 1024 --slots 96 --json maps.json

Rows (ms per call, median of interleaved blocks):

* ``ground truth``: :func:`sample_maps`, the obstacles scattered into their candidate cells;
* ``ground truth + labels``: :func:`sample_map_layers` with class labels (what the sensor needs);
* ``dense reference``: every cell against every box, the formulation the scatter replaces;
* ``sensor frame``: one perception frame for every env (noise, segmenter, fusion update,
  read-back), with 1 and 4 segmented points per cell;
* ``TerrainMaps step``: the transform as an env runs it, ground truth vs the realistic sensor
  (10 Hz frames at a 50 Hz policy, so one step in five captures), averaged over steps.

The baseline is the policy step of :class:`semloco.envs.Go2Env` for the same N (obstacles
virtual, density 10 /m²); if the env cannot be built, raw ``mujoco.rollout`` of
``semloco/assets/scene.xml`` for N envs × 4 physics steps. Each row is timed in blocks that
alternate with the baseline, so that a background load hits both alike, and prints the ratio.
"""

from __future__ import annotations

import argparse
import json
import math
import torch
from tensordict import TensorDict

from _common import interleaved, machine, stepping_action
from semloco import keys
from semloco.envs.catalogue import SEMANTIC_CLASSES, semantic_class_costs
from semloco.geometry import heading_to_world, map_cell_centres
from semloco.perception import (
    DEFAULT_GRID,
    SemanticFusion,
    SensorConfig,
    SimulatedSegmenter,
    TerrainMaps,
    noisy_elevation,
    random_obstacles,
    sample_map_layers,
    sample_maps,
)




def dense_maps(pose, boxes, height, cost, valid):
    n = pose.shape[0]
    world = heading_to_world(map_cell_centres().reshape(1, -1, 2).expand(n, -1, -1), pose)
    x, y, b = world[..., 0, None], world[..., 1, None], boxes[:, None]
    inside = (x >= b[..., 0]) & (x <= b[..., 2]) & (y >= b[..., 1]) & (y <= b[..., 3]) & valid[:, None]
    h = torch.where(inside, height[:, None], -1.0)
    top, idx = h.max(-1)
    c = torch.where(top >= 0, cost.gather(1, idx), 0.0)
    return torch.stack([top.clamp(min=0), c], 1).view(n, 2, 30, 24)


def env_step_baseline(n: int):
    """``(name, step_fn, close_fn)`` of the baseline: a Go2Env policy step, else raw rollout."""
    try:
        from semloco.envs import EnvConfig, Go2Env

        env = Go2Env(EnvConfig(num_envs=n, density=10.0, obstacle_mode="virtual", seed=0))
        td = env.reset()
        k = {"step": 0}

        def step():
            nonlocal td
            td["action"] = stepping_action(k["step"], n)
            k["step"] += 1
            td = env.step_mdp(env.step(td))

        for _ in range(5):
            step()
        return f"Go2Env step (N={n}, K={env.num_obstacles}, virtual)", step, env.close
    except Exception as e:  # the env is optional for this benchmark
        import mujoco
        import numpy as np
        from mujoco import rollout

        from semloco.robot import asset_path

        print(f"Go2Env unavailable ({type(e).__name__}: {e}); falling back to raw mujoco.rollout")
        model = mujoco.MjModel.from_xml_path(str(asset_path("scene.xml")))
        datas = [mujoco.MjData(model) for _ in range(max(1, torch.get_num_threads()))]
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.zeros((n, mujoco.mj_stateSize(model, spec)))
        mujoco.mj_getState(model, datas[0], state[0], spec)
        state[:] = state[0]
        ctrl = np.zeros((n, 4, model.nu))
        return f"raw mujoco.rollout (N={n} x 4 physics steps)", lambda: rollout.rollout(model, datas, state, ctrl), \
            lambda: None


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--slots", type=int, default=64, help="obstacle slots K per env")
    p.add_argument("--density", type=float, default=15.0, help="obstacles per m² of the 1.3 m disk")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (0: torch's choice); with 2 threads on a busy 2-core machine every "
                        "parallel kernel can wait for a descheduled thread, so 1 gives steadier numbers")
    p.add_argument("--json", type=str, default=None, help="also write the rows to this file")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    n, k = a.num_envs, a.slots
    g = torch.Generator().manual_seed(a.seed)
    obs = random_obstacles(n, k, density=a.density, radius=1.3, generator=g)
    pose = torch.cat([0.2 * torch.randn(n, 2, generator=g), (2 * torch.rand(n, 1, generator=g) - 1) * math.pi], 1)
    args = (pose, obs[keys.OBSTACLE_AABB], obs[keys.OBSTACLE_HEIGHT], obs[keys.OBSTACLE_COST],
            obs[keys.OBSTACLE_VALID])
    label = obs[keys.OBSTACLE_LABEL]
    print(f"machine: {machine()}")
    print(f"N = {n}, K = {k} ({int(obs[keys.OBSTACLE_VALID][0].sum())} valid, {a.density:g} /m² over a 1.3 m disk)")
    assert torch.equal(sample_maps(*args), dense_maps(*args)), "scatter and dense maps disagree"

    rows = [
        ("ground truth (sample_maps)", lambda: sample_maps(*args), a.steps),
        ("ground truth + labels", lambda: sample_map_layers(*args, label), a.steps),
        ("dense reference (cells x boxes)", lambda: dense_maps(*args), 1),
    ]

    cost = semantic_class_costs()
    seg = SimulatedSegmenter.with_accuracy(0.8, len(SEMANTIC_CLASSES))
    cfg = SensorConfig.realistic()

    def sensor_frame(ppc):
        grid = DEFAULT_GRID.subdivided(ppc)
        fusion = SemanticFusion(n, cost)
        centres = grid.cell_centres().reshape(1, -1, 2).expand(n, -1, -1)

        def frame():
            layers = sample_map_layers(*args, label, grid)
            coarse = layers if ppc == 1 else sample_map_layers(*args, label)
            elevation, _ = noisy_elevation(coarse.height, cfg, g)
            pred = seg.predict(layers.label.reshape(n, -1), g)
            probs = fusion.update_class_major(heading_to_world(centres, pose), seg.log_likelihood_class_major(pred))
            semantic = (cost @ probs).view(n, 30, 24) if ppc == 1 else fusion.cost_map(pose)
            return torch.stack([elevation, semantic], 1)

        return frame

    for ppc in (1, 2):
        rows.append((f"sensor frame, {ppc * ppc} point(s)/cell", sensor_frame(ppc), max(1, a.steps // 2)))

    def transform_step(transform):
        td = TensorDict({keys.BASE_POSE: pose.clone(), **obs}, batch_size=[n])
        transform._reset(td.empty(), td)
        nxt = td.clone()

        def step():
            nxt[keys.BASE_POSE] = nxt[keys.BASE_POSE] + torch.tensor([0.008, 0.0, 0.0])
            transform._step(td, nxt)

        return step

    rows.append(("TerrainMaps step, ground truth", transform_step(TerrainMaps()), a.steps))
    for ppc in (1, 2):
        t = TerrainMaps("sensor", sensor=SensorConfig.realistic(points_per_cell=ppc))
        # 10 Hz frames at 50 Hz: whole multiples of 5 steps per block average over the cycle.
        rows.append((f"TerrainMaps step, realistic sensor, {ppc * ppc} pt/cell", transform_step(t), 5))

    base_name, base_step, close = env_step_baseline(n)
    print(f"baseline: {base_name}; each row is timed in blocks alternating with it\n")
    print(f"{'':44} {'ms':>8} {'baseline ms':>12} {'ratio':>7}")
    results = {}
    for name, fn, steps in rows:
        fn()
        t_row, t_base = interleaved(fn, base_step, a.rounds, steps)
        results[name] = {"ms": 1e3 * t_row, "baseline_ms": 1e3 * t_base, "ratio": t_row / t_base}
        print(f"{name:44} {1e3 * t_row:8.2f} {1e3 * t_base:12.2f} {t_row / t_base:7.3f}", flush=True)
    close()
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"machine": machine(), "num_envs": n, "slots": k, "baseline": base_name,
                       "rows": results}, f, indent=1)


if __name__ == "__main__":
    main()
