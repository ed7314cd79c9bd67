"""What the sixteenth pass cut from a training iteration, each part against its earlier form in the same run.

    python benchmarks/batch_costs.py                 # cpu preset, stage 1, N = 256, one torch thread
    python benchmarks/batch_costs.py --reps 21 --iterations 12

Four rows, all on the cpu preset's trainer (stage 1, N = 256, one torch thread, the critic's thread on):

* *the policy call*: the collector's policy (``SamplingPolicy``) on 256 envs' observations
  against the TorchRL policy it stands for (``make_actor``'s ``ProbabilisticActor``), and the actor
  network's own pass beside them. Thread CPU ms per env step, median of ``--reps`` × 10
  interleaved calls;

* *the batch's stack*: the collector's copy of a batch's 24 steps into its buffer at the end of a
  collection (``torch.stack(..., out=buffer)``), of the keys the trainer stores now
  (``PPOTrainer.stored_keys``) against every key of a step (TorchRL's collector). Thread CPU ms,
  median of ``--reps`` interleaved calls;
* *the normalisers' update*: ``PPOTrainer._update_normalizers`` now (the critic's thread estimating
  half of v̂ and updating the critic's statistics beside this thread) against both updates in
  this thread. Wall-clock ms, as the two threads run at once; interleaved, ``--reps`` each;
* *whole iterations*: two trainers of the same config, one as it is and one as it was before
  this pass (TorchRL's collector storing every key, running the ``ProbabilisticActor``; both
  normalisers' updates in the learner's thread), iterating in turn (``--iterations`` each after
  one warm-up), each from its own copy of the random state: the two give the same numbers, so
  they do the same work (checked: the same parameters at the end, or the script stops). The median
  wall clock of collection, of the update and of the whole iteration, and the median of the
  per-pair ratios.

Both forms of the first three rows give the same numbers (checked before timing, or the script stops).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from _common import LEARNER_CRITIC, interleaved_thread_ms, load_average, machine
from semloco.rl import ppo
from semloco.rl.config import apply_overrides, preset
from semloco.rl.networks import SamplingPolicy


@torch.no_grad()
def normalizers_in_one_thread(trainer: ppo.PPOTrainer, data) -> None:
    """Both normalisers' update in the calling thread (the code before this pass)."""
    a, c = trainer.actor_net, trainer.critic_net
    command, behaviour, proprio = data[ppo.ob.OBS_COMMAND], data[ppo.ob.OBS_BEHAVIOUR], data[ppo.ob.OBS_PROPRIO]
    footholds = data[ppo.ob.OBS_FOOTHOLDS] if ppo.ob.OBS_FOOTHOLDS in a.in_keys else None
    a.normalizer.update(a.vector(command, behaviour, a.estimate_velocity(proprio), proprio, footholds))
    c.normalizer.update(c.vector(command, behaviour, proprio, data[ppo.ob.CRITIC_STATE]))


def normalizer_state(trainer):
    return [b.clone() for n in (trainer.actor_net.normalizer, trainer.critic_net.normalizer) for b in n.buffers()]


def load_normalizer_state(trainer, state) -> None:
    for b, s in zip([b for n in (trainer.actor_net.normalizer, trainer.critic_net.normalizer) for b in n.buffers()],
                    state):
        b.copy_(s)


