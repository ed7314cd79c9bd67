"""Training throughput: collected policy-steps/s and PPO update time, beside the bare env.

    python benchmarks/train_throughput.py                     # N = 256, cpu preset, its 1 torch thread
    python benchmarks/train_throughput.py --networks paper    # the paper's network sizes
    python benchmarks/train_throughput.py --profile           # per-part timings, before / after issue 13
    python benchmarks/train_throughput.py --collectors 1      # in-process vs collector processes, sync vs async
    python benchmarks/train_throughput.py --plot out.png      # also a figure: an iteration's seconds by layer

Prints, measured in this run on the same machine:

* bare ``Go2Env`` steps/s (zero-action stepping of the same env config, no transforms);
* the full task env (all transforms) stepped by hand with a zero policy;
* the TorchRL collector with the real policy network (what training collects);
* training: collect + PPO update (epochs × minibatches) of each batch, and its seconds by layer as
  timed inside the training iterations (base env, transforms, policy, collector, update);

and the ratios of each to the bare env, so the cost of every layer shows. The bare env is also
timed in a block of ``--steps`` steps after every training iteration, so that each iteration has its
own ratio against the bare env just before and after it (the *interleaved* line: less moved by the
VM's drift within a run than the ratio of the medians to the before and after timings). Last, the *work bound*:
the process CPU seconds of a training iteration (all its threads, MuJoCo's included) spread over
the machine's cores without a gap: an estimate of the training rate that no schedule of this work
(threads, processes, asynchronous collection) could beat on this machine. Another schedule does a
little more or less work, and the machine's speed moves within a run, so it is not a strict bound.
Then the *lag-free bound*: collection and update one after the other (every batch from the policy
the last update left, as the presets train), with the task env's transforms made free: the bare
env's seconds for a batch (its own step and observation), plus the policy's and the collector's
seconds as timed inside the training iterations, plus the update as the trainer runs it.

``--profile`` runs the trainer as it was before issue 13 (:class:`LegacyTrainer`, kept here as the
baseline) and the current one alternately, iteration by iteration, on envs of the same config, and
prints the seconds of each part of an iteration (collect: env steps, policy, collector; GAE; the
update's minibatch copies, loss forward, backward, optimiser; normalisers), then each network's
forward and forward + backward on one minibatch of real data, old and new code side by side.

``--collectors W`` compares the in-process collector with ``W`` collector processes, synchronous
(TorchRL's ``MultiSyncCollector``, for W > 1) and asynchronous (``MultiAsyncCollector``: collection
of the next batch runs while the learner updates), in the order in-process, sync, async, in-process.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import replace

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from _common import load_average, machine, stepping_action, time_forward, time_method
from semloco.envs import Go2Env
from semloco.geometry import MAP_SHAPE
from semloco.rl import observation as ob
from semloco.rl.config import apply_overrides, preset
from semloco.rl.networks import (ACTOR_IN_KEYS, CRITIC_IN_KEYS, Actor, Critic, LinearMapEncoder, NetworkConfig,
                                  make_actor)
from semloco.rl.ppo import PPOTrainer, Stopwatch, _unique
from semloco.rl.task import make_env


def rate(fn, steps: int, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    return n * steps / (time.perf_counter() - t)


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2] if xs else float("nan")


# ---------------------------------------------------------------------- the trainer before issue 13
def _legacy_encode(encoder, maps):
    if isinstance(encoder, LinearMapEncoder):  # no convolutions: nothing older to run
        return encoder(maps)
    batch = maps.shape[:-3]
    return encoder.head(encoder.conv(maps.reshape(-1, 2, *MAP_SHAPE))).reshape(*batch, -1)


class _LegacyActor(nn.Module):
    """The actor's forward before issue 13: O_t assembled with its maps, the maps sliced back out of
    it, v̂ computed and detached (the loss ran the estimator again), PyTorch's own conv backward."""

    def __init__(self, actor: Actor):
        super().__init__()
        self.actor = actor
        self.in_keys = list(ACTOR_IN_KEYS)  # the paper's inputs (the profile runs without footholds)

    def forward(self, command, behaviour, proprio, maps):
        a = self.actor
        obs = a.observation(command, behaviour, proprio, maps)
        vector = a.normalizer(obs[..., :ob.VECTOR_DIM])
        m = obs[..., ob.VECTOR_DIM:].reshape(*obs.shape[:-1], 2, *MAP_SHAPE)
        return a.mlp(torch.cat([vector, _legacy_encode(a.encoder, m)], -1)), obs[..., ob.PROPRIO_SLICES["lin_vel_estimate"]]

    def forward_with_features(self, command, behaviour, proprio, maps):
        loc, v_hat = self(command, behaviour, proprio, maps)
        return loc, v_hat, loc.new_zeros(*loc.shape[:-1], 0)  # its critic had a CNN of its own


