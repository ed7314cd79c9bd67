"""The critic's update and values in a process of its own, beside the next collection
(``PPOConfig.critic_process``).

A synchronous collection leaves one of two cores idle about half the time: MuJoCo's rollout uses
both, the transforms and the policy one. A second Python *thread* cannot use that core, as the
transforms' hundreds of small torch operations hand the GIL back and forth with it at every call;
a process can. The collector needs only the actor, so the critic's update of batch k can run while
batch k+1 is collected, and the critic's values of batch k+1's states as each step arrives:

* iteration k: each collected step's critic inputs are copied into shared memory
  (:meth:`CriticProcess.record`), the process evaluates them (after finishing the update of batch
  k−1 and its normaliser); GAE takes those values (:meth:`CriticProcess.values`), the actor's update
  runs in the learner's two threads, then the process gets batch k's value targets, minibatch rows,
  learning rates and the actor's gradient norms (:meth:`CriticProcess.train`).
* the process: the critic's clipped value loss (TorchRL's ``ClipPPOLoss.loss_critic``), gradient
  clip and Adam step on each minibatch the actor's update drew, at the learning rate the actor's
  step used; then the critic normaliser's update over batch k; then the values of batch k+1.

So the critic sees the same minibatches, learning rates and normaliser statistics in the same order
as in the learner's thread. What differs is the joint gradient clip: the critic's step clips by the
joint norm exactly (the actor's norm at each step comes with the batch), but the actor's steps
cannot wait for the critic's, so the actor clips by its own norm joined with the critic's norm of
the same step one update earlier. The process runs at the lowest priority (``nice`` 19), so it
takes the idle core and yields to MuJoCo's threads.
The critic's parameters and normaliser live in shared memory: the learner's critic module is the
same tensors, up to date whenever the process waits for work (after :meth:`values` and
:meth:`optimizer_state`).
"""

from __future__ import annotations

import os
import traceback
from dataclasses import dataclass

import torch
import torch.multiprocessing as mp
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from semloco.rl import observation as ob
from semloco.rl.networks import CRITIC_IN_KEYS, Actor, Critic, CriticModule, NetworkConfig, make_actor, make_critic

MICRO_ROWS = 384
"""Rows of each forward + backward pass of the critic's update (a minibatch's gradient is summed
over passes of this size): a smaller working set beside MuJoCo's threads than a whole minibatch."""

VECTOR_KEYS = tuple(k for k in CRITIC_IN_KEYS if k != ob.CRITIC_MAPS)
"""The critic's vector inputs, in the order of :meth:`Critic.vector`."""


@dataclass(frozen=True)
class CriticTrainStats:
    """What the process reports of one batch's critic update."""

    loss_critic: float
    """The value loss (× ``critic_coeff``), mean over the minibatch steps."""
    grad_norms: tuple[float, ...]
    """The critic's gradient norm at each minibatch step, before the clip."""


