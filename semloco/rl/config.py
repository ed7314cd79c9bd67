"""Training configuration: stages, presets and command-line overrides.

A :class:`TrainConfig` is a frozen tree of dataclasses. Presets (``smoke``, ``cpu``, ``cpu-long``,
``paper``) are functions returning one; ``--set a.b=value`` overrides rebuild it with
:func:`dataclasses.replace` (never mutation), coercing ``value`` to the field's type.
"""

from __future__ import annotations

import ast
import collections.abc
import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass, replace

from semloco.envs import EnvConfig
from semloco.envs.catalogue import CLASS_NAMES
from semloco.rl.commands import CommandConfig, DensityConfig
from semloco.rl.networks import NetworkConfig
from semloco.rl.ppo import PPOConfig
from semloco.rl.task import ABLATIONS, TaskConfig, ablate

STAGE1_CLASSES = ("cable", "smartphone", "power_bank", "tablet", "notebook", "small_box")
"""Stage 1 draws from fewer classes; stage 2 uses the whole catalogue ("more varied")."""


@dataclass(frozen=True)
class StageConfig:
    """One training stage."""

    name: str
    obstacle_mode: str
    """``"virtual"`` (stage 1), ``"movable"`` (stage 2: rigid bodies the robot can push) or
    ``"rigid"`` (immovable static boxes)."""
    density: DensityConfig
    """Obstacle-density curriculum of the stage."""
    obstacle_classes: tuple[str, ...] = CLASS_NAMES
    max_env_steps: int = 10_000_000
    """Budget in env steps (the stage ends at whichever budget runs out first)."""
    max_minutes: float = 60.0
    """Budget in wall-clock minutes."""
    stop_when_converged: bool = False
    """End early once forward tracking and falls meet ``converged_*`` for 10 iterations."""
    converged_velocity_ratio: float = 0.875
    """Mean forward velocity ≥ this × the mean commanded v_x."""
    converged_fall_rate: float = 0.05
    command_ranges: tuple[tuple[float, float], ...] | None = None
    """Command ranges of this stage (``CommandConfig.ranges``); None keeps the task's."""
    command_initial: tuple[tuple[float, float], ...] | None = None
    """Initial curriculum box of this stage (``CommandConfig.initial``); None keeps the task's."""
    time_fraction: float | None = None
    """Share of the run's ``TrainConfig.hours`` this stage gets, relative to the other active stages
    (None: in proportion to ``max_minutes``)."""


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run."""

    preset: str = "custom"
    seed: int = 0
    num_envs: int = 256
    nthread: int = 0
    """MuJoCo rollout threads (0: all cores)."""
    workers: int = 1
    """Collector processes (TorchRL ``MultiSyncCollector`` when > 1); they split ``num_envs``."""
    async_collection: bool = False
    """Collect in ``workers`` processes while the learner updates (TorchRL ``MultiAsyncCollector``);
    each iteration then trains on one process's ``num_envs / workers`` envs, one update off-policy."""
    torch_threads: int = 0
    """Intra-op threads of torch for the networks (0: torch's default)."""
    task: TaskConfig = TaskConfig()
    ppo: PPOConfig = PPOConfig()
    networks: NetworkConfig = NetworkConfig()
    stages: tuple[StageConfig, ...] = ()
    ablation: str | None = None
    """One of :data:`semloco.rl.task.ABLATIONS`, or None for the full method."""
    checkpoint_every: int = 25
    """Iterations between checkpoints (one is also written at the end of every stage)."""
    checkpoint_minutes: float = 5.0
    """Also write ``latest.pt`` once this many wall-clock minutes passed since the last one (0: off)."""
    hours: float | None = None
    """Wall-clock budget of the whole run in hours, split over the active stages by their
    ``time_fraction`` (time a stage leaves unused goes to the later ones); it replaces the stages'
    ``max_minutes``. None: each stage runs for its ``max_minutes``."""
    snapshot_every_steps: int = 0
    """Env steps between weights-only snapshots ``snapshots/<stage>_<env steps>.pt`` kept for
    learning curves measured by evaluation (``analysis/avoidance_curve.py``); 0 keeps none."""
    probe_seconds: float = 10.0
    """At each stage's end, walk fresh envs at a fixed 0.4 m/s command for this long with the mean
    action and record the speed and falls (0 disables)."""
    device: str = "auto"
    """``"auto"`` (CUDA for the networks when present), ``"cpu"`` or ``"cuda"``."""

    def __post_init__(self):
        if self.ablation is not None and self.ablation not in ABLATIONS:
            raise ValueError(f"ablation: {self.ablation!r} is not one of {ABLATIONS}")
        if self.num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        if self.hours is not None and not self.hours > 0:
            raise ValueError(f"hours: must be > 0 (or None), got {self.hours}")
        if not self.checkpoint_minutes >= 0:
            raise ValueError(f"checkpoint_minutes: must be >= 0, got {self.checkpoint_minutes}")
        if any(st.time_fraction is not None and not st.time_fraction > 0 for st in self.stages):
            raise ValueError("stages: time_fraction must be > 0 (or None)")

    def stage_task(self, index: int) -> TaskConfig:
        """The task of stage ``index``, ablation applied."""
        import os

        st = self.stages[index]
        nthread = self.nthread or (os.cpu_count() or 1)
        env = replace(self.task.env, num_envs=self.num_envs, nthread=nthread, seed=self.seed + 101 * index,
                      obstacle_mode=st.obstacle_mode, obstacle_classes=st.obstacle_classes,
                      density=st.density.start if st.density.enabled else st.density.maximum,
                      max_density=st.density.maximum)
        # One replace for both: a stage narrowing the ranges must be able to move the initial box
        # inside them (two replaces would validate the old box against the new ranges).
        overrides = {name: tuple(map(tuple, value)) for name, value in
                     (("ranges", st.command_ranges), ("initial", st.command_initial)) if value is not None}
        command = replace(self.task.command, **overrides)
        task = replace(self.task, env=env, density=st.density, command=command, seed=self.seed + 7 * index)
        return ablate(task, self.ablation) if self.ablation else task

    def stage_budget_s(self, index: int, elapsed_before_s: float) -> float:
        """Wall-clock seconds stage ``index`` may train, ``elapsed_before_s`` having gone to the
        active stages before it: its ``max_minutes``, or with ``hours`` its share of what is left."""
        st = self.stages[index]
        if self.hours is None:
            return 60.0 * st.max_minutes
        rest = [i for i in self.active_stages() if i >= index]
        weight = lambda i: (self.stages[i].time_fraction if self.stages[i].time_fraction is not None  # noqa: E731
                            else self.stages[i].max_minutes)
        left = max(0.0, 3600.0 * self.hours - elapsed_before_s)
        return left * weight(index) / sum(weight(i) for i in rest)

    def active_stages(self) -> list[int]:
        """Indices of the stages this run trains (``no-virtual-stage`` skips the virtual ones)."""
        idx = list(range(len(self.stages)))
        if self.ablation == "no-virtual-stage":
            idx = [i for i in idx if self.stages[i].obstacle_mode != "virtual"]
        return idx