class _LegacyCritic(nn.Module):
    """The critic before issue 13: a CNN of its own over the noiseless maps (``critic_map_features="own"``)."""

    def __init__(self, critic: Critic):
        super().__init__()
        self.critic = critic

    def forward(self, command, behaviour, proprio, critic_state, critic_maps):
        c = self.critic
        x = c.normalizer(c.vector(command, behaviour, proprio, critic_state))
        return c.mlp(torch.cat([x, _legacy_encode(c.encoder, critic_maps)], -1))


class LegacyTrainer(PPOTrainer):
    """:class:`PPOTrainer` as it was before issue 13 (same networks and hyper-parameters): TorchRL's GAE
    over the root and next halves, functional ``ClipPPOLoss`` plus a second estimator pass, a copy
    per minibatch, for-loop Adam, normalisers fed the whole O_t, a collector that clones its batch.
    It shares today's env, transforms and policy modules (``make_actor``), so their later cuts (the
    native kernels, the fifteenth pass's per-call ones) are in both columns of ``--profile``."""

    def __init__(self, task, ppo, networks):
        from torchrl.collectors import Collector
        from torchrl.envs.utils import ExplorationType
        from torchrl.objectives import ClipPPOLoss
        from torchrl.objectives.value import GAE

        from semloco.rl.ppo import EpisodeTracker

        self.task, self.ppo, self.device = task, ppo, torch.device("cpu")
        self.num_envs, self.workers, self.async_collection = task.env.num_envs, 1, False
        self.actor_net, self.critic_net = Actor(networks), Critic(replace(networks, critic_map_features="own"))
        self.policy = make_actor(_LegacyActor(self.actor_net), init_log_std=networks.init_log_std)
        self.value = TensorDictModule(_LegacyCritic(self.critic_net), in_keys=CRITIC_IN_KEYS, out_keys=["state_value"])
        self.loss = ClipPPOLoss(self.policy, self.value, clip_epsilon=ppo.clip_epsilon, entropy_coeff=ppo.entropy_coeff,
                                critic_coeff=ppo.critic_coeff, loss_critic_type="l2", normalize_advantage=True,
                                clip_value=ppo.clip_value)
        self.gae = GAE(gamma=ppo.gamma, lmbda=ppo.lmbda, value_network=self.value, average_gae=False)
        self._params = _unique(list(self.policy.parameters()) + list(self.value.parameters()))
        self._actor_loss, self._critic_thread = None, None  # the update in one thread
        self._critic_beside = False
        self.optimizer = torch.optim.Adam(self._params, lr=ppo.learning_rate)
        self.learning_rate = ppo.learning_rate
        self.frames_per_batch = self.num_envs * ppo.steps_per_env
        self.env = make_env(task)
        self.collector = Collector(self.env, self.policy, frames_per_batch=self.frames_per_batch, total_frames=-1,
                                   policy_device="cpu", env_device="cpu", storing_device="cpu",
                                   auto_register_policy_transforms=False, exploration_type=ExplorationType.RANDOM)
        self._iterator = iter(self.collector)
        self._loss_keys = tuple(dict.fromkeys(
            list(ACTOR_IN_KEYS) + list(CRITIC_IN_KEYS) + [ob.LIN_VEL_TARGET, "action", "action_log_prob",
                                                          "sample_log_prob", "advantage", "value_target",
                                                          "state_value", "loc", "scale"]))
        self.generator = torch.Generator().manual_seed(task.seed + 17)
        self.episodes = EpisodeTracker(self.num_envs)
        self.iterations = self.env_steps = 0

    def _update(self, flat, watch=None):
        ppo, watch = self.ppo, watch or Stopwatch()
        size = flat.shape[0]
        mb = size // ppo.minibatches
        sums, count = {}, 0
        flat = flat.select(*self._loss_keys, strict=False)
        for _ in range(ppo.epochs):
            perm = torch.randperm(size, generator=self.generator)
            for k in range(ppo.minibatches):
                with watch("minibatch"):
                    batch = flat[perm[k * mb:(k + 1) * mb]]
                with watch("loss"):
                    losses = self.loss(batch)
                    v_hat = self.actor_net.estimate_velocity(batch[ob.OBS_PROPRIO])
                    estimator = (v_hat - batch[ob.LIN_VEL_TARGET]).square().sum(-1).mean()
                    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"] \
                        + ppo.estimator_coeff * estimator
                kl = float(losses["kl_approx"].detach())
                with watch("backward"):
                    self.optimizer.zero_grad()
                    total.backward()
                with watch("optimizer"):
                    grad_norm = torch.nn.utils.clip_grad_norm_(self.optimizer.param_groups[0]["params"],
                                                               ppo.max_grad_norm)
                    self.optimizer.step()
                    self._adapt_lr(kl)
                with watch("bookkeeping"):
                    losses = losses.detach()
                    step = {"loss_objective": float(losses["loss_objective"]), "loss_critic": float(losses["loss_critic"]),
                            "approx_kl": kl, "estimator_mse": float(estimator.detach()),
                            "clip_fraction": float(losses["clip_fraction"]), "grad_norm": float(grad_norm)}
                    for key, v in step.items():
                        sums[key] = sums.get(key, 0.0) + v
                    count += 1
        return {k: v / count for k, v in sums.items()}

    @torch.no_grad()
    def _update_normalizers(self, data):
        a, c = self.actor_net, self.critic_net
        obs = a.observation(data[ob.OBS_COMMAND], data[ob.OBS_BEHAVIOUR], data[ob.OBS_PROPRIO], data[ob.OBS_MAPS])
        a.normalizer.update(obs[..., :ob.VECTOR_DIM])
        c.normalizer.update(c.vector(data[ob.OBS_COMMAND], data[ob.OBS_BEHAVIOUR], data[ob.OBS_PROPRIO],
                                     data[ob.CRITIC_STATE]))