class CriticProcess:
    """The learner's side of the critic process; see the module docstring.

    ``critic``: the learner's critic (own map encoder), moved to shared memory here;
    ``shapes``: each critic input's shape per env (``{key: (dims...)}``); ``num_envs`` N and
    ``steps`` T: a batch's size; ``loss_kwargs``: the PPO loss's (``critic_coeff``, ``clip_value``...);
    ``max_grad_norm`` and ``learning_rate``: the critic's clip and initial Adam rate.

    Per batch: :meth:`begin_batch`, then ``T`` calls of :meth:`record` (the collector's policy makes
    them), :meth:`values` ``[N, T, 1]``, then :meth:`train` once the actor's update has run.
    """

    def __init__(self, critic: Critic, networks: NetworkConfig, shapes: dict[str, tuple[int, ...]], *, num_envs: int,
                 steps: int, loss_kwargs: dict, max_grad_norm: float, learning_rate: float):
        if not critic.own_encoder:
            raise ValueError("critic_process needs a critic with its own map encoder (networks.critic_map_features='own')")
        missing = [k for k in CRITIC_IN_KEYS if k not in shapes]
        if missing:
            raise KeyError(f"critic_process: no shape for {missing}")
        self.num_envs, self.steps = num_envs, steps
        critic.share_memory()
        # [T, N, ...] per slot: a step's rows are contiguous; two slots, as batch k trains while k+1 fills
        self._inputs = [TensorDict({k: torch.zeros(steps, num_envs, *shapes[k]) for k in CRITIC_IN_KEYS},
                                   batch_size=[steps, num_envs]).share_memory_() for _ in range(2)]
        self._values = [torch.zeros(steps, num_envs, 1).share_memory_() for _ in range(2)]
        self._targets = [torch.zeros(steps, num_envs, 1).share_memory_() for _ in range(2)]
        ctx = _context()
        self._steps_ready = ctx.Semaphore(0)
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, name="semloco-critic", daemon=True,
                                    args=(child, os.getpid(), self._steps_ready, critic, networks, self._inputs,
                                          self._values, self._targets, loss_kwargs, max_grad_norm, learning_rate))
        self._process.start()
        child.close()
        self._slot, self._t, self._armed = 0, 0, False
        self.last_stats: CriticTrainStats | None = None
        """The most recent batch's critic update, once the process has reported it."""
        self._expect("ready")

    # ---------------------------------------------------------------- a batch
    def begin_batch(self) -> None:
        """The next ``T`` :meth:`record` calls are this batch's steps 0 … T−1."""
        if self._armed:
            raise RuntimeError("CriticProcess.begin_batch: the last batch did not end (an iteration was interrupted); "
                               "the trainer cannot go on, load its last checkpoint into a new one")
        self._t, self._armed = 0, True
        self._send("collect", self._slot)

    def record(self, tensordict: TensorDictBase) -> None:
        """Copy one collected step's critic inputs (root keys, ``[N, ...]``) for the process; a no-op
        outside a batch (the collector's first call of its policy, which infers the output keys)."""
        if not self._armed:
            return
        if self._t >= self.steps:
            raise RuntimeError(f"CriticProcess.record: more than {self.steps} steps in one batch")
        row = self._inputs[self._slot]
        for k in CRITIC_IN_KEYS:
            row.get(k)[self._t].copy_(tensordict.get(k))
        self._t += 1
        self._steps_ready.release()

    @property
    def pid(self) -> int:
        """The process's id (its CPU time is in ``/proc/<pid>/stat``)."""
        return self._process.pid

    def values(self) -> torch.Tensor:
        """The critic's values ``[N, T, 1]`` of this batch's states (waits for the process)."""
        if not self._armed or self._t != self.steps:
            raise RuntimeError(f"CriticProcess.values: {self._t} of {self.steps} steps recorded")
        self._expect("values")
        self._armed = False
        return self._values[self._slot].transpose(0, 1).clone()

    def train(self, value_target: torch.Tensor, rows: list[torch.Tensor], learning_rates: list[float],
              actor_norms: list[float], critic_rows: int) -> None:
        """Hand over this batch's critic update and return at once: ``value_target [N, T, 1]``, the
        rows of each minibatch step in the flat ``[N·T]`` order of the learner's batch (the critic
        reads the first ``critic_rows`` of each), the learning rate of each step and the actor's
        gradient norm at each (the critic's clip takes the joint norm of both)."""
        if not len(rows) == len(learning_rates) == len(actor_norms):
            raise ValueError(f"CriticProcess.train: {len(rows)} minibatches, {len(learning_rates)} learning rates, "
                             f"{len(actor_norms)} actor norms")
        self._targets[self._slot].copy_(value_target.transpose(0, 1))
        self._send("train", self._slot, [r.clone() for r in rows], list(learning_rates), list(actor_norms),
                   int(critic_rows))
        self._slot ^= 1

    # ---------------------------------------------------------------- checkpoints
    def optimizer_state(self) -> dict:
        """The critic's Adam state (after any update handed over: the shared parameters are then current)."""
        if self._armed:
            raise RuntimeError("CriticProcess: no state in the middle of a batch")
        self._send("state")
        return self._expect("state")[1]

    def load_optimizer_state(self, state: dict) -> None:
        self._send("load", state)
        self._expect("loaded")

    def close(self) -> None:
        """Stop the process once it has finished the update handed to it (the critic's parameters are
        then final), or at once if it waits for the steps of an interrupted batch."""
        if self._process.is_alive():
            try:
                self._send("stop")
            except (BrokenPipeError, OSError):
                pass
            self._process.join(timeout=0.5 if self._armed else 120)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(timeout=5)
        self._conn.close()

    # ---------------------------------------------------------------- messages
    def _send(self, *message) -> None:
        self._conn.send(message)

    def _expect(self, kind: str):
        """Read the process's replies up to the next ``kind`` one (keeping the training reports)."""
        while True:
            if not self._conn.poll(600):
                raise TimeoutError(f"the critic process sent no {kind!r} reply in 10 minutes")
            reply = self._conn.recv()
            if reply[0] == "error":
                raise RuntimeError(f"the critic process failed:\n{reply[1]}")
            if reply[0] == "trained":
                self.last_stats = CriticTrainStats(reply[1], tuple(reply[2]))
                continue
            if reply[0] != kind:
                raise RuntimeError(f"the critic process replied {reply[0]!r}, expected {kind!r}")
            return reply


# -------------------------------------------------------------------- the process
def _context():
    """A fork server that has imported this module: each critic process after the first starts in a
    fraction of a second instead of importing torch and TorchRL anew (spawn's cost, ~3 s)."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload([__name__])
    return ctx


def _alive(pid: int) -> bool:
    """Whether the learner's process still runs (a killed one may linger as a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: whether the number is taken
        try:
            os.kill(pid, 0)
        except (ProcessLookupError, PermissionError):
            return False
        return True


