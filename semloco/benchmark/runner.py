"""The batched trial runner: every (policy, density) of a protocol on N envs at once.

:func:`run_trials` runs a list of layouts on one env, an env taking the next trial as soon as its
own ends; :func:`evaluate` runs every policy and density of a :class:`~semloco.benchmark.protocol.Protocol`
and summarises them (:mod:`semloco.benchmark.metrics`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from semloco import keys
from semloco.benchmark.metrics import (
    OUTCOMES,
    SUCCESS,
    FootstepCounter,
    TrialRecords,
    classify_outcome,
    summarize,
    support_contact,
    touched_cost,
    track_distance,
)
from semloco.benchmark.policies import EvalPolicy, unique_names
from semloco.benchmark.protocol import Protocol, density_key, make_eval_env
from semloco.robot import POLICY_DT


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
    rigid = base.config.physical_obstacles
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
                harm = base.scene_harm()
                records.displaced[rows] = harm["displaced"][ended]
                records.displacement[rows] = harm["displacement"][ended]
                records.displaced_fragility[rows] = harm["displaced_fragility"][ended]
                records.tipped[rows] = harm["tipped"][ended]
                records.static_contact_steps[rows] = base.static_contact_steps[ended]
                records.physics_failures[rows] = base.physics_failures[ended]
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
    """``{policy: {density_key: summary}}`` (:func:`semloco.benchmark.metrics.summarize`)."""
    records: dict[str, dict[str, TrialRecords]]
    """The per-trial rows behind each summary."""


def evaluate(policies: list[EvalPolicy], protocol: Protocol = Protocol(), *, num_envs: int = 250,
             nthread: int | None = None, seed: int = 0, progress: bool = True,
             trajectory_dir: Path | None = None, out: Path | None = None,
             on_cell: Callable[[Evaluation], None] | None = None) -> Evaluation:
    """Evaluate ``policies`` under ``protocol``; one batched run per (policy, density).

    ``seed`` seeds the env and the transforms (which draw nothing random under this protocol's
    settings with ground-truth maps); the layouts depend on ``protocol.layout_seed`` only.

    ``out``: each finished (policy, density) cell is written to ``out/cells/`` as it completes
    (:mod:`semloco.benchmark.cells`), and cells already there from an earlier run under the same
    protocol are read instead of run (a cell whose trajectory log is asked for and missing runs
    again). ``on_cell`` is called with the evaluation so far after each cell.
    """
    from tqdm import tqdm

    from semloco.benchmark import cells

    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs: must be an int >= 1, got {num_envs!r}")
    if nthread is not None and (isinstance(nthread, bool) or not isinstance(nthread, int) or nthread < 1):
        raise ValueError(f"nthread: must be an int >= 1 (MuJoCo rollout threads) or None for all cores, "
                         f"got {nthread!r}")
    unique_names(policies)
    done = cells.check_cells(out, protocol, policies, seed) if out is not None else {}
    total = len(policies) * len(protocol.densities) * protocol.trials
    bar = tqdm(total=total, unit="trial", desc="evaluate", disable=not progress, dynamic_ncols=True)
    summaries: dict[str, dict[str, dict]] = {}
    records: dict[str, dict[str, TrialRecords]] = {}
    layouts = torch.arange(protocol.trials)
    for policy in policies:
        summaries[policy.name], records[policy.name] = {}, {}
        for density in protocol.densities:
            key = density_key(density)
            movable = protocol.obstacle_mode == "movable" and density > 0
            log_path = None if trajectory_dir is None else Path(trajectory_dir) / f"{slug(policy.name)}_rho{key}.npz"
            if (policy.name, key) in done and (log_path is None or log_path.is_file()):
                _, rec = cells.read_cell(done[(policy.name, key)])
                records[policy.name][key] = rec
                summaries[policy.name][key] = summarize(rec, protocol.track_length, movable=movable)
                bar.update(len(rec))
                continue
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
            summaries[policy.name][key] = summarize(rec, protocol.track_length, movable=movable)
            if recorder is not None:
                recorder.save(log_path, policy=policy.name, source=policy.source, density=float(density),
                              protocol=asdict(protocol), trials=rec.as_dict(), outcomes=list(OUTCOMES))
            if out is not None:
                cells.write_cell(out, policy, density, protocol, seed, min(num_envs, protocol.trials), rec)
            if on_cell is not None:
                on_cell(Evaluation(protocol, summaries, records))
    bar.close()
    return Evaluation(protocol, summaries, records)


def slug(name: str) -> str:
    """A file-name-safe version of a policy name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "policy"