# ---------------------------------------------------------------------- instrumentation
class CollectTimer:
    """Seconds spent inside the collector in the env's steps (with the resets TorchRL makes after
    them), in the base env's own ``_step`` and ``_reset`` within those, and in the policy's forward
    passes."""

    def __init__(self, trainer: PPOTrainer, clock):
        env = trainer.env
        if env is None:
            raise ValueError("CollectTimer needs the in-process collector (workers = 1)")
        self.seconds: dict[str, float] = {}
        time_method(env, "step_and_maybe_reset", self.seconds, "env", clock)
        time_method(env.base_env, "_step", self.seconds, "base", clock)
        time_method(env.base_env, "_reset", self.seconds, "base", clock)
        time_forward(trainer.collector.policy, self.seconds, "policy", clock)  # the module the collector runs

    def pop(self) -> tuple[float, float, float]:
        """(env steps, base env within them, policy) seconds since the last call."""
        out = tuple(self.seconds.get(k, 0.0) for k in ("env", "base", "policy"))
        self.seconds.clear()
        return out


PARTS = (("collect", "collect (all)"), ("collect/env", "  env steps (all transforms)"),
         ("collect/policy", "  policy forward"), ("collect/collector", "  collector (carrier, stacking, copies)"),
         ("bookkeeping", "episode stats, batch metrics"), ("gae", "GAE (critic passes + recursion)"),
         ("minibatch", "minibatch copies"), ("loss", "loss forward (all networks)"), ("backward", "backward"),
         ("critic_wait", "wait for the critic's thread"), ("optimizer", "grad clip + Adam step"),
         ("normalizers", "normalisers"), ("update", "update (GAE … normalisers)"), ("iteration", "iteration"))


def profile_iterations(trainers: dict, iterations: int, clock) -> dict[str, dict[str, float]]:
    """Median seconds (on ``clock``) of each part per iteration, the trainers run alternately."""
    timers = {}
    for name, t in trainers.items():
        t.clock = clock
        timers[name] = CollectTimer(t, clock)
    rows = {name: [] for name in trainers}
    for i in range(iterations + 1):
        for name, tr in trainers.items():
            m = tr.iteration()
            env_s, _, policy_s = timers[name].pop()
            if i == 0:  # warm-up (first collection includes start-up)
                continue
            parts = {k[len("time/"):]: v for k, v in m.items() if k.startswith("time/")}
            parts["collect/env"], parts["collect/policy"] = env_s, policy_s
            parts["collect/collector"] = parts["collect"] - env_s - policy_s
            parts["update"] = sum(v for k, v in parts.items() if k not in ("collect", "bookkeeping")
                                  and not k.startswith("collect/"))
            parts["iteration"] = parts["update"] + parts["collect"] + parts["bookkeeping"]
            parts["wall"] = m["collect_s"] + m["update_s"]
            rows[name].append(parts)
    return {name: {k: median([r.get(k, 0.0) for r in rs]) for k in [k for k, _ in PARTS] + ["wall"]}
            for name, rs in rows.items()}


