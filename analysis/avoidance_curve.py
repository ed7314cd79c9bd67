"""Does a training run learn to avoid? Virtual-mode C against env steps, from its snapshots.

    python -m semloco.rl.train --preset cpu --out runs/cpu --set snapshot_every_steps=250000
    python analysis/avoidance_curve.py ours=runs/cpu --densities 10 25 --trials 20 \\
        --out docs/figures/avoidance_curve

Each run folder's ``snapshots/<stage>_<env steps>.pt`` (written with ``snapshot_every_steps``) of
the chosen stage (default ``virtual``) is evaluated with the benchmark's protocol and virtual
obstacles (placement alone: nothing blocks the walk), beside ``blind-walk`` on the same layouts.
Writes ``avoidance_curve.json`` / ``.csv`` / ``.png`` (C with its 95 % interval against env steps,
one line per run and density, blind-walk as the reference) and prints the table. ``--every K``
evaluates every K-th snapshot (the last always).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from semloco.benchmark import Protocol, evaluate, load_policy  # noqa: E402
from semloco.cli import Parser  # noqa: E402
from semloco.benchmark.protocol import density_key  # noqa: E402

SNAPSHOT = re.compile(r"^(?P<stage>[A-Za-z0-9-]+)_(?P<steps>\d+)\.pt$")


def snapshots(run: Path, stage: str) -> list[tuple[int, Path]]:
    """``(env steps, path)`` of the run's snapshots of ``stage``, in training order."""
    found = []
    for path in sorted((run / "snapshots").glob("*.pt")):
        m = SNAPSHOT.match(path.name)
        if m and m["stage"] == stage:
            found.append((int(m["steps"]), path))
    return sorted(found)


def parse_run(spec: str) -> tuple[str, Path]:
    name, sep, folder = spec.partition("=")
    return (name, Path(folder)) if sep else (Path(spec).name, Path(spec))


def main(argv=None) -> dict:
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="*", metavar="[NAME=]RUN_DIR", help="training run folders with snapshots/")
    p.add_argument("--stage", default="virtual", help="stage whose snapshots to evaluate (default virtual)")
    p.add_argument("--densities", type=float, nargs="+", default=[10.0, 25.0])
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--every", type=int, default=1, help="evaluate every K-th snapshot (and the last)")
    p.add_argument("--num-envs", type=int, default=40)
    p.add_argument("--nthread", type=int, default=None)
    p.add_argument("--out", type=Path, default=Path("runs/avoidance_curve"))
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--replot", action="store_true", help="redraw --out's avoidance_curve.png from its JSON and exit")
    a = p.parse_args(argv)
    if a.replot:
        saved = a.out / "avoidance_curve.json"
        if not saved.is_file():
            p.error(f"--replot: {saved} does not exist")
        report = json.loads(saved.read_text())
        plot(report["rows"], report["protocol"]["densities"], a.out / "avoidance_curve.png",
             report["protocol"].get("track_length", 10.0))
        print(f"redrew {a.out}/avoidance_curve.png")
        return report
    if not a.runs:
        p.error("give at least one [NAME=]RUN_DIR (or --replot)")
    if a.trials < 1 or a.every < 1 or a.num_envs < 1:
        p.error("--trials, --every and --num-envs must be >= 1")
    runs = [parse_run(spec) for spec in a.runs]
    plan: dict[str, list[tuple[int, Path]]] = {}
    for name, folder in runs:
        found = snapshots(folder, a.stage)
        if not found:
            p.error(f"{folder}: no snapshots/{a.stage}_<steps>.pt (train with --set snapshot_every_steps=N)")
        keep = found[:: a.every]
        if keep[-1] != found[-1]:
            keep.append(found[-1])
        plan[name] = keep
    if a.out.exists() and not a.out.is_dir():
        p.error(f"--out: {a.out} exists and is not a folder")
    a.out.mkdir(parents=True, exist_ok=True)
    try:
        protocol = Protocol(densities=tuple(a.densities), trials=a.trials, obstacle_mode="virtual")
    except ValueError as e:
        p.error(str(e))
    policies = [load_policy("blind-walk")]
    labels = {}
    for name, keep in plan.items():
        for steps, path in keep:
            label = f"{name}@{steps}"
            policies.append(load_policy(f"{label}={path}"))
            labels[label] = (name, steps)
    result = evaluate(policies, protocol, num_envs=a.num_envs, nthread=a.nthread, progress=not a.no_progress)
    rows = []
    for label, per in result.summaries.items():
        name, steps = labels.get(label, (label, None))
        for d in protocol.densities:
            s = per[density_key(d)]
            rows.append({"run": name, "env_steps": steps, "density": d, "C": s["C"], "C_low": s["C_ci"][0],
                         "C_high": s["C_ci"][1], "S": s["S"], "D": s["D"], "footsteps": s["footsteps"]})
    report = {"protocol": {"densities": list(protocol.densities), "trials": a.trials, "obstacle_mode": "virtual",
                           "track_length": protocol.track_length},
              "rows": rows}
    (a.out / "avoidance_curve.json").write_text(json.dumps(report, indent=1))
    with open(a.out / "avoidance_curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, protocol.densities, a.out / "avoidance_curve.png", protocol.track_length)
    print(f"{'run':<20} {'env steps':>10} " + " ".join(f"{'C @' + density_key(d):>9}" for d in protocol.densities))
    for key in dict.fromkeys((r["run"], r["env_steps"]) for r in rows):
        cells = [r for r in rows if (r["run"], r["env_steps"]) == key]
        steps = "—" if key[1] is None else f"{key[1]:,}"
        print(f"{key[0]:<20} {steps:>10} " + " ".join(f"{_pct(r['C']):>9}" for r in cells))
    print(f"wrote {a.out}/avoidance_curve.json, .csv, .png")
    return report


def _pct(v) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.1f} %"