def _stages(minutes1: float, minutes2: float, steps1: int, steps2: int, converge: bool) -> tuple[StageConfig, ...]:
    return (
        StageConfig("virtual", "virtual", DensityConfig(start=2.0, maximum=15.0, levels=8),
                    STAGE1_CLASSES, steps1, minutes1, stop_when_converged=converge),
        StageConfig("rigid", "movable", DensityConfig(start=5.0, maximum=25.0, levels=9),
                    CLASS_NAMES, steps2, minutes2),
    )


def preset(name: str) -> TrainConfig:
    """``smoke`` (about a minute on 2 cores), ``cpu`` (this kind of machine, about an hour),
    ``cpu-long`` (the same, 3.5 hours), ``cpu-avoid`` (``cpu`` with the stage-1 signal that learnt
    avoidance, :data:`CPU_AVOID_OVERRIDES`) or ``paper`` (4096 envs as in the paper)."""
    if name == "smoke":
        return TrainConfig(
            preset="smoke", num_envs=64,
            ppo=PPOConfig(steps_per_env=16, epochs=3, minibatches=2),
            networks=NetworkConfig(actor_hidden=(128, 64), critic_hidden=(128, 64), estimator_hidden=(64, 32),
                                   map_channels=(4, 8), map_features=16),
            stages=_stages(1.0, 0.25, 150_000, 30_000, converge=False),
            task=TaskConfig(env=EnvConfig(episode_length_s=5.0),
                            command=CommandConfig(initial=((0.3, 0.5), (-0.05, 0.05), (-0.1, 0.1)))),
            checkpoint_every=10,
        )
    if name == "cpu":
        # Measured on 2 cores (benchmarks/train_throughput.py): with the paper's [512, 256, 128] MLPs
        # and a (8, 16) map encoder the PPO update of 6144 steps takes ~2.2× longer than with these
        # sizes, and the update, not the simulation, bounds the steps a 20-minute stage gets.
        # 2 epochs × 4 minibatches: half the update of 4 × 4, and stage 1 walked after fewer env
        # steps (0.4 M against 0.5 M; 1 epoch: 0.6 M; benchmarks/learning_speed.py, README). Of
        # those 8 minibatch steps 6 are taken (1.5 passes): the update takes about a quarter less,
        # and on five seeds stage 1 walked no later than with 8 (docs/throughput.md, "Thirteenth
        # pass"). The results trained before this schedule pin ppo.minibatch_steps=8. The critic
        # trains in a process of its own beside the next collection (ppo.critic_process): 1.07-1.24x
        # the steps/s on 2 cores, and stage 1 walked within the spread of the preset without it
        # (docs/throughput.md, "Seventeenth pass"); the results trained before pin it false.
        return TrainConfig(
            preset="cpu", num_envs=256, torch_threads=1,
            ppo=PPOConfig(epochs=2, minibatch_steps=6, critic_process=True),
            networks=NetworkConfig(actor_hidden=(256, 128, 64), critic_hidden=(256, 128, 64),
                                   map_channels=(4, 8), map_features=32),
            stages=_stages(20.0, 40.0, 50_000_000, 50_000_000, True),
        )
    if name == "cpu-long":
        # The cpu preset for the README's results: 3.5 h on 2 cores, a third in stage 1 as in the
        # cpu preset (time, not env steps, ends the stages), a checkpoint every 5 minutes, meant to
        # run in pieces of an hour or two (--stop-after-hours, then --resume).
        cpu = preset("cpu")
        return replace(cpu, preset="cpu-long", hours=3.5, checkpoint_minutes=5.0,
                       stages=tuple(replace(st, max_env_steps=2_000_000_000) for st in cpu.stages))
    if name == "cpu-avoid":
        # The cpu preset with the stage-1 signal that learnt avoidance in the fewest steps (README,
        # "Which learning signal teaches placement", E8): C 0.44 x the blind walk's at rho 10 in
        # virtual mode after 4.08 M env steps, walking slowly (0.16 m/s under a 0.4 m/s command).
        cfg = apply_overrides(preset("cpu"), list(CPU_AVOID_OVERRIDES))
        return replace(cfg, preset="cpu-avoid")
    if name == "paper":
        return TrainConfig(preset="paper", num_envs=4096, stages=_stages(90.0, 210.0, 2_000_000_000, 2_000_000_000, True))
    raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")


