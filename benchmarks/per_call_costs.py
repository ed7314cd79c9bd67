"""What the fifteenth pass cut from a training iteration, each part against its earlier form in the same run.

    python benchmarks/per_call_costs.py              # cpu preset, stage 1, N = 256, one torch thread
    python benchmarks/per_call_costs.py --reps 31

Each row times a part of one env step in the form semloco has now and
in the form it had before, on the same data; thread CPU ms per call, median of ``--reps`` calls
interleaved round by round (``interleaved_thread_ms``), and their ratio. The earlier forms are
rebuilt here from public pieces, so that both run side by side:

* *policy call*: the cpu preset's TorchRL policy on 256 envs' observations, its modules writing
  their outputs directly (``TensorOutputModule``), against the same modules as plain
  ``TensorDictModule``, which pass every output through ``TensorDict.from_any`` (a pandas probe
  by ``importlib`` when pandas is not installed); the actor network's own pass beside them;
* *reward step*: ``MultiplicativeReward._step`` on a captured step, one non-finite test per group
  of terms and the terms set as one TensorDict, against a test per term and one nested set per
  term (the step's arithmetic is the same);
* *scale_maps*: the maps scaled in one copy against a stack of the two channels;
* *heading velocity*: ``heading_velocity`` reading the env's yaw against one computing it from
  the quaternion (the reward, the command and the density curriculum call it every step).

Every pair gives the same numbers: checked before timing, or the script stops.
"""

from __future__ import annotations

import argparse

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor

from _common import interleaved_thread_ms, load_average, machine, step_open_loop
from semloco import keys
from semloco.rl import transforms as rl_transforms
from semloco.rl.commands import heading_velocity
from semloco.rl.config import preset
from semloco.rl.ppo import PPOTrainer
from semloco.rl.task import make_env


def plain_policy(policy: ProbabilisticActor) -> ProbabilisticActor:
    """``policy`` (:func:`semloco.rl.networks.make_actor`) with its two ``TensorOutputModule`` s
    replaced by plain ``TensorDictModule`` s of the same modules."""
    core, scale = policy.module[0].module
    old_core = TensorDictModule(core.module, in_keys=core.in_keys, out_keys=core.out_keys,
                                method="forward_with_features")
    old_scale = TensorDictModule(scale.module, in_keys=scale.in_keys, out_keys=scale.out_keys)
    return ProbabilisticActor(TensorDictSequential(old_core, old_scale), in_keys=["loc", "scale"],
                              out_keys=["action"], distribution_class=IndependentNormal, return_log_prob=True)


def per_term_step(reward, tensordict, next_tensordict):
    """``MultiplicativeReward._step`` as it was: a non-finite test per term, one set per term."""
    n = next_tensordict.batch_size[0]
    action = tensordict.get("action").detach().float()

    def clean(values):
        out = {}
        for name, value in values.items():
            bad = ~torch.isfinite(value)
            if bad.any():
                reward.nan_counts[name] += int(bad.sum())
                value = torch.where(bad, torch.zeros_like(value), value)
            out[name] = value
        return out

    total, terms = reward._evaluate(reward.context(next_tensordict, action, reward._touchdown(next_tensordict)), n,
                                    clean)
    reward._previous_action = action.clone()
    next_tensordict.set("reward", total[:, None])
    for name, v in terms.items():
        next_tensordict.set((rl_transforms.REWARD_TERMS, name), v[:, None])
    return next_tensordict