def plain_collector(self):
    """TorchRL's collector as the trainer made it before (every key stored)."""
    self.env = ppo.make_env(self.task)
    return Collector(self.env, self.policy, return_same_td=True, frames_per_batch=self.frames_per_batch,
                     total_frames=-1, policy_device=self.device, env_device="cpu", storing_device="cpu",
                     exploration_type=ppo.ExplorationType.RANDOM, auto_register_policy_transforms=False)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=15)
    p.add_argument("--iterations", type=int, default=8)
    a = p.parse_args()
    if a.reps < 1 or a.iterations < 1:
        raise SystemExit("--reps and --iterations must be >= 1")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = apply_overrides(preset("cpu"), [LEARNER_CRITIC])  # the trainer these parts belong to
    task = cfg.stage_task(0)
    print(f"machine: {machine()}; load average {load_average()}")
    ours = ppo.PPOTrainer(task, cfg.ppo, cfg.networks)
    made = ppo.PPOTrainer._make_collector
    ppo.PPOTrainer._make_collector = plain_collector
    try:
        torch.manual_seed(0)  # the same initial weights
        theirs = ppo.PPOTrainer(task, cfg.ppo, cfg.networks)
    finally:
        ppo.PPOTrainer._make_collector = made
    theirs._update_normalizers = lambda data: normalizers_in_one_thread(theirs, data)
    try:
        first_batch = torch.get_rng_state()
        every = next(theirs._iterator).clone()
        sampler, actor = ours.collector.policy, ours.actor_net
        if not isinstance(sampler, SamplingPolicy):
            raise SystemExit(f"the trainer's collector runs {type(sampler).__name__}, not a SamplingPolicy")
        obs = every[:, 0].select(*actor.in_keys).clone()
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            torch.manual_seed(1)
            new_out = sampler(obs.clone(False))
            torch.manual_seed(1)
            old_out = ours.policy(obs.clone(False))
            if not all(torch.equal(new_out[k], old_out[k]) for k in sampler.out_keys):
                raise SystemExit("the sampling policy and the TorchRL policy do not give the same numbers")
            inputs = [obs.get(k) for k in actor.in_keys]
            policy_rows = interleaved_thread_ms({
                "SamplingPolicy (now)": lambda: sampler(obs.clone(False)),
                "the TorchRL policy, ProbabilisticActor (before)": lambda: ours.policy(obs.clone(False)),
                "the actor network alone": lambda: actor.forward_with_features(*inputs),
            }, a.reps * 10)
        steps = [every[:, t].clone() for t in range(every.shape[1])]
        stored_keys = list(ours.collector._final_rollout.keys(True, True))
        stored = [s.select(*stored_keys) for s in steps]
        buffer_every, buffer_stored = every.clone(), every.select(*stored_keys).clone()
        torch.stack(stored, 1, out=buffer_stored)
        if not all(torch.equal(buffer_stored[k], every[k]) for k in stored_keys):
            raise SystemExit("the stack of the stored keys differs from those keys of every key's")
        print(f"a step's leaves: {len(list(every.keys(True, True)))} (every key), {len(stored[0].keys(True, True))} "
              f"(stored); numbers per env step: {sum(x[0, 0].numel() for x in every.values(True, True))}, "
              f"{sum(x[0, 0].numel() for x in buffer_stored.values(True, True))}")
        stack_rows = interleaved_thread_ms({
            "stack of the stored keys (now)": lambda: torch.stack(stored, 1, out=buffer_stored),
            "stack of every key (before)": lambda: torch.stack(steps, 1, out=buffer_every),
        }, a.reps)

        data = every.copy()
        start = normalizer_state(ours)
        ours._update_normalizers(data)
        now = normalizer_state(ours)
        load_normalizer_state(ours, start)
        normalizers_in_one_thread(ours, data)
        if not all(torch.equal(x, y) for x, y in zip(now, normalizer_state(ours))):
            raise SystemExit("the two normaliser updates do not give the same numbers")

        def restored(fn):
            def call():
                load_normalizer_state(ours, start)
                fn()
            return call

        norm_rows = interleaved_thread_ms({
            "normalisers, v̂ halves and the critic's in its thread (now)": restored(lambda: ours._update_normalizers(data)),
            "normalisers, all in one thread (before)": restored(lambda: normalizers_in_one_thread(ours, data)),
        }, a.reps, clock=time.perf_counter)  # wall clock: the update now works in two threads
        load_normalizer_state(ours, start)

        torch.set_rng_state(first_batch)
        next(ours._iterator)  # the batch theirs gave as ``every``
        parts = {"ours": [], "theirs": []}
        rng = {name: torch.get_rng_state() for name in parts}  # each its own stream of actions, from the same state
        for i in range(a.iterations + 1):
            for name, trainer in (("ours", ours), ("theirs", theirs)):
                torch.set_rng_state(rng[name])
                m = trainer.iteration()
                rng[name] = torch.get_rng_state()
                if i:
                    parts[name].append((m["collect_s"], m["update_s"], m["collect_s"] + m["update_s"]))
        if not all(torch.equal(x, y) for x, y in zip(ours._params, theirs._params)):
            raise SystemExit("the two trainers' parameters differ after the same iterations")
    finally:
        ours.close()
        theirs.close()

    for title, rows, unit in (("the policy call, per env step", policy_rows, "thread CPU"),
                              ("the collector's end-of-batch stack, per iteration", stack_rows, "thread CPU"),
                              ("the normalisers' update, per iteration", norm_rows, "wall clock")):
        print(f"\n{title} ({unit} ms, median of {a.reps * (10 if rows is policy_rows else 1)})")
        names = list(rows)
        print(f"  {names[0]:<62} {rows[names[0]]:8.2f} ms   now ÷ before {rows[names[0]] / rows[names[1]]:.2f}")
        for name in names[1:]:
            print(f"  {name:<62} {rows[name]:8.2f} ms")
    print(f"\nwhole iterations, this pass's trainer (now) and the one before it in turn, {a.iterations} each "
          f"(wall clock s, medians); load average {load_average()}")
    for j, part in enumerate(("collection", "update", "iteration")):
        mine, other = [x[j] for x in parts["ours"]], [x[j] for x in parts["theirs"]]
        ratio = statistics.median(x / y for x, y in zip(mine, other))
        print(f"  {part:<11} now {statistics.median(mine):.3f}  before {statistics.median(other):.3f}  "
              f"median ratio now ÷ before {ratio:.3f}")


if __name__ == "__main__":
    main()