def _time(fn, reps: int) -> float:
    """Median CPU seconds of the calling thread per call (one torch thread computes there)."""
    fn()
    ts = []
    for _ in range(reps):
        t = time.thread_time()
        fn()
        ts.append(time.thread_time() - t)
    return median(ts)


def network_rows(new: PPOTrainer, networks: NetworkConfig, batch, reps: int) -> list[tuple[str, float, float, float, float]]:
    """``(part, old fwd, old fwd+bwd, new fwd, new fwd+bwd)`` seconds on one minibatch, old and new
    code of each part timed alternately on the same data (the old critic: a CNN of its own)."""
    a, c = new.actor_net, new.critic_net
    old_c = Critic(replace(networks, critic_map_features="own"))
    cmd, beh, pro, maps = (batch[k] for k in (ob.OBS_COMMAND, ob.OBS_BEHAVIOUR, ob.OBS_PROPRIO, ob.OBS_MAPS))
    cs, cmaps = batch[ob.CRITIC_STATE], batch[ob.CRITIC_MAPS]
    legacy_actor, legacy_critic = _LegacyActor(a), _LegacyCritic(old_c)
    v_hat = a.estimate_velocity(pro).detach()
    features = a.encoder(maps).detach()
    actor_vec = torch.cat([a.normalizer(a.vector(cmd, beh, v_hat, pro)), features], -1)
    critic_vec = torch.cat([c.normalizer(c.vector(cmd, beh, pro, cs)), features], -1)

    def first(y):
        return y[0] if isinstance(y, tuple) else y

    def none():
        return None

    parts = [
        ("velocity estimator", lambda: a.estimate_velocity(pro), lambda: a.estimate_velocity(pro)),
        ("actor map CNN", lambda: _legacy_encode(a.encoder, maps), lambda: a.encoder(maps)),
        ("actor MLP", lambda: a.mlp(actor_vec), lambda: a.mlp(actor_vec)),
        # a critic on the actor's features (critic_map_features="actor"/"shared") has no CNN of its own
        ("critic map CNN", lambda: _legacy_encode(old_c.encoder, cmaps), (lambda: c.encoder(cmaps)) if c.own_encoder else none),
        ("critic MLP", lambda: old_c.mlp(critic_vec), lambda: c.mlp(critic_vec)),
        # the old loss ran the estimator a second time, for its regression loss
        ("whole actor (+ estimator loss pass)",
         lambda: (first(legacy_actor(cmd, beh, pro, maps)), a.estimate_velocity(pro)),
         lambda: a(cmd, beh, pro, maps)),
        ("whole critic", lambda: legacy_critic(cmd, beh, pro, cs, cmaps),
         lambda: c(cmd, beh, pro, cs, cmaps if c.own_encoder else features)),
    ]
    out = []
    for name, old, new_fn in parts:
        def fwd(f):
            def run():
                with torch.no_grad():
                    f()
            return run

        def fb(f):
            def run():
                y = f()
                if y is None:
                    return
                ys = y if isinstance(y, tuple) else (y,)
                sum(first(t).sum() for t in ys).backward()
            return run

        times = [[], [], [], []]
        for _ in range(3):
            for j, fn in enumerate((fwd(old), fb(old), fwd(new_fn), fb(new_fn))):
                times[j].append(_time(fn, reps))
        out.append((name, *map(median, times)))
    for p in list(new._params) + list(old_c.parameters()):
        p.grad = None
    return out


def optimizer_rows(new: PPOTrainer, reps: int) -> list[tuple[str, float]]:
    """Seconds of one Adam step (and the grad-norm clip) in each implementation, same parameters."""
    params = [p.detach().clone().requires_grad_() for p in new._params]
    for p in params:
        p.grad = torch.randn_like(p)
    rows = []
    for name, kw in (("Adam, for-loop (before)", {"foreach": False}), ("Adam, foreach", {"foreach": True}),
                     ("Adam, fused", {"fused": True})):
        opt = torch.optim.Adam(params, lr=1e-4, **kw)
        rows.append((name, _time(opt.step, reps)))
    rows.append(("grad-norm clip, for-loop", _time(lambda: torch.nn.utils.clip_grad_norm_(params, 1e9, foreach=False), reps)))
    rows.append(("grad-norm clip, foreach", _time(lambda: torch.nn.utils.clip_grad_norm_(params, 1e9, foreach=True), reps)))
    return rows


