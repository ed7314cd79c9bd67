"""Learning curves from a run's ``metrics.csv``: ``python -m semloco.rl.curves runs/cpu [--out FILE]``."""

from __future__ import annotations

import csv
from pathlib import Path

from semloco.cli import Parser, input_errors, readable_file, writable_file


REQUIRED = ("stage", "env_steps")
"""Columns a ``metrics.csv`` needs to be drawn (every version of the file has them)."""


def read_metrics(path: str | Path) -> dict[str, list]:
    """Columns of ``metrics.csv`` (numbers where they parse, ``nan`` where empty).

    Raises ``ValueError`` when the file is not a training run's ``metrics.csv``."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or not set(REQUIRED) <= set(rows[0]):
        raise ValueError(f"{str(path)!r} is not a training run's metrics.csv "
                         f"({'no rows' if not rows else 'no ' + ', '.join(sorted(set(REQUIRED) - set(rows[0])))})")
    cols: dict[str, list] = {k: [] for k in (rows[0].keys() if rows else [])}
    for r in rows:
        for k, v in r.items():
            try:
                cols[k].append(float(v) if v != "" else float("nan"))
            except ValueError:
                cols[k].append(v)
    return cols


def plot_learning_curves(csv_path: str | Path, png_path: str | Path, title: str | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    c = read_metrics(csv_path)
    steps = np.array(c.get("env_steps_total", c["env_steps"]), dtype=float) / 1e6
    stage = c["stage"]
    fig, ax = plt.subplots(2, 3, figsize=(15, 7.5), constrained_layout=True)

    def smooth(y, k=5):
        y = np.array(y, dtype=float)
        out = np.full_like(y, np.nan)
        for i in range(len(y)):
            w = y[max(0, i - k + 1): i + 1]
            w = w[np.isfinite(w)]
            out[i] = w.mean() if len(w) else np.nan
        return out

    def panel(a, keys, ylabel, labels=None):
        for i, k in enumerate(keys):
            if k in c:
                a.plot(steps, smooth(c[k]), label=(labels[i] if labels else k))
        a.set_xlabel("env steps (M)")
        a.set_ylabel(ylabel)
        a.grid(alpha=0.3)
        if len(keys) > 1:
            a.legend(fontsize=8)
        for j in range(1, len(stage)):
            if stage[j] != stage[j - 1]:
                a.axvline(steps[j], color="k", ls="--", lw=0.8)

    panel(ax[0, 0], ["episode_return"], "mean episode return")
    panel(ax[0, 1], ["forward_velocity", "command_vx"], "m/s", ["forward velocity", "commanded v_x"])
    panel(ax[0, 2], ["fall_rate"], "ended episodes that fell")
    if "density_mean" in c:  # the obstacle-density curriculum on a second axis
        twin = ax[0, 2].twinx()
        twin.plot(steps, c["density_mean"], color="tab:gray", lw=1.0, label="density (/m²)")
        twin.set_ylabel("mean obstacle density (/m²)", color="tab:gray")
    panel(ax[1, 0], ["reward/primary", "reward/velocity_tracking_exp", "reward/foothold_tracking_exp"],
          "per step", ["r_primary", "w·r_vel", "w·r_sem"])
    panel(ax[1, 1], ["reward/penalty", "reward/foot_clearance_relu", "reward/gait_contact_mismatch"],
          "per step", ["Σ w·c (penalty)", "clearance", "gait contact"])
    panel(ax[1, 2], ["foot_obstacle_rate", "body_contact_rate"], "fraction of steps",
          ["foot on obstacle (per foot)", "body contact"])
    wall = c.get("time_s")
    if wall is not None and len(wall):
        ax[0, 0].set_title(f"{len(steps)} iterations, {steps[-1]:.2f} M steps")
    if title:
        fig.suptitle(title)
    png_path = Path(png_path)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path


IMAGE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg")


def main(argv=None):
    p = Parser(prog="python -m semloco.rl.curves", description=__doc__)
    p.add_argument("run", type=Path, help="a run folder (with metrics.csv) or the CSV itself")
    p.add_argument("--out", type=Path, default=None, help="image file (.png, .pdf, .svg, .jpg)")
    p.add_argument("--title", default=None)
    a = p.parse_args(argv)
    with input_errors(p):
        csv_path = a.run / "metrics.csv" if a.run.is_dir() else a.run
        readable_file(csv_path, "run")
        try:
            read_metrics(csv_path)
        except (UnicodeDecodeError, csv.Error):
            raise ValueError(f"run: {str(csv_path)!r} is not a readable metrics.csv (not CSV text)") from None
        except ValueError as e:
            raise ValueError(f"run: {e}") from None
        out = writable_file(a.out or csv_path.with_name("learning_curves.png"), "--out", IMAGE_SUFFIXES)
    print(plot_learning_curves(csv_path, out, a.title))


if __name__ == "__main__":
    main()
