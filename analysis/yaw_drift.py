"""Yaw drift and centroidal angular momentum against the asymmetry of the chosen footholds.

    python analysis/yaw_drift.py                           # generates its logs, writes docs/figures
    python analysis/yaw_drift.py --log run.npz [--log other.npz] --out /tmp/yaw

The paper names as a limitation that asymmetric footholds induce angular momentum the policy does
not compensate, hence yaw drift. This measures it on trajectory logs (:mod:`semloco.trajlog`).

* **Yaw drift** (rad): base yaw accumulated since the episode began minus the commanded yaw
  rate integrated over the same time; its slope over a window is the drift rate (rad/s).
* **Centroidal angular momentum** L (N·m·s, world axes, about the CoM) from Pinocchio's
  ``computeCentroidalMomentum`` on the logged base pose, twist and joint state.
* **Foothold asymmetry**: at each touchdown the offset Δ of the planned foothold from the
  planner's Raibert point (both in the heading frame of the base at touchdown). Two patterns turn
  a walking robot, each converted to the yaw rate it implies:
  stride asymmetry ``ω_x = f·(Δx̄_right − Δx̄_left) / w`` (one side's steps longer) and the
  front/rear lateral pattern of Raibert's own yaw term ``ω_y = 2(Δȳ_front − Δȳ_rear) / (T_st·l)``
  (``f`` gait frequency, ``w``/``l`` stance width/length, ``T_st = d/f``). Also reported: the
  signed mean lateral offset Δȳ of left and of right feet.

Each env's first episode is cut into windows of ``--window`` s; per window the drift rate, mean
L_z and the implied yaw rates are compared across windows (Pearson r, permutation p-value).

Without ``--log`` the script generates two logs with :func:`semloco.scripted.record_scripted_walk`
among virtual clutter: the scripted walk **landing on the planner's footholds** (the footholds
shape the motion) and the **blind** scripted walk (the planner runs, its footholds are ignored:
the control, whose drift the footholds cannot explain). Writes ``yaw_drift.png`` and
``yaw_drift.json``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from semloco import keys  # noqa: E402
from semloco.cli import Parser, check_float, check_int, input_errors, read_log, writable_dir  # noqa: E402
from semloco.geometry import quat_to_rpy, world_to_heading, wrap_angle  # noqa: E402
from semloco.kinematics import Go2Kinematics  # noqa: E402
from semloco.planning import nominal_footholds, raibert_footholds, split_behaviour  # noqa: E402
from semloco.robot import LEG_SIGN_X, LEG_SIGN_Y  # noqa: E402
from semloco.trajlog import Trajectory  # noqa: E402

FIGURE_FEATURE = "lateral"
"""The implied-yaw pattern on the figure's x axes (``stride``, ``lateral`` or ``total``)."""
NEEDED = (keys.BASE_QUAT, keys.BASE_POS, keys.BASE_LIN_VEL, keys.BASE_ANG_VEL, keys.JOINT_POS,
          keys.JOINT_VEL, keys.COMMAND, keys.BEHAVIOUR, keys.FOOT_SWING, keys.FOOT_TARGET_WORLD)


# ---------------------------------------------------------------------------- measures
def unwrapped_yaw(base_quat: torch.Tensor) -> torch.Tensor:
    """Continuous base yaw ``[T, N]`` (rad) from ``base_quat [T, N, 4]``."""
    yaw = quat_to_rpy(base_quat.to(torch.float64))[..., 2]
    steps = wrap_angle(yaw[1:] - yaw[:-1])
    return torch.cat([yaw[:1], yaw[:1] + torch.cumsum(steps, 0)], 0)


def yaw_drift(base_quat: torch.Tensor, command: torch.Tensor, dt: float) -> torch.Tensor:
    """Heading error ``[T, N]`` (rad): yaw turned since step 0 minus the commanded ω_z integrated
    (the command of step t acting over ``[t, t + dt)``)."""
    yaw = unwrapped_yaw(base_quat)
    commanded = torch.cumsum(command[..., 2].to(torch.float64) * dt, 0)
    commanded = torch.cat([torch.zeros_like(commanded[:1]), commanded[:-1]], 0)
    return (yaw - yaw[:1]) - commanded


