"""PPO on the Go2 task with TorchRL: collector, GAE, ClipPPOLoss, KL-adaptive learning rate.

One :class:`PPOTrainer` owns the env, the networks, the optimiser and the collector of a training
stage and runs :meth:`PPOTrainer.iteration`: collect ``N × T`` steps, compute advantages
(:class:`Advantage`: GAE, bootstrapping from the value of the true next state at a time-out, not
at a termination, one critic pass per distinct state), run ``epochs × minibatches`` clipped-PPO
updates with the velocity estimator's regression loss (:class:`SemLocoPPOLoss`), adapt the learning
rate to the measured KL, then update the observation normalisers. Every quantity it logs is in the
returned metrics (approx-KL, clip fraction, explained variance, steps/s, every reward term, episode
statistics, curricula, the seconds of each part of the iteration).
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import unravel_key

from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from semloco import keys
from semloco.rl import observation as ob
from semloco.rl.critic_process import CriticProcess, CriticTrainStats, RecordingPolicy
from semloco.rl.networks import (LIN_VEL_ESTIMATE, MAP_FEATURES, Actor, Critic, NetworkConfig, SamplingPolicy,
                                 make_actor, make_critic)
from semloco.rl.task import TaskConfig, make_env
from semloco.rl.transforms import REWARD_TERMS


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters (legged_gym's defaults unless noted)."""

    steps_per_env: int = 24
    """T: policy steps per env per iteration."""
    epochs: int = 5
    minibatches: int = 4
    minibatch_steps: int | None = None
    """Gradient steps per update; ``None``: ``epochs × minibatches``. Fewer end the last epoch early
    (2 epochs × 4 minibatches with 6 steps: 1.5 passes over the batch); the minibatches drawn are
    the first ones of the full schedule. The cpu presets take 6: stage 1 walked within 0.6 M env
    steps on five seeds of five, no later than with 8, and the update took about a quarter less
    (docs/throughput.md, "Thirteenth pass")."""
    learning_rate: float = 1e-3
    desired_kl: float = 0.01
    """Target of the adaptive learning rate (÷1.5 above 2×, ×1.5 below ½×)."""
    lr_bounds: tuple[float, float] = (1e-5, 1e-2)
    clip_epsilon: float = 0.2
    gamma: float = 0.99
    lmbda: float = 0.95
    entropy_coeff: float = 0.005
    critic_coeff: float = 1.0
    estimator_coeff: float = 1.0
    """Weight of the velocity estimator's MSE in the total loss."""
    max_grad_norm: float = 1.0
    clip_value: float | None = 0.2
    """Clip of the value update (None: unclipped)."""
    reward_scale: float = 0.02
    """Rewards are multiplied by this before GAE (the policy dt, as legged_gym does), so that
    returns, values and the critic's loss stay of order 1 next to the policy loss."""
    proximal: bool = True
    """Asynchronous collection: clip and measure KL against the learner's policy, weighting each
    advantage by π_prox / π_behav (decoupled PPO, :meth:`PPOTrainer._reweight_to_proximal`);
    ``False``: against the policy that acted, as plain PPO does. No effect on synchronous batches."""
    max_importance_weight: float = 2.0
    """Clip of π_prox / π_behav, the weight of each advantage under ``proximal``."""
    weights_every_minibatch: bool = False
    """Asynchronous collection: hand the learner's weights to the collector processes after every
    minibatch step, not only once per update. Measured on stage 1 of the cpu preset (five seeds,
    docs/throughput.md, "Fifth pass"): two walked within 0.6 M env steps against three without it,
    and the staleness KL did not drop, so it is off by default."""
    critic_beside_actor: bool = True
    """On a CPU with one torch intra-op thread (the cpu presets), run the critic's loss and backward
    pass in a second thread beside the actor's; the gradients are the same to the bit. Only for a
    critic with its own map encoder (``networks.critic_map_features="own"``) and synchronous
    collection: during a synchronous update the sim's core idles."""
    critic_fraction: float = 1.0
    """Share of each minibatch that the value loss reads: its first ``round(fraction × size)`` rows
    (Python's ``round``, halves to even; at least one), a random subset (minibatches are drawn from
    a fresh permutation each epoch). The policy loss reads the whole minibatch. Below 1 the
    critic's forward and backward passes shrink by that share (in its own thread with
    ``critic_beside_actor``). At 0.5 the cpu preset's update took a third less CPU time but about
    as long (the actor's thread bounds it), and stage 1 walked about 0.2 M env steps later
    (docs/throughput.md, "Thirteenth pass")."""
    critic_process: bool = False
    """Run the critic's update, its normaliser's and its values in a process of its own beside the
    next collection (:mod:`semloco.rl.critic_process`), and the actor's minibatch steps in two
    threads of half a minibatch each. Applies with the in-process synchronous collector, the networks
    on a CPU with one torch thread and a critic with its own map encoder; elsewhere the critic trains
    in the learner's process. The schedule is the same; the joint gradient clip is not quite: the
    critic's step clips by the joint norm of both networks' gradients (the actor's norm comes with
    the step), the actor's by its own norm and the critic's norm of the same step one update
    earlier (:meth:`PPOTrainer._clip_actor_jointly`). On in the cpu presets: 1.07–1.24× the steps/s
    on 2 cores, stage 1 walking within the spread of the trainer without it (docs/throughput.md,
    "Seventeenth pass"). Needs a main module that can be imported (``if __name__ == "__main__":``),
    as multiprocessing's fork server does."""

    @property
    def update_steps(self) -> int:
        """Minibatch (gradient) steps per update: ``minibatch_steps``, else ``epochs × minibatches``."""
        return self.epochs * self.minibatches if self.minibatch_steps is None else self.minibatch_steps

    def schedule(self) -> str:
        """The update's schedule in words: ``"2 epochs × 4 minibatches"``, ``"6 steps of 2 epochs × 4 minibatches"``."""
        full = f"{self.epochs} epochs × {self.minibatches} minibatches"
        return full if self.update_steps == self.epochs * self.minibatches else f"{self.update_steps} steps of {full}"

    def __post_init__(self):
        for name in ("steps_per_env", "epochs", "minibatches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.minibatch_steps is not None and not 1 <= self.minibatch_steps <= self.epochs * self.minibatches:
            raise ValueError(f"minibatch_steps must lie in [1, epochs × minibatches = {self.epochs * self.minibatches}] "
                             f"or be None, got {self.minibatch_steps} (a preset's minibatch_steps stays when epochs "
                             f"or minibatches change: set ppo.minibatch_steps too, None for every step)")
        if not self.critic_coeff > 0:  # the loss's critic term would vanish (TorchRL drops it at 0)
            raise ValueError(f"critic_coeff must be > 0 (the critic trains with the policy), got {self.critic_coeff}")
        if not self.max_importance_weight >= 1.0:
            raise ValueError(f"max_importance_weight must be >= 1, got {self.max_importance_weight}")
        if not 0 < self.gamma <= 1 or not 0 <= self.lmbda <= 1:
            raise ValueError("gamma must lie in (0, 1] and lmbda in [0, 1]")
        if not 0 < self.critic_fraction <= 1:
            raise ValueError(f"critic_fraction must lie in (0, 1], got {self.critic_fraction}")


class Advantage:
    """GAE(γ, λ) over ``[N, T]`` batches (time last): writes ``state_value``, ``("next", "state_value")``,
    ``advantage`` and ``value_target``.

    A terminated step does not bootstrap; a truncated one (time limit) bootstraps from the value
    of its true next observation; both cut the λ-trace (TorchRL's :class:`GAE` does the recursion).
    The critic runs once per distinct state: the next state of step t is the root state of step
    t + 1 unless the episode ended there (the env was reset) or t is the batch's last step, so
    only those next states get a pass of their own.
    """

    def __init__(self, value_module, ppo: PPOConfig, collected_features: bool = True):
        """``collected_features``: a critic on the actor's map features reads those the policy wrote
        while collecting (the same numbers when the collecting policy has the learner's weights;
        ``False`` for asynchronous batches, whose policy is an update behind: the encoder reruns)."""
        self.value_module = value_module
        self.collected_features = collected_features
        self.gae = GAE(gamma=ppo.gamma, lmbda=ppo.lmbda, value_network=None, average_gae=False)

    @torch.no_grad()
    def __call__(self, data: TensorDictBase, executor: ThreadPoolExecutor | None = None,
                 value: torch.Tensor | None = None) -> TensorDictBase:
        """``executor``: runs the critic on half the envs' root states beside this thread's half;
        ``value``: the root states' values ``[N, T, 1]`` when already computed (the critic process)."""
        optional = list(getattr(self.value_module, "optional_keys", [])) if self.collected_features else []
        in_keys = list(self.value_module.in_keys) + optional
        nxt = data.get("next")
        if value is not None:
            if value.shape != (*data.shape, 1):
                raise ValueError(f"value: shape {tuple(value.shape)}, expected {(*data.shape, 1)}")
        elif executor is not None and data.shape[0] > 1:
            roots = data.select(*in_keys, strict=False)
            half = roots.shape[0] // 2
            first = executor.submit(self._values, roots[:half])
            rest = self._values(roots[half:])
            value = torch.cat([first.result(), rest])
        else:
            value = self._values(data.select(*in_keys, strict=False))
        own = nxt.get("done").reshape(value.shape[:-1]).clone()
        own[..., -1] = True
        next_value = torch.empty_like(value)
        next_value[..., :-1, :] = value[..., 1:, :]
        next_value[own] = self.value_module(nxt.select(*in_keys, strict=False)[own]).get("state_value")
        data.set("state_value", value)
        data.set(("next", "state_value"), next_value)
        return self.gae(data)

    @torch.no_grad()  # also in a worker thread (grad mode is per thread)
    def _values(self, states: TensorDictBase) -> torch.Tensor:
        return self.value_module(states).get("state_value")


def make_advantage(value_module, ppo: PPOConfig, collected_features: bool = True) -> Advantage:
    """The advantage estimator of PPO (:class:`Advantage`)."""
    return Advantage(value_module, ppo, collected_features)


class SemLocoPPOLoss(ClipPPOLoss):
    """TorchRL's clipped PPO loss plus the velocity estimator's regression loss.

    The estimator's output comes from the same actor pass that gives the log-probabilities (the
    actor returns v̂ with its graph; the policy MLP sees it detached), so the estimator runs once
    per minibatch. Adds ``loss_estimator`` (``estimator_coeff`` × MSE) and ``estimator_mse``.
    """

    def __init__(self, actor_network, critic_network, *, estimator_coeff: float = 1.0, **kwargs):
        super().__init__(actor_network, critic_network, **kwargs)
        self.estimator_coeff = estimator_coeff
        self._estimate: torch.Tensor | None = None

    def _get_cur_log_prob(self, tensordict, params=None):
        out = super()._get_cur_log_prob(tensordict, params)
        if params is None:  # the current policy's pass; the loss's copy of the batch now holds v̂
            self._estimate = tensordict.get(LIN_VEL_ESTIMATE)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super().forward(tensordict)
        estimate, self._estimate = self._estimate, None
        mse = (estimate - tensordict.get(ob.LIN_VEL_TARGET)).square().sum(-1).mean()
        out.set("loss_estimator", self.estimator_coeff * mse)
        out.set("estimator_mse", mse.detach())
        return out


class Stopwatch:
    """Seconds per named part of an iteration (``with watch("gae"): ...``) on ``clock``: wall clock
    by default; ``time.process_time`` counts CPU seconds, which other jobs on the cores do not inflate."""

    def __init__(self, clock=time.perf_counter):
        self.clock = clock
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        t = self.clock()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + self.clock() - t


def explained_variance(value: torch.Tensor, target: torch.Tensor) -> float:
    """``1 - Var(target - value) / Var(target)`` (1: perfect, 0: no better than the mean)."""
    var = target.var()
    return float(1.0 - (target - value).var() / var) if var > 0 else float("nan")


class EpisodeTracker:
    """Per-env running return, length and forward speed; statistics of episodes that ended."""

    def __init__(self, num_envs: int):
        self.ret = torch.zeros(num_envs)
        self.length = torch.zeros(num_envs)
        self.finished_returns: list[float] = []
        self.finished_lengths: list[float] = []
        self.finished_falls: list[float] = []

    def update(self, reward: torch.Tensor, done: torch.Tensor, terminated: torch.Tensor) -> None:
        """``reward, done, terminated``: ``[N, T]`` of one batch (time along dim 1)."""
        for t in range(reward.shape[1]):  # T steps, vectorised over envs
            self.ret += reward[:, t]
            self.length += 1
            d = done[:, t]
            if d.any():
                self.finished_returns += self.ret[d].tolist()
                self.finished_lengths += self.length[d].tolist()
                self.finished_falls += terminated[:, t][d].float().tolist()
                self.ret[d] = 0.0
                self.length[d] = 0.0

    def pop(self) -> dict[str, float]:
        out = {}
        if self.finished_returns:
            out = {"episode_return": sum(self.finished_returns) / len(self.finished_returns),
                   "episode_length": sum(self.finished_lengths) / len(self.finished_lengths),
                   "fall_rate": sum(self.finished_falls) / len(self.finished_falls),
                   "episodes": float(len(self.finished_returns))}
        self.finished_returns, self.finished_lengths, self.finished_falls = [], [], []
        return out

    def state_dict(self) -> dict:
        return {"ret": self.ret.clone(), "length": self.length.clone()}

    def load_state_dict(self, s: dict) -> None:
        self.ret, self.length = s["ret"].clone(), s["length"].clone()


class TrajectoryEpisodes(EpisodeTracker):
    """:class:`EpisodeTracker` for batches that come from any of several processes in any order
    (the asynchronous collector): running sums are keyed by TorchRL's trajectory ids, which are
    unique across collector processes."""

    def __init__(self):
        super().__init__(0)
        self.running: dict[int, tuple[float, float]] = {}

    def update(self, reward: torch.Tensor, done: torch.Tensor, terminated: torch.Tensor,
               traj_ids: torch.Tensor | None = None) -> None:
        ids, inverse = torch.unique(traj_ids, return_inverse=True)
        ret = torch.zeros(len(ids)).index_add_(0, inverse.reshape(-1), reward.reshape(-1).float())
        length = torch.bincount(inverse.reshape(-1), minlength=len(ids))
        ended = torch.zeros(len(ids), dtype=torch.bool)
        ended[inverse[done]] = True
        fell = torch.zeros(len(ids), dtype=torch.bool)
        fell[inverse[done & terminated]] = True
        for i, tid in enumerate(ids.tolist()):
            r0, n0 = self.running.pop(tid, (0.0, 0.0))
            r, n = r0 + float(ret[i]), n0 + float(length[i])
            if ended[i]:
                self.finished_returns.append(r)
                self.finished_lengths.append(n)
                self.finished_falls.append(float(fell[i]))
            else:
                self.running[tid] = (r, n)

    def state_dict(self) -> dict:
        return {}  # the envs restart on resume, and their episodes with them

    def load_state_dict(self, s: dict) -> None:
        self.running = {}


class StoringCollector(Collector):
    """TorchRL's single-process :class:`~torchrl.collectors.Collector` that stores only ``stored_keys``
    of each step (nested keys; the env and the policy still see every key).

    A collected step holds the root and the ``"next"`` copy of every observation, the policy's
    intermediate outputs and logging data; the learner reads a part of them. The collector stacks
    the steps it stores into one buffer at the end of a batch, a copy of every leaf; what it does
    not store it does not copy (the next step's policy maps, the root copy of the reward terms...):
    the buffer holds the stored keys alone, and the stack fills the buffer's keys. (TorchRL's own
    ``compact_obs`` option, which drops every observation from ``"next"``, is refused: the critic
    needs the true final observation of a time-out.)
    """

    def __init__(self, env, policy, *, stored_keys, **kwargs):
        self.stored_keys = list(stored_keys)
        super().__init__(env, policy, **kwargs)

    def _setup_compact_obs(self, compact_obs: bool) -> None:
        if compact_obs:
            raise ValueError("StoringCollector chooses what it stores itself (stored_keys); compact_obs must be False")
        self.compact_obs, self._compact_next_keys = False, ()

    def _maybe_make_final_rollout(self, make_rollout: bool):
        if not make_rollout:
            raise ValueError("StoringCollector stores into the collector's buffer: it needs use_buffers")
        super()._maybe_make_final_rollout(make_rollout)
        every = [_key_tuple(k) for k in self._final_rollout.keys(True, True)]
        stored = [_key_tuple(k) for k in self.stored_keys]
        missing = [s for s in stored if not any(k[:len(s)] == s for k in every)]
        if missing:
            raise KeyError(f"stored_keys not in a collected step: {sorted(map(str, missing))}")
        # The end-of-batch stack fills the buffer's keys only: a step's other keys are not copied.
        self._final_rollout = self._final_rollout.exclude(
            *(k for k in every if not any(k[:len(s)] == s for s in stored)))


@torch.no_grad()  # in the critic's thread too (grad mode is per thread)
def _estimate_without_grad(actor: Actor, proprio: torch.Tensor) -> torch.Tensor:
    return actor.estimate_velocity(proprio)


def _key_tuple(key) -> tuple[str, ...]:
    key = unravel_key(key)
    return (key,) if isinstance(key, str) else key


class PPOTrainer:
    """One training stage: env, networks, loss, optimiser, collector.

    ``workers`` > 1 steps ``num_envs / workers`` envs in each of that many processes (TorchRL's
    ``MultiSyncCollector``). ``async_collection`` runs the collector processes side by side with
    the learner (TorchRL's ``MultiAsyncCollector``): while one batch trains, the next is being
    collected by the policy of before the update: the new weights reach the collector in the
    middle of a batch, so its first steps are one update behind the learner's policy. The update then
    clips and measures KL against the learner's own policy and weights each advantage by the
    importance ratio to the policy that acted (:meth:`_reweight_to_proximal`).
    Each iteration then trains on one process's batch (``num_envs / workers`` envs × T steps).
    On a CPU the critic's half of the update runs in a thread of its own (``ppo.critic_beside_actor``).
    """

    def __init__(self, task: TaskConfig, ppo: PPOConfig = PPOConfig(), networks: NetworkConfig = NetworkConfig(),
                 *, device: str | torch.device = "cpu", actor: Actor | None = None, critic: Critic | None = None,
                 log_std: torch.Tensor | None = None, workers: int = 1, async_collection: bool = False):
        if workers < 1 or task.env.num_envs % workers:
            raise ValueError(f"workers: {workers} must be >= 1 and divide num_envs = {task.env.num_envs}")
        self.task, self.ppo, self.networks, self.device = task, ppo, networks, torch.device(device)
        self.num_envs = task.env.num_envs
        self.workers, self.async_collection = workers, async_collection
        self.actor_net = (actor or Actor(networks)).to(self.device)
        self.critic_net = (critic or Critic(networks)).to(self.device)
        self.policy = make_actor(self.actor_net, init_log_std=networks.init_log_std).to(self.device)
        if log_std is not None:
            self.log_std_param.data.copy_(log_std)
        self.value = make_critic(self.critic_net, self.actor_net).to(self.device)
        self.loss = self._make_loss()
        self.gae = make_advantage(self.value, ppo, collected_features=not async_collection)
        self._actor_loss, self._critic_thread, self._critic_process = None, None, None
        # Where the idle core it takes exists (the in-process synchronous collector, one torch thread)
        # and the critic can train apart from the actor (its own encoder); elsewhere the critic trains
        # here, in a thread beside the actor's where critic_beside_actor allows.
        self._in_process = bool(ppo.critic_process and self.critic_net.own_encoder and self.device.type == "cpu"
                                and workers == 1 and not async_collection and torch.get_num_threads() == 1)
        # the critic's optimiser lives in its process with ppo.critic_process
        self._params = _unique(list(self.policy.parameters()) + ([] if self._in_process else list(self.value.parameters())))
        # Only where the second thread has a core to itself: a critic on the actor's map features
        # reads them from the actor's pass (and, "shared", trains the actor's CNN through them);
        # asynchronous collection keeps the other core busy during the update (there the thread made
        # it 1.17 s against 0.91 s, benchmarks/train_throughput.py --collectors 1); and two teams of
        # several intra-op threads would share the cores.
        two_threads = bool(self.critic_net.own_encoder and self.device.type == "cpu" and not async_collection
                           and torch.get_num_threads() == 1)
        self._critic_beside = two_threads and ppo.critic_beside_actor and not self._in_process
        if ppo.critic_fraction < 1 and not self.critic_net.own_encoder:
            raise ValueError(f"critic_fraction={ppo.critic_fraction} < 1 needs a critic with its own map encoder "
                             f"(networks.critic_map_features='own'): a critic on the actor's map features reads "
                             f"them from the actor's pass over every row, so fewer rows would save nothing")
        if self._critic_beside or ppo.critic_fraction < 1 or self._in_process:
            self._actor_loss = self._make_loss(critic=False)
        if self._in_process:  # one loss per thread (a loss keeps v̂ between calls); the advantage standardised beforehand
            self._half_losses = [self._make_loss(critic=False, normalize_advantage=False) for _ in range(2)]
        self.optimizer = self._make_optimizer(self._params, ppo.learning_rate)
        self.learning_rate = ppo.learning_rate
        envs_per_batch = self.num_envs // workers if async_collection else self.num_envs
        self.frames_per_batch = envs_per_batch * ppo.steps_per_env
        self.env = None
        self._loss_keys = tuple(dict.fromkeys(
            list(self.actor_net.in_keys) + ([] if self._in_process else list(self.value.in_keys))
            + [ob.LIN_VEL_TARGET, "action", "action_log_prob",
                                                          "sample_log_prob", "advantage", "value_target",
                                                          "state_value", "loc", "scale"]))
        self.collector = self._make_collector()
        self._iterator = iter(self.collector)
        self.generator = torch.Generator().manual_seed(task.seed + 17)
        self.episodes = TrajectoryEpisodes() if async_collection else EpisodeTracker(envs_per_batch)
        self.iterations = 0
        self.env_steps = 0

    clock = staticmethod(time.perf_counter)
    """Clock of the ``time/<part>`` metrics (benchmarks set ``time.process_time``)."""

    def _make_loss(self, critic: bool = True, normalize_advantage: bool = True) -> SemLocoPPOLoss:
        """The PPO loss (``critic=False``: without the critic's term, which :meth:`_critic_step` adds)."""
        return SemLocoPPOLoss(self.policy, self.value, **self._loss_kwargs(critic, normalize_advantage))

    def _loss_kwargs(self, critic: bool = True, normalize_advantage: bool = True) -> dict:
        ppo = self.ppo
        # functional=False: the loss calls the modules with their own parameters instead of swapping
        # in a functional copy on every call.
        return dict(clip_epsilon=ppo.clip_epsilon, entropy_coeff=ppo.entropy_coeff,
                    # 0, not None: TorchRL reads None as 1 when a critic network is given
                    critic_coeff=ppo.critic_coeff if critic else 0.0, loss_critic_type="l2",
                    normalize_advantage=normalize_advantage, clip_value=ppo.clip_value,
                    estimator_coeff=ppo.estimator_coeff, functional=False)

    def _make_optimizer(self, params, lr: float) -> torch.optim.Optimizer:
        return torch.optim.Adam(params, lr=lr, fused=True)

    def _make_collector(self):
        common = dict(frames_per_batch=self.frames_per_batch, total_frames=-1, policy_device=self.device,
                      env_device="cpu", storing_device="cpu", exploration_type=ExplorationType.RANDOM,
                      auto_register_policy_transforms=False)
        if self.workers == 1 and not self.async_collection:
            self.env = make_env(self.task)
            # return_same_td: the batch is the collector's own buffer (no copy of every map per
            # iteration); the next collection overwrites it, after this iteration is done with it.
            # the same numbers as self.policy, without TorchRL's per-call wrapping
            features = MAP_FEATURES in getattr(self.value, "optional_keys", [])
            sampler = SamplingPolicy(self.policy, write_features=features)
            if self._in_process:
                spec = self.env.observation_spec
                shapes = {k: tuple(spec[k].shape[1:]) for k in self.value.in_keys}
                self._critic_process = CriticProcess(
                    self.critic_net, self.networks, shapes, num_envs=self.num_envs, steps=self.ppo.steps_per_env,
                    loss_kwargs=self._loss_kwargs(), max_grad_norm=self.ppo.max_grad_norm,
                    learning_rate=self.ppo.learning_rate)
                sampler = RecordingPolicy(sampler, self._critic_process)
            return StoringCollector(self.env, sampler, stored_keys=self.stored_keys(), return_same_td=True, **common)
        # One env batch per process; env state stays in the workers.
        # Asynchronous: the learner trains while the workers step, so it keeps a core of its own.
        tasks = worker_tasks(self.task, self.workers, reserve=1 if self.async_collection else 0)
        factories = [partial(make_env, t) for t in tasks]
        # num_threads: TorchRL would otherwise give this process (cores - workers) torch threads
        common["num_threads"] = torch.get_num_threads()
        if self.async_collection:
            return MultiAsyncCollector(factories, self.policy, **common)
        return MultiSyncCollector(factories, self.policy, **common)

    _METRIC_KEYS = (REWARD_TERMS, ob.LIN_VEL_TARGET, keys.COMMAND, keys.FOOT_SWING, keys.FOOT_OBSTACLE_CONTACT,
                    keys.BODY_CONTACT)
    """What :meth:`_batch_metrics` reads of each step's ``"next"`` half."""

    def stored_keys(self) -> list:
        """The keys of a collected step that the learner reads: the loss's and the critic's inputs at
        the root, the critic's inputs, reward, flags and logged data at ``"next"`` (a key naming a
        sub-tensordict keeps all of it; with ``ppo.critic_process`` the critic's root inputs go to
        its process instead). The in-process collector stores these alone."""
        value_keys = list(self.value.in_keys)
        root = [k for k in self._loss_keys if k not in ("advantage", "value_target", "state_value", "sample_log_prob")]
        root += list(getattr(self.value, "optional_keys", []))  # the map features, for a critic that reads them
        flags = ["reward", "done", "terminated", "truncated"]
        return list(dict.fromkeys(root + ([] if self._in_process else value_keys) + [("collector", "traj_ids")]
                                  + [("next", k) for k in flags + value_keys + list(self._METRIC_KEYS)]))

    # ------------------------------------------------------------------ helpers
    @property
    def log_std_param(self) -> torch.nn.Parameter:
        return next(p for n, p in self.policy.named_parameters() if "scale" in n or "log" in n)

    def curriculum_metrics(self) -> dict[str, float]:
        if self.env is None:  # the envs live in worker processes
            return {}
        t = self.env.transform
        out = {}
        for tr in t:
            if tr.__class__.__name__ == "VelocityCommand":
                out["command_coverage"] = tr.curriculum.coverage
                out["command_max_vx"] = tr.curriculum.max_forward()
            if tr.__class__.__name__ == "DensityCurriculumTransform":
                out["density_mean"] = float(tr.curriculum.density.mean())
        return out

    # ------------------------------------------------------------------ one iteration
    def iteration(self) -> dict[str, float]:
        """Collect one batch and update; returns the iteration's metrics (``time/<part>``: seconds
        spent in each part of this iteration)."""
        watch = Stopwatch(self.clock)
        t0 = time.perf_counter()
        process = self._critic_process
        with watch("collect"):
            if process is not None:
                process.begin_batch()
            data = next(self._iterator)  # [N, T], or [W, N/W, T] from several workers
            if data.batch_dims == 3:
                data = data.reshape(-1, data.shape[-1])
        t_collect = time.perf_counter() - t0
        n, T = data.batch_size
        with watch("bookkeeping"):
            nxt = data["next"]
            ends = (nxt["reward"][..., 0], nxt["done"][..., 0], nxt["terminated"][..., 0])
            if isinstance(self.episodes, TrajectoryEpisodes):
                self.episodes.update(*ends, data["collector", "traj_ids"])
            else:
                self.episodes.update(*ends)
            metrics = self._batch_metrics(data)
        t1 = time.perf_counter()
        value = None
        if process is not None:
            with watch("critic_wait"):  # the critic process's values of this batch (after its update of the last)
                value = process.values()
        with watch("gae"), torch.no_grad():
            data = data.copy().to(self.device)  # new keys go into this copy, not into the collector's buffer
            data["next", "reward"] = data["next", "reward"] * self.ppo.reward_scale
            self._advantage(data, value)
        update = self._update(data.reshape(-1), watch)
        with watch("normalizers"):
            self._update_normalizers(data)
        if process is not None:
            with watch("critic_handover"):
                process.train(data["value_target"], *self._minibatch_log)
                self._minibatch_log = None
        if self.env is None:
            with watch("weight_sync"):
                self.collector.update_policy_weights_()
        t_update = time.perf_counter() - t1
        self.iterations += 1
        self.env_steps += n * T
        metrics.update(update)
        metrics.update(self.episodes.pop())
        metrics.update(self.curriculum_metrics())
        metrics.update({f"time/{k}": v for k, v in watch.seconds.items()})
        metrics.update({"iteration": self.iterations, "env_steps": self.env_steps, "collect_s": t_collect,
                        "update_s": t_update, "steps_per_s": n * T / (t_collect + t_update),
                        "collect_steps_per_s": n * T / t_collect, "learning_rate": self.learning_rate})
        return metrics

    def _batch_metrics(self, data: TensorDictBase) -> dict[str, float]:
        nxt = data["next"]
        out = {"reward": float(nxt["reward"].mean())}
        for name in nxt[REWARD_TERMS].keys():
            out[f"reward/{name}"] = float(nxt[REWARD_TERMS, name].mean())
        vel = nxt[ob.LIN_VEL_TARGET]
        cmd = nxt[keys.COMMAND]
        out["forward_velocity"] = float(vel[..., 0].mean())
        out["command_vx"] = float(cmd[..., 0].mean())
        out["velocity_error"] = float((vel[..., :2] - cmd[..., :2]).norm(dim=-1).mean())
        swing = nxt[keys.FOOT_SWING].float()
        hits = nxt[keys.FOOT_OBSTACLE_CONTACT].float()
        out["foot_obstacle_rate"] = float(hits.mean())
        out["body_contact_rate"] = float(nxt[keys.BODY_CONTACT].float().any(-1).float().mean())
        out["swing_fraction"] = float(swing.mean())
        return out

    _LOGGED = ("loss_objective", "loss_critic", "loss_entropy", "estimator_mse", "kl_approx", "clip_fraction",
               "entropy")
    _LOGGED_ACTOR = tuple(k for k in _LOGGED if k != "loss_critic")

    def _update(self, flat: TensorDictBase, watch: Stopwatch | None = None) -> dict[str, float]:
        """``epochs`` passes of ``minibatches`` clipped-PPO steps over the flat batch, in a fresh
        random order each epoch (``minibatch_steps`` steps in all when set)."""
        ppo = self.ppo
        watch = watch or Stopwatch()
        size = flat.shape[0]
        mb = size // ppo.minibatches
        critic_rows = max(1, round(ppo.critic_fraction * mb))
        # Only what the loss reads: the "next" half would be copied with every shuffle.
        flat = flat.select(*self._loss_keys, strict=False)
        extra = {}
        if self.async_collection and ppo.proximal:
            with watch("proximal"):
                extra = self._reweight_to_proximal(flat, mb)
        stats = []
        steps = ppo.update_steps
        rows, rates, norms = [], [], []  # for the critic process: each step's rows, learning rate, actor norm
        logged = self._LOGGED_ACTOR if self._in_process else self._LOGGED  # the process reports the critic's loss
        for epoch in range(ppo.epochs):
            # drawn for every epoch, run or not: the generator moves as in the full schedule
            perm = torch.randperm(size, generator=self.generator).to(self.device)
            for k in range(min(ppo.minibatches, steps - epoch * ppo.minibatches)):
                with watch("minibatch"):
                    # index_select copies whole rows: 2× faster than advanced indexing on the maps
                    idx = perm[k * mb:(k + 1) * mb]
                    batch = flat.apply(lambda x, i=idx: x.index_select(0, i), batch_size=[mb])
                if self._in_process:
                    self.optimizer.zero_grad(set_to_none=True)
                    rows.append(idx)
                    rates.append(self.learning_rate)
                    with watch("loss"):  # forward and backward, each thread on half the minibatch
                        losses = self._split_actor_step(batch)
                elif self._actor_loss is not None:
                    self.optimizer.zero_grad(set_to_none=True)
                    # a shallow copy (or the first rows, a view): the critic writes state_value into it
                    critic_batch = batch.clone(False) if critic_rows == mb else batch[:critic_rows]
                    critic = self._critic_pool().submit(self._critic_step, critic_batch) if self._critic_beside \
                        else None
                    try:
                        with watch("loss"):  # the actor's part; the critic's runs beside it
                            losses = self._actor_loss(batch)
                            total = losses["loss_objective"] + losses["loss_entropy"] + losses["loss_estimator"]
                        with watch("backward"):
                            total.backward()
                        if critic is None:
                            with watch("critic"):
                                loss_critic = self._critic_step(critic_batch)
                        else:
                            with watch("critic_wait"):  # the critic's thread, when it finishes after the actor's
                                loss_critic = critic.result()
                    except BaseException as error:
                        # wait first: no gradient may land after the raise
                        critic_error = critic.exception() if critic is not None else None
                        if critic_error is not None and critic_error is not error:
                            error.add_note(f"the critic's thread raised too: {critic_error!r}")
                        raise
                    losses.set("loss_critic", loss_critic)
                else:
                    with watch("loss"):
                        losses = self.loss(batch)
                        total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"] \
                            + losses["loss_estimator"]
                    with watch("backward"):
                        self.optimizer.zero_grad(set_to_none=True)
                        total.backward()
                # Sample estimate of KL(old ‖ current) on this minibatch, before its step.
                kl = float(losses["kl_approx"])
                with watch("optimizer"):
                    if self._in_process:
                        grad_norm = self._clip_actor_jointly(len(norms), norms)
                    else:
                        grad_norm = torch.nn.utils.clip_grad_norm_(self._params, ppo.max_grad_norm, foreach=True)
                    self.optimizer.step()
                    self._adapt_lr(kl)
                if self.env is None and self.async_collection and ppo.weights_every_minibatch:
                    with watch("weight_sync"):
                        self.collector.update_policy_weights_()
                stats.append(torch.stack([losses[key].detach().reshape(()) for key in logged] + [grad_norm]))
        mean = torch.stack(stats).mean(0).tolist()
        out = dict(zip(logged + ("grad_norm",), mean))
        if self._in_process:
            self._minibatch_log = (rows, rates, norms, critic_rows)
            last = self._critic_process.last_stats  # the critic's update of the previous batch
            out["loss_critic"] = last.loss_critic if last is not None else float("nan")
            out["critic_grad_norm"] = sum(last.grad_norms) / len(last.grad_norms) if last else float("nan")
        out["approx_kl"] = out.pop("kl_approx")
        out.update(extra)
        with torch.no_grad():
            out["explained_variance"] = explained_variance(flat["state_value"].reshape(-1),
                                                           flat["value_target"].reshape(-1))
            out["action_std"] = float(torch.exp(self.log_std_param).mean())
        return out

    def _advantage(self, data: TensorDictBase, value: torch.Tensor | None = None) -> TensorDictBase:
        """GAE of a collected batch (the critic's pass split over two threads with ``critic_beside_actor``;
        ``value``: the root states' values, when the critic process computed them)."""
        if value is not None or not self._critic_beside:
            return self.gae(data, value=value)
        return self.gae(data, self._critic_pool())

    def _split_actor_step(self, batch: TensorDictBase) -> TensorDictBase:
        """The actor's loss and backward pass on ``batch`` in two threads, half the rows each: the
        advantage standardised over the whole minibatch first (as the loss does), each half's loss
        weighted by its share of the rows, so the gradients add up to the whole minibatch's (to
        rounding). Returns the losses and statistics as row-weighted means of the halves'."""
        adv = self._actor_loss._maybe_normalize_advantage(batch.get("advantage"), batch, update_norm=False)
        batch.set("advantage", adv)
        size = batch.shape[0]
        half = size // 2
        parts = (batch[:half], batch[half:])
        shares = (half / size, (size - half) / size)
        first = self._critic_pool().submit(self._half_actor_step, 0, parts[0], shares[0])
        try:
            second = self._half_actor_step(1, parts[1], shares[1])
        except BaseException:
            first.exception()  # wait: no gradient may land after the raise
            raise
        other = first.result()
        return TensorDict({k: other[k] * shares[0] + second[k] * shares[1] for k in self._LOGGED_ACTOR}, batch_size=[])

    def _half_actor_step(self, which: int, batch: TensorDictBase, share: float) -> TensorDictBase:
        losses = self._half_losses[which](batch)
        total = losses["loss_objective"] + losses["loss_entropy"] + losses["loss_estimator"]
        (total * share).backward()
        return losses.select(*self._LOGGED_ACTOR).detach()

    def _clip_actor_jointly(self, step: int, actor_norms: list[float]) -> torch.Tensor:
        """Clip the actor's gradient at minibatch step ``step`` as the joint clip of both networks
        would, with the critic's gradient norm of the same step one update earlier (the critic's
        step of this update runs later, in its process, and clips by the exact joint norm with the
        actor's norm appended here to ``actor_norms``). Returns the joint norm used."""
        grads = [p.grad for p in self._params if p.grad is not None]
        norm = torch.nn.utils.get_total_norm(grads, foreach=True)
        actor_norms.append(float(norm))
        last = self._critic_process.last_stats
        critic = last.grad_norms[step] if last is not None and step < len(last.grad_norms) else 0.0
        joint = torch.sqrt(norm.square() + critic ** 2)
        torch.nn.utils.clip_grads_with_norm_(self._params, self.ppo.max_grad_norm, joint, foreach=True)
        return joint

    def _critic_pool(self) -> ThreadPoolExecutor:
        if self._critic_thread is None:
            self._critic_thread = ThreadPoolExecutor(1, thread_name_prefix="critic", initializer=torch.set_num_threads,
                                                     initargs=(torch.get_num_threads(),))
        return self._critic_thread

    def _critic_step(self, batch: TensorDictBase) -> torch.Tensor:
        """The critic's loss on ``batch`` (``critic_coeff`` × clipped value loss) and its backward pass."""
        loss, _, _ = self.loss.loss_critic(batch)  # writes state_value into the caller's shallow clone
        loss = loss.mean()
        loss.backward()
        return loss.detach()

    @torch.no_grad()
    def _reweight_to_proximal(self, flat: TensorDictBase, chunk: int) -> dict[str, float]:
        """Decoupled PPO for a batch collected partly one update behind (asynchronous collection): the
        clipped ratio and the KL that adapts the learning rate are taken to the *proximal* policy,
        the learner's at the start of this update, instead of the behaviour policy that acted, and
        each advantage is weighted by π_prox / π_behav (clipped to ``max_importance_weight``), the
        importance weight between the two. Without it the clip and the KL also see the updates the
        collector missed. The loss then standardises the weighted advantages per minibatch (TorchRL's
        ``normalize_advantage``), so the weight acts before the standardisation; the weights stay
        within about 1 % of 1 on average in stage 1 (``importance_weight``). Stage 1 of the cpu
        preset (benchmarks/learning_speed.py, README): without it no seed walked within 0.7 M env
        steps; with it one seed of two walked after 0.6 M, in pairs and alone on the cores alike;
        the synchronous trainer walks after 0.3–0.4 M. Sets new entries in ``flat`` (the tensors
        it held are not written into); returns metrics."""
        key = self.loss.tensor_keys.sample_log_prob
        behaviour = flat.get(key)
        parts = []
        for start in range(0, flat.shape[0], chunk):  # minibatch-sized passes stay in cache
            td = flat[start:start + chunk].select(*self.actor_net.in_keys)
            parts.append(self.policy.get_dist(td).log_prob(flat.get("action")[start:start + chunk]))
        proximal = torch.cat(parts).reshape(behaviour.shape)
        log_ratio = proximal - behaviour
        ratio = log_ratio.exp()
        weight = ratio.clamp(max=self.ppo.max_importance_weight)
        flat.set(key, proximal)
        advantage = flat.get("advantage")
        flat.set("advantage", advantage * weight.reshape(*weight.shape, *([1] * (advantage.ndim - weight.ndim))))
        return {"staleness_kl": float((-log_ratio).mean()), "importance_weight": float(weight.mean()),
                "importance_weight_clipped": float((ratio > self.ppo.max_importance_weight).float().mean())}

    def _adapt_lr(self, kl: float) -> None:
        ppo = self.ppo
        if not math.isfinite(kl):
            return
        if kl > 2.0 * ppo.desired_kl:
            self.learning_rate = max(ppo.lr_bounds[0], self.learning_rate / 1.5)
        elif kl < 0.5 * ppo.desired_kl:
            self.learning_rate = min(ppo.lr_bounds[1], self.learning_rate * 1.5)
        for g in self.optimizer.param_groups:
            g["lr"] = self.learning_rate

    @torch.no_grad()
    def _update_normalizers(self, data: TensorDictBase) -> None:
        """Both normalisers' statistics over the batch, v̂ from the updated estimator. With
        ``critic_beside_actor`` the critic's thread estimates v̂ for half the rows beside this
        thread's half (the same numbers as one pass), then updates the critic's normaliser; with
        ``critic_process`` that thread estimates half and the critic's process updates its own."""
        a, c = self.actor_net, self.critic_net
        command, behaviour, proprio = data[ob.OBS_COMMAND], data[ob.OBS_BEHAVIOUR], data[ob.OBS_PROPRIO]
        footholds = data[ob.OBS_FOOTHOLDS] if ob.OBS_FOOTHOLDS in a.in_keys else None
        critic_vector = None if self._in_process else c.vector(command, behaviour, proprio, data[ob.CRITIC_STATE])
        if not ((self._critic_beside or self._in_process) and data.shape[0] > 1):
            a.normalizer.update(a.vector(command, behaviour, a.estimate_velocity(proprio), proprio, footholds))
            if critic_vector is not None:
                c.normalizer.update(critic_vector)
            return
        half = data.shape[0] // 2
        pool = self._critic_pool()
        rest = pool.submit(_estimate_without_grad, a, proprio[half:])
        critic = pool.submit(c.normalizer.update, critic_vector) if critic_vector is not None else None
        try:
            v_hat = torch.cat([a.estimate_velocity(proprio[:half]), rest.result()])
            a.normalizer.update(a.vector(command, behaviour, v_hat, proprio, footholds))
        finally:
            if critic is not None:
                critic.result()  # no statistics may change after this returns or raises

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Everything needed to continue exactly: networks, optimiser, env and transform state,
        the collector's carried step, RNG states, counters (tensors and plain containers only).

        With several workers or asynchronous collection the envs live in other processes: their
        state is not saved and a resumed run restarts them (networks, optimiser and counters
        continue)."""
        env_part = {} if self.env is None else {"env": env_state_dict(self.env),
                                                "carrier": self.collector._carrier.clone().to_dict()}
        optimizer, process_part = self.optimizer.state_dict(), {}
        if self._critic_process is not None:  # first: the process finishes the update handed to it
            optimizer = _merge_optimizer_states(optimizer, self._critic_process.optimizer_state())
            last = self._critic_process.last_stats  # the actor's next clip reads them
            process_part = {"critic_grad_norms": list(last.grad_norms) if last is not None else []}
        return {**env_part, **process_part,
            "actor": self.actor_net.state_dict(),
            "critic": self.critic_net.state_dict(),
            "policy": self.policy.state_dict(),
            "optimizer": optimizer,
            "learning_rate": self.learning_rate,
            "iterations": self.iterations,
            "env_steps": self.env_steps,
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "episodes": self.episodes.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict` (of a trainer with or without ``ppo.critic_process``: the
        optimiser's state is saved as one Adam over the actor's and then the critic's parameters)."""
        process = self._critic_process
        if process is not None:
            process.optimizer_state()  # no update handed over earlier may land after this load
        self.actor_net.load_state_dict(state["actor"])
        self.critic_net.load_state_dict(state["critic"])
        self.policy.load_state_dict(state["policy"])
        if process is not None:
            actor_state, critic_state = _split_optimizer_state(state["optimizer"], len(self._params))
            self.optimizer.load_state_dict(actor_state)
            process.load_optimizer_state(critic_state)
            norms = state.get("critic_grad_norms") or []  # none in a checkpoint of the critic in this process
            process.last_stats = CriticTrainStats(float("nan"), tuple(norms)) if norms else None
        else:
            self.optimizer.load_state_dict(state["optimizer"])
        self.learning_rate = state["learning_rate"]
        self.iterations, self.env_steps = state["iterations"], state["env_steps"]
        self.generator.set_state(state["generator"])
        if self.env is not None and "env" in state:  # the episodes go on; in new processes they start afresh
            self.episodes.load_state_dict(state["episodes"])
            load_env_state_dict(self.env, state["env"])
            carrier = TensorDict.from_dict(state["carrier"], batch_size=self.collector._carrier.batch_size)
            self.collector._carrier.update(carrier)
        torch.set_rng_state(state["torch_rng"])

    def close(self) -> None:
        threads = torch.get_num_threads()
        self.collector.shutdown()
        if self._critic_thread is not None:
            self._critic_thread.shutdown()
            self._critic_thread = None
        if self._critic_process is not None:
            self._critic_process.close()
            self._critic_process = None
        # A multi-process collector's shutdown raises this process's torch threads (to the cores'
        # count): several times slower updates when other jobs share the cores.
        torch.set_num_threads(threads)


def _merge_optimizer_states(actor: dict, critic: dict) -> dict:
    """One Adam state over the actor's parameters and then the critic's, from the two optimisers'
    (``ppo.critic_process``): the layout of the single optimiser a trainer without it saves."""
    first = len(actor["param_groups"][0]["params"])
    count = first + len(critic["param_groups"][0]["params"])
    state = dict(actor["state"])
    state.update({first + i: v for i, v in critic["state"].items()})
    return {"state": state, "param_groups": [{**actor["param_groups"][0], "params": list(range(count))}]}


def _split_optimizer_state(merged: dict, first: int) -> tuple[dict, dict]:
    """:func:`_merge_optimizer_states` undone: the first ``first`` parameters' state, then the rest's."""
    (group,) = merged["param_groups"]
    count = len(group["params"])
    if not 0 < first < count:
        raise ValueError(f"optimiser state of {count} parameters cannot hold {first} actor parameters and a critic's")
    state = merged["state"]
    actor = {"state": {i: state[i] for i in range(first) if i in state},
             "param_groups": [{**group, "params": list(range(first))}]}
    critic = {"state": {i - first: state[i] for i in range(first, count) if i in state},
              "param_groups": [{**group, "params": list(range(count - first))}]}
    return actor, critic


def worker_tasks(task: TaskConfig, workers: int, reserve: int = 0) -> list[TaskConfig]:
    """``task`` split over ``workers`` processes: N/W envs each, their own seeds (transforms, env
    and sensor noise), the cores shared (less ``reserve`` cores kept for the learner)."""
    import os
    from dataclasses import replace

    n = task.env.num_envs // workers
    threads = max(1, ((os.cpu_count() or 1) - reserve) // workers)
    return [replace(task, seed=task.seed + 1000 * w,
                    env=replace(task.env, num_envs=n, seed=task.env.seed + 1000 * w, nthread=threads),
                    sensor=replace(task.sensor, seed=task.sensor.seed + 1000 * w))
            for w in range(workers)]


def _unique(params):
    seen, out = set(), []
    for p in params:
        if id(p) not in seen:
            seen.add(id(p))
            out.append(p)
    return out


# ---------------------------------------------------------------------- env state (for resume)
def env_state_dict(env) -> dict:
    """The transformed env's complete state: the base env's, the transforms' buffers, generators
    and curricula."""
    base = env.base_env
    out = {"base": base.state_dict_full(), "transforms": {}}
    for i, tr in enumerate(env.transform):
        entry = {"buffers": {k: v.clone() for k, v in tr.named_buffers() if v is not None}}
        if getattr(tr, "generator", None) is not None:
            entry["generator"] = tr.generator.get_state()
        for attr in ("curriculum",):
            obj = getattr(tr, attr, None)
            if obj is not None and hasattr(obj, "state_dict"):
                entry[attr] = obj.state_dict()
        extra = getattr(tr, "extra_state", None)
        if callable(extra):
            entry["extra"] = extra()
        out["transforms"][str(i)] = entry
    return out


def load_env_state_dict(env, state: dict) -> None:
    env.base_env.load_state_dict_full(state["base"])
    for i, tr in enumerate(env.transform):
        entry = state["transforms"][str(i)]
        for name, value in entry["buffers"].items():
            _set_buffer(tr, name, value.clone())
        if "generator" in entry:
            tr.generator.set_state(entry["generator"])
        if "curriculum" in entry:
            tr.curriculum.load_state_dict(entry["curriculum"])
        if "extra" in entry:
            tr.load_extra_state(entry["extra"])


def _set_buffer(module: torch.nn.Module, dotted: str, value: torch.Tensor) -> None:
    *path, name = dotted.split(".")
    for p in path:
        module = getattr(module, p)
    module._buffers[name] = value


@torch.no_grad()
def velocity_probe(policy, task: TaskConfig, *, command: float = 0.4, seconds: float = 10.0,
                   num_envs: int = 64, density: float | None = None, seed: int = 12345) -> dict[str, float]:
    """Walk ``num_envs`` fresh envs of ``task`` at a fixed forward command with the policy's mean
    action for ``seconds``; returns the mean forward speed of the envs not yet fallen (the step of
    a fall included; after a 1 s start-up, m/s) and the fraction that fell. Noise-free
    observations, the given density."""
    from dataclasses import replace

    from semloco.rl.commands import CommandConfig, DensityConfig

    env_cfg = replace(task.env, num_envs=num_envs, seed=seed,
                      density=task.density.maximum if density is None else density, max_density=None)
    probe = replace(task, env=env_cfg, command=CommandConfig(fixed=(command, 0.0, 0.0)),
                    density=DensityConfig(enabled=False), observation=replace(task.observation, noise=False))
    env = make_env(probe)
    td = env.reset()
    alive = torch.ones(num_envs, dtype=torch.bool)
    speed_sum, count = 0.0, 0
    steps = int(round(seconds / 0.02))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(steps):
            td = env.step(policy(td))
            nxt = td["next"]
            if t >= 50:
                v = nxt[ob.LIN_VEL_TARGET][:, 0]
                speed_sum += float(v[alive].sum())
                count += int(alive.sum())
            alive &= ~nxt["terminated"].reshape(-1)
            td = env.step_mdp(td)
    env.close()
    return {"probe_command": command, "probe_forward_velocity": speed_sum / max(count, 1),
            "probe_fall_rate": float((~alive).float().mean()), "probe_seconds": seconds,
            "probe_density": env_cfg.density}
