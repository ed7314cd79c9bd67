"""Can the core that idles during synchronous collection do useful work? Five probes: one checks
that CPU time counts work, three put work beside the collection, one times the map CNN as im2col.

    python benchmarks/idle_core.py            # N = 256, cpu preset, 1 torch thread

During a synchronous iteration MuJoCo's rollout uses both cores, but the transforms, the env's own
step and the policy run on one, with the other idle. Measured here, each against its baseline in
the same run:

0. *CPU time counts work*: the bare env's process CPU time and wall clock per step with MuJoCo on
   one thread and on two. If the pool's threads spun while waiting, two would cost far more CPU
   than one (``benchmarks/train_throughput.py``'s work bound relies on this).
1. *Two env halves in two threads*: two task envs of N/2 stepped side by side, one in a second
   Python thread (MuJoCo on one thread each, then on two), against one env of N with MuJoCo on two
   threads. MuJoCo's rollout and torch's kernels release the GIL; the transforms' Python does not.
2. *The critic's values during collection*: the collector's policy call also submits the critic's
   pass over that step's states to a second thread, so GAE would need none of its own. Prints the
   collection time with and without it (alternating batches), the GAE time it would save, and
   checks that the values are those GAE computes (``torch.equal``).
3. *The map CNN as unfold + matmul* (im2col), forward and forward + backward of one minibatch of
   1 536, against the encoder's strided convolutions (``MapEncoder``), thread CPU time.
4. *The update rearranged without lag*: the collector needs only the actor, so the critic's update
   of one batch could run beside the collection of the next, leaving the actor's update alone
   between two collections, perhaps split into two threads of half a minibatch each. Times, on
   the same real minibatches (epochs × minibatches of them) and alternating: collection alone and
   with the critic's update beside it; the trainer's update as it is (critic beside actor), the
   actor's alone and the actor's split in two (each with the trainer's grad clip and Adam step).
   It prints collection + update for each arrangement (GAE, the normalisers and the bookkeeping,
   the same in all, are left out); the trainer does not run the rearranged one (its grad clip and
   Adam step are joint over actor and critic).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import torch
import torch.nn.functional as F
from _common import LEARNER_CRITIC, machine, step_open_loop
from train_throughput import _time

from semloco.envs import Go2Env
from semloco.geometry import MAP_SHAPE
from semloco.rl.config import apply_overrides, preset
from semloco.rl.networks import MapEncoder, NetworkConfig
from semloco.rl.ppo import PPOTrainer
from semloco.rl.task import make_env


def bare_cpu(task, steps: int) -> None:
    n = task.env.num_envs
    print(f"\n0. bare env, ms per step of {n} envs")
    print(f"{'MuJoCo threads':<48} {'CPU':>7} {'wall':>7}")
    for nthread in (1, 2):
        env = Go2Env(replace(task.env, nthread=nthread))
        td = step_open_loop(env, env.reset(), n, 10)
        cpu, wall = time.process_time(), time.perf_counter()
        step_open_loop(env, td, n, steps, 10)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        env.close()
        print(f"{nthread:<48} {1e3 * cpu / steps:>7.2f} {1e3 * wall / steps:>7.2f}")


def env_halves(task, steps: int) -> None:
    n = task.env.num_envs

    def make(num, nthread, offset=0):
        return make_env(replace(task, seed=task.seed + offset,
                                env=replace(task.env, num_envs=num, nthread=nthread, seed=task.env.seed + offset)))

    env = make(n, 2)
    td = step_open_loop(env, env.reset(), n, 10)
    t = time.perf_counter()
    step_open_loop(env, td, n, steps, 10)
    one = (time.perf_counter() - t) / steps
    env.close()
    print(f"\n1. env halves in two threads (ms per step of all {n} envs, wall clock)")
    print(f"{'one env of ' + str(n) + ', MuJoCo on 2 threads':<48} {1e3 * one:>7.2f}   1.00×")
    half = n // 2
    for nthread in (1, 2):
        envs = [make(half, nthread, offset) for offset in (0, 1000)]
        tds = [step_open_loop(e, e.reset(), half, 10) for e in envs]
        pool = ThreadPoolExecutor(1, initializer=torch.set_num_threads, initargs=(1,))

        def step_second(i):
            tds[1] = step_open_loop(envs[1], tds[1], half, 1, i)

        t = time.perf_counter()
        for i in range(10, 10 + steps):
            other = pool.submit(step_second, i)
            tds[0] = step_open_loop(envs[0], tds[0], half, 1, i)
            other.result()
        two = (time.perf_counter() - t) / steps
        pool.shutdown()
        for e in envs:
            e.close()
        label = f"two envs of {half} in two threads, MuJoCo on {nthread}"
        print(f"{label:<48} {1e3 * two:>7.2f}   {one / two:.2f}× the speed")


def values_during_collection(task, cfg, batches: int) -> None:
    trainer = PPOTrainer(task, cfg.ppo, cfg.networks)
    adv = trainer.gae
    keys = list(adv.value_module.in_keys) + list(getattr(adv.value_module, "optional_keys", []))
    pool = ThreadPoolExecutor(1, initializer=torch.set_num_threads, initargs=(1,))
    policy = trainer.collector._wrapped_policy
    pending, active = [], {"on": False}

    def policy_and_values(td):
        if active["on"]:
            pending.append(pool.submit(adv._values, td.select(*keys, strict=False).clone()))
        return policy(td)

    trainer.collector._wrapped_policy = policy_and_values
    for _ in range(2):
        trainer.iteration()
    rows = {False: [], True: []}
    equal = True
    for b in range(2 * batches):
        on = b % 2 == 1
        active["on"] = on
        pending.clear()
        t = time.perf_counter()
        data = next(trainer._iterator)
        collect = time.perf_counter() - t
        t = time.perf_counter()
        values = torch.stack([f.result() for f in pending], 1) if on else None
        wait = time.perf_counter() - t
        d = data.copy()
        t = time.perf_counter()
        trainer._advantage(d)
        gae = time.perf_counter() - t
        if on:
            equal &= torch.equal(values, d["state_value"])
        rows[on].append((collect + wait, gae))
    trainer.close()
    pool.shutdown()
    base = statistics.median(r[0] for r in rows[False])
    with_values = statistics.median(r[0] for r in rows[True])
    gae = statistics.median(r[1] for r in rows[False])
    print(f"\n2. critic values during collection (s per batch of {task.env.num_envs * cfg.ppo.steps_per_env} "
          f"steps, wall clock, median of {batches} each, alternating)")
    print(f"{'collection':<48} {base:>7.3f}")
    print(f"{'collection with the values beside it':<48} {with_values:>7.3f}   {with_values - base:+.3f}")
    print(f"{'GAE it would save (two threads)':<48} {gae:>7.3f}")
    print(f"values equal to GAE's: {equal}")


def _unfold_conv(x, weight, bias):
    n, c, h, w = x.shape
    o = weight.shape[0]
    cols = F.unfold(x, 3, padding=1, stride=2)  # [n, 9c, L]
    return (weight.view(o, -1) @ cols + bias.view(1, o, 1)).view(n, o, (h + 1) // 2, (w + 1) // 2)


def _ms(fn) -> float:
    return 1e3 * _time(fn, 20)  # thread CPU ms per call, median of 20 after a warm-up call


def unfold_cnn() -> None:
    print(f"\n3. map CNN on a minibatch of 1536 maps of 2 × {MAP_SHAPE[0]} × {MAP_SHAPE[1]} (thread CPU ms)")
    print(f"{'channels':<12} {'encoder fwd':>12} {'encoder f+b':>12} {'unfold fwd':>12} {'unfold f+b':>12}")
    maps = torch.randn(1536, 2, *MAP_SHAPE)
    for channels, features in (((4, 8), 16), ((8, 16), 64)):
        enc = MapEncoder(channels, features)
        convs = [m for m in enc.modules() if isinstance(m, torch.nn.Conv2d)]
        linear = next(m for m in enc.modules() if isinstance(m, torch.nn.Linear))

        def unfolded(x):
            for conv in convs:
                x = F.elu(_unfold_conv(x, conv.weight, conv.bias))
            return F.elu(linear(x.flatten(1)))

        def fb(f):
            def run():
                enc.zero_grad(set_to_none=True)
                f(maps).sum().backward()
            return run

        if not torch.allclose(enc(maps), unfolded(maps), atol=1e-5):
            raise SystemExit("the unfold encoder does not compute the encoder's function")
        print(f"{str(channels):<12} {_ms(lambda: enc(maps)):>12.2f} {_ms(fb(enc)):>12.2f} "
              f"{_ms(lambda: unfolded(maps)):>12.2f} {_ms(fb(unfolded)):>12.2f}")


def _loss_batch(trainer: PPOTrainer):
    """One real batch with its advantages, flat and with the loss's keys (what ``_update`` receives)."""
    data = next(trainer._iterator).clone()  # the collector's own buffer: the next batch overwrites it
    data["next", "reward"] = data["next", "reward"] * trainer.ppo.reward_scale
    trainer._advantage(data)
    return data.reshape(-1).select(*trainer._loss_keys, strict=False)


