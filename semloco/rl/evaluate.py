"""The paper's benchmark (Table I): ``python -m semloco.rl.evaluate``.

Protocol (:class:`Protocol`; ``docs/evaluation.md`` gives the reasons):

* a straight track 10 m long (world x from the start at 0) and 2 m wide (``|y| ≤ 1``), obstacles
  of the whole catalogue, **rigid**, at 10, 15, 20 and 25 obstacles per m²;
* trial ``i`` of density ρ runs layout ``i`` of ρ (:func:`semloco.envs.layout.sample_track_layout`,
  a function of ``(layout_seed, ρ, i)`` only), from the home pose at the origin with yaw 0 and no
  joint noise, so every policy meets the same scenes and a trial is repeatable on its own;
* the command: 0.4 m/s forward, no lateral velocity, and a yaw rate that holds the track's
  heading, ``ω_z = clip(0.5 · wrap(0 − yaw), ±0.5 rad/s)`` (:class:`HeadingHold`), as an operator
  steering a robot down a corridor would, and a lateral command that holds the centre line,
  ``v_y = clip(−0.5 · y, ±0.2 m/s)``; ``heading_gain = lateral_gain = 0`` gives the pure (0.4, 0, 0);
* a trial ends with **success** when the base reaches x = 10 m, or fails: a fall (roll or pitch
  beyond 1 rad, base below 0.12 m), a trunk contact, the base leaving the track (``|y| > 1 m``),
  or the time limit of 50 s (twice the 25 s the command needs);
* no observation noise and no domain randomisation; the policy's own observation, map and
  planner settings (those of its training stage).

Metrics: :mod:`semloco.rl.metrics` (D, S, C, fragility-weighted C, leg and trunk contacts, 95 %
intervals). Trials run batched: ``--num-envs`` envs each run one trial, and an env whose trial
ends takes the next one at once.

Examples::

    python -m semloco.rl.evaluate --policy stand --policy blind-walk --densities 10 25 --trials 20 --out runs/eval
    python -m semloco.rl.evaluate --checkpoint runs/cpu/rigid.pt --trials 500 --out runs/eval_cpu
    python -m semloco.rl.evaluate --policy ours=runs/cpu/rigid.pt --video runs/ours.mp4 --out runs/eval
    python -m semloco.rl.evaluate --merge runs/eval_a runs/eval_b:ours=ours-v2 --out runs/eval_ab   # one table

Writes into ``--out``: ``results.json`` (``{policy: {"10": {"D": m, "S": %, "C": %, ...}}}``),
``results.csv``, ``results.png``, ``trials.csv`` (one row per trial), ``protocol.json``, and with
``--log-trajectories`` one trajectory log per policy and density under ``trajectories/``
(:mod:`semloco.trajlog`).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import step_mdp

from semloco import keys
from semloco.envs import EnvConfig
from semloco.envs.catalogue import CLASS_NAMES
from semloco.envs.config import DomainRandomization, TrackConfig
from semloco.geometry import wrap_angle
from semloco.rl.commands import CommandConfig, DensityConfig
from semloco.rl.metrics import (OUTCOMES, SUCCESS, FootstepCounter, TrialRecords, classify_outcome, summarize,
                                support_contact, touched_cost, track_distance)
from semloco.rl.policies import EvalPolicy, load_policy, unique_names
from semloco.rl.task import TaskConfig, make_env
from semloco.rl.transforms import MultiplicativeReward, PrivilegedObservation
from semloco.robot import POLICY_DT
from semloco.versions import package_versions

PAPER_DENSITIES = (10.0, 15.0, 20.0, 25.0)


@dataclass(frozen=True)
class Protocol:
    """The evaluation protocol (module docstring)."""

    densities: tuple[float, ...] = PAPER_DENSITIES
    """Obstacle densities (obstacles per m²)."""
    trials: int = 500
    """Trials per density; trial i runs layout i."""
    forward_speed: float = 0.4
    """Commanded forward velocity (m/s)."""
    track_length: float = 10.0
    """Track length; a trial succeeds when the base reaches x = track_length (m)."""
    track_width: float = 2.0
    """Track width; the base leaving ``|y| ≤ width / 2`` fails the trial (m)."""
    time_limit_s: float = 50.0
    """Simulated seconds before a trial times out (a failure)."""
    obstacle_mode: str = "rigid"
    """``"rigid"`` (the paper's evaluation) or ``"virtual"``."""
    layout_seed: int = 0
    """Seed of the layout family."""
    heading_gain: float = 0.5
    """Yaw-rate command per radian of heading error (1/s); 0 commands ω_z = 0."""
    max_yaw_rate: float = 0.5
    """Bound of the heading-hold yaw-rate command (rad/s)."""
    lateral_gain: float = 0.5
    """Lateral-velocity command per metre off the track's centre line (1/s); 0 commands v_y = 0."""
    max_lateral_speed: float = 0.2
    """Bound of the lateral command (m/s)."""
    min_air_steps: int = 2
    """Shortest swing counted as a footstep (policy steps; :mod:`semloco.rl.metrics`)."""

    def __post_init__(self):
        if len(self.densities) == 0:
            raise ValueError("densities: give at least one density")
        for d in self.densities:
            if not (math.isfinite(d) and d >= 0):
                raise ValueError(f"densities: {d} is not a density >= 0 (obstacles per m²)")
        if len(set(density_key(d) for d in self.densities)) != len(self.densities):
            raise ValueError(f"densities: {self.densities} repeats a density")
        if not (isinstance(self.trials, int) and self.trials >= 1):
            raise ValueError(f"trials: must be an int >= 1, got {self.trials!r}")
        for name in ("forward_speed", "track_length", "track_width", "time_limit_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.obstacle_mode not in ("rigid", "virtual"):
            raise ValueError(f"obstacle_mode: {self.obstacle_mode!r} is not 'rigid' or 'virtual'")
        if self.heading_gain < 0 or self.max_yaw_rate < 0:
            raise ValueError("heading_gain and max_yaw_rate must be >= 0")
        if self.lateral_gain < 0 or self.max_lateral_speed < 0:
            raise ValueError("lateral_gain and max_lateral_speed must be >= 0")
        if self.min_air_steps < 1:
            raise ValueError(f"min_air_steps: must be >= 1, got {self.min_air_steps}")

    def env_config(self, density: float, num_envs: int, nthread: int | None = None, seed: int = 0) -> EnvConfig:
        """The track env of one density (density 0: a bare track). K (the obstacle slots) depends
        on the density only, so a trial's physics does not depend on which other densities or
        policies are evaluated."""
        return EnvConfig(
            num_envs=num_envs, seed=seed, nthread=(os.cpu_count() or 1) if nthread is None else nthread,
            episode_length_s=self.time_limit_s, obstacle_mode=self.obstacle_mode if density > 0 else "none",
            density=float(density),
            max_density=float(density), obstacle_classes=CLASS_NAMES, layout="track",
            track=TrackConfig(length=self.track_length, width=self.track_width, layout_seed=self.layout_seed),
            init_joint_noise=0.0, domain_randomization=DomainRandomization(),
        )

    def task(self, policy_task: TaskConfig, density: float, num_envs: int, nthread: int | None = None,
             seed: int = 0) -> TaskConfig:
        """``policy_task`` (the policy's observation, maps, planner, gait) on this protocol's track."""
        env = replace(self.env_config(density, num_envs, nthread, seed), clip_actions=policy_task.env.clip_actions)
        gait = replace(policy_task.gait, ranges=None, random_initial_phase=False)
        return replace(policy_task, env=env, command=CommandConfig(fixed=(self.forward_speed, 0.0, 0.0)),
                       gait=gait, observation=replace(policy_task.observation, noise=False),
                       density=DensityConfig(enabled=False), seed=seed, slim_output=False)


def density_key(density: float) -> str:
    """The JSON key of a density: ``10.0 → "10"``, ``12.5 → "12.5"``."""
    return f"{float(density):g}"


# ------------------------------------------------------------------------------ heading hold
class HeadingHold(Transform):
    """Replaces the yaw-rate command by one that holds a world heading, and optionally the
    lateral command by one that holds the track's centre line.

    Reads ``keys.COMMAND [N, 3]`` and ``keys.BASE_POSE [N, 3]``; writes ``keys.COMMAND`` with
    ``ω_z = clip(gain · wrap(heading − yaw), ±max_rate)`` (rad/s) and, when ``lateral_gain > 0``,
    ``v_y = clip(−lateral_gain · d · cos(yaw − heading), ±max_lateral)`` (m/s, heading frame), ``d``
    the base's signed distance from the line through the origin along ``heading`` (m); ``v_x`` is
    unchanged (and ``v_y`` too when ``lateral_gain = 0``). Place it right after the transform that
    writes the command.

    Example:
        >>> env = TransformedEnv(base_env, Compose(VelocityCommand(CommandConfig(fixed=(0.4, 0, 0))),
        ...                                        HeadingHold(gain=0.5, max_rate=0.5)))
        >>> td = env.reset()
        >>> td["command"].shape           # [N, 3]; a base yawed by +0.2 rad gets ω_z = -0.1
        torch.Size([N, 3])
    """

    def __init__(self, gain: float = 0.5, max_rate: float = 0.5, heading: float = 0.0,
                 lateral_gain: float = 0.0, max_lateral: float = 0.2):
        if gain < 0 or max_rate < 0 or lateral_gain < 0 or max_lateral < 0:
            raise ValueError(f"gain, max_rate, lateral_gain and max_lateral must be >= 0, got "
                             f"{gain}, {max_rate}, {lateral_gain}, {max_lateral}")
        super().__init__(in_keys=[keys.COMMAND, keys.BASE_POSE], out_keys=[keys.COMMAND])
        self.gain, self.max_rate, self.heading = float(gain), float(max_rate), float(heading)
        self.lateral_gain, self.max_lateral = float(lateral_gain), float(max_lateral)

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        command = tensordict.get(keys.COMMAND).clone()
        pose = tensordict.get(keys.BASE_POSE)
        yaw = pose[..., 2]
        rate = self.gain * wrap_angle(self.heading - yaw)
        command[..., 2] = rate.clamp(-self.max_rate, self.max_rate).to(command.dtype)
        if self.lateral_gain > 0:
            c, s = math.cos(self.heading), math.sin(self.heading)
            offset = -s * pose[..., 0] + c * pose[..., 1]  # signed distance left of the centre line
            v_y = -self.lateral_gain * offset * torch.cos(yaw - self.heading)
            command[..., 1] = v_y.clamp(-self.max_lateral, self.max_lateral).to(command.dtype)
        return tensordict.set(keys.COMMAND, command)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The same on stored data (stateless)."""
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if keys.COMMAND not in observation_spec.keys():
            raise KeyError(f"HeadingHold needs {keys.COMMAND!r} from an earlier transform (VelocityCommand)")
        return observation_spec


TRAINING_ONLY_TRANSFORMS = (PrivilegedObservation, MultiplicativeReward)
"""Transforms of the training chain whose outputs (critic inputs, reward) no policy reads."""


def make_eval_env(policy: EvalPolicy, protocol: Protocol, density: float, num_envs: int,
                  nthread: int | None = None, seed: int = 0) -> TransformedEnv:
    """The policy's transformed env on the protocol's track at ``density``: the training chain of
    :func:`semloco.rl.task.make_env` with :class:`HeadingHold` after the command, without
    :data:`TRAINING_ONLY_TRANSFORMS` (the env's own reward, zero, stays)."""
    env = make_env(protocol.task(policy.task, density, num_envs, nthread, seed))
    chain = env.transform
    for i in reversed(range(len(chain))):
        if isinstance(chain[i], TRAINING_ONLY_TRANSFORMS):
            chain.pop(i)
    if protocol.heading_gain > 0 or protocol.lateral_gain > 0:
        chain.insert(1, HeadingHold(protocol.heading_gain, protocol.max_yaw_rate,
                                    lateral_gain=protocol.lateral_gain, max_lateral=protocol.max_lateral_speed))
    return env


# ------------------------------------------------------------------------------ trials
@dataclass
class _Running:
    """Per-env accumulators of the trials in progress."""

    n: int
    max_x: torch.Tensor = field(init=False)
    steps: torch.Tensor = field(init=False)
    footsteps: torch.Tensor = field(init=False)
    colliding: torch.Tensor = field(init=False)
    harm: torch.Tensor = field(init=False)
    leg_steps: torch.Tensor = field(init=False)

    def __post_init__(self):
        self.max_x = torch.full((self.n,), -math.inf)
        self.harm = torch.zeros(self.n)
        self.steps, self.footsteps, self.colliding, self.leg_steps = (torch.zeros(self.n, dtype=torch.long)
                                                                      for _ in range(4))

    def reset(self, mask: torch.Tensor) -> None:
        self.max_x[mask] = -math.inf
        for t in (self.harm, self.steps, self.footsteps, self.colliding, self.leg_steps):
            t[mask] = 0


TRIAL_KEY = "eval_trial"
"""Extra key of the trajectory logs: ``[T, N]`` layout index of the trial each env runs (-1 idle)."""


def run_trials(env: TransformedEnv, policy, protocol: Protocol, layouts, *, on_step=None, recorder=None,
               progress=None) -> TrialRecords:
    """Run the trials of ``layouts`` (``[M]`` layout indices) batched on ``env``.

    Args:
        env: from :func:`make_eval_env` (its density is the trials' density).
        policy: TensorDict module writing ``action``.
        protocol: the protocol (track size, footstep definition).
        layouts: layout index of each trial.
        on_step: called with the env output after the reset and after every step (``[N]``
            TensorDict), e.g. to render a video.
        recorder: a :class:`semloco.trajlog.TrajectoryRecorder` fed every step (with
            :data:`TRIAL_KEY`, and ``done`` set where a trial ended).
        progress: a tqdm bar advanced by one per finished trial.

    Returns the trials' :class:`TrialRecords`, in the order of ``layouts``.
    """
    base = env.base_env
    n = base.num_envs
    layouts = torch.as_tensor(layouts, dtype=torch.long).flatten()
    m = int(layouts.numel())
    if m == 0:
        raise ValueError("layouts: no trials to run")
    rigid = base.config.obstacle_mode == "rigid"
    length, half_width = protocol.track_length, 0.5 * protocol.track_width
    records = TrialRecords.empty(m)
    trial = torch.full((n,), -1, dtype=torch.long)
    first = min(n, m)
    trial[:first] = torch.arange(first)
    next_trial = first
    base.set_layout_index(layouts[trial.clamp_min(0)])
    counter = FootstepCounter(n, protocol.min_air_steps)
    run = _Running(n)
    with torch.no_grad():
        td = env.reset()
        if on_step is not None:
            on_step(td)
        if recorder is not None:
            recorder.append(_log_state(td, trial, layouts, torch.zeros(n, dtype=torch.bool)))
        while (trial >= 0).any():
            td = env.step(policy(td))
            nxt = td.get("next")
            active = trial >= 0
            pos = nxt.get(keys.BASE_POS)
            obstacle = nxt.get(keys.FOOT_OBSTACLE_CONTACT)
            support = support_contact(nxt.get(keys.FOOT_CONTACT), obstacle, rigid)
            cost = touched_cost(nxt.get(keys.FOOT_POS), nxt.get(keys.OBSTACLE_AABB), nxt.get(keys.OBSTACLE_HEIGHT),
                                nxt.get(keys.OBSTACLE_COST), nxt.get(keys.OBSTACLE_VALID))
            events = counter.update(support, obstacle, cost)
            body = nxt.get(keys.BODY_CONTACT)
            run.max_x = torch.maximum(run.max_x, pos[:, 0])
            run.steps += 1
            run.footsteps += events.touchdown.sum(-1)
            run.colliding += events.colliding.sum(-1)
            run.harm += events.harm.sum(-1)
            run.leg_steps += body[:, 1:].any(-1)
            outcome = classify_outcome(pos[:, 0] >= length, nxt.get("terminated").reshape(n), body[:, 0],
                                       pos[:, 1].abs() > half_width, nxt.get("truncated").reshape(n))
            ended = active & (outcome >= 0)
            if on_step is not None:
                on_step(nxt)
            if recorder is not None:
                recorder.append(_log_state(nxt, trial, layouts, ended))
            if ended.any():
                rows = trial[ended]
                success = outcome[ended] == SUCCESS
                records.layout_index[rows] = layouts[rows]
                records.outcome[rows] = outcome[ended]
                records.distance[rows] = track_distance(run.max_x[ended][None], length, success)
                records.duration_s[rows] = run.steps[ended].float() * POLICY_DT
                records.policy_steps[rows] = run.steps[ended]
                records.footsteps[rows] = run.footsteps[ended]
                records.colliding_footsteps[rows] = run.colliding[ended]
                records.harm[rows] = run.harm[ended]
                records.leg_contact_steps[rows] = run.leg_steps[ended]
                if progress is not None:
                    progress.update(int(ended.sum()))
                free = ended.nonzero().squeeze(1)
                k = min(len(free), m - next_trial)
                trial[free[:k]] = torch.arange(next_trial, next_trial + k)
                trial[free[k:]] = -1
                next_trial += k
            td = step_mdp(td)
            reset = ended | td.get("done").reshape(n)
            if reset.any() and (trial >= 0).any():
                base.set_layout_index(torch.where(trial >= 0, layouts[trial.clamp_min(0)], base.layout_index))
                td.set("done", reset[:, None])
                td = env.maybe_reset(td)
                td.pop("_reset", None)
                counter.reset(reset)
                run.reset(reset)
    return records


def _log_state(state: TensorDictBase, trial: torch.Tensor, layouts: torch.Tensor, ended: torch.Tensor):
    out = state.clone(recurse=False)
    out.set(TRIAL_KEY, torch.where(trial >= 0, layouts[trial.clamp_min(0)], torch.full_like(trial, -1)))
    out.set("done", ended[:, None].clone())
    return out


# ------------------------------------------------------------------------------ evaluation
@dataclass
class Evaluation:
    """Results of :func:`evaluate`."""

    protocol: Protocol
    summaries: dict[str, dict[str, dict]]
    """``{policy: {density_key: summary}}`` (:func:`semloco.rl.metrics.summarize`)."""
    records: dict[str, dict[str, TrialRecords]]
    """The per-trial rows behind each summary."""


def evaluate(policies: list[EvalPolicy], protocol: Protocol = Protocol(), *, num_envs: int = 250,
             nthread: int | None = None, seed: int = 0, progress: bool = True,
             trajectory_dir: Path | None = None) -> Evaluation:
    """Evaluate ``policies`` under ``protocol``; one batched run per (policy, density).

    ``seed`` seeds the env and the transforms (which draw nothing random under this protocol's
    settings with ground-truth maps); the layouts depend on ``protocol.layout_seed`` only.
    """
    from tqdm import tqdm

    if num_envs < 1:
        raise ValueError(f"num_envs: must be >= 1, got {num_envs}")
    unique_names(policies)
    total = len(policies) * len(protocol.densities) * protocol.trials
    bar = tqdm(total=total, unit="trial", desc="evaluate", disable=not progress, dynamic_ncols=True)
    summaries: dict[str, dict[str, dict]] = {}
    records: dict[str, dict[str, TrialRecords]] = {}
    layouts = torch.arange(protocol.trials)
    for policy in policies:
        summaries[policy.name], records[policy.name] = {}, {}
        for density in protocol.densities:
            key = density_key(density)
            bar.set_postfix_str(f"{policy.name} ρ={key}")
            env = make_eval_env(policy, protocol, density, min(num_envs, protocol.trials), nthread, seed)
            recorder = None
            if trajectory_dir is not None:
                from semloco.trajlog import TrajectoryRecorder

                recorder = TrajectoryRecorder(extra_keys=(TRIAL_KEY,))
            try:
                rec = run_trials(env, policy.module, protocol, layouts, recorder=recorder, progress=bar)
            finally:
                env.close()
            records[policy.name][key] = rec
            summaries[policy.name][key] = summarize(rec, protocol.track_length)
            if recorder is not None:
                path = Path(trajectory_dir) / f"{slug(policy.name)}_rho{key}.npz"
                recorder.save(path, policy=policy.name, source=policy.source, density=float(density),
                              protocol=asdict(protocol), trials=rec.as_dict(), outcomes=list(OUTCOMES))
    bar.close()
    return Evaluation(protocol, summaries, records)


def slug(name: str) -> str:
    """A file-name-safe version of a policy name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "policy"


# ------------------------------------------------------------------------------ reporting
TABLE_METRICS = (("D", "D (m)", "{:.2f}"), ("S", "S (%)", "{:.1f}"), ("C", "C (%)", "{:.1f}"))


def format_table(summaries: dict[str, dict[str, dict]], densities: tuple[float, ...]) -> str:
    """The paper's layout: rows = policies, column groups = densities, each D / S / C."""
    name_w = max([len("Policy")] + [len(p) for p in summaries])
    cell_w = 8
    group_w = cell_w * len(TABLE_METRICS)
    line1 = " " * name_w + " | " + " | ".join(f"{density_key(d) + ' obstacles/m²':^{group_w}}" for d in densities)
    line2 = f"{'Policy':<{name_w}} | " + " | ".join(
        "".join(f"{label:>{cell_w}}" for _, label, _ in TABLE_METRICS) for _ in densities)
    rows = [line1, line2, "-" * len(line2)]
    for name, per_density in summaries.items():
        cells = []
        for d in densities:
            s = per_density.get(density_key(d), {})
            cells.append("".join(f"{_fmt(s.get(k), fmt):>{cell_w}}" for k, _, fmt in TABLE_METRICS))
        rows.append(f"{name:<{name_w}} | " + " | ".join(cells))
    return "\n".join(rows)


def _fmt(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return fmt.format(value)


def _json_ready(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    return obj


CSV_COLUMNS = ("D", "S", "C", "C_weighted", "leg_contact", "trunk_contact")
VERSIONS_KEY = "versions"
"""Entry of ``protocol.json`` holding :func:`semloco.versions.package_versions` of the run (a merge
of runs on one stack keeps it once, of runs on several stacks keeps each folder's)."""


def write_results(result: Evaluation, out: Path) -> dict[str, Path]:
    """``results.json``, ``results.csv``, ``trials.csv``, ``protocol.json`` and ``results.png``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in ("results.json", "results.csv", "trials.csv", "protocol.json",
                                           "results.png")}
    paths["results.json"].write_text(json.dumps(_json_ready(result.summaries), indent=1))
    protocol = {**_json_ready(asdict(result.protocol)), VERSIONS_KEY: package_versions()}
    paths["protocol.json"].write_text(json.dumps(protocol, indent=1))
    _write_summary_csv(result.summaries, paths["results.csv"])
    with open(paths["trials.csv"], "w", newline="") as f:
        w = csv.writer(f)
        fields_ = list(TrialRecords.empty(0).as_dict())
        w.writerow(["policy", "density"] + fields_)
        for name, per_density in result.records.items():
            for key, rec in per_density.items():
                cols = rec.as_dict()
                for i in range(len(rec)):
                    vals = [cols[c][i] for c in fields_]
                    vals[fields_.index("outcome")] = OUTCOMES[vals[fields_.index("outcome")]]
                    w.writerow([name, key] + [_csv(v) for v in vals])
    plot_results(result.summaries, result.protocol.densities, paths["results.png"])
    return paths


def _write_summary_csv(summaries: dict[str, dict[str, dict]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        header = ["policy", "density"]
        for c in CSV_COLUMNS:
            header += [c, f"{c}_low", f"{c}_high"]
        header += ["trials", "footsteps", "colliding_footsteps", "mean_duration_s"]
        header += [f"outcome_{o}" for o in OUTCOMES]
        w.writerow(header)
        for name, per_density in summaries.items():
            for key, s in per_density.items():
                row = [name, key]
                for c in CSV_COLUMNS:
                    row += [_csv(s[c]), _csv(s[f"{c}_ci"][0]), _csv(s[f"{c}_ci"][1])]
                row += [s["trials"], s["footsteps"], s["colliding_footsteps"], _csv(s["mean_duration_s"])]
                row += [_csv(s["outcomes"][o]) for o in OUTCOMES]
                w.writerow(row)


def merge_results(dirs: list[Path], out: Path, renames: list[dict[str, str]] | None = None
                  ) -> dict[str, dict[str, dict]]:
    """Combine the outputs of several evaluations run under the same protocol into ``out``.

    Each of ``dirs`` holds what :func:`write_results` wrote; ``renames[i]`` maps policy names of
    ``dirs[i]`` to new ones (two checkpoints both evaluated as ``ours``). Trials are deterministic
    per (policy, layout), so policies evaluated in separate runs compare as if run together, and a
    policy found in several folders with identical results (a baseline evaluated each time) is
    kept once. Raises ``ValueError`` when the protocols differ (naming the fields) or one name
    carries different results. Writes ``results.json``, ``results.csv``, ``trials.csv``,
    ``protocol.json`` and ``results.png``.
    """
    dirs = [Path(d) for d in dirs]
    renames = renames if renames is not None else [{} for _ in dirs]
    if len(dirs) < 2:
        raise ValueError("merge: give at least two evaluation folders")
    if len(renames) != len(dirs):
        raise ValueError(f"merge: {len(renames)} renames for {len(dirs)} folders")
    protocol, summaries, trial_rows, trial_header = None, {}, [], None
    versions: dict[str, dict] = {}
    for d, rename in zip(dirs, renames):
        for name in ("results.json", "protocol.json", "trials.csv"):
            if not (d / name).is_file():
                raise ValueError(f"merge: {d} has no {name} (not an evaluation folder?)")
        this = json.loads((d / "protocol.json").read_text())
        # the package versions are a record, not part of the protocol
        versions[str(d)] = this.pop(VERSIONS_KEY, None)
        if protocol is None:
            protocol = this
        elif this != protocol:
            diff = sorted(k for k in set(this) | set(protocol) if this.get(k) != protocol.get(k))
            raise ValueError(f"merge: {d} was evaluated under another protocol (fields differ: {diff})")
        found = json.loads((d / "results.json").read_text())
        unknown = sorted(set(rename) - set(found))
        if unknown:
            raise ValueError(f"merge: {d} has no policy {unknown[0]!r} to rename (it has {sorted(found)})")
        kept = set()
        for policy, per_density in found.items():
            name = rename.get(policy, policy)
            if name in summaries:
                if summaries[name] != per_density:
                    raise ValueError(f"merge: policy {name!r} has different results in two folders; "
                                     f"rename one (DIR:{policy}=NEW)")
                continue
            summaries[name] = per_density
            kept.add(policy)
        with open(d / "trials.csv", newline="") as f:
            rows = list(csv.reader(f))
        trial_header = trial_header or rows[0]
        trial_rows += [[rename.get(r[0], r[0])] + r[1:] for r in rows[1:] if r[0] in kept]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(summaries, indent=1))
    distinct = {json.dumps(v, sort_keys=True) for v in versions.values()}
    protocol[VERSIONS_KEY] = next(iter(versions.values())) if len(distinct) == 1 else versions
    (out / "protocol.json").write_text(json.dumps(protocol, indent=1))
    _write_summary_csv(summaries, out / "results.csv")
    with open(out / "trials.csv", "w", newline="") as f:
        csv.writer(f).writerows([trial_header] + trial_rows)
    plot_results(summaries, tuple(protocol["densities"]), out / "results.png")
    return summaries


def parse_merge_spec(spec: str) -> tuple[Path, dict[str, str]]:
    """``"DIR"`` or ``"DIR:OLD=NEW[,OLD=NEW...]"`` → (folder, renames)."""
    folder, sep, rest = spec.partition(":")
    renames = {}
    if sep:
        for item in rest.split(","):
            old, eq, new = item.partition("=")
            if not eq or not old or not new:
                raise ValueError(f"merge: {spec!r}: a rename is OLD=NEW, got {item!r}")
            renames[old] = new
    return Path(folder), renames


def _csv(v):
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v


def plot_results(summaries: dict[str, dict[str, dict]], densities: tuple[float, ...], path: Path) -> None:
    """Grouped bars of D, S and C per density, one bar per policy, 95 % intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(summaries)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
    x = np.arange(len(densities))
    width = 0.8 / max(1, len(names))
    for ax, (metric, label, _) in zip(axes, TABLE_METRICS):
        for j, name in enumerate(names):
            vals, lo, hi = [], [], []
            for d in densities:
                s = summaries[name][density_key(d)]
                v = s[metric]
                ok = v is not None and math.isfinite(v)
                vals.append(v if ok else 0.0)
                lo.append(max(0.0, v - s[f"{metric}_ci"][0]) if ok else 0.0)
                hi.append(max(0.0, s[f"{metric}_ci"][1] - v) if ok else 0.0)
            pos = x + (j - (len(names) - 1) / 2) * width
            ax.bar(pos, vals, width, yerr=[lo, hi], capsize=2, label=name)
            for xp, d in zip(pos, densities):
                v = summaries[name][density_key(d)][metric]
                if v is None or not math.isfinite(v):
                    ax.text(xp, 0, "n/a", ha="center", va="bottom", fontsize=7)
        if metric != "D":
            ax.set_ylim(0, 105 if metric == "S" else None)
        ax.set_xticks(x, [density_key(d) for d in densities])
        ax.set_xlabel("obstacles / m²")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Track benchmark (95 % intervals)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------------------------------------ video
def render_video(policy: EvalPolicy, protocol: Protocol, density: float, layout_index: int, path: Path, *,
                 nthread: int | None = None, seed: int = 0, fps: int = 25, width: int = 640,
                 height: int = 360) -> TrialRecords:
    """Render trial ``layout_index`` of ``density`` to ``path`` (mp4); returns its record.

    The trial is run again alone; it is the same trial as in the batched evaluation (a trial
    depends only on its layout and the policy)."""
    from semloco.rl.video import TrialVideo

    env = make_eval_env(policy, protocol, density, 1, nthread, seed)
    try:
        video = TrialVideo(env, path, fps=fps, width=width, height=height,
                           title=f"{policy.name}  rho {density_key(density)}/m^2  layout {layout_index}",
                           track_length=protocol.track_length, track_width=protocol.track_width)
        try:
            rec = run_trials(env, policy.module, protocol, [layout_index], on_step=video)
        finally:
            video.close()
    finally:
        env.close()
    return rec


# ------------------------------------------------------------------------------ CLI
def main(argv=None) -> Evaluation | None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", "--checkpoint", dest="policies", action="append", default=[], metavar="SPEC",
                   help="stand, blind-walk, a checkpoint path or NAME=PATH (repeat for several)")
    p.add_argument("--densities", type=float, nargs="+", default=list(PAPER_DENSITIES), metavar="RHO")
    p.add_argument("--trials", type=int, default=500, help="trials per density (default 500)")
    p.add_argument("--out", type=Path, default=Path("runs/eval"))
    p.add_argument("--num-envs", type=int, default=250, help="envs run at once (default 250)")
    p.add_argument("--nthread", type=int, default=None, help="MuJoCo rollout threads (default: all cores)")
    p.add_argument("--seed", type=int, default=0, help="layout family and env seed (default 0)")
    p.add_argument("--time-limit", type=float, default=Protocol.time_limit_s, help="seconds per trial")
    p.add_argument("--speed", type=float, default=Protocol.forward_speed, help="forward command (m/s)")
    p.add_argument("--heading-gain", type=float, default=Protocol.heading_gain,
                   help="heading-hold gain (1/s); 0 commands no yaw rate")
    p.add_argument("--lateral-gain", type=float, default=Protocol.lateral_gain,
                   help="centre-line hold gain (1/s); 0 commands no lateral velocity")
    p.add_argument("--obstacle-mode", choices=("rigid", "virtual"), default="rigid")
    p.add_argument("--video", type=Path, default=None, metavar="FILE.mp4",
                   help="render one trial per policy (FILE_<policy>.mp4 when several policies)")
    p.add_argument("--video-density", type=float, default=None, help="density of the video (default: the first)")
    p.add_argument("--video-trial", type=int, default=0, help="layout index of the video trial")
    p.add_argument("--log-trajectories", action="store_true", help="write trajectory logs into OUT/trajectories/")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--merge", nargs="+", default=None, metavar="DIR[:OLD=NEW]",
                   help="combine earlier evaluations' folders (same protocol) into --out, renaming "
                        "policies where given; runs nothing")
    a = p.parse_args(argv)
    if a.merge is not None:
        if a.policies:
            p.error("--merge combines finished evaluations; give no --policy with it")
        try:
            specs = [parse_merge_spec(spec) for spec in a.merge]
            summaries = merge_results([d for d, _ in specs], a.out, [r for _, r in specs])
        except ValueError as e:
            p.error(str(e))
        densities = tuple(json.loads((a.out / "protocol.json").read_text())["densities"])
        print(format_table(summaries, densities))
        print(f"\nmerged into {a.out}/")
        return None
    if not a.policies:
        p.error("give at least one --policy (stand, blind-walk, or a checkpoint path)")
    try:
        protocol = Protocol(densities=tuple(a.densities), trials=a.trials, forward_speed=a.speed,
                            time_limit_s=a.time_limit, obstacle_mode=a.obstacle_mode, layout_seed=a.seed,
                            heading_gain=a.heading_gain, lateral_gain=a.lateral_gain)
        policies = [load_policy(s) for s in a.policies]
        unique_names(policies)
    except ValueError as e:
        p.error(str(e))
    if a.video is not None and a.video.suffix != ".mp4":
        p.error(f"--video: {str(a.video)!r} must end in .mp4")
    result = evaluate(policies, protocol, num_envs=a.num_envs, nthread=a.nthread, seed=a.seed,
                      progress=not a.no_progress,
                      trajectory_dir=a.out / "trajectories" if a.log_trajectories else None)
    paths = write_results(result, a.out)
    print()
    print(format_table(result.summaries, protocol.densities))
    print(f"\nresults in {a.out}/ ({', '.join(sorted(p_.name for p_ in paths.values()))})")
    if a.video is not None:
        density = protocol.densities[0] if a.video_density is None else a.video_density
        for policy in policies:
            path = a.video if len(policies) == 1 else a.video.with_name(f"{a.video.stem}_{slug(policy.name)}.mp4")
            render_video(policy, protocol, density, a.video_trial, path, nthread=a.nthread, seed=a.seed)
            print(f"video: {path}")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