def run_profile(task, cfg, a) -> None:
    before_ppo = replace(cfg.ppo, epochs=a.before_epochs) if a.before_epochs else cfg.ppo
    # "after": the update in one thread, so that each part's time is its own; "beside": the same
    # with the critic's loss and backward pass in a second thread (ppo.critic_beside_actor), whose
    # parts overlap (its "loss forward" and "backward" are the actor's, while the critic's run beside them;
    # then the wait for the critic's thread).
    trainers = {"before": LegacyTrainer(task, before_ppo, cfg.networks),
                "after": PPOTrainer(task, replace(cfg.ppo, critic_beside_actor=False, critic_process=False),
                                    cfg.networks),
                "beside": PPOTrainer(task, replace(cfg.ppo, critic_beside_actor=True, critic_process=False),
                                     cfg.networks)}
    clock = time.process_time if a.clock == "cpu" else time.perf_counter
    parts = profile_iterations(trainers, a.iterations, clock)
    batch_n = cfg.num_envs * cfg.ppo.steps_per_env
    unit = "CPU seconds of the process (all its threads)" if a.clock == "cpu" else "wall-clock seconds"
    print(f"\nper iteration of {batch_n} steps, {unit}, median of {a.iterations}, the trainers alternating; "
          f"before: {before_ppo.epochs} epochs × {before_ppo.minibatches} minibatches (every step), after: "
          f"{cfg.ppo.schedule()} in one thread, beside: after with the critic in a second thread:")
    print(f"{'part':<40} {'before s':>9} {'after s':>9} {'after/before':>12} {'beside s':>9}")
    for key, label in PARTS:
        b, f, c = parts["before"][key], parts["after"][key], parts["beside"][key]
        print(f"{label:<40} {b:>9.3f} {f:>9.3f} {f / b if b > 0 else float('nan'):>12.2f} {c:>9.3f}")
    b, f, c = (batch_n / parts[k]["wall"] for k in ("before", "after", "beside"))
    print(f"training, wall clock: before {b:.0f} steps/s, after {f:.0f} steps/s ({f / b:.2f}×), "
          f"beside {c:.0f} steps/s ({c / b:.2f}×)")

    new = trainers["after"]
    data = next(new._iterator)  # one more batch, advantages for a real minibatch
    data = data.copy()
    data["next", "reward"] = data["next", "reward"] * cfg.ppo.reward_scale
    new.gae(data)
    mb = batch_n // cfg.ppo.minibatches
    flat = data.reshape(-1).select(*new._loss_keys, ob.CRITIC_MAPS, strict=False)
    batch = flat[torch.randperm(flat.shape[0])[:mb]]
    rows = network_rows(new, cfg.networks, batch, a.reps)
    print(f"\nnetworks on one minibatch of {mb} (thread CPU ms; median of 3 × {a.reps}, old and new code alternating):")
    print(f"{'part':<38} {'old fwd':>8} {'old f+b':>8} {'new fwd':>8} {'new f+b':>8}")
    for name, *t in rows:
        print(f"{name:<38} " + " ".join(f"{1e3 * x:>8.2f}" for x in t))
    print(f"\noptimiser on the {sum(p.numel() for p in new._params):,} parameters (thread CPU ms per call):")
    for name, t in optimizer_rows(new, a.reps):
        print(f"{name:<38} {1e3 * t:>8.3f}")
    # the loss's own overhead: functional (parameters swapped in per call) vs not
    from torchrl.objectives import ClipPPOLoss
    loss_f = ClipPPOLoss(new.policy, new.value, clip_epsilon=0.2, entropy_coeff=0.0, critic_coeff=1.0,
                         loss_critic_type="l2", clip_value=0.2)
    t_func, t_plain = [], []
    for _ in range(3):
        t_func.append(_time(lambda: loss_f(batch), a.reps))
        t_plain.append(_time(lambda: new.loss(batch), a.reps))
    print(f"loss forward, ClipPPOLoss functional (before) {1e3 * median(t_func):.1f} ms, "
          f"SemLocoPPOLoss functional=False {1e3 * median(t_plain):.1f} ms (incl. the networks)")
    for tr in trainers.values():
        tr.close()