PRESETS = ("smoke", "cpu", "cpu-long", "cpu-avoid", "paper")

CPU_AVOID_OVERRIDES = (
    "stages.0.max_env_steps=4080000", "stages.0.max_minutes=60", "stages.0.stop_when_converged=false",
    "snapshot_every_steps=340000",
    "task.reward.primary.2.weight=4.0",          # foothold_touchdown_exp, sigma (2 cm)^2
    "task.reward.penalties.12.weight=0.5",       # foot_obstacle_count
    "task.observation.footholds=true", "networks.foothold_inputs=true",
    "stages.0.command_initial=((0.3,0.5),(-0.1,0.1),(-0.3,0.3))",
    "stages.0.command_ranges=((0.3,0.5),(-0.1,0.1),(-0.3,0.3))",
    "ppo.minibatch_steps=8",                     # E8 trained before the cpu preset took 6
    "ppo.critic_process=false",                  # and with the critic in the learner
)
"""``cpu-avoid``: the overrides of the ``cpu`` preset that trained E8 (the README's commands)."""


def apply_overrides(config, overrides: list[str]):
    """``["ppo.learning_rate=3e-4", "stages.0.max_minutes=5"]`` applied with ``replace``.

    Each value is parsed for its field's annotated type, strictly: a value that does not parse
    (``stages.1.command_ranges=((-0.2,0.8``), an unknown field or an out-of-range index raises
    ``ValueError`` naming the override; so does a value the dataclass's own checks reject.
    Numbers: ``1e6`` is a valid int, ``1.5`` is not; NaN is never a value. Tuples, ``None`` and
    nested tuples are Python literals: ``((-0.2, 0.8), (-0.2, 0.2), (-0.5, 0.5))``.
    """
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value, e.g. ppo.learning_rate=3e-4")
        path, raw = item.split("=", 1)
        path = path.strip()
        if not path or any(not part for part in path.split(".")):
            raise ValueError(f"override {item!r}: expected key=value with a dotted field path")
        try:
            config = _replace_path(config, path.split("."), raw.strip(), path)
        except ValueError as e:
            message = str(e)
            raise ValueError(message if message.startswith("override ") else f"override {path!r}: {message}") from None
    return config


