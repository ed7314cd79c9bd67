"""How much room does the planner leave? Safety margin and search grid, measured on clutter.

    python analysis/planner_margin.py                       # figure + JSON in docs/figures
    python analysis/planner_margin.py --states 500 --out /tmp/margin

The argmin of the planner's cost J lands on the boundary of the dilated obstacle (every step
away from the Raibert point costs), so the dilation beyond the foot radius — the *safety margin* —
is all the room a controller has for its tracking error. This script plans footholds for random
states among catalogue clutter at each density and measures, for every (margin, grid) pair:

* **safe**: the fraction of targets the planner reports collision-free and reachable;
* **clear**: the fraction of targets at least ``--clearance`` (default 4 cm) from every box
  (horizontal distance from the foot centre to the box footprint; the benchmark counts a touch
  within 3.2 cm);
* the clearance distribution and the mean displacement from the Raibert point.

States: base at the origin with a random yaw, the evaluation's command (0.4 m/s forward, small
random lateral and yaw rates), the default gait, catalogue obstacles over a 1 m disk at the
density; search with the reach veto on. Writes ``planner_margin.png`` and ``planner_margin.json``;
prints the table of the planner's defaults.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from semloco import keys  # noqa: E402
from semloco.cli import Parser  # noqa: E402
from semloco.geometry import heading_to_world  # noqa: E402
from semloco.perception import random_obstacles  # noqa: E402
from semloco.planning import BehaviourParams, nominal_footholds, raibert_footholds, search_footholds  # noqa: E402
from semloco.planning.transforms import FootholdPlannerConfig  # noqa: E402
from semloco.robot import FOOT_RADIUS  # noqa: E402

DENSITIES = (10.0, 15.0, 20.0, 25.0)
MARGINS = (0.0, 0.01, 0.018, 0.028, 0.04)
GRIDS = ((9, 0.02), (13, 0.02), (17, 0.02), (13, 0.015), (17, 0.015))
"""(candidates per side, spacing in m)."""
OBSTACLE_RADIUS = 1.0
"""Clutter is drawn over a disk of this radius (m) around the base."""


def sample_states(num: int, density: float, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """``num`` planning states at ``density`` around the evaluation command (float64)."""
    u = lambda *shape: torch.rand(*shape, generator=generator, dtype=torch.float64)  # noqa: E731
    command = torch.stack([torch.full((num,), 0.4, dtype=torch.float64), 0.2 * u(num) - 0.1,
                           0.6 * u(num) - 0.3], -1)
    pose = torch.stack([torch.zeros(num, dtype=torch.float64), torch.zeros(num, dtype=torch.float64),
                        (2 * u(num) - 1) * math.pi], -1)
    slots = max(1, round(density * math.pi * OBSTACLE_RADIUS**2))
    obstacles = random_obstacles(num, slots, density=density, radius=OBSTACLE_RADIUS, generator=generator,
                                 dtype=torch.float64)
    gait = BehaviourParams()
    nominal = nominal_footholds(torch.tensor(gait.stance_width, dtype=torch.float64),
                                torch.tensor(gait.stance_length, dtype=torch.float64))
    raibert = raibert_footholds(nominal.expand(num, 4, 2), command, gait.frequency, gait.duty)
    return {"pose": pose, "command": command, "raibert": raibert, "base_height": gait.base_height,
            "stance_time": gait.duty / gait.frequency,
            "boxes": obstacles[keys.OBSTACLE_AABB], "valid": obstacles[keys.OBSTACLE_VALID]}


def box_clearance(points: torch.Tensor, boxes: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Horizontal distance ``[N, 4]`` from world points ``[N, 4, 2]`` to the nearest valid box
    footprint ``[N, K, 4]`` (0 inside one; inf with no box)."""
    lo, hi = boxes[:, None, :, :2], boxes[:, None, :, 2:]
    p = points[:, :, None, :]
    gap = (p - torch.maximum(torch.minimum(p, hi), lo)).norm(dim=-1)
    return torch.where(valid[:, None, :], gap, torch.full_like(gap, math.inf)).amin(-1)


def measure(states: dict, margin: float, grid_size: int, resolution: float, clearance: float) -> dict:
    """Plan with one (margin, grid) and summarise safety, clearance and displacement."""
    cfg = FootholdPlannerConfig(grid_size=grid_size, resolution=resolution, safety_margin=margin)
    n = states["pose"].shape[0]
    reach = cfg.reach_check(torch.full((n,), states["base_height"], dtype=torch.float64), states["command"],
                            torch.full((n,), states["stance_time"], dtype=torch.float64))
    plan = search_footholds(states["raibert"], states["pose"], states["boxes"], states["valid"], reach=reach,
                            **cfg.search_kwargs())
    gap = box_clearance(heading_to_world(plan.target, states["pose"]), states["boxes"], states["valid"])
    moved = (plan.target - states["raibert"]).norm(dim=-1)
    finite = gap.clamp_max(0.3).flatten()
    return {
        "margin": margin, "grid_size": grid_size, "resolution": resolution,
        "safe": float(plan.safe.float().mean()),
        "clear": float((gap >= clearance).float().mean()),
        "touch_distance_or_less": float((gap < FOOT_RADIUS + 0.01).float().mean()),
        "moved_fraction": float((moved > 1e-9).float().mean()),
        "mean_displacement_m": float(moved.mean()),
        "clearance_quantiles_m": {f"{q:g}": float(finite.quantile(q)) for q in (0.01, 0.05, 0.1, 0.25, 0.5)},
        "_clearance": finite,
    }