# ---------------------------------------------------------------------- collectors
def run_collectors(task, cfg, a, r_bare) -> None:
    batch_n = cfg.num_envs * cfg.ppo.steps_per_env
    w = a.collectors
    kinds = [("in-process collector", 1, False)] + ([(f"{w} processes, sync", w, False)] if w > 1 else []) \
        + [(f"{w} process{'es' if w > 1 else ''}, async", w, True), ("in-process collector (again)", 1, False)]
    print(f"\ncollectors (training steps/s; median of {a.iterations} iterations after 2 warm-up; each kind in turn):")
    print(f"{'collector':<34} {'train steps/s':>13} {'÷ bare env':>10} {'wait s':>7} {'update s':>8}")
    for label, workers, is_async in kinds:
        tr = PPOTrainer(task, cfg.ppo, cfg.networks, workers=workers, async_collection=is_async)
        rates, waits, updates = [], [], []
        for i in range(a.iterations + 2):
            m = tr.iteration()
            if i >= 2:
                rates.append(m["steps_per_s"])
                waits.append(m["collect_s"])
                updates.append(m["update_s"])
        tr.close()
        r = median(rates)
        print(f"{label:<34} {r:>13.0f} {r / r_bare:>10.2f} {median(waits):>7.2f} {median(updates):>8.2f}")
    print(f"(async: each iteration trains on one process's batch of {batch_n // a.collectors} steps; "
          f"'wait s' is the learner's wait for it)")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--networks", choices=("preset", "paper"), default="preset",
                   help="the preset's network sizes or the paper's ([512, 256, 128] MLPs, (8, 16) CNN, 64 features)")
    p.add_argument("--stage", type=int, default=0, help="0: virtual obstacles, 1: movable (stage 2)")
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--reps", type=int, default=5, help="repetitions of each network timing (--profile)")
    p.add_argument("--profile", action="store_true", help="per-part timings, the trainer before and after issue 13")
    p.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                   help="--profile's clock: CPU seconds (robust to other jobs on the cores) or wall clock")
    p.add_argument("--before-epochs", type=int, default=None,
                   help="--profile: epochs of the trainer before issue 13 (its preset had 4; default: the same)")
    p.add_argument("--collectors", type=int, default=0, metavar="W",
                   help="also compare in-process, W sync and W async collector processes")
    p.add_argument("--torch-threads", type=int, default=None, help="default: the preset's (cpu: 1)")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--plot", metavar="PNG", default=None,
                   help="also draw where one training iteration's seconds go, against the bar's budget (0.40 × "
                        "the bare env's steps/s; 0.25 × with --networks paper)")
    a = p.parse_args()
    if a.iterations < 1 or a.steps < 1:
        p.error("--iterations and --steps must be >= 1 (the first iteration only warms up)")
    if a.plot and not a.plot.endswith(".png"):
        raise SystemExit(f"--plot must name a .png file, got {a.plot!r}")
    cfg = apply_overrides(preset(a.preset), [f"num_envs={a.num_envs}"] + a.overrides)
    if a.networks == "paper":
        cfg = replace(cfg, networks=NetworkConfig())
    threads = a.torch_threads if a.torch_threads is not None else cfg.torch_threads
    if threads:
        torch.set_num_threads(threads)
    task = cfg.stage_task(a.stage)
    n = a.num_envs
    print(f"machine: {machine()}")
    print(f"preset {a.preset}, stage {cfg.stages[a.stage].name}, N = {n}, density {task.env.density}, "
          f"K = {task.env.num_obstacles}, networks {cfg.networks.actor_hidden} "
          f"{cfg.networks.map_channels if cfg.networks.map_encoder == 'cnn' else 'linear map encoder'}, "
          f"load average {load_average()}")
    if a.overrides:
        print("overrides: " + " ".join(a.overrides))

    bare = Go2Env(task.env)
    td = bare.reset()
    k = {"i": 0}

    def bare_step():
        nonlocal td
        td["action"] = stepping_action(k["i"], n)
        k["i"] += 1
        td = bare.step_mdp(bare.step(td))

    r_bare = rate(bare_step, a.steps, n)

    env = make_env(task)
    etd = env.reset()

    def task_step():
        nonlocal etd
        etd["action"] = stepping_action(k["i"], n)
        k["i"] += 1
        etd = env.step_mdp(env.step(etd))

    r_task = rate(task_step, a.steps, n)
    env.close()

    trainer = PPOTrainer(task, cfg.ppo, cfg.networks)
    if a.plot and trainer.env is None:
        trainer.close()
        raise SystemExit("--plot needs the in-process collector (workers = 1)")
    timer = CollectTimer(trainer, time.perf_counter) if trainer.env is not None else None
    collect, update, work, layers, iteration_rates, bare_blocks = [], [], [], [], [], []
    for i in range(a.iterations + 1):
        cpu = trainer_cpu_seconds(trainer)
        m = trainer.iteration()
        if i > 0:
            collect.append(m["collect_steps_per_s"])
            update.append(m["update_s"])
            work.append(trainer_cpu_seconds(trainer) - cpu)
            iteration_rates.append(m["steps_per_s"])
            if timer is not None:
                layers.append(measured_parts(m["collect_s"], *timer.pop(), m["update_s"]))
        elif timer is not None:
            timer.pop()  # the first iteration warms up
        bare_blocks.append(rate(bare_step, a.steps, n))  # brackets each iteration with the bare env
    process = trainer._critic_process is not None
    update_cpu = float("nan") if process else update_cpu_time(trainer, a.iterations)
    trainer.close()
    r_bare_end = rate(bare_step, a.steps, n)  # the load may have moved: the bare env again, after
    bare.close()
    r_ref = math.sqrt(r_bare * r_bare_end)
    r_collect, t_update = median(collect), median(update)
    batch = n * cfg.ppo.steps_per_env
    r_train = batch / (batch / r_collect + t_update)
    print(f"{'layer':<34} {'steps/s':>10} {'÷ bare env':>10}")
    print(f"{'bare Go2Env (before, after)':<34} {r_bare:>5.0f},{r_bare_end:>5.0f} {1.0:>10.2f}")
    print(f"{'task env (all transforms)':<34} {r_task:>10.0f} {r_task / r_ref:>10.2f}")
    print(f"{'collector + policy network':<34} {r_collect:>10.0f} {r_collect / r_ref:>10.2f}")
    print(f"{'training (collect + update)':<34} {r_train:>10.0f} {r_train / r_ref:>10.2f}")
    paired = interleaved_ratios(iteration_rates, bare_blocks)
    print(f"interleaved: training ÷ bare env per iteration, against the bare env timed just before and after it: "
          f"median {median(paired):.2f} (min {min(paired):.2f}, max {max(paired):.2f}, {len(paired)} iterations)")
    print(f"PPO update of {batch} steps ({cfg.ppo.schedule()}): "
          f"{t_update:.2f} s wall clock, "
          + ("the critic's part in its process beside the collection (ppo.critic_process)" if process else
             f"{update_cpu:.2f} CPU s (all threads)")
          + f"; {torch.get_num_threads()} torch thread(s), critic beside actor: {trainer._critic_beside}; "
          f"load average {load_average()}")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    r_bound = batch / (median(work) / cores)
    print(f"work bound: {median(work):.2f} CPU s per iteration ({'both processes' if process else 'process'}, "
          f"all threads; median) on {cores} "
          f"cores = {r_bound:.0f} steps/s, {r_bound / r_ref:.2f} × bare env, if every part overlapped "
          f"perfectly (an estimate of the most any schedule of this work could train)")
    inside = {k: median([row[k] for row in layers]) for k in layers[0]} if layers else {}
    if inside:
        print("one training iteration, wall clock s (median of each part), as timed inside it: "
              + ", ".join(f"{k} {v:.2f}" for k, v in inside.items()))
        policy_collector_s, source = inside["policy"] + inside["collector"], "as timed inside the iterations"
    else:  # collector processes: only the rates
        policy_collector_s, source = max(0.0, batch / r_collect - batch / r_task), "the collector row against the task env's"
    t_free = lag_free_seconds(batch, r_ref, policy_collector_s, t_update)
    print(f"lag-free bound: {batch / t_free:.0f} steps/s, {batch / t_free / r_ref:.3f} × bare env: collection and "
          f"update one after the other (no lag), with the task env's transforms free (the bare env's time, the "
          f"policy's and collector's, {source}, then the update as timed above)")
    if a.plot:
        title = (f"{cfg.stages[a.stage].name} stage, N = {n}, {a.networks} networks; {machine().split(',')[0]}")
        bar = 0.25 if a.networks == "paper" else 0.40  # issue 13's bars
        plot_iteration(a.plot, inside, batch, r_ref, t_free, r_bound, bar, title)
        print(f"wrote {a.plot}")
    if a.profile:
        run_profile(task, cfg, a)
    if a.collectors:
        run_collectors(task, cfg, a, r_ref)