def touchdown_offsets(log: Trajectory) -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets ``[T, N, 4, 2]`` of the planned footholds from the planner's Raibert points (heading
    frame of the base at touchdown, m) and the touchdown flags ``[T, N, 4]`` (scheduled swing at
    t − 1, stance at t)."""
    swing = log[keys.FOOT_SWING].bool()
    touchdown = torch.zeros_like(swing)
    touchdown[1:] = swing[:-1] & ~swing[1:]
    if keys.BASE_POSE in log:
        pose = log[keys.BASE_POSE].to(torch.float64)
    else:
        yaw = quat_to_rpy(log[keys.BASE_QUAT].to(torch.float64))[..., 2]
        pose = torch.cat([log[keys.BASE_POS][..., :2].to(torch.float64), yaw[..., None]], -1)
    target = world_to_heading(log[keys.FOOT_TARGET_WORLD].to(torch.float64), pose)
    b = split_behaviour(log[keys.BEHAVIOUR].to(torch.float64))
    raibert = raibert_footholds(nominal_footholds(b.stance_width, b.stance_length),
                                log[keys.COMMAND].to(torch.float64), b.frequency, b.duty)
    return target - raibert, touchdown


def implied_yaw_rates(offset: torch.Tensor, touchdown: torch.Tensor, behaviour: torch.Tensor
                      ) -> dict[str, torch.Tensor]:
    """Yaw rates (rad/s) implied by the mean foothold offsets of a set of touchdowns.

    ``offset [..., M, 4, 2]``, ``touchdown [..., M, 4]`` (the touchdowns to average over the M
    axis), ``behaviour [..., M, 13]`` (its mean over M sets f, d, w, l). Returns ``stride``
    (ω_x), ``lateral`` (ω_y), ``total`` and the mean lateral offsets ``left_dy`` / ``right_dy``
    (m), each ``[...]``; NaN where a group of feet never touched down.
    """
    b = split_behaviour(behaviour.to(torch.float64).mean(-2))
    w = touchdown.to(torch.float64)
    sx = torch.tensor(LEG_SIGN_X, dtype=torch.float64)
    sy = torch.tensor(LEG_SIGN_Y, dtype=torch.float64)

    def mean_over(component: torch.Tensor, legs: torch.Tensor) -> torch.Tensor:
        weight = w * legs
        return (component * weight).sum((-1, -2)) / weight.sum((-1, -2))

    dx, dy = offset[..., 0], offset[..., 1]
    left, right = (sy > 0).to(torch.float64), (sy < 0).to(torch.float64)
    front, rear = (sx > 0).to(torch.float64), (sx < 0).to(torch.float64)
    stride = b.frequency * (mean_over(dx, right) - mean_over(dx, left)) / b.stance_width
    stance_time = b.duty / b.frequency
    lateral = 2 * (mean_over(dy, front) - mean_over(dy, rear)) / (stance_time * b.stance_length)
    return {"stride": stride, "lateral": lateral, "total": stride + lateral,
            "left_dy": mean_over(dy, left), "right_dy": mean_over(dy, right)}


def centroidal_angular_momentum(log: Trajectory, kin: Go2Kinematics) -> torch.Tensor:
    """L about the CoM ``[T, N, 3]`` (world axes, N·m·s) of every logged state."""
    h = kin.centroidal_momentum(log[keys.BASE_POS], log[keys.BASE_QUAT], log[keys.JOINT_POS],
                                log[keys.BASE_LIN_VEL], log[keys.BASE_ANG_VEL], log[keys.JOINT_VEL])
    return h[..., 3:]


def windows(log: Trajectory, kin: Go2Kinematics, window_s: float) -> dict[str, torch.Tensor]:
    """Per (env, window) of each env's first episode: drift rate, mean L_z, implied yaw rates."""
    log.require(*NEEDED, why="record with the GaitClock and FootholdPlanner transforms")
    dt = log.dt
    steps = max(2, int(round(window_s / dt)))
    alive = log.episode_mask()                                               # [T, N]
    drift = yaw_drift(log[keys.BASE_QUAT], log[keys.COMMAND], dt)
    angular = centroidal_angular_momentum(log, kin)[..., 2]
    offset, touchdown = touchdown_offsets(log)
    count = (log.num_steps - 1) // steps
    rows = {k: [] for k in ("env", "start_s", "drift_rate", "angular_z", "stride", "lateral",
                            "total", "left_dy", "right_dy")}
    for k in range(count):
        s, e = k * steps, (k + 1) * steps
        full = alive[s:e + 1].all(0)                                          # [N]
        sel = slice(s + 1, e + 1)
        rates = implied_yaw_rates(offset[sel].transpose(0, 1), touchdown[sel].transpose(0, 1),
                                  log[keys.BEHAVIOUR][sel].transpose(0, 1))
        rows["env"].append(torch.arange(log.num_envs)[full])
        rows["start_s"].append(torch.full((int(full.sum()),), s * dt))
        rows["drift_rate"].append(((drift[e] - drift[s]) / (steps * dt))[full])
        rows["angular_z"].append(angular[s:e + 1].mean(0)[full])
        for name, value in rates.items():
            rows[name].append(value[full])
    return {k: torch.cat(v).to(torch.float64) for k, v in rows.items()}