def plot(results: dict, defaults: tuple, clearance: float, path: Path) -> None:
    fig, axes = plt.subplots(2, len(results), figsize=(4 * len(results), 7), constrained_layout=True,
                             squeeze=False)
    colours = plt.cm.viridis([i / max(1, len(GRIDS) - 1) for i in range(len(GRIDS))])
    for col, (key, rows) in enumerate(results.items()):
        ax = axes[0, col]
        for colour, (m_grid, res) in zip(colours, GRIDS):
            sel = [r for r in rows if r["grid_size"] == m_grid and r["resolution"] == res]
            x = [100 * r["margin"] for r in sel]
            ax.plot(x, [100 * r["clear"] for r in sel], "-o", color=colour, ms=3,
                    label=f"{m_grid}×{m_grid} @ {100 * res:g} cm")
            ax.plot(x, [100 * r["safe"] for r in sel], ":", color=colour)
        ax.axvline(100 * defaults[0], color="k", lw=0.8, alpha=0.5)
        ax.set_title(f"ρ = {key} obstacles/m²")
        ax.set_xlabel("safety margin beyond the foot radius (cm)")
        ax.set_ylim(50, 100.5)
        ax.grid(alpha=0.3)
        if col == 0:
            ax.set_ylabel(f"targets ≥ {100 * clearance:g} cm from every box (%, solid)\nreported safe (%, dotted)")
            ax.legend(fontsize=7, loc="lower right")
        ax = axes[1, col]
        for r, style, label in ((_pick(rows, 0.0, 9, 0.02), "--", "margin 0, 9×9 @ 2 cm"),
                                (_pick(rows, *defaults), "-", "defaults")):
            if r is None:
                continue
            values = torch.sort(r["_clearance"]).values
            ax.plot(100 * values, torch.linspace(0, 100, len(values)), style, label=label)
        ax.axvline(100 * (FOOT_RADIUS + 0.01), color="r", lw=0.8, label="benchmark touch (3.2 cm)")
        ax.axvline(100 * clearance, color="k", lw=0.8, alpha=0.5)
        ax.set_xlim(0, 20)
        ax.set_xlabel("clearance of the target from the nearest box (cm)")
        ax.grid(alpha=0.3)
        if col == 0:
            ax.set_ylabel("cumulative share of targets (%)")
            ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Planner safety margin and grid: where the targets land among catalogue clutter")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pick(rows, margin, grid_size, resolution):
    for r in rows:
        if math.isclose(r["margin"], margin) and r["grid_size"] == grid_size and math.isclose(r["resolution"], resolution):
            return r
    return None


def main(argv=None) -> dict:
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--states", type=int, default=2000, help="planning states per density (default 2000)")
    p.add_argument("--densities", type=float, nargs="+", default=list(DENSITIES))
    p.add_argument("--clearance", type=float, default=0.04, help="clearance counted as clear (m)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("docs/figures"))
    a = p.parse_args(argv)
    if a.states < 1:
        p.error("--states must be >= 1")
    if not all(math.isfinite(d) and d > 0 for d in a.densities):
        p.error("--densities must be > 0")
    if not (math.isfinite(a.clearance) and a.clearance > 0):
        p.error("--clearance must be > 0 (m)")
    try:
        a.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        p.error(f"--out: cannot create {a.out}: {e.strerror}")
    defaults = (FootholdPlannerConfig().safety_margin, FootholdPlannerConfig().grid_size,
                FootholdPlannerConfig().resolution)
    generator = torch.Generator().manual_seed(a.seed)
    results: dict[str, list[dict]] = {}
    for density in a.densities:
        states = sample_states(a.states, density, generator)
        rows = [measure(states, m, g, r, a.clearance) for g, r in GRIDS for m in MARGINS]
        if _pick(rows, *defaults) is None:
            rows.append(measure(states, *defaults, a.clearance))
        results[f"{density:g}"] = rows
    plot(results, defaults, a.clearance, a.out / "planner_margin.png")
    public = {key: [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
              for key, rows in results.items()}
    report = {"states_per_density": a.states, "clearance_m": a.clearance, "seed": a.seed,
              "defaults": {"safety_margin": defaults[0], "grid_size": defaults[1], "resolution": defaults[2]},
              "results": public}
    (a.out / "planner_margin.json").write_text(json.dumps(report, indent=1))
    print(f"planner defaults: margin {100 * defaults[0]:g} cm, {defaults[1]}×{defaults[1]} @ {100 * defaults[2]:g} cm")
    print(f"{'rho':>5} {'safe %':>7} {'>= ' + format(100 * a.clearance, 'g') + ' cm %':>10} "
          f"{'touch %':>8} {'moved %':>8} {'mean |d| cm':>11}")
    for key, rows in results.items():
        r = _pick(rows, *defaults)
        print(f"{key:>5} {100 * r['safe']:7.1f} {100 * r['clear']:10.1f} {100 * r['touch_distance_or_less']:8.1f} "
              f"{100 * r['moved_fraction']:8.1f} {100 * r['mean_displacement_m']:11.2f}")
    print(f"wrote {a.out / 'planner_margin.png'} and {a.out / 'planner_margin.json'}")
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