def _replace_path(obj, path: list[str], raw: str, full: str, hint=None):
    head, rest = path[0], path[1:]
    if isinstance(obj, tuple):
        if not head.isdigit():
            raise ValueError(f"override {full!r}: {head!r} is not an index (0 … {len(obj) - 1})")
        i = int(head)
        if i >= len(obj):
            raise ValueError(f"override {full!r}: index {i} is out of range ({len(obj)} entries)")
        items = list(obj)
        element = _tuple_element_type(hint, i)
        items[i] = (_replace_path(items[i], rest, raw, full, element) if rest
                    else _coerce(items[i], raw, full, element))
        return tuple(items)
    if not dataclasses.is_dataclass(obj):
        what = "None" if obj is None else type(obj).__name__
        raise ValueError(f"override {full!r}: {head!r} reaches into a {what} value, which has no fields")
    names = [f.name for f in dataclasses.fields(obj)]
    if head not in names:
        raise ValueError(f"override {full!r}: no field {head!r} (fields: {', '.join(names)})")
    current = getattr(obj, head)
    hint = _field_types(type(obj))[head]
    new = _replace_path(current, rest, raw, full, hint) if rest else _coerce(current, raw, full, hint)
    try:
        return replace(obj, **{head: new})
    except (ValueError, TypeError) as e:
        message = str(e)
        if message.startswith(f"{head}:"):  # the dataclass named the field already
            message = message[len(head) + 1:].lstrip()
        raise ValueError(f"override {full!r}: {message}") from None


@functools.lru_cache(maxsize=None)
def _field_types(cls) -> dict:
    return typing.get_type_hints(cls)


def _tuple_element_type(hint, index: int):
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return args[0]
        if index < len(args):
            return args[index]
    return None


def _coerce(current, raw: str, full: str, hint=None):
    """``raw`` (command-line text) as a value of the field's type ``hint``."""
    if hint is None:  # no annotation reached (not for our dataclasses): judge by the current value
        hint = typing.Any if current is None or isinstance(current, tuple) else type(current)
    if dataclasses.is_dataclass(hint) or (dataclasses.is_dataclass(current) and not _is_union(hint)):
        fields_ = ", ".join(f.name for f in dataclasses.fields(current if current is not None else hint))
        raise ValueError(f"override {full!r}: is a group of fields; set one of them ({fields_})")
    try:
        return _from_text(hint, raw)
    except _NoParse as e:
        raise ValueError(f"override {full!r}: expected {_type_name(hint)}, got {raw!r} ({e})") from None