def interleaved_ratios(iteration_rates: list[float], bare_blocks: list[float]) -> list[float]:
    """Each training iteration's steps/s over the geometric mean of the bare env's rate in the blocks
    timed just before and just after it (``bare_blocks[i]`` follows iteration ``i``, the warm-up
    first; ``iteration_rates[j]`` is iteration ``j + 1``). The VM's speed drifts by up to a third
    within one run, so a ratio of rates measured seconds apart moves less than one of the whole run's
    medians against two bare-env timings taken before and after it."""
    if len(bare_blocks) != len(iteration_rates) + 1:
        raise ValueError(f"{len(bare_blocks)} bare-env blocks for {len(iteration_rates)} iterations: "
                         f"one before each iteration and one after the last are needed")
    return [r / math.sqrt(before * after)
            for r, before, after in zip(iteration_rates, bare_blocks[:-1], bare_blocks[1:])]


def lag_free_seconds(batch: int, r_bare: float, policy_collector_s: float, t_update: float) -> float:
    """Seconds per iteration of a synchronous trainer (each batch collected by the policy that the
    previous update left) whose transforms cost nothing: ``batch`` steps at the bare env's
    ``r_bare`` steps/s, plus the policy's and the collector's seconds per batch, plus the update's
    ``t_update`` s. A trainer that runs this update after each collection trains no faster than
    ``batch`` over this. (Until the ninth pass of docs/throughput.md the policy's and collector's
    part was the collector row's seconds against the task env's; that difference of two rates moved
    by ±0.2 s between runs, so it is now timed inside the training iterations.)"""
    return batch / r_bare + policy_collector_s + t_update