def plot(rows: list[dict], densities, path: Path, track_length: float = 10.0) -> None:
    """C against env steps per run and density; a hollow marker where the policy did not walk half
    the track on average (D < ``track_length`` / 2: stepping in place keeps C low without avoiding),
    each point labelled with its D (m)."""
    fig, axes = plt.subplots(1, len(densities), figsize=(5.5 * len(densities), 3.8), squeeze=False,
                             constrained_layout=True)
    for ax, d in zip(axes[0], densities):
        ref = [r for r in rows if r["env_steps"] is None and r["density"] == d]
        for r in ref:
            ax.axhline(r["C"], color="k", ls="--", lw=1, label=f"{r['run']} ({r['C']:.1f} %)")
            ax.axhspan(r["C_low"], r["C_high"], color="k", alpha=0.08)
        for name in dict.fromkeys(r["run"] for r in rows if r["env_steps"] is not None):
            sel = sorted((r for r in rows if r["run"] == name and r["density"] == d), key=lambda r: r["env_steps"])
            x = [r["env_steps"] / 1e6 for r in sel]
            (line,) = ax.plot(x, [r["C"] for r in sel], "-", label=name)
            ax.fill_between(x, [r["C_low"] for r in sel], [r["C_high"] for r in sel], alpha=0.2, color=line.get_color())
            for xi, r in zip(x, sel):
                walked = r["D"] >= 0.5 * track_length
                ax.plot([xi], [r["C"]], "o", ms=5, color=line.get_color(),
                        markerfacecolor=line.get_color() if walked else "white")
                ax.annotate(f"{r['D']:.1f} m", (xi, r["C"]), textcoords="offset points", xytext=(3, 4), fontsize=6,
                            color=line.get_color())
        ax.set_title(f"virtual obstacles, ρ = {density_key(d)} /m² (labels: D; hollow: D < {0.5 * track_length:g} m)",
                     fontsize=9)
        ax.set_xlabel("env steps (M)")
        ax.set_ylabel("step collision rate C (%)")
        ax.set_ylim(0, None)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