class _NoParse(Exception):
    """What was expected, for the error message."""


def _is_union(hint) -> bool:
    return typing.get_origin(hint) in (typing.Union, types.UnionType)


def _from_text(hint, raw: str):
    if _is_union(hint):
        arms = typing.get_args(hint)
        if type(None) in arms and raw == "None":
            return None
        error = _NoParse("matches no arm")
        for arm in arms:
            if arm is type(None):
                continue
            try:
                return _from_text(arm, raw)
            except _NoParse as e:
                error = e
        raise error
    if hint is str:
        return raw
    if typing.get_origin(hint) is typing.Literal:
        if raw in typing.get_args(hint):
            return raw
        raise _NoParse("not one of the choices")
    if hint is bool:
        if raw.lower() in ("1", "true", "yes"):
            return True
        if raw.lower() in ("0", "false", "no"):
            return False
        raise _NoParse("not true/false/yes/no/1/0")
    if hint is int:
        try:
            return int(raw)
        except ValueError:
            pass
        try:
            value = float(raw)
        except ValueError:
            raise _NoParse("not a number") from None
        if math.isfinite(value) and value == int(value):
            return int(value)
        raise _NoParse("not a whole number")
    if hint is float:
        try:
            value = float(raw)
        except ValueError:
            raise _NoParse("not a number") from None
        if math.isnan(value):
            raise _NoParse("NaN is never a value")
        return value
    if typing.get_origin(hint) is collections.abc.Callable:
        raise _NoParse("a function cannot be set from the command line")
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        if hint is typing.Any:
            return raw
        raise _NoParse("not a Python literal: check the brackets and commas") from None
    return _check_literal(hint, value)