def correlation(x: torch.Tensor, y: torch.Tensor, permutations: int = 2000, seed: int = 0) -> dict:
    """Pearson r, least-squares slope and a two-sided permutation p-value of finite pairs."""
    ok = torch.isfinite(x) & torch.isfinite(y)
    x, y = x[ok].numpy(), y[ok].numpy()
    n = int(x.size)
    if n < 3 or x.std() == 0 or y.std() == 0:
        return {"n": n, "r": None, "slope": None, "p_value": None}
    r = float(np.corrcoef(x, y)[0, 1])
    slope = float(np.polyfit(x, y, 1)[0])
    rng = np.random.default_rng(seed)
    shuffled = np.array([np.corrcoef(x, rng.permutation(y))[0, 1] for _ in range(permutations)])
    p = float((np.abs(shuffled) >= abs(r)).mean())
    return {"n": n, "r": round(r, 4), "slope": round(slope, 4), "p_value": round(max(p, 1.0 / permutations), 4)}


def analyse(log: Trajectory, kin: Go2Kinematics, window_s: float) -> dict:
    """Windows and the correlations of one log."""
    w = windows(log, kin, window_s)
    inertia, _ = kin.centroidal_inertia(log[keys.BASE_POS][0], log[keys.BASE_QUAT][0],
                                        log[keys.JOINT_POS][0])
    drift = yaw_drift(log[keys.BASE_QUAT], log[keys.COMMAND], log.dt)
    alive = log.episode_mask()
    final = torch.where(alive, drift, torch.nan)
    last = alive.float().cumsum(0).argmax(0)                                  # last step of episode 0
    end_drift = final[last, torch.arange(log.num_envs)]
    end_time = log["time"][last, torch.arange(log.num_envs)].to(torch.float64)
    return {
        "windows": w,
        "summary": {
            "policy": log.metadata.get("policy"), "density": log.metadata.get("density"),
            "envs": log.num_envs, "seconds": round(log.num_steps * log.dt, 2), "windows": int(w["env"].numel()),
            "mean_abs_drift_rate": round(float(w["drift_rate"].abs().mean()), 4),
            "mean_abs_end_drift_rad": round(float(end_drift.abs().mean()), 4),
            "mean_episode_s": round(float(end_time.mean()), 2),
            "mean_abs_angular_z": round(float(w["angular_z"].abs().mean()), 4),
            "inertia_zz": round(float(inertia[:, 2, 2].mean()), 4),
            "mean_abs_implied_yaw": round(float(w["total"].abs().nanmean()), 4),
            "corr_drift_vs_implied": correlation(w["total"], w["drift_rate"]),
            "corr_drift_vs_stride": correlation(w["stride"], w["drift_rate"]),
            "corr_drift_vs_lateral": correlation(w["lateral"], w["drift_rate"]),
            "corr_angular_vs_implied": correlation(w["total"], w["angular_z"]),
            "corr_drift_vs_angular": correlation(w["angular_z"], w["drift_rate"]),
            "corr_drift_vs_left_minus_right_dy": correlation(w["left_dy"] - w["right_dy"], w["drift_rate"]),
        },
        "drift": drift, "alive": alive,
        "angular": centroidal_angular_momentum(log, kin)[..., 2],
    }