def lag_free_update(task, cfg, batches: int) -> None:
    trainer = PPOTrainer(task, cfg.ppo, cfg.networks)
    if not trainer._critic_beside:
        raise SystemExit("probe 4 needs the critic beside the actor (a critic with its own map encoder, 1 thread)")
    for _ in range(2):
        trainer.iteration()
    flat = _loss_batch(trainer)
    mb = flat.shape[0] // cfg.ppo.minibatches
    order = [torch.randperm(flat.shape[0], generator=torch.Generator().manual_seed(e)) for e in range(cfg.ppo.epochs)]

    def minibatches():  # as the trainer's update copies them: index_select of whole rows
        slots = [(perm, k) for perm in order for k in range(cfg.ppo.minibatches)][:cfg.ppo.update_steps]
        for perm, k in slots:
            idx = perm[k * mb:(k + 1) * mb]
            yield flat.apply(lambda x, i=idx: x.index_select(0, i), batch_size=[mb])

    second_loss = trainer._make_loss(critic=False)  # the actor's loss keeps v̂ between calls: one per thread
    actor_params = [p for p in trainer.policy.parameters() if p.requires_grad]
    critic_params = list(trainer.value.parameters())
    # Learning rates of 0: the timings must not move the networks the next batches are collected with.
    actor_opt = torch.optim.Adam(actor_params, lr=0.0, fused=True)
    critic_opt = torch.optim.Adam(critic_params, lr=0.0, fused=True)
    pool = ThreadPoolExecutor(1, initializer=torch.set_num_threads, initargs=(1,))

    def actor_loss(batch, loss):
        out = loss(batch)
        return out["loss_objective"] + out["loss_entropy"] + out["loss_estimator"]

    def step(optimizer, params):  # as the trainer's: clip by the norm, then Adam
        torch.nn.utils.clip_grad_norm_(params, cfg.ppo.max_grad_norm, foreach=True)
        optimizer.step()

    def critic_update():
        for batch in minibatches():
            critic_opt.zero_grad(set_to_none=True)
            trainer._critic_step(batch.clone(False))
            step(critic_opt, critic_params)

    def actor_update():
        for batch in minibatches():
            actor_opt.zero_grad(set_to_none=True)
            actor_loss(batch, trainer._actor_loss).backward()
            step(actor_opt, actor_params)

    def half_gradients(batch, loss):
        return torch.autograd.grad(actor_loss(batch, loss), actor_params, allow_unused=True)

    def actor_update_split():
        # Each half's loss is its own mean (the advantage standardised per half: a timing, not the
        # trainer's loss); the gradient is the mean of the two halves'.
        for batch in minibatches():
            half = batch.shape[0] // 2
            first = pool.submit(half_gradients, batch[:half], second_loss)
            rest = half_gradients(batch[half:], trainer._actor_loss)
            for p, a, b in zip(actor_params, first.result(), rest):
                p.grad = None if a is None else 0.5 * (a + b)
            step(actor_opt, actor_params)

    def timed(fn):
        t = time.perf_counter()
        fn()
        return time.perf_counter() - t

    def trainer_update() -> float:
        """The trainer's own update, timed; the networks and the optimiser are put back after it."""
        nets = [(m, {k: v.clone() for k, v in m.state_dict().items()}) for m in (trainer.policy, trainer.value)]
        optimizer = copy.deepcopy(trainer.optimizer.state_dict())
        learning_rate, generator = trainer.learning_rate, trainer.generator.get_state()
        try:
            return timed(lambda: trainer._update(flat))
        finally:
            for module, state in nets:
                module.load_state_dict(state)
            trainer.optimizer.load_state_dict(optimizer)
            trainer.learning_rate = learning_rate
            trainer.generator.set_state(generator)

    def collect_with_critic():
        critic = pool.submit(critic_update)
        next(trainer._iterator)
        critic.result()

    parts = {"collection": lambda: timed(lambda: next(trainer._iterator)),
             "collection + the critic's update beside it": lambda: timed(collect_with_critic),
             "update as the trainer runs it (critic beside actor)": trainer_update,
             "the actor's update alone, one thread": lambda: timed(actor_update),
             "the actor's update in two threads": lambda: timed(actor_update_split)}
    wall = {k: [] for k in parts}
    for _ in range(batches):
        for name, fn in parts.items():
            wall[name].append(fn())
    trainer.close()
    pool.shutdown()
    med = {k: statistics.median(v) for k, v in wall.items()}
    steps = task.env.num_envs * cfg.ppo.steps_per_env
    print(f"\n4. the update rearranged without lag (s per batch of {steps} steps, wall clock, median of {batches}, "
          f"alternating; {cfg.ppo.schedule()})")
    for name, v in med.items():
        print(f"{name:<56} {v:>7.3f}")
    now = med["collection"] + med["update as the trainer runs it (critic beside actor)"]
    for label, actor in (("one thread", "the actor's update alone, one thread"),
                         ("two threads", "the actor's update in two threads")):
        later = med["collection + the critic's update beside it"] + med[actor]
        print(f"{'collection + update rearranged, actor in ' + label:<56} {later:>7.3f}   {now / later:.2f}× "
              f"the trainer's {now:.3f}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--steps", type=int, default=40, help="env steps per timing (probes 0 and 1)")
    p.add_argument("--batches", type=int, default=10, help="batches per mode (probes 2 and 4)")
    p.add_argument("--probes", default="01234", help="which probes to run, e.g. 2 or 013")
    p.add_argument("--networks", choices=("preset", "paper"), default="preset",
                   help="the preset's network sizes or the paper's (as benchmarks/train_throughput.py)")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    a = p.parse_args()
    if a.steps < 1 or a.batches < 1:
        raise SystemExit("--steps and --batches must be >= 1")
    if not a.probes or set(a.probes) - set("01234"):
        raise SystemExit(f"--probes: digits 0-4, got {a.probes!r}")
    torch.set_num_threads(1)
    cfg = apply_overrides(preset(a.preset), [LEARNER_CRITIC] + a.overrides)  # the trainer these probes ran beside
    if a.networks == "paper":
        cfg = replace(cfg, networks=NetworkConfig())
    task = cfg.stage_task(0)
    print(f"machine: {machine()}; preset {a.preset}, N = {task.env.num_envs}, networks {a.networks}")
    probes = {"0": lambda: bare_cpu(task, a.steps), "1": lambda: env_halves(task, a.steps),
              "2": lambda: values_during_collection(task, cfg, a.batches), "3": unfold_cnn,
              "4": lambda: lag_free_update(task, cfg, a.batches)}
    for key in sorted(set(a.probes)):
        probes[key]()


if __name__ == "__main__":
    main()