def _check_literal(hint, value):
    """``value`` (from ``ast.literal_eval``) checked against ``hint``, tuples normalised."""
    if hint is typing.Any:
        return value
    if _is_union(hint):
        for arm in typing.get_args(hint):
            try:
                return _check_literal(arm, value)
            except _NoParse:
                continue
        raise _NoParse(f"{value!r} is not a {_type_name(hint)}")
    if hint is type(None):
        if value is None:
            return None
        raise _NoParse(f"{value!r} is not None")
    origin = typing.get_origin(hint)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (tuple, list)):
            raise _NoParse(f"{value!r} is not a tuple")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_literal(args[0], v) for v in value)
        if len(value) != len(args):
            raise _NoParse(f"{value!r} has {len(value)} entries, expected {len(args)}")
        return tuple(_check_literal(a, v) for a, v in zip(args, value))
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise _NoParse(f"{value!r} is not a dict")
        args = typing.get_args(hint)
        if args:
            return {_check_literal(args[0], k): _check_literal(args[1], v) for k, v in value.items()}
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
            raise _NoParse(f"{value!r} is not a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _NoParse(f"{value!r} is not an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise _NoParse(f"{value!r} is not True/False")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise _NoParse(f"{value!r} is not a string")
        return value
    if typing.get_origin(hint) is typing.Literal:
        if value in typing.get_args(hint):
            return value
        raise _NoParse(f"{value!r} is not one of the choices")
    raise _NoParse("this type cannot be set from the command line")


def _type_name(hint) -> str:
    if isinstance(hint, type) and typing.get_origin(hint) is None:
        return hint.__name__
    return str(hint).replace("typing.", "").replace("semloco.", "")


def config_diff(a, b, prefix: str = "") -> list[str]:
    """Dotted paths of the leaf fields where two configs of the same shape differ."""
    if dataclasses.is_dataclass(a) and type(a) is type(b):
        out = []
        for f in dataclasses.fields(a):
            out += config_diff(getattr(a, f.name), getattr(b, f.name), f"{prefix}{f.name}.")
        return out
    if (isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b)
            and any(dataclasses.is_dataclass(x) for x in a)):
        out = []
        for i, (x, y) in enumerate(zip(a, b)):
            out += config_diff(x, y, f"{prefix}{i}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


RESUMABLE_FIELDS = ("checkpoint_every", "checkpoint_minutes", "probe_seconds", "torch_threads", "nthread", "hours",
                    "snapshot_every_steps", "ppo.critic_beside_actor")
"""Fields a ``--resume`` may change: budgets, bookkeeping and threads, nothing the saved state depends on."""
RESUMABLE_STAGE_FIELDS = ("max_env_steps", "max_minutes", "time_fraction", "stop_when_converged",
                          "converged_velocity_ratio", "converged_fall_rate")
"""Fields of any stage a ``--resume`` may change (budgets and the stopping rule); every field of a
stage that has not started yet may change too."""


def resume_conflicts(before: TrainConfig, after: TrainConfig, stage: int) -> list[str]:
    """Fields where ``after`` differs from ``before`` that a run resumed in stage ``stage`` cannot take."""
    bad = []
    for path in config_diff(before, after):
        parts = path.split(".")
        if path in RESUMABLE_FIELDS:
            continue
        if parts[0] == "stages" and len(parts) >= 3:
            if int(parts[1]) > stage or parts[2] in RESUMABLE_STAGE_FIELDS:
                continue
        bad.append(path)
    return bad


def validate(cfg: TrainConfig) -> TrainConfig:
    """Build every active stage's task (each dataclass checks its fields) before any work; raise
    ``ValueError`` naming the stage and field."""
    if not cfg.stages:
        raise ValueError("stages: a run needs at least one stage")
    if not cfg.active_stages():
        raise ValueError(f"ablation {cfg.ablation!r} leaves no stage to train")
    names = [st.name for st in cfg.stages]
    if len(set(names)) != len(names):
        raise ValueError(f"stages: stage names must differ (they name the checkpoints), got {names}")
    for name, value in (("checkpoint_every", cfg.checkpoint_every), ("workers", cfg.workers)):
        if value < 1:
            raise ValueError(f"{name}: must be >= 1, got {value}")
    if cfg.nthread < 0 or cfg.torch_threads < 0:
        raise ValueError("nthread and torch_threads: must be >= 0 (0: the default)")
    if cfg.num_envs % cfg.workers:
        raise ValueError(f"num_envs: {cfg.num_envs} envs do not split over workers={cfg.workers}")
    if not (math.isfinite(cfg.probe_seconds) and cfg.probe_seconds >= 0):
        raise ValueError(f"probe_seconds: must be a finite number >= 0, got {cfg.probe_seconds}")
    if cfg.device not in ("auto", "cpu", "cuda") and not cfg.device.startswith("cuda:"):
        raise ValueError(f"device: {cfg.device!r} is not 'auto', 'cpu' or 'cuda'")
    if cfg.networks.foothold_inputs != cfg.task.observation.footholds:
        raise ValueError(f"networks.foothold_inputs ({cfg.networks.foothold_inputs}) and "
                         f"task.observation.footholds ({cfg.task.observation.footholds}) must agree: the env "
                         f"writes obs_footholds exactly when the actor reads them")
    for i in cfg.active_stages():
        st = cfg.stages[i]
        if isinstance(st.obstacle_classes, str):
            raise ValueError(f"stages.{i}.obstacle_classes: expected a tuple of class names, got the string "
                             f"{st.obstacle_classes!r}")
        if st.max_env_steps < 1 or not st.max_minutes > 0:
            raise ValueError(f"stages.{i}: max_env_steps and max_minutes must be > 0")
        try:
            cfg.stage_task(i)
        except (ValueError, TypeError) as e:
            raise ValueError(f"stages.{i} ({st.name}): {e}") from None
    return cfg