def stacked_scale_maps(maps, config):
    elevation = maps[:, 0].clamp(0.0, config.elevation_clip) * config.elevation_scale
    return torch.stack([elevation, maps[:, 1]], 1)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=21, help="interleaved calls per row")
    a = p.parse_args()
    if a.reps < 1:
        raise SystemExit("--reps must be >= 1")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = preset("cpu")
    task = cfg.stage_task(0)
    n = task.env.num_envs
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"preset cpu, stage 1, N = {n}: thread CPU ms per call, median of {a.reps} interleaved calls")

    trainer = PPOTrainer(task, cfg.ppo, cfg.networks)
    try:
        batch = next(trainer._iterator).copy()
        policy, actor = trainer.policy, trainer.actor_net
        old_policy = plain_policy(policy)
        obs = batch[:, 0].select(*actor.in_keys).clone()
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            torch.manual_seed(1)
            new_out = policy(obs.clone(False))
            torch.manual_seed(1)
            old_out = old_policy(obs.clone(False))
            if not all(torch.equal(new_out[k], old_out[k]) for k in old_out.keys()):
                raise SystemExit("the two policies do not give the same numbers")
            parts = [obs.get(k) for k in actor.in_keys]
            policy_rows = interleaved_thread_ms({
                "policy call, modules writing directly (now)": lambda: policy(obs.clone(False)),
                "policy call, plain TensorDictModule (before)": lambda: old_policy(obs.clone(False)),
                "the actor network alone": lambda: actor.forward_with_features(*parts),
            }, a.reps)
    finally:
        trainer.close()

    env = make_env(task)
    reward = next(t for t in env.transform if isinstance(t, rl_transforms.MultiplicativeReward))
    observation = next(t for t in env.transform if isinstance(t, rl_transforms.PolicyObservation))
    captured = {}
    kept = reward._step

    def capture(tensordict, next_tensordict):
        captured.update(td=tensordict.clone(), next=next_tensordict.clone())
        return kept(tensordict, next_tensordict)

    td = step_open_loop(env, env.reset(), n, 10)
    reward._step = capture
    step_open_loop(env, td, n, 1, start=10)
    reward._step = kept
    env.close()
    state = {"previous": reward._previous_action.clone(), "air": reward._air_steps.clone()}

    def restored(fn):
        def call():
            reward._previous_action, reward._air_steps = state["previous"].clone(), state["air"].clone()
            return fn(captured["td"], captured["next"].clone(False))
        return call

    new_step, old_step = restored(reward._step)(), restored(lambda t, nt: per_term_step(reward, t, nt))()
    if not all(torch.equal(new_step.get(k), old_step.get(k)) for k in ("reward",)) or not all(
            torch.equal(new_step[rl_transforms.REWARD_TERMS, k], old_step[rl_transforms.REWARD_TERMS, k])
            for k in reward.term_names):
        raise SystemExit("the two reward steps do not give the same numbers")
    nxt = captured["next"]
    maps = nxt.get(keys.MAPS)
    if not torch.equal(rl_transforms.scale_maps(maps, observation.config), stacked_scale_maps(maps, observation.config)):
        raise SystemExit("the two map scalings differ")
    without_pose = nxt.exclude(keys.BASE_POSE)
    if not all(torch.equal(x, y) for x, y in zip(heading_velocity(nxt), heading_velocity(without_pose))):
        raise SystemExit("heading_velocity differs with and without the env's yaw")
    step_rows = interleaved_thread_ms({
        "reward step, a test per group (now)": restored(reward._step),
        "reward step, a test per term (before)": restored(lambda t, nt: per_term_step(reward, t, nt)),
        "scale_maps, one copy (now)": lambda: rl_transforms.scale_maps(maps, observation.config),
        "scale_maps, a stack (before)": lambda: stacked_scale_maps(maps, observation.config),
        "heading velocity, the env's yaw (now)": lambda: heading_velocity(nxt),
        "heading velocity, yaw from the quaternion (before)": lambda: heading_velocity(without_pose),
    }, a.reps * 5)

    for title, rows in (("the policy, per env step (256 envs)", policy_rows),
                        ("the transforms' parts, per env step (256 envs)", step_rows)):
        print(f"\n{title}")
        names = list(rows)
        for i, name in enumerate(names):
            ratio = ""
            if name.endswith("(now)") and i + 1 < len(names) and names[i + 1].endswith("(before)"):
                ratio = f"   now ÷ before {rows[name] / rows[names[i + 1]]:.2f}"
            print(f"  {name:<52} {rows[name]:8.3f} ms{ratio}")


if __name__ == "__main__":
    main()
