"""Foothold planner speed: ms per ``search_footholds`` call, culled vs the dense reference.

For N = 4096, 256 and 1 envs × 4 legs, the planner's M × M grid (``--grid-size``, default 13)
and K = 64 obstacle boxes per env drawn from the catalogue's sizes around each robot (about 16 obstacles per m², the densities of the
paper's track), it times the planner's default (culled) collision test and the dense broadcast
(every candidate × every box) on the same inputs in the same process, checks that they give the
same answer and prints the ratio. "default" is ``method="auto"``: dense for a handful of envs,
culled beyond. Also times the map-based search, the gait + Raibert + touchdown-pose part of
a planner step, and a whole ``FootholdPlanner.plan`` (what the transform computes per step).

    python benchmarks/planner.py [--repeats 50] [--threads 2]
    python benchmarks/planner.py --reach     # share of grid candidates the legs can reach

``--reach`` checks the search grid against the leg workspace instead (Pinocchio model of
``semloco.kinematics``): for grid resolutions 0.02/0.025/0.03 m, forward commands 0–1 m/s and
base heights 0.27/0.30 m, the share of each leg's M × M candidates around its Raibert point
that inverse kinematics reaches inside the joint ranges with the knees clear.
"""

from __future__ import annotations

import argparse
import time

import torch
from _common import interleaved, machine
from tensordict import TensorDict

from semloco import keys
from semloco.envs.catalogue import class_table
from semloco.geometry import MAP_SHAPE
from semloco.planning import (
    BehaviourParams,
    foot_phases,
    nominal_footholds,
    predict_base_pose,
    raibert_footholds,
    search_footholds,
    search_footholds_on_map,
    swing_mask,
    swing_progress,
    time_to_touchdown,
)
from semloco.planning.transforms import FootholdPlanner, FootholdPlannerConfig

NUM_BOXES = 64
SCENE_HALF_WIDTH = 1.0  # boxes fall in a 2 m × 2 m square around each base


def make_scene(num_envs: int, generator: torch.Generator):
    """Base poses, commands, foot phases and K boxes per env (world frame)."""
    table = class_table()
    base_pose = torch.empty(num_envs, 3)
    base_pose[:, :2] = 10.0 * torch.rand(num_envs, 2, generator=generator) - 5.0
    base_pose[:, 2] = (2 * torch.rand(num_envs, generator=generator) - 1) * torch.pi
    command = torch.zeros(num_envs, 3)
    command[:, 0] = 0.4
    command[:, 2] = 0.5 * (2 * torch.rand(num_envs, generator=generator) - 1)
    cls = torch.multinomial(table["prob"], num_envs * NUM_BOXES, replacement=True,
                            generator=generator).view(num_envs, NUM_BOXES)

    def uniform(ranges):
        low, high = ranges[cls, 0], ranges[cls, 1]
        return low + (high - low) * torch.rand(low.shape, generator=generator)

    length, width = uniform(table["length"]), uniform(table["width"])
    along_x = torch.rand(num_envs, NUM_BOXES, generator=generator) < 0.5
    size_x = torch.where(along_x, length, width)
    size_y = torch.where(along_x, width, length)
    centre = base_pose[:, None, :2] + SCENE_HALF_WIDTH * (
        2 * torch.rand(num_envs, NUM_BOXES, 2, generator=generator) - 1)
    boxes = torch.stack([centre[..., 0] - size_x / 2, centre[..., 1] - size_y / 2,
                         centre[..., 0] + size_x / 2, centre[..., 1] + size_y / 2], -1)
    valid = torch.rand(num_envs, NUM_BOXES, generator=generator) < 0.95
    gait_phase = torch.rand(num_envs, generator=generator)
    return base_pose, command, gait_phase, boxes, valid