def measured_parts(collect_s: float, env_s: float, base_s: float, policy_s: float,
                   update_s: float) -> dict[str, float]:
    """One training iteration's wall-clock seconds by layer, from :class:`CollectTimer`'s counts
    inside its collection: the base env (physics, observation, resets), the transforms (the rest
    of the env's steps and resets, TorchRL's own env-step work included), the policy, the
    collector's own work, and the update. They sum to the iteration but for its episode bookkeeping."""
    return {"base env": base_s, "transforms": env_s - base_s, "policy": policy_s,
            "collector": collect_s - env_s - policy_s, "update": update_s}


_LAYER_LABELS = {"base env": "base env (physics, its observation, resets)",
                 "transforms": "transforms (maps, planner, reward, …) and TorchRL's env step", "policy": "policy",
                 "collector": "collector (carrier, stacking)", "update": "PPO update"}


def plot_iteration(path: str, parts: dict[str, float], batch: int, r_bare: float, t_free: float, r_bound: float,
                   bar: float, title: str) -> None:
    """One horizontal bar of a training iteration's seconds by layer (:func:`measured_parts`), with
    the seconds that ``bar`` × the bare env's steps/s allows, the lag-free bound and the work bound."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 2.4))
    left = 0.0
    colours = ("#7f7f7f", "#d62728", "#ff7f0e", "#bcbd22", "#1f77b4")
    for (key, sec), colour in zip(parts.items(), colours):
        ax.barh(0, sec, left=left, color=colour, edgecolor="white", label=f"{_LAYER_LABELS[key]}: {sec:.2f} s")
        if sec > 0.08:
            ax.text(left + sec / 2, 0, f"{sec:.2f}", ha="center", va="center", color="white", fontsize=9)
        left += sec
    lines = [(batch / (bar * r_bare), f"{bar:.2f} × the bare env's steps/s (the bar)", "-"),
             (t_free, "lag-free bound", "--"),
             (batch / r_bound, "work bound (all cores)", ":")]
    for x, label, style in lines:
        ax.axvline(x, color="k", linestyle=style, label=f"{label}: {x:.2f} s")
    ax.set_yticks([])
    ax.set_xlim(0, max(left, max(x for x, *_ in lines)) * 1.05)
    ax.set_xlabel(f"seconds per training iteration of {batch} steps (median of each part; "
                  f"bare env alone: {batch / r_bare:.2f} s)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.28), ncol=2, fontsize=8, frameon=False)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def trainer_cpu_seconds(trainer: PPOTrainer) -> float:
    """CPU seconds so far of this process (all threads) and of the trainer's critic process, if any."""
    total = time.process_time()
    process = trainer._critic_process
    if process is not None:
        with open(f"/proc/{process.pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
    return total


def update_cpu_time(trainer: PPOTrainer, reps: int) -> float:
    """Median CPU seconds of this process (all its threads: the learner's and, with
    ``ppo.critic_beside_actor``, the critic's) for one update (GAE, epochs, normalisers) of a
    collected batch: what the update costs, whatever else runs on the machine (the in-process
    collector is idle meanwhile)."""
    data = next(trainer._iterator).copy()
    data["next", "reward"] = data["next", "reward"] * trainer.ppo.reward_scale
    out = []
    for _ in range(reps):
        d = data.copy()
        t = time.process_time()
        trainer._advantage(d)
        trainer._update(d.reshape(-1))
        trainer._update_normalizers(d)
        out.append(time.process_time() - t)
    return median(out)


if __name__ == "__main__":
    main()
