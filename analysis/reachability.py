"""Are the footholds the planner picks reachable by the legs? (Pinocchio model of the Go2.)

    python analysis/reachability.py                      # figure + JSON in docs/figures
    python analysis/reachability.py --fail-below 0.99 --out /tmp/reach

Two sources of planned footholds, both checked with :meth:`Go2Kinematics.reachable` (closed-form
leg IK + damped least squares under the joint ranges, knee above its foot and above the floor):

* **sampled states**: per density (10/15/20/25 obstacles/m² by default), ``--states`` states with a
  command drawn uniformly over the training ranges (``CommandConfig().ranges``), behaviour
  parameters drawn around the defaults (:data:`BEHAVIOUR_RANGES`) and catalogue clutter around the
  robot; ``raibert_footholds`` + ``search_footholds`` pick each foot's target in the touchdown
  heading frame. Each target is checked at touchdown (base at the sampled height, level) and at
  lift-off (the same world foothold after the base has followed the command for the stance time).
* **planned-walk rollouts**: the scripted walk placing each foot closed loop on the planner's
  targets (:class:`semloco.scripted.PlannedWalk`) among virtual obstacles at each density; every
  target is checked at the step its foot touches down, against the base's actual height and tilt.

Prints a summary, writes ``reachability.png`` (each leg's reachable ground region in the heading
frame at ``--base-height``, the planner's search grid at the nominal command and the chosen
targets) and ``reachability.json`` (fractions per leg and density, the worst cases, the largest
grid whose candidates all stay reachable). ``--fail-below F`` exits 1 when a reachable fraction
is below F.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from semloco import keys, robot  # noqa: E402
from semloco.cli import Parser, check_densities, check_float, check_int, input_errors, writable_dir  # noqa: E402
from semloco.geometry import quat_rotate_inverse, quat_to_rpy, world_to_heading  # noqa: E402
from semloco.kinematics import Go2Kinematics  # noqa: E402
from semloco.perception import random_obstacles  # noqa: E402
from semloco.planning import (  # noqa: E402
    BehaviourParams,
    nominal_footholds,
    predict_base_pose,
    raibert_footholds,
    search_footholds,
)
from semloco.planning.transforms import FootholdPlannerConfig  # noqa: E402
from semloco.rl.commands import CommandConfig  # noqa: E402

BEHAVIOUR_RANGES = {
    "base_height": (0.25, 0.32),
    "stance_width": (0.24, 0.34),
    "stance_length": (0.40, 0.50),
    "frequency": (1.5, 3.0),
}
"""Uniform ranges of the sampled behaviour parameters (m, Hz); the duty stays at the walk's."""
GRID_SIZES = (3, 5, 7, 9, 11, 13, 15)
RESOLUTIONS = (0.01, 0.015, 0.02, 0.025, 0.03, 0.04, 0.05)
OBSTACLE_RADIUS = 1.0
"""Clutter is drawn over a disk of this radius (m) around the base."""