# ---------------------------------------------------------------------------- figure
def figure(results: list[dict], path: Path, dt: float) -> None:
    colours = ["#c62828", "#1565c0", "#2e7d32", "#6a1b9a"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    for k, res in enumerate(results):
        colour, name = colours[k % len(colours)], res["summary"]["policy"] or f"log {k}"
        drift, alive = res["drift"], res["alive"]
        t = torch.arange(drift.shape[0]) * dt
        for n in range(drift.shape[1]):
            d = torch.where(alive[:, n], drift[:, n], torch.nan)
            axes[0, 0].plot(t, d, color=colour, lw=0.7, alpha=0.5, label=name if n == 0 else None)
        for n in range(min(2, drift.shape[1])):
            a = torch.where(alive[:, n], res["angular"][:, n], torch.nan)
            axes[0, 1].plot(t, a, color=colour, lw=0.7, alpha=0.8, label=f"{name}, env {n}")
        w, s = res["windows"], res["summary"]
        x = w[FIGURE_FEATURE]
        c = s[f"corr_drift_vs_{FIGURE_FEATURE}"]
        axes[1, 0].scatter(x, w["drift_rate"], s=10, color=colour, alpha=0.6,
                           label=f"{name}: r = {c['r']}, p = {c['p_value']}, n = {c['n']}")
        c2 = correlation(x, w["angular_z"])
        axes[1, 1].scatter(x, w["angular_z"], s=10, color=colour, alpha=0.6,
                           label=f"{name}: r = {c2['r']}, p = {c2['p_value']}")
        ok = torch.isfinite(x)
        if ok.sum() > 2 and c["slope"] is not None:
            xs = torch.linspace(float(x[ok].min()), float(x[ok].max()), 2)
            fit = np.polyfit(x[ok].numpy(), w["drift_rate"][ok].numpy(), 1)
            axes[1, 0].plot(xs, fit[0] * xs.numpy() + fit[1], color=colour, lw=1.2)
    axes[0, 0].set(title="yaw drift (yaw − ∫ ω_cmd dt), first episode per env", xlabel="time (s)",
                   ylabel="rad")
    axes[0, 1].set(title="centroidal angular momentum L_z (Pinocchio)", xlabel="time (s)",
                   ylabel="N·m·s")
    xlabel = "ω_y = 2(Δȳ_front − Δȳ_rear)/(T_st·l) of the planned footholds (rad/s)"
    axes[1, 0].set(title="drift rate vs the footholds' front/rear lateral asymmetry, per window",
                   xlabel=xlabel, ylabel="drift rate (rad/s)")
    axes[1, 1].set(title="mean L_z vs the same asymmetry, per window", xlabel=xlabel,
                   ylabel="mean L_z (N·m·s)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = Parser(description=__doc__.split("\n")[0])
    parser.add_argument("--log", type=Path, action="append", default=[],
                        help="trajectory log(s) (.npz); none: generate them")
    parser.add_argument("--generate", action="store_true",
                        help="generate logs with the scripted walk even when --log is given")
    parser.add_argument("--envs", type=int, default=24)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--density", type=float, default=20.0)
    parser.add_argument("--window", type=float, default=2.0, help="window length (s)")
    parser.add_argument("--save-logs", type=Path, default=None, help="folder for the generated logs")
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    with input_errors(parser):
        check_int("--envs", args.envs, 1)
        check_float("--seconds", args.seconds, positive=True)
        check_float("--density", args.density, minimum=0.0)
        check_float("--window", args.window, positive=True)
        writable_dir(args.out, "--out")
        if args.save_logs is not None:
            writable_dir(args.save_logs, "--save-logs")
        logs = [read_log(p) for p in args.log]
    start = time.time()
    kin = Go2Kinematics()
    if args.generate or not logs:
        from semloco.scripted import record_scripted_walk

        for follow in (True, False):
            log = record_scripted_walk(args.envs, args.seconds, density=args.density,
                                       follow_planner=follow, seed=args.seed, kinematics=kin)
            logs.append(log)
            if args.save_logs is not None:
                log.save(args.save_logs / f"{log.metadata['policy']}.npz")
    results = [analyse(log, kin, args.window) for log in logs]
    args.out.mkdir(parents=True, exist_ok=True)
    figure(results, args.out / "yaw_drift.png", logs[0].dt)
    summary = {"window_s": args.window, "runs": [r["summary"] for r in results],
               "seconds": round(time.time() - start, 1)}
    (args.out / "yaw_drift.json").write_text(json.dumps(summary, indent=2))
    for r in summary["runs"]:
        corr = lambda name: f"{r[name]['r']} (p {r[name]['p_value']})"  # noqa: E731
        print(f"{r['policy']} at density {r['density']}: {r['windows']} windows of {args.window} s, "
              f"mean |drift rate| {r['mean_abs_drift_rate']} rad/s, mean |end drift| "
              f"{r['mean_abs_end_drift_rad']} rad; r(drift rate, ω implied): stride "
              f"{corr('corr_drift_vs_stride')}, lateral {corr('corr_drift_vs_lateral')}, total "
              f"{corr('corr_drift_vs_implied')}; r(L_z, total) {corr('corr_angular_vs_implied')}; "
              f"r(drift rate, L_z) {corr('corr_drift_vs_angular')}")
    print(f"wrote {args.out / 'yaw_drift.png'} and {args.out / 'yaw_drift.json'} in {summary['seconds']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