def time_ms(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in ms over ``repeats`` calls (after 3 warm-up calls)."""
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    times.sort()
    return 1e3 * times[len(times) // 2]


def reach_table(grid_size: int) -> None:
    """Share of reachable candidates per leg for a few resolutions, speeds and base heights."""
    from semloco.kinematics import Go2Kinematics

    kin = Go2Kinematics()
    params = BehaviourParams()
    f64 = dict(dtype=torch.float64)
    nominal = nominal_footholds(torch.tensor(params.stance_width, **f64),
                                torch.tensor(params.stance_length, **f64))
    half = (grid_size - 1) // 2
    steps = torch.arange(-half, half + 1, **f64)
    print(f"M = {grid_size}; share of candidates reachable per leg (FL, FR, RL, RR)")
    print(f"{'res (m)':>8} {'v_x (m/s)':>10} {'height (m)':>11}   reachable")
    for resolution in (0.02, 0.025, 0.03):
        offsets = torch.stack(torch.meshgrid(steps, steps, indexing="ij"), -1).view(-1, 2) * resolution
        for speed in (0.0, 0.4, 0.8, 1.0):
            raibert = raibert_footholds(nominal, torch.tensor([speed, 0.0, 0.0], **f64),
                                        torch.tensor(params.frequency, **f64),
                                        torch.tensor(params.duty, **f64))
            candidates = raibert[None] + offsets[:, None, :]                     # [C, 4, 2]
            for height in (0.27, 0.30):
                targets = kin.heading_targets_to_base(candidates, base_height=height)
                share = kin.reachable(targets, base_height=height).mask.double().mean(0)
                print(f"{resolution:>8.3f} {speed:>10.1f} {height:>11.2f}   "
                      + "  ".join(f"{x:6.1%}" for x in share.tolist()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reach", action="store_true", help="print the workspace table instead")
    parser.add_argument("--grid-size", type=int, default=FootholdPlannerConfig().grid_size,
                        help="M of the M x M candidate grid (default: the planner's)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.reach:
        reach_table(args.grid_size)
        return
    generator = torch.Generator().manual_seed(0)
    params = BehaviourParams()
    print(machine())
    print(f"M = {args.grid_size}, K = {NUM_BOXES}, resolution 0.02 m; times are medians (ms per call)")
    print(f"{'N':>6} {'gait+raibert':>13} {'default':>9} {'culled':>9} {'dense':>9} "
          f"{'dense/default':>14} {'map':>9} {'plan()':>9}")
    for num_envs in (4096, 256, 1):
        base_pose, command, gait_phase, boxes, valid = make_scene(num_envs, generator)
        offsets = torch.tensor(params.phase_offsets)
        frequency = torch.full((num_envs,), params.frequency)
        duty = torch.full((num_envs,), params.duty)
        nominal = nominal_footholds(torch.full((num_envs,), params.stance_width),
                                    torch.full((num_envs,), params.stance_length))

        def plan_inputs():
            phases = foot_phases(gait_phase, offsets)
            raibert = raibert_footholds(nominal, command, frequency, duty)
            touchdown = predict_base_pose(base_pose[:, None], command[:, None],
                                          time_to_touchdown(phases, frequency))
            return raibert, touchdown

        raibert, touchdown = plan_inputs()

        def search(method):
            return search_footholds(raibert, touchdown, boxes, valid, grid_size=args.grid_size,
                                    method=method)

        results = {method: search(method) for method in ("auto", "culled", "dense")}
        for method in ("auto", "culled"):
            if not (torch.equal(results[method].target, results["dense"].target)
                    and torch.equal(results[method].safe, results["dense"].safe)):
                raise SystemExit(f"{method} and dense searches disagree at N = {num_envs}")
        semantic = torch.rand(num_envs, *MAP_SHAPE, generator=generator)
        big = num_envs >= 4096
        repeats = max(5, args.repeats // 10) if big else args.repeats
        t_inputs = time_ms(plan_inputs, repeats)
        t_culled = time_ms(lambda: search("culled"), repeats)
        # Default and reference in alternating blocks, so that a background load hits both alike.
        # Blocks of several calls, so that the cache a dense call leaves cold costs little.
        t_default, t_dense = interleaved(lambda: search("auto"), lambda: search("dense"),
                                         rounds=3 if big else 5, steps=3 if big else max(3, repeats // 3))
        t_default, t_dense = 1e3 * t_default, 1e3 * t_dense
        t_map = time_ms(lambda: search_footholds_on_map(raibert, semantic, threshold=0.9,
                                                        grid_size=args.grid_size), repeats)
        phases = foot_phases(gait_phase, offsets)
        step_td = TensorDict({
            keys.COMMAND: command, keys.BASE_POSE: base_pose,
            keys.BEHAVIOUR: params.to_vector().expand(num_envs, -1).clone(),
            keys.FOOT_PHASE: phases, keys.FOOT_SWING: swing_mask(phases, params.duty),
            keys.SWING_PROGRESS: swing_progress(phases, params.duty),
            keys.OBSTACLE_AABB: boxes, keys.OBSTACLE_VALID: valid}, batch_size=[num_envs])
        planner = FootholdPlanner(FootholdPlannerConfig(grid_size=args.grid_size))
        t_plan = time_ms(lambda: planner.plan(step_td), repeats)
        print(f"{num_envs:>6} {t_inputs:>13.3f} {t_default:>9.3f} {t_culled:>9.3f} {t_dense:>9.3f} "
              f"{t_dense / t_default:>13.1f}x {t_map:>9.3f} {t_plan:>9.3f}")
        res = results["auto"]
        print(f"{'':>6} safe legs {res.safe.float().mean().item():.1%}, "
              f"moved off the Raibert point {(res.cost > 0).float().mean().item():.1%}")


if __name__ == "__main__":
    main()
