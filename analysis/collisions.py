"""The anatomy of a step collision, from the benchmark's trajectory logs.

    python -m semloco.benchmark --policy blind-walk --policy planned-walk --obstacle-mode virtual \\
        --densities 10 25 --trials 40 --out runs/eval_virtual --log-trajectories
    python analysis/collisions.py runs/eval_virtual/trajectories/*.npz --out docs/figures/collisions

For every (policy, density) log, the footsteps are those of the benchmark's C
(:class:`semloco.benchmark.metrics.FootstepCounter`, the same rules), and each one is taken apart:

* **where it collided**: *touchdown* (the foot touched an obstacle on the step it landed),
  *swing* (it touched one on the way, not where it landed), or not at all; C is their sum.
  Contacts that begin while a foot stands (a stance foot sliding or kicked into an obstacle), or
  in a lift-off too short to be a footstep that goes on as stance (a foot hopping onto a box),
  are counted beside, per footstep, as *stance*; C does not count them;
* **the planned target at touchdown**: its clearance (horizontal distance from the foot centre to
  the nearest box footprint) and whether the planner had moved it ≥ ``--avoid`` (2 cm) from its
  Raibert point (an *avoidance* footstep);
* **the touchdown error**: horizontal distance between where the foot landed and the target,
  separately for avoidance footsteps and the rest;
* **what a swing collision touched**: the height of the tallest box the foot came within touching
  distance of during that swing, in bins (:data:`HEIGHT_BINS`): a swing that meets a box taller
  than the walk's swing apex cannot clear it by placement alone. A swing contact whose box is not
  among the logged nearest ones counts as *unlocated*.

Needs logs with ``foot_target_world``, ``foot_raibert_world``, ``foot_obstacle_contact`` and the
obstacles near the robot (``near_obstacle_*``), which ``--log-trajectories`` writes. Writes
``collisions.json``, ``collisions.csv`` and ``collisions.png`` into ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from semloco import keys  # noqa: E402
from semloco.cli import Parser  # noqa: E402
from semloco.benchmark.metrics import (  # noqa: E402
    FOOT_RADIUS, TOUCH_MARGIN, count_footsteps, ratio_ci, support_contact, touched_cost)
from semloco.trajlog import DONE, NEAR_AABB, NEAR_HEIGHT, NEAR_VALID, Trajectory, load_trajectory  # noqa: E402

TRIAL_KEY = "eval_trial"
"""The benchmark's per-step trial index (-1: the env runs no trial)."""
AVOID_DISTANCE = 0.02
"""A target this far (m) or more from its Raibert point makes an avoidance footstep."""
TOUCH_DISTANCE = FOOT_RADIUS + TOUCH_MARGIN
"""The benchmark counts a foot this close to a box (m) as touching it."""
NEEDED = (keys.FOOT_POS, keys.FOOT_CONTACT, keys.FOOT_OBSTACLE_CONTACT, keys.FOOT_TARGET_WORLD,
          keys.FOOT_RAIBERT_WORLD, NEAR_AABB, NEAR_HEIGHT, NEAR_VALID)
HEIGHT_BINS = (0.02, 0.05, 0.08)
"""Edges (m) of the box-height bins of swing collisions: below 2 cm (what a noisy elevation map
loses), 2–5, 5–8 and from 8 cm (above the scripted walks' swing apex of about 8 cm at the sole)."""
HEIGHT_LABELS = ("below_2cm", "2_5cm", "5_8cm", "8cm_up")