def _serve(conn, parent: int, steps_ready, critic: Critic, networks: NetworkConfig, inputs, values, targets,
           loss_kwargs: dict, max_grad_norm: float, learning_rate: float) -> None:
    try:
        os.nice(19)
    except OSError:
        pass
    torch.set_num_threads(1)
    try:
        worker = _Worker(critic, networks, inputs, values, targets, loss_kwargs, max_grad_norm, learning_rate)
        conn.send(("ready",))
        while True:
            message = conn.recv()
            kind = message[0]
            if kind == "stop":
                return
            if kind == "collect":
                if not worker.evaluate(message[1], steps_ready, parent):
                    return  # the learner is gone
                conn.send(("values",))
            elif kind == "train":
                conn.send(("trained", *worker.train(*message[1:])))
            elif kind == "state":
                conn.send(("state", worker.optimizer.state_dict()))
            elif kind == "load":
                worker.optimizer.load_state_dict(message[1])
                conn.send(("loaded",))
            else:
                raise ValueError(f"unknown message {kind!r}")
    except (EOFError, KeyboardInterrupt):
        return
    except BaseException:
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:
            pass


class _Worker:
    def __init__(self, critic: Critic, networks: NetworkConfig, inputs, values, targets, loss_kwargs: dict,
                 max_grad_norm: float, learning_rate: float):
        from semloco.rl.ppo import SemLocoPPOLoss  # ppo imports this module

        self.critic, self.inputs, self.values, self.targets = critic, inputs, values, targets
        self.value: CriticModule = make_critic(critic)
        # TorchRL's loss needs a policy; only its critic term runs here
        policy = make_actor(Actor(networks))
        self.loss = SemLocoPPOLoss(policy, self.value, **loss_kwargs)
        self.params = list(critic.parameters())
        self.optimizer = torch.optim.Adam(self.params, lr=learning_rate, fused=True)
        self.max_grad_norm = max_grad_norm

    @torch.no_grad()
    def evaluate(self, slot: int, steps_ready, parent: int) -> bool:
        """The values of each step of a batch as the learner records it; ``False`` if the learner's
        process ended first (a SIGKILL leaves no pipe message to wake this one)."""
        td, out = self.inputs[slot], self.values[slot]
        for t in range(td.shape[0]):
            while not steps_ready.acquire(timeout=1.0):
                if not _alive(parent):
                    return False
            out[t].copy_(self.value(td[t].select(*self.value.in_keys)).get("state_value"))
        return True

    def train(self, slot: int, rows: list[torch.Tensor], learning_rates: list[float], actor_norms: list[float],
              critic_rows: int):
        td = self.inputs[slot]
        T, N = td.shape
        flat = td.reshape(-1)
        old, target = self.values[slot].reshape(-1, 1), self.targets[slot].reshape(-1, 1)
        losses, norms = [], []
        for idx, lr, actor_norm in zip(rows, learning_rates, actor_norms):
            idx = idx[:critic_rows]
            r = (idx % T) * N + idx // T  # the learner's row n·T + t is this buffer's t·N + n
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            self.optimizer.zero_grad(set_to_none=True)
            loss = 0.0
            for start in range(0, r.shape[0], MICRO_ROWS):
                part = r[start:start + MICRO_ROWS]
                batch = flat.apply(lambda x: x.index_select(0, part), batch_size=[part.shape[0]])
                batch.set("state_value", old.index_select(0, part))
                batch.set("value_target", target.index_select(0, part))
                value_loss, _, _ = self.loss.loss_critic(batch)
                value_loss = value_loss.mean() * (part.shape[0] / r.shape[0])
                value_loss.backward()
                loss = loss + value_loss.detach()
            # the clip of the joint norm, as one optimiser over both networks clips: the actor's part
            # of the sum of squares came with the step
            grads = [p.grad for p in self.params if p.grad is not None]
            norm = torch.nn.utils.get_total_norm(grads, foreach=True)
            joint = torch.sqrt(norm.square() + actor_norm ** 2)
            torch.nn.utils.clip_grads_with_norm_(self.params, self.max_grad_norm, joint, foreach=True)
            norms.append(float(norm))
            self.optimizer.step()
            losses.append(loss.detach())
        # the normaliser's statistics over the batch in the learner's [N, T] order, as the learner's thread does
        with torch.no_grad():
            self.critic.normalizer.update(self.critic.vector(*(td.get(k).transpose(0, 1) for k in VECTOR_KEYS)))
        return float(torch.stack(losses).mean()), norms


class RecordingPolicy(TensorDictModuleBase):
    """The collector's policy with each step's critic inputs handed to a :class:`CriticProcess`
    first (:meth:`CriticProcess.record`); otherwise ``policy`` itself: its keys, modules and numbers.

    Example:
        >>> collecting = RecordingPolicy(SamplingPolicy(make_actor(Actor())), critic_process)
        >>> # td: the actor's inputs and the critic's (obs_*, critic_state [N, 41], critic_maps [N, 2, 30, 24])
        >>> collecting(td)["action"].shape
        torch.Size([N, 12])
    """

    def __init__(self, policy: TensorDictModuleBase, recorder: CriticProcess):
        super().__init__()
        self.policy = policy
        self._recorder = [recorder]  # not a submodule
        self.in_keys = list(dict.fromkeys(list(policy.in_keys) + list(CRITIC_IN_KEYS)))
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._recorder[0].record(tensordict)
        return self.policy(tensordict)
