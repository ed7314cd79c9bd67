"""Foot height of each leg against the swing references over several gait cycles.

    python analysis/swing_tracking.py                      # generates a scripted-walk log
    python analysis/swing_tracking.py --log run.npz --env 3 --cycles 4 --out /tmp/swing

For one env of a trajectory log (:mod:`semloco.trajlog`): each leg's sole height above the floor
(foot centre − foot radius, the height the clearance reward uses) against the √sin lower bound
``z_ref = s_feet·√sin(π φ_swing) + δz`` and the strict ``s_feet·sin(π φ_swing)`` of the ablation,
with the scheduled swing phases shaded (from ``foot_swing``, ``swing_progress`` and the swing
height in ``behaviour``). Writes ``swing_tracking.png`` and ``swing_tracking.json`` (per leg over
the plotted swings: mean and worst shortfall below ``z_ref``, fraction of swing time below it, the
RMS error to the strict reference, the mean apex).

Without ``--log`` it records the scripted walk (:func:`semloco.scripted.record_scripted_walk`, no
obstacles, 0.4 m/s).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from semloco import keys, robot  # noqa: E402
from semloco.cli import Parser, check_float, check_int, input_errors, read_log, writable_dir  # noqa: E402
from semloco.planning import split_behaviour, swing_height_reference, swing_height_reference_strict  # noqa: E402
from semloco.trajlog import Trajectory  # noqa: E402

DELTA_Z = 0.02
"""δz of the clearance reference (m), the paper's."""


def swing_series(log: Trajectory, env: int, start_s: float, cycles: float) -> dict[str, torch.Tensor]:
    """Time ``[T']``, sole height, both references and the swing flags ``[T', 4]`` of ``env`` over
    ``cycles`` gait cycles from ``start_s`` (within its first episode)."""
    log.require(keys.FOOT_POS, keys.FOOT_SWING, keys.SWING_PROGRESS, keys.BEHAVIOUR,
                why="record with the GaitClock transform")
    if not 0 <= env < log.num_envs:
        raise ValueError(f"env must lie in [0, {log.num_envs}), got {env}")
    b = split_behaviour(log[keys.BEHAVIOUR][:, env].to(torch.float64))
    frequency = float(b.frequency[0])
    alive = log.episode_mask()[:, env]
    t = torch.arange(log.num_steps, dtype=torch.float64) * log.dt
    keep = alive & (t >= start_s) & (t <= start_s + cycles / frequency)
    if keep.sum() < 2:
        raise ValueError(f"env {env} has no data in [{start_s}, {start_s + cycles / frequency}] s of its "
                         f"first episode")
    swing = log[keys.FOOT_SWING][keep, env].bool()
    progress = log[keys.SWING_PROGRESS][keep, env].to(torch.float64)
    s_feet = b.swing_height[keep][:, None]
    height = log[keys.FOOT_POS][keep, env, :, 2].to(torch.float64) - robot.FOOT_RADIUS
    zero = torch.zeros_like(height)
    return {
        "time": t[keep], "height": height, "swing": swing,
        "reference": torch.where(swing, swing_height_reference(progress, s_feet, DELTA_Z), zero),
        "strict": torch.where(swing, swing_height_reference_strict(progress, s_feet), zero),
        "swing_height": s_feet[:, 0], "frequency": torch.tensor(frequency),
    }


def tracking_stats(series: dict[str, torch.Tensor]) -> dict[str, dict]:
    """Per leg, over the swing samples: shortfall below z_ref, time below it, strict RMS, apex."""
    out = {}
    for i, leg in enumerate(robot.LEGS):
        sw = series["swing"][:, i]
        if not sw.any():
            out[leg] = {"swing_samples": 0}
            continue
        h, ref, strict = series["height"][sw, i], series["reference"][sw, i], series["strict"][sw, i]
        short = (ref - h).clamp_min(0)
        # apex of each swing: the maximum height between its start and end
        edges = torch.diff(sw.to(torch.int8), prepend=torch.zeros(1, dtype=torch.int8))
        group = torch.cumsum(edges == 1, 0)[sw]
        apexes = [float(h[group == g].max()) for g in group.unique()]
        out[leg] = {
            "swing_samples": int(sw.sum()),
            "mean_shortfall_m": round(float(short.mean()), 4),
            "max_shortfall_m": round(float(short.max()), 4),
            "fraction_below_reference": round(float((short > 0).float().mean()), 4),
            "rms_to_strict_m": round(float((h - strict).square().mean().sqrt()), 4),
            "mean_apex_m": round(sum(apexes) / len(apexes), 4),
        }
    return out


