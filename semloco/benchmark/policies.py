"""Policies the benchmark evaluates: built-in references and trained checkpoints.

``load_policy(spec)`` turns a command-line policy spec into an :class:`EvalPolicy`:

* ``"stand"``: the zero action (the robot holds its default pose); it never walks, so it checks
  the protocol's bookkeeping (D = 0, S = 0, no footsteps);
* ``"blind-walk"``: the scripted open-loop walk of :mod:`semloco.scripted` (joint trajectories
  from the gait clock, no perception), the benchmark's reference for the step collision rate of a
  policy that cannot see;
* ``"planned-walk"``: the same walk placing every swing foot closed loop on the planner's target
  (:class:`semloco.scripted.PlannedWalk`, ground-truth obstacles): the ceiling of the foothold
  planner with a controller that lands where it is told;
* a path to a training checkpoint (``*.pt`` of :mod:`semloco.rl.train`), optionally named as
  ``NAME=PATH``: the actor's mean action (deterministic), run on the observation, map and planner
  settings the checkpoint's stage was trained with.

Every policy is a TensorDict module that reads the transformed env's output and writes
``action [N, 12]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from semloco import robot
from semloco.rl.networks import LIN_VEL_ESTIMATE, Actor
from semloco.rl.task import TaskConfig

BUILTIN_POLICIES: tuple[str, ...] = ("stand", "blind-walk", "planned-walk")


@dataclass
class EvalPolicy:
    """A policy ready for evaluation."""

    name: str
    """Row label of the results table."""
    module: TensorDictModuleBase
    """Reads the env output, writes ``action [N, 12]``."""
    task: TaskConfig
    """Task settings the policy expects (observation, maps, planner, gait); the protocol replaces
    its env, command and curricula."""
    source: str
    """``"builtin"`` or the checkpoint path."""


class StandPolicy(TensorDictModuleBase):
    """Zero action: PD targets at the default pose. Writes ``action [N, 12]``.

    Example:
        >>> td = StandPolicy()(env.reset())
        >>> td["action"].abs().max()
        tensor(0.)
    """

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = [], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set("action", torch.zeros(*tensordict.batch_size, robot.NUM_JOINTS))


class ActorPolicy(TensorDictModuleBase):
    """The trained actor's mean action (what the Gaussian policy outputs in deterministic mode).

    Reads the actor's ``in_keys`` (:func:`semloco.rl.networks.actor_in_keys`); writes ``action [N, 12]`` and the velocity
    estimate ``lin_vel_estimate [N, 3]``.
    """

    def __init__(self, actor: Actor):
        super().__init__()
        self.actor = actor.eval()
        self.in_keys, self.out_keys = list(actor.in_keys), ["action", LIN_VEL_ESTIMATE]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc, v_hat = self.actor(*[tensordict.get(k) for k in self.in_keys])
        tensordict.set("action", loc)
        tensordict.set(LIN_VEL_ESTIMATE, v_hat)
        return tensordict


def load_actor(path: str | Path, flag: str = "checkpoint") -> tuple[Actor, TaskConfig, dict]:
    """Actor, the task of its stage and the raw checkpoint of a training checkpoint ``path``.

    Raises ``ValueError`` (:class:`semloco.rl.train.CheckpointError`) naming ``flag`` when the file
    is missing, unreadable, not a semloco checkpoint or does not fit its own config.
    """
    from semloco.rl.train import CheckpointError, checkpoint_config, read_checkpoint

    ck = read_checkpoint(path, flag)
    cfg = checkpoint_config(ck, flag)
    actor = Actor(cfg.networks)
    try:
        actor.load_state_dict(ck["trainer"]["actor"])
        task = cfg.stage_task(int(ck["stage"]))
    except (KeyError, RuntimeError, ValueError, IndexError, TypeError) as e:
        raise CheckpointError(f"{flag}: {str(path)!r} does not fit the config it records "
                              f"({str(e).strip().splitlines()[0][:120] if str(e).strip() else type(e).__name__})") from None
    return actor.eval(), task, ck


def load_policy(spec: str) -> EvalPolicy:
    """A built-in name (:data:`BUILTIN_POLICIES`), a checkpoint path, or ``NAME=PATH``."""
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"policy: expected a built-in name or a checkpoint path, got {spec!r}")
    if spec == "stand":
        return EvalPolicy("stand", StandPolicy(), TaskConfig(), "builtin")
    if spec in ("blind-walk", "planned-walk"):
        from semloco.planning.transforms import GaitClockConfig
        from semloco.scripted import PlannedWalk, ScriptedWalk

        walk = ScriptedWalk() if spec == "blind-walk" else PlannedWalk()
        # the clock (which the walk reads) and the planner run the walk's gait
        return EvalPolicy(spec, walk, TaskConfig(gait=GaitClockConfig(behaviour=walk.config.behaviour())),
                          "builtin")
    name, sep, path = spec.partition("=")
    if not sep:
        name, path = _checkpoint_name(Path(spec)), spec
    if not Path(path).is_file():
        raise ValueError(f"--policy: {spec!r} is neither a built-in policy ({', '.join(BUILTIN_POLICIES)}) "
                         f"nor an existing checkpoint file ({path!r} does not exist)")
    actor, task, _ = load_actor(path, "--policy")
    return EvalPolicy(name, ActorPolicy(actor), task, str(path))


def _checkpoint_name(path: Path) -> str:
    """``runs/cpu/rigid.pt`` → ``cpu/rigid``: the run folder tells checkpoints of one name apart."""
    return f"{path.parent.name}/{path.stem}" if path.parent.name else path.stem


def unique_names(policies: list[EvalPolicy]) -> None:
    """Raise ``ValueError`` when two policies share a row label."""
    seen: dict[str, str] = {}
    for p in policies:
        if p.name in seen:
            raise ValueError(f"policy: two policies are named {p.name!r} ({seen[p.name]} and {p.source}); "
                             f"name them with NAME=PATH")
        seen[p.name] = p.source