# ---------------------------------------------------------------------------- sampled states
def sample_states(num: int, density: float, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """``num`` random planning states at ``density``: pose, command, behaviour, obstacles."""
    g = generator
    u = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    ranges = torch.tensor(CommandConfig().ranges)
    command = ranges[:, 0] + (ranges[:, 1] - ranges[:, 0]) * u(num, 3)
    behaviour = {k: lo + (hi - lo) * u(num) for k, (lo, hi) in BEHAVIOUR_RANGES.items()}
    behaviour["duty"] = torch.full((num,), BehaviourParams().duty)
    yaw = (2 * u(num) - 1) * math.pi
    pose = torch.stack([torch.zeros(num), torch.zeros(num), yaw], -1)
    slots = max(1, round(density * math.pi * OBSTACLE_RADIUS**2))
    obstacles = random_obstacles(num, slots, density=density, radius=OBSTACLE_RADIUS, generator=g)
    return {"pose": pose, "command": command, **behaviour,
            "boxes": obstacles[keys.OBSTACLE_AABB], "valid": obstacles[keys.OBSTACLE_VALID]}


def raibert_points(states: dict) -> torch.Tensor:
    """Raibert footholds ``[S, 4, 2]`` in each state's (touchdown) heading frame."""
    nominal = nominal_footholds(states["stance_width"], states["stance_length"])
    return raibert_footholds(nominal, states["command"], states["frequency"], states["duty"])


def liftoff_targets(target_xy: torch.Tensor, command: torch.Tensor, frequency: torch.Tensor,
                    duty: torch.Tensor) -> torch.Tensor:
    """Touchdown footholds ``[..., 4, 2]`` (touchdown heading frame) seen from the base at lift-off,
    after it followed ``command [..., 3]`` for the stance time ``duty / frequency`` (``[...]``)."""
    stance_time = duty / frequency
    liftoff_pose = predict_base_pose(torch.zeros_like(command), command, stance_time)
    return world_to_heading(target_xy, liftoff_pose)


def check_sampled(kin: Go2Kinematics, states: dict, planner: FootholdPlannerConfig) -> dict:
    """Plan every state, check touchdown and lift-off reachability of each target."""
    raibert = raibert_points(states)
    reach = planner.reach_check(states["base_height"], states["command"], states["duty"] / states["frequency"])
    plan = search_footholds(raibert, states["pose"], states["boxes"], states["valid"], reach=reach,
                            **planner.search_kwargs())
    height = states["base_height"]
    touchdown = kin.reachable(kin.heading_targets_to_base(plan.target, height), base_height=height)
    lift_xy = liftoff_targets(plan.target, states["command"], states["frequency"], states["duty"])
    lift = kin.reachable(kin.heading_targets_to_base(lift_xy, height), base_height=height)
    return {"raibert": raibert, "target": plan.target, "safe": plan.safe,
            "touchdown": touchdown, "liftoff": lift, "mask": touchdown.mask & lift.mask}


def worst_cases(density: float, states: dict, checked: dict, count: int) -> list[dict]:
    """The ``count`` least comfortable targets: unreachable first, then by joint margin."""
    mask = checked["mask"]
    margin = torch.minimum(checked["touchdown"].margin, checked["liftoff"].margin)
    residual = torch.maximum(checked["touchdown"].residual, checked["liftoff"].residual)
    badness = torch.where(mask, -margin, 1.0 + residual).flatten()
    top = torch.topk(badness, min(count, badness.numel())).indices
    out = []
    for flat in top.tolist():
        s, leg = divmod(flat, robot.NUM_LEGS)
        offset = checked["target"][s, leg] - checked["raibert"][s, leg]
        out.append({
            "density": density, "leg": robot.LEGS[leg], "reachable": bool(mask[s, leg]),
            "reachable_at_touchdown": bool(checked["touchdown"].mask[s, leg]),
            "reachable_at_liftoff": bool(checked["liftoff"].mask[s, leg]),
            "residual_m": round(float(residual[s, leg]), 4), "margin_rad": round(float(margin[s, leg]), 4),
            "command": [round(float(v), 3) for v in states["command"][s]],
            "base_height": round(float(states["base_height"][s]), 3),
            "frequency": round(float(states["frequency"][s]), 3),
            "stance_width": round(float(states["stance_width"][s]), 3),
            "stance_length": round(float(states["stance_length"][s]), 3),
            "target_heading_xy": [round(float(v), 3) for v in checked["target"][s, leg]],
            "offset_from_raibert": [round(float(v), 3) for v in offset],
        })
    return out


def _grid_fractions(kin: Go2Kinematics, states: dict, centres: torch.Tensor) -> list[dict]:
    """Fraction of each (M, r) grid's candidates around ``centres [S, 4, 2]`` that are reachable
    at touchdown and at lift-off. Closed-form IK (exact inside the ranges); each resolution's
    largest grid is checked once and the smaller ones read off its centre."""
    height = states["base_height"]

    def ok(xy):  # xy [S, 4, C, 2] → reachable [S, 4, C]
        c = xy.shape[2]
        flat = xy.permute(0, 2, 1, 3)                                          # [S, C, 4, 2]
        h = height[:, None].expand(-1, c)
        check = lambda t: kin.reachable(kin.heading_targets_to_base(t, h), base_height=h,  # noqa: E731
                                        method="closed_form").mask
        lift_xy = liftoff_targets(flat, states["command"][:, None], states["frequency"][:, None],
                                  states["duty"][:, None])
        return (check(flat) & check(lift_xy)).permute(0, 2, 1)

    half_max = (max(GRID_SIZES) - 1) // 2
    steps = torch.arange(-half_max, half_max + 1)
    gi, gj = torch.meshgrid(steps, steps, indexing="ij")
    ring = torch.maximum(gi.abs(), gj.abs()).flatten()                          # Chebyshev radius
    unit = torch.stack([gi.flatten(), gj.flatten()], -1).to(centres.dtype)    # [C, 2]
    table = []
    for res in RESOLUTIONS:
        reach = ok(centres[:, :, None, :] + res * unit)                         # [S, 4, C]
        for m in GRID_SIZES:
            inside = ring <= (m - 1) // 2
            table.append({"grid_size": m, "resolution": res,
                          "half_extent_m": round((m - 1) // 2 * res, 4),
                          "reachable_fraction": round(reach[..., inside].float().mean().item(), 5)})
    table.sort(key=lambda r: (r["grid_size"], r["resolution"]))
    return table


def _widest(table: list[dict], threshold: float) -> dict | None:
    """Widest grid (half-extent, then the finer resolution) with at least ``threshold`` reachable."""
    good = [row for row in table if row["reachable_fraction"] >= threshold]
    return max(good, key=lambda r: (r["half_extent_m"], -r["resolution"])) if good else None


def grid_suggestion(kin: Go2Kinematics, states: dict, raibert: torch.Tensor, threshold: float) -> dict:
    """Largest search grids whose candidates stay reachable.

    * **nominal**: the evaluation command (0.4, 0, 0) and the default behaviour, at base heights
      spanning the sampled range: every candidate must be reachable;
    * **sampled**: over the sampled states whose Raibert points are themselves reachable (no grid
      fixes a command the legs cannot follow), at least ``threshold`` of the candidates.
    """
    lo, hi = BEHAVIOUR_RANGES["base_height"]
    b = BehaviourParams()
    heights = torch.linspace(lo, hi, 8)
    nominal = {"base_height": heights, "command": torch.tensor([[0.4, 0.0, 0.0]]).expand(8, 3),
               "frequency": torch.full((8,), b.frequency), "duty": torch.full((8,), b.duty)}
    nominal_centres = raibert_points({**nominal, "stance_width": torch.full((8,), b.stance_width),
                                      "stance_length": torch.full((8,), b.stance_length)})
    nominal_table = _grid_fractions(kin, nominal, nominal_centres)
    single = _raibert_reachable(kin, states, raibert)
    kept = {k: v[single] for k, v in states.items() if k in ("base_height", "command", "frequency", "duty")}
    sampled_table = _grid_fractions(kin, kept, raibert[single]) if single.any() else []
    return {"nominal": {"command": [0.4, 0.0, 0.0], "base_heights": [lo, hi],
                        "suggested": _widest(nominal_table, 1.0), "table": nominal_table},
            "sampled": {"states_with_reachable_raibert": round(float(single.float().mean()), 4),
                        "threshold": threshold, "suggested": _widest(sampled_table, threshold),
                        "table": sampled_table}}


def _raibert_reachable(kin: Go2Kinematics, states: dict, raibert: torch.Tensor) -> torch.Tensor:
    """``[S]`` bool: all four Raibert points reachable at touchdown and lift-off."""
    h = states["base_height"]
    lift = liftoff_targets(raibert, states["command"], states["frequency"], states["duty"])
    td = kin.reachable(kin.heading_targets_to_base(raibert, h), base_height=h, method="closed_form").mask
    lo = kin.reachable(kin.heading_targets_to_base(lift, h), base_height=h, method="closed_form").mask
    return (td & lo).all(-1)


# ---------------------------------------------------------------------------- rollouts
def check_rollouts(kin: Go2Kinematics, densities, num_envs: int, seconds: float, seed: int) -> dict:
    """The scripted walk landing on the planner's targets among virtual obstacles; every target is
    checked at the step its foot touches down (schedule), in the base's actual pose. Envs that
    terminate stop counting."""
    from semloco.envs import EnvConfig
    from semloco.scripted import PlannedWalk, make_scripted_env

    policy = PlannedWalk(kinematics=kin)
    steps = int(round(seconds / robot.POLICY_DT))
    out = {}
    for density in densities:
        env = make_scripted_env(policy.config, EnvConfig(
            num_envs=num_envs, obstacle_mode="virtual", density=float(density), seed=seed))
        td = env.reset()
        was_swing = td[keys.FOOT_SWING].clone()
        alive = torch.ones(num_envs, dtype=torch.bool)
        masks, heights, margins = [], [], []
        for _ in range(steps):
            td = env.step(policy(td))["next"]
            alive &= ~td["terminated"].reshape(-1)
            touchdown = was_swing & ~td[keys.FOOT_SWING] & alive[:, None]          # [N, 4]
            was_swing = td[keys.FOOT_SWING].clone()
            if touchdown.any():
                res = check_state_targets(kin, td)
                masks.append(res.mask[touchdown])
                margins.append(res.margin[touchdown])
                heights.append(td[keys.BASE_POS][:, 2][touchdown.nonzero()[:, 0]])
        env.close()
        mask = torch.cat(masks) if masks else torch.zeros(0, dtype=torch.bool)
        out[f"{density:g}"] = {
            "touchdowns": int(mask.numel()),
            "reachable_fraction": round(float(mask.float().mean()), 5) if mask.numel() else None,
            "min_margin_rad": round(float(torch.cat(margins).min()), 4) if margins else None,
            "mean_base_height": round(float(torch.cat(heights).mean()), 4) if heights else None,
            "terminated_envs": int((~alive).sum()),
        }
    return out


def check_state_targets(kin: Go2Kinematics, td):
    """Planned world targets of every foot (foot centre on the floor), checked in the actual base
    pose of ``td`` (position and full orientation)."""
    pos, quat = td[keys.BASE_POS].double(), td[keys.BASE_QUAT].double()
    xy = td[keys.FOOT_TARGET_WORLD].double()
    target = torch.cat([xy, torch.full(xy.shape[:-1] + (1,), robot.FOOT_RADIUS, dtype=torch.float64)], -1)
    in_base = quat_rotate_inverse(quat[:, None].expand(-1, 4, 4), target - pos[:, None])
    return kin.reachable(in_base, base_height=pos[:, 2], base_rpy=quat_to_rpy(quat))


# ---------------------------------------------------------------------------- figure
def region_figure(kin: Go2Kinematics, path: Path, base_height: float, heights: tuple[float, float],
                  planner: FootholdPlannerConfig, samples: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    """Each leg's reachable ground region (heading frame, level base), grid and targets."""
    behaviour = BehaviourParams()
    nominal = nominal_footholds(torch.tensor(behaviour.stance_width), torch.tensor(behaviour.stance_length))
    command = torch.tensor([0.4, 0.0, 0.0])
    raibert = raibert_footholds(nominal, command, behaviour.frequency, behaviour.duty)
    half = (planner.grid_size - 1) // 2
    steps = torch.arange(-half, half + 1) * planner.resolution
    gx, gy = torch.meshgrid(steps, steps, indexing="ij")
    fig, axes = plt.subplots(2, 2, figsize=(10, 9), sharex=False, sharey=False)
    order = {"FL": (0, 1), "FR": (1, 1), "RL": (0, 0), "RR": (1, 0)}  # left legs on top
    for leg_index, leg in enumerate(robot.LEGS):
        ax = axes[order[leg]]
        cx = float(kin.hip_offset[leg_index, 0])
        cy = float(kin.hip_offset[leg_index, 1] + kin.thigh_offset[leg_index, 1])
        xs = torch.linspace(cx - 0.42, cx + 0.42, 169)
        ys = torch.linspace(cy - 0.46, cy + 0.46, 185)
        mx, my = torch.meshgrid(xs, ys, indexing="ij")
        xy = torch.zeros(mx.numel(), 4, 2)
        xy[:] = nominal
        xy[:, leg_index, 0] = mx.flatten()
        xy[:, leg_index, 1] = my.flatten()
        for h, style in ((base_height, "fill"), (heights[0], ":"), (heights[1], "--")):
            mask = kin.reachable(kin.heading_targets_to_base(xy, h), base_height=h,
                                 method="closed_form").mask[:, leg_index]
            grid = mask.reshape(mx.shape).float()
            if style == "fill":
                ax.contourf(mx, my, grid, levels=[0.5, 1.5], colors=["#cfe8cf"])
                ax.contour(mx, my, grid, levels=[0.5], colors=["#2e7d32"], linewidths=1.2)
            else:
                ax.contour(mx, my, grid, levels=[0.5], colors=["#555555"], linewidths=0.9,
                           linestyles=style)
        targets, at_touchdown, at_liftoff = samples[leg_index]
        ok = at_touchdown & at_liftoff
        ax.scatter(targets[ok, 0], targets[ok, 1], s=2, c="#1565c0", alpha=0.25, lw=0,
                   label="chosen targets (reachable)")
        late = at_touchdown & ~at_liftoff
        ax.scatter(targets[late, 0], targets[late, 1], s=7, c="#ef6c00", lw=0,
                   label="unreachable at lift-off only")
        ax.scatter(targets[~at_touchdown, 0], targets[~at_touchdown, 1], s=7, c="#c62828", lw=0,
                   label="unreachable at touchdown")
        px, py = raibert[leg_index]
        ax.scatter(px + gx.flatten(), py + gy.flatten(), s=7, facecolors="none", edgecolors="k",
                   linewidths=0.6, label=f"search grid {planner.grid_size}×{planner.grid_size} "
                                          f"@ {planner.resolution * 100:.0f} cm (v_x 0.4)")
        ax.plot([cx], [float(kin.hip_offset[leg_index, 1])], "k^", ms=6, label="hip joint")
        ax.set_title(f"{leg}: reachable at base height {base_height:.2f} m (green), "
                     f"{heights[0]:.2f} m (dotted), {heights[1]:.2f} m (dashed)", fontsize=8)
        ax.set_xlabel("heading-frame x (m)")
        ax.set_ylabel("heading-frame y (m)")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        if leg == "FL":
            ax.legend(fontsize=6, loc="lower left", markerscale=2)
    fig.suptitle("Heading frame, level base, foot on the floor; targets: planner picks over sampled "
                 "states (each at its own base height)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ---------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = Parser(description=__doc__.split("\n")[0])
    parser.add_argument("--densities", type=float, nargs="+", default=[10, 15, 20, 25])
    parser.add_argument("--states", type=int, default=2000, help="sampled states per density")
    parser.add_argument("--grid-states", type=int, default=240,
                        help="states (over all densities) for the grid-size suggestion")
    parser.add_argument("--rollout-envs", type=int, default=8, help="0 skips the scripted-gait rollouts")
    parser.add_argument("--rollout-seconds", type=float, default=4.0)
    parser.add_argument("--base-height", type=float, default=None,
                        help="base height of the figure's region (default: the gait's)")
    parser.add_argument("--grid-threshold", type=float, default=0.99,
                        help="reachable fraction a grid needs over the sampled states")
    parser.add_argument("--worst", type=int, default=10)
    parser.add_argument("--fail-below", type=float, default=None)
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    with input_errors(parser):  # everything, the output folder included, before the work
        check_densities("--densities", args.densities)
        check_int("--states", args.states, 1)
        check_int("--grid-states", args.grid_states, 1)
        check_int("--rollout-envs", args.rollout_envs, 0)
        check_float("--rollout-seconds", args.rollout_seconds, positive=True)
        if args.base_height is not None:
            check_float("--base-height", args.base_height, positive=True)
        check_float("--grid-threshold", args.grid_threshold, 0.0, 1.0)
        check_int("--worst", args.worst, 0)
        if args.fail_below is not None:
            check_float("--fail-below", args.fail_below, minimum=0.0)
        writable_dir(args.out, "--out")
    torch.manual_seed(args.seed)
    start = time.time()
    kin = Go2Kinematics()
    planner = FootholdPlannerConfig()
    g = torch.Generator().manual_seed(args.seed)
    result = {"planner": {"grid_size": planner.grid_size, "resolution": planner.resolution},
              "behaviour_ranges": BEHAVIOUR_RANGES, "command_ranges": CommandConfig().ranges,
              "sampled": {}, "worst_cases": []}
    per_leg_ok = torch.zeros(4)
    per_leg_n = torch.zeros(4)
    leg_samples = [[] for _ in range(4)]
    grid_pool = []
    for density in args.densities:
        states = sample_states(args.states, density, g)
        checked = check_sampled(kin, states, planner)
        mask = checked["mask"]
        per_leg_ok += mask.float().sum(0)
        per_leg_n += mask.shape[0]
        result["sampled"][f"{density:g}"] = {
            "reachable_fraction": round(float(mask.float().mean()), 5),
            "per_leg": {leg: round(float(mask[:, i].float().mean()), 5) for i, leg in enumerate(robot.LEGS)},
            "at_touchdown": round(float(checked["touchdown"].mask.float().mean()), 5),
            "at_liftoff": round(float(checked["liftoff"].mask.float().mean()), 5),
            "safe_fraction": round(float(checked["safe"].float().mean()), 5),
            "mean_offset_from_raibert_m": round(float((checked["target"] - checked["raibert"]).norm(dim=-1).mean()), 4),
        }
        result["worst_cases"] += worst_cases(density, states, checked, args.worst)
        for i in range(4):
            leg_samples[i].append((checked["target"][:, i], checked["touchdown"].mask[:, i],
                                   checked["liftoff"].mask[:, i]))
        take = max(1, args.grid_states // len(args.densities))
        grid_pool.append({k: v[:take] for k, v in states.items()})
    result["worst_cases"].sort(key=lambda r: (r["reachable"], r["margin_rad"]))
    result["worst_cases"] = result["worst_cases"][: args.worst]
    overall = float(per_leg_ok.sum() / per_leg_n.sum())
    result["sampled_overall"] = round(overall, 5)
    result["sampled_per_leg"] = {leg: round(float(per_leg_ok[i] / per_leg_n[i]), 5)
                                 for i, leg in enumerate(robot.LEGS)}
    timings = {"sampled": time.time() - start}
    pool = {k: torch.cat([p[k] for p in grid_pool]) for k in grid_pool[0] if k not in ("boxes", "valid")}
    result["grid"] = grid_suggestion(kin, pool, raibert_points(pool), args.grid_threshold)
    timings["grid"] = time.time() - start - sum(timings.values())

    rollout_fracs = []
    if args.rollout_envs > 0:
        result["rollout"] = check_rollouts(kin, args.densities, args.rollout_envs, args.rollout_seconds,
                                           args.seed)
        rollout_fracs = [v["reachable_fraction"] for v in result["rollout"].values()
                         if v["reachable_fraction"] is not None]
        timings["rollout"] = time.time() - start - sum(timings.values())

    from semloco.scripted import ScriptedWalkConfig

    base_height = args.base_height if args.base_height is not None else ScriptedWalkConfig().base_height
    args.out.mkdir(parents=True, exist_ok=True)
    samples = [tuple(torch.cat(parts) for parts in zip(*leg_samples[i])) for i in range(4)]
    region_figure(kin, args.out / "reachability.png", base_height, BEHAVIOUR_RANGES["base_height"],
                  planner, samples)
    result["figure_base_height"] = base_height
    timings["figure"] = time.time() - start - sum(timings.values())
    result["timings_s"] = {k: round(v, 1) for k, v in timings.items()}
    result["seconds"] = round(time.time() - start, 1)
    (args.out / "reachability.json").write_text(json.dumps(result, indent=2))

    print(f"planner grid {planner.grid_size}x{planner.grid_size} @ {planner.resolution} m; "
          f"{args.states} sampled states per density")
    print(f"{'density':>8} {'reach':>8} " + " ".join(f"{leg:>7}" for leg in robot.LEGS)
          + f" {'touchdn':>8} {'liftoff':>8}")
    for d, r in result["sampled"].items():
        print(f"{d:>8} {r['reachable_fraction']:>8.4f} "
              + " ".join(f"{r['per_leg'][leg]:>7.4f}" for leg in robot.LEGS)
              + f" {r['at_touchdown']:>8.4f} {r['at_liftoff']:>8.4f}")
    print(f"overall {overall:.4f}")
    if "rollout" in result:
        for d, r in result["rollout"].items():
            print(f"planned walk at density {d}: {r['touchdowns']} touchdowns, reachable "
                  f"{r['reachable_fraction']}, min margin {r['min_margin_rad']} rad, mean base height "
                  f"{r['mean_base_height']} m, {r['terminated_envs']} envs terminated")
    nominal, sampled = result["grid"]["nominal"], result["grid"]["sampled"]

    def describe(row):
        return (f"{row['grid_size']}x{row['grid_size']} @ {row['resolution']} m (±{row['half_extent_m']} m)"
                if row else "none")

    print(f"widest grid with every candidate reachable at v_x 0.4, base {nominal['base_heights'][0]}-"
          f"{nominal['base_heights'][1]} m: {describe(nominal['suggested'])}")
    print(f"sampled states whose Raibert points are reachable: {sampled['states_with_reachable_raibert']:.3f}; "
          f"widest grid with >= {sampled['threshold']} of candidates reachable: {describe(sampled['suggested'])}")
    for w in result["worst_cases"][:3]:
        print("worst:", json.dumps(w))
    print(f"wrote {args.out / 'reachability.png'} and {args.out / 'reachability.json'} "
          f"in {result['seconds']} s")
    if args.fail_below is not None:
        fracs = [overall] + rollout_fracs
        if min(fracs) < args.fail_below:
            print(f"FAIL: reachable fraction {min(fracs):.4f} < {args.fail_below}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