def figure(series: dict[str, torch.Tensor], path: Path, title: str) -> None:
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    t = series["time"]
    for i, (ax, leg) in enumerate(zip(axes, robot.LEGS)):
        sw = series["swing"][:, i]
        edges = torch.diff(sw.to(torch.int8), prepend=torch.zeros(1, dtype=torch.int8),
                           append=torch.zeros(1, dtype=torch.int8))
        starts, ends = (edges == 1).nonzero().flatten(), (edges == -1).nonzero().flatten()
        for s, e in zip(starts.tolist(), ends.tolist()):
            ax.axvspan(float(t[s]), float(t[min(e, len(t) - 1)]), color="#fff3c4", lw=0)
        ref = torch.where(sw, series["reference"][:, i], torch.nan)
        strict = torch.where(sw, series["strict"][:, i], torch.nan)
        ax.plot(t, series["height"][:, i], color="k", lw=1.4, label="sole height")
        ax.plot(t, ref, color="#c62828", lw=1.2, ls="--", label="√sin reference + δz (lower bound)")
        ax.plot(t, strict, color="#1565c0", lw=1.0, ls=":", label="strict sin reference")
        ax.set_ylabel(f"{leg} (m)")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1].set_xlabel("time (s); shaded: scheduled swing")
    axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = Parser(description=__doc__.split("\n")[0])
    parser.add_argument("--log", type=Path, default=None, help="trajectory log (.npz); none: generate one")
    parser.add_argument("--env", type=int, default=0)
    parser.add_argument("--start", type=float, default=1.0, help="first plotted time (s)")
    parser.add_argument("--cycles", type=float, default=3.0, help="gait cycles to plot")
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    with input_errors(parser):
        check_int("--env", args.env, 0)
        check_float("--start", args.start, minimum=0.0)
        check_float("--cycles", args.cycles, positive=True)
        writable_dir(args.out, "--out")
        log = read_log(args.log) if args.log is not None else None
        if log is not None and args.env >= log.num_envs:
            raise ValueError(f"--env: must lie in [0, {log.num_envs}) for this log, got {args.env}")
    if log is None:
        from semloco.scripted import ScriptedWalkConfig, record_scripted_walk

        seconds = args.start + args.cycles / ScriptedWalkConfig().frequency + 0.5
        log = record_scripted_walk(args.env + 1, seconds, density=0.0, follow_planner=False,
                                   seed=args.seed)
    series = swing_series(log, args.env, args.start, args.cycles)
    stats = tracking_stats(series)
    args.out.mkdir(parents=True, exist_ok=True)
    s_feet = float(series["swing_height"].mean())
    title = (f"{log.metadata.get('policy', 'log')}, env {args.env}: foot height vs swing references "
             f"(s_feet {s_feet:.3f} m, δz {DELTA_Z} m, f {float(series['frequency']):.2f} Hz)")
    figure(series, args.out / "swing_tracking.png", title)
    (args.out / "swing_tracking.json").write_text(json.dumps(
        {"policy": log.metadata.get("policy"), "env": args.env, "start_s": args.start,
         "cycles": args.cycles, "swing_height": s_feet, "delta_z": DELTA_Z, "legs": stats}, indent=2))
    for leg, s in stats.items():
        print(f"{leg}: " + ", ".join(f"{k} {v}" for k, v in s.items()))
    print(f"wrote {args.out / 'swing_tracking.png'} and {args.out / 'swing_tracking.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