@dataclass
class Footsteps:
    """One row per footstep of a log (flattened over time, envs and feet)."""

    landed_on: torch.Tensor
    """bool: touched an obstacle on its touchdown step."""
    swing_only: torch.Tensor
    """bool: touched one during the swing only."""
    target_clearance: torch.Tensor
    """Clearance of the planned target from the nearest box (m; inf with none near)."""
    foot_clearance: torch.Tensor
    """Clearance of the foot where it landed (m)."""
    error: torch.Tensor
    """Horizontal touchdown error |foot − target| (m)."""
    avoidance: torch.Tensor
    """bool: the target lay ≥ AVOID_DISTANCE from its Raibert point."""
    stance_contacts: int
    """Contacts begun by standing feet over the whole log."""
    touched_height: torch.Tensor
    """Height of the tallest box the foot came within touching distance of while it collided on
    this footstep (m; 0 where it collided with none of the logged boxes or did not collide)."""
    trial: torch.Tensor | None = None
    """The benchmark trial of each footstep (long), for C's interval clustered by trial."""
    trials: torch.Tensor | None = None
    """Every trial the log ran (sorted, unique), those without a footstep included."""


def box_clearance(points: torch.Tensor, boxes: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Horizontal distance from points ``[..., P, 2]`` to the nearest valid box footprint
    ``[..., M, 4]`` (0 inside one, inf when none is valid) → ``[..., P]``."""
    p = points[..., :, None, :]
    lo, hi = boxes[..., None, :, :2], boxes[..., None, :, 2:]
    gap = (p - torch.maximum(torch.minimum(p, hi), lo)).norm(dim=-1)
    gap = torch.where(valid[..., None, :].bool(), gap, torch.full_like(gap, math.inf))
    return gap.amin(-1) if gap.shape[-1] else torch.full(gap.shape[:-1], math.inf)


def rigid_log(log: Trajectory) -> bool:
    """Whether the log's obstacles carried load (anything but virtual)."""
    protocol = log.metadata.get("protocol") or {}
    return protocol.get("obstacle_mode", log.metadata.get("obstacle_mode", "rigid")) != "virtual"


def footsteps(log: Trajectory, avoid: float = AVOID_DISTANCE) -> Footsteps:
    """Take every footstep of ``log`` apart (module docstring)."""
    log.require(*NEEDED, why="log with `python -m semloco.benchmark --log-trajectories`")
    t_len, n = log.num_steps, log.num_envs
    active = log[TRIAL_KEY].reshape(t_len, n) >= 0 if TRIAL_KEY in log else torch.ones(t_len, n, dtype=torch.bool)
    start = torch.zeros(t_len, n, dtype=torch.bool)
    start[0] = True
    if DONE in log:
        start[1:] |= log[DONE].reshape(t_len, n)[:-1].bool()
    obstacle = log[keys.FOOT_OBSTACLE_CONTACT].bool()
    support = support_contact(log[keys.FOOT_CONTACT], obstacle, rigid_log(log))
    boxes, valid, box_height = log[NEAR_AABB], log[NEAR_VALID], log[NEAR_HEIGHT]
    # the footstep counter's "harm" is the largest cost touched on a footstep: with each box's
    # height as its cost, that is the tallest box touched
    near_height = touched_cost(log[keys.FOOT_POS], boxes, box_height, box_height, valid)
    ev = count_footsteps(support, obstacle, cost=near_height, episode_start=start)
    step = ev.touchdown & active[..., None]                                     # [T, N, 4]
    foot_xy = log[keys.FOOT_POS][..., :2]
    target = log[keys.FOOT_TARGET_WORLD]
    target_gap = box_clearance(target, boxes, valid)                            # [T, N, 4]
    foot_gap = box_clearance(foot_xy, boxes, valid)
    moved = (target - log[keys.FOOT_RAIBERT_WORLD]).norm(dim=-1)
    trial = (log[TRIAL_KEY].reshape(t_len, n).long() if TRIAL_KEY in log
             else torch.zeros(t_len, n, dtype=torch.long))
    return Footsteps(
        landed_on=ev.landed_on[step], swing_only=(ev.colliding & ~ev.landed_on)[step],
        target_clearance=target_gap[step], foot_clearance=foot_gap[step],
        error=(foot_xy - target).norm(dim=-1)[step], avoidance=moved[step] >= avoid,
        stance_contacts=int((ev.stance_contact & active[..., None]).sum()),
        touched_height=ev.harm[step],
        trial=trial[..., None].expand_as(step)[step], trials=torch.unique(trial[active]),
    )


def c_interval(steps: Footsteps) -> tuple[float | None, float | None]:
    """C's 95 % interval (%), clustered by trial as the benchmark's (:func:`ratio_ci`)."""
    if steps.trial is None or steps.trials is None or not steps.trials.numel():
        return None, None
    index = torch.searchsorted(steps.trials, steps.trial)
    hits = torch.zeros(len(steps.trials), dtype=torch.float64).index_add_(
        0, index, (steps.landed_on | steps.swing_only).double())
    count = torch.zeros(len(steps.trials), dtype=torch.float64).index_add_(
        0, index, torch.ones(len(index), dtype=torch.float64))
    _, low, high = ratio_ci(hits, count)
    return (None, None) if math.isnan(low) else (100.0 * low, 100.0 * high)


def _pct(x: torch.Tensor) -> float | None:
    return 100.0 * float(x.float().mean()) if x.numel() else None


def _quantile(x: torch.Tensor, q: float) -> float | None:
    x = x[torch.isfinite(x)]
    return float(x.double().quantile(q)) if x.numel() else None


def summarize(steps: Footsteps) -> dict:
    """The table row of one log (percentages in %, distances in m)."""
    n = int(steps.landed_on.numel())
    avoid, rest = steps.avoidance, ~steps.avoidance
    low, high = c_interval(steps)
    return {
        "footsteps": n,
        "C": _pct(steps.landed_on | steps.swing_only),
        "C_low": low, "C_high": high,
        "C_touchdown": _pct(steps.landed_on),
        "C_swing": _pct(steps.swing_only),
        "stance_contacts_per_100_footsteps": 100.0 * steps.stance_contacts / n if n else None,
        "avoidance_footsteps": _pct(avoid),
        "target_within_touch": _pct(steps.target_clearance < TOUCH_DISTANCE),
        "target_clearance_median": _quantile(steps.target_clearance, 0.5),
        "target_clearance_p10": _quantile(steps.target_clearance, 0.1),
        "error_median_avoidance": _quantile(steps.error[avoid], 0.5),
        "error_p90_avoidance": _quantile(steps.error[avoid], 0.9),
        "error_median_rest": _quantile(steps.error[rest], 0.5),
        "error_p90_rest": _quantile(steps.error[rest], 0.9),
        "C_avoidance": _pct((steps.landed_on | steps.swing_only)[avoid]),
        "C_rest": _pct((steps.landed_on | steps.swing_only)[rest]),
        **swing_by_height(steps),
    }


def swing_by_height(steps: Footsteps) -> dict[str, float | None]:
    """Swing collisions (% of all footsteps) by the height of the tallest box touched
    (:data:`HEIGHT_BINS`), and those whose box is not in the log (``C_swing_unlocated``)."""
    h, swing = steps.touched_height, steps.swing_only
    located = swing & (h > 0)
    bins = torch.bucketize(h, torch.tensor(HEIGHT_BINS, dtype=h.dtype), right=True)
    out = {f"C_swing_{label}": _pct(located & (bins == i)) for i, label in enumerate(HEIGHT_LABELS)}
    out["C_swing_unlocated"] = _pct(swing & ~(h > 0))
    return out


def benchmark_c(log: Trajectory) -> float | None:
    """C of the same trials as the benchmark computed it (from the log's metadata)."""
    trials = log.metadata.get("trials")
    if not trials:
        return None
    steps, hits = sum(trials["footsteps"]), sum(trials["colliding_footsteps"])
    return 100.0 * hits / steps if steps else None


COLUMNS = ("footsteps", "C", "C_low", "C_high", "C_touchdown", "C_swing", "stance_contacts_per_100_footsteps",
           "avoidance_footsteps", "target_within_touch", "target_clearance_median", "target_clearance_p10",
           "error_median_avoidance", "error_p90_avoidance", "error_median_rest", "error_p90_rest",
           "C_avoidance", "C_rest", *(f"C_swing_{label}" for label in HEIGHT_LABELS), "C_swing_unlocated",
           "C_benchmark")


def _fmt(v, scale=1.0, digits=1) -> str:
    return "—" if v is None else f"{scale * v:.{digits}f}"


def format_table(rows: dict[str, dict[str, dict]]) -> str:
    head = (f"{'policy':<22} {'rho':>4} {'steps':>6} {'C %':>6} {'touchdn':>7} {'swing':>6} {'≥8cm':>5} {'stance':>6} "
            f"{'avoid %':>7} {'tgt<3.2cm':>9} {'err avoid cm (p50/p90)':>22} {'err rest cm':>12}")
    lines = [head, "-" * len(head)]
    for policy, per in rows.items():
        for rho, r in per.items():
            lines.append(
                f"{policy:<22} {rho:>4} {r['footsteps']:>6} {_fmt(r['C']):>6} {_fmt(r['C_touchdown']):>7} "
                f"{_fmt(r['C_swing']):>6} {_fmt(r['C_swing_8cm_up']):>5} {_fmt(r['stance_contacts_per_100_footsteps']):>6} "
                f"{_fmt(r['avoidance_footsteps']):>7} {_fmt(r['target_within_touch']):>9} "
                f"{_fmt(r['error_median_avoidance'], 100) + ' / ' + _fmt(r['error_p90_avoidance'], 100):>22} "
                f"{_fmt(r['error_median_rest'], 100) + ' / ' + _fmt(r['error_p90_rest'], 100):>12}")
    return "\n".join(lines)


def plot(rows: dict[str, dict[str, dict]], samples: dict[tuple[str, str], Footsteps], path: Path) -> None:
    densities = sorted({rho for per in rows.values() for rho in per}, key=float)
    policies = list(rows)
    fig, axes = plt.subplots(len(densities), 3, figsize=(16, 3.6 * len(densities)), squeeze=False,
                             constrained_layout=True)
    from matplotlib.lines import Line2D

    def legend(ax, solid: str, dotted: str) -> None:
        handles = [Line2D([], [], color=colours[p], label=p) for p in policies]
        handles += [Line2D([], [], color="k", ls="-", label=solid), Line2D([], [], color="k", ls=":", label=dotted)]
        ax.legend(handles=handles, fontsize=6, loc="lower right")

    colours = {p: plt.cm.tab10(i % 10) for i, p in enumerate(policies)}
    for r, rho in enumerate(densities):
        ax = axes[r, 0]
        names = [p for p in policies if rho in rows[p]]
        x = range(len(names))
        td = [rows[p][rho]["C_touchdown"] or 0.0 for p in names]
        sw = [rows[p][rho]["C_swing"] or 0.0 for p in names]
        st = [rows[p][rho]["stance_contacts_per_100_footsteps"] or 0.0 for p in names]
        ax.bar(x, td, color="tab:red", label="touchdown on an obstacle")
        tall = [rows[p][rho]["C_swing_8cm_up"] or 0.0 for p in names]
        low = [a - b for a, b in zip(sw, tall)]
        ax.bar(x, low, bottom=td, color="tab:orange", label="touched during the swing, box < 8 cm or unlocated")
        ax.bar(x, tall, bottom=[a + b for a, b in zip(td, low)], color="tab:brown",
               label="touched during the swing, box ≥ 8 cm tall")
        ax.bar([i + 0.3 for i in x], st, width=0.25, color="tab:gray", label="stance contacts (not in C)")
        ax.set_xticks(list(x), names, rotation=25, ha="right", fontsize=7)
        ax.set_ylabel(f"ρ = {rho}: % of footsteps")
        ax.grid(axis="y", alpha=0.3)
        if r == 0:
            ax.set_title("C, split")
            ax.legend(fontsize=7)
        ax = axes[r, 1]
        for p in names:
            s = samples[(p, rho)]
            for mask, style in ((s.avoidance, "-"), (~s.avoidance, ":")):
                e = torch.sort(s.error[mask]).values
                if e.numel():
                    ax.plot(100 * e, torch.linspace(0, 100, e.numel()), style, color=colours[p])
        ax.set_xlim(0, 15)
        ax.set_xlabel("touchdown error |foot − target| (cm)")
        ax.set_ylabel("cumulative %")
        ax.grid(alpha=0.3)
        if r == 0:
            ax.set_title("touchdown error")
            legend(ax, "avoidance footsteps", "the rest")
        ax = axes[r, 2]
        for p in names:
            s = samples[(p, rho)]
            for values, style in ((s.target_clearance, "-"), (s.foot_clearance, ":")):
                v = torch.sort(values.clamp_max(0.5)).values
                if v.numel():
                    ax.plot(100 * v, torch.linspace(0, 100, v.numel()), style, color=colours[p])
        ax.axvline(100 * TOUCH_DISTANCE, color="r", lw=0.8)
        ax.set_xlim(0, 20)
        ax.set_xlabel("clearance from the nearest box at touchdown (cm)")
        ax.grid(alpha=0.3)
        if r == 0:
            ax.set_title("clearance at touchdown (red: touching distance)")
            legend(ax, "planned target", "where the foot landed")
    fig.suptitle("Anatomy of step collisions")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def analyse(paths: list[Path], avoid: float = AVOID_DISTANCE):
    """``({policy: {density: row}}, {(policy, density): Footsteps})`` of the logs at ``paths``."""
    rows: dict[str, dict[str, dict]] = {}
    samples: dict[tuple[str, str], Footsteps] = {}
    for path in paths:
        log = load_trajectory(path)
        policy = str(log.metadata.get("policy", Path(path).stem))
        rho = f"{float(log.metadata.get('density', math.nan)):g}"
        steps = footsteps(log, avoid)
        rows.setdefault(policy, {})[rho] = {**summarize(steps), "C_benchmark": benchmark_c(log), "log": str(path)}
        samples[(policy, rho)] = steps
    for per in rows.values():
        per_sorted = dict(sorted(per.items(), key=lambda kv: float(kv[0])))
        per.clear()
        per.update(per_sorted)
    return rows, samples


def main(argv=None) -> dict:
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", type=Path, nargs="+", help="trajectory logs (.npz) of the benchmark")
    p.add_argument("--out", type=Path, default=Path("runs/collisions"))
    p.add_argument("--avoid", type=float, default=AVOID_DISTANCE,
                   help="target-to-Raibert distance of an avoidance footstep (m, default 0.02)")
    a = p.parse_args(argv)
    missing = [str(x) for x in a.logs if not x.is_file()]
    if missing:
        p.error(f"logs: no such file: {', '.join(missing)}")
    if not (math.isfinite(a.avoid) and a.avoid > 0):
        p.error("--avoid must be > 0 (m)")
    if a.out.exists() and not a.out.is_dir():
        p.error(f"--out: {a.out} exists and is not a folder")
    try:
        a.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        p.error(f"--out: cannot create {a.out}: {e.strerror}")
    try:
        rows, samples = analyse(a.logs, a.avoid)
    except (KeyError, ValueError) as e:
        p.error(str(e).strip("'\""))
    (a.out / "collisions.json").write_text(json.dumps({"avoid_distance_m": a.avoid, "rows": rows}, indent=1))
    with open(a.out / "collisions.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["policy", "density", *COLUMNS])
        for policy, per in rows.items():
            for rho, r in per.items():
                w.writerow([policy, rho] + ["" if r[c] is None else f"{r[c]:.6g}" for c in COLUMNS])
    plot(rows, samples, a.out / "collisions.png")
    print(format_table(rows))
    for policy, per in rows.items():
        for rho, r in per.items():
            if r["C_benchmark"] is not None and r["C"] is not None and abs(r["C_benchmark"] - r["C"]) > 1e-3:
                print(f"note: {policy} at {rho}: C here {r['C']:.2f} % vs the benchmark's {r['C_benchmark']:.2f} %")
    print(f"wrote {a.out / 'collisions.json'}, collisions.csv, collisions.png")
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
