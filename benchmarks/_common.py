"""Helpers shared by the benchmark scripts (timing and a moving open-loop action)."""

from __future__ import annotations

import platform
import time

import torch


def machine() -> str:
    """A one-line description of the machine the numbers come from."""
    import os

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    from semloco import native

    kernels = "on" if native.enabled() else "off"
    return (f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} torch threads, "
            f"semloco.native kernels {kernels}")


def load_average(fields: int = 3) -> str:
    """The machine's load average over 1, 5 and 15 minutes (the first ``fields`` of them), as
    ``/proc/loadavg`` gives it, or ``"n/a"``: whether other jobs shared the cores."""
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:fields])
    except OSError:
        return "n/a"


def stepping_action(step: int, n: int, amplitude: float = 0.6, frequency: float = 2.0) -> torch.Tensor:
    """An open-loop trot in place: thighs and calves swing in diagonal pairs (``[n, 12]``).

    Moving feet make contacts come and go as they do in training, unlike a robot standing still.
    """
    t = step * 0.02
    phase = torch.tensor([0.0, 0.5, 0.5, 0.0]) * 2 * torch.pi  # FL, FR, RL, RR
    s = torch.sin(2 * torch.pi * frequency * t + phase)
    a = torch.zeros(n, 4, 3)
    a[:, :, 1] = amplitude * s
    a[:, :, 2] = -amplitude * s.clamp(min=0)
    return a.reshape(n, 12)


def step_open_loop(env, td, n: int, steps: int, start: int = 0):
    """Step ``env`` (``n`` envs) ``steps`` times with :func:`stepping_action` from step ``start``;
    returns the last root tensordict."""
    for i in range(start, start + steps):
        td["action"] = stepping_action(i, n)
        td = env.step_mdp(env.step(td))
    return td


def interleaved(fn_a, fn_b, rounds: int, steps: int) -> tuple[float, float]:
    """Median seconds per call of ``fn_a`` and ``fn_b``, timed in alternating blocks so that a
    background load hits both alike."""
    ta, tb = [], []
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(steps):
            fn_a()
        ta.append((time.perf_counter() - t) / steps)
        t = time.perf_counter()
        for _ in range(steps):
            fn_b()
        tb.append((time.perf_counter() - t) / steps)
    ta.sort()
    tb.sort()
    return ta[len(ta) // 2], tb[len(tb) // 2]


def interleaved_thread_ms(rows: dict, reps: int, clock=time.thread_time) -> dict[str, float]:
    """Median thread CPU ms per call of each function in ``rows`` (name → function), the calls
    interleaved round by round so that a drift in the machine's speed hits them alike. Thread CPU
    time holds a call's whole work when torch runs on one thread (the cpu presets); a call that
    also works in other threads needs ``clock=time.perf_counter`` (wall clock)."""
    times = {name: [] for name in rows}
    for _ in range(reps):
        for name, fn in rows.items():
            t = clock()
            fn()
            times[name].append(clock() - t)
    return {name: 1e3 * sorted(ts)[len(ts) // 2] for name, ts in times.items()}


def add_task_env_arguments(parser) -> None:
    """``--preset``, ``--stage``, ``--nthread`` and ``--set``: which task env a benchmark steps."""
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--stage", type=int, default=0, help="0: stage 1 (virtual obstacles), 1: stage 2")
    parser.add_argument("--nthread", type=int, default=1, help="MuJoCo rollout threads")
    parser.add_argument("--set", dest="overrides", action="append", default=[])


LEARNER_CRITIC = "ppo.critic_process=false"
"""The override that keeps the critic in the learner's process (in a thread beside the actor's): the
trainer of the passes before the seventeenth, whose parts the benchmarks that time them take apart."""


def task_from_arguments(a):
    """The preset's config (``--set`` applied) and its ``--stage`` task with MuJoCo on ``--nthread``
    threads, from the arguments of :func:`add_task_env_arguments`."""
    from dataclasses import replace

    from semloco.rl.config import apply_overrides, preset

    cfg = apply_overrides(preset(a.preset), a.overrides)
    task = cfg.stage_task(a.stage)
    return cfg, replace(task, env=replace(task.env, nthread=a.nthread))


def time_method(obj, method: str, seconds: dict, key: str, clock=time.perf_counter) -> None:
    """Add the ``clock`` seconds of every call of ``obj.method`` to ``seconds[key]``. The wrapper is
    an instance attribute of this ``obj`` only (TorchRL calls the env's and the transforms' hooks
    as ``self.base_env._step``, ``t._step``, …, so it sees them)."""
    inner = getattr(obj, method)

    def timed(*args, **kwargs):
        t = clock()
        try:
            return inner(*args, **kwargs)
        finally:
            seconds[key] = seconds.get(key, 0.0) + clock() - t
    setattr(obj, method, timed)


def time_forward(module, seconds: dict, key: str, clock=time.perf_counter) -> None:
    """Add the ``clock`` seconds of every forward pass of ``module`` to ``seconds[key]`` (hooks)."""
    start = {}

    def done(*_):
        seconds[key] = seconds.get(key, 0.0) + clock() - start["t"]

    module.register_forward_pre_hook(lambda *_: start.update(t=clock()))
    module.register_forward_hook(done)


def capture_step(env, n: int) -> tuple[tuple, tuple]:
    """The arguments of the maps' and the planner's calls in one step of ``env`` after 10 warm-up
    steps of an open-loop trot: ``(sample_map_layers args, (search_footholds args, kwargs))``."""
    from semloco.perception import transform as maps_transform
    from semloco.planning import transforms as planner_transform

    maps_args, search_args = [], []
    kept_maps, kept_search = maps_transform.sample_map_layers, planner_transform.search_footholds

    def maps(*args):
        maps_args.append(args)
        return kept_maps(*args)

    def search(*args, **kwargs):
        search_args.append((args, kwargs))
        return kept_search(*args, **kwargs)

    td = step_open_loop(env, env.reset(), n, 10)
    maps_transform.sample_map_layers, planner_transform.search_footholds = maps, search
    try:
        step_open_loop(env, td, n, 1, start=10)
    finally:
        maps_transform.sample_map_layers, planner_transform.search_footholds = kept_maps, kept_search
    if not maps_args:
        raise SystemExit("the task env's TerrainMaps did not rasterise this step")
    return maps_args[-1], (search_args[-1] if search_args else None)


def network_minibatch_arguments(doc: str):
    """Parse ``--networks preset|paper``, ``--batch`` and ``--reps`` for a benchmark that times the
    networks on one minibatch; set one torch thread (the cpu presets') and seed 0. Returns the
    arguments and the :class:`~semloco.rl.networks.NetworkConfig` they name."""
    import argparse

    from semloco.rl.config import preset
    from semloco.rl.networks import NetworkConfig

    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--networks", choices=("preset", "paper"), default="preset",
                   help="the cpu preset's networks or the paper's sizes")
    p.add_argument("--batch", type=int, default=1536, help="minibatch size (the cpu preset's)")
    p.add_argument("--reps", type=int, default=15)
    a = p.parse_args()
    if a.reps < 1 or a.batch < 1:
        p.error("--reps and --batch must be >= 1")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return a, (preset("cpu").networks if a.networks == "preset" else NetworkConfig())


def random_network_inputs(n: int) -> tuple[torch.Tensor, ...]:
    """Random inputs of ``n`` rows for the actor and the critic: ``(command, behaviour, proprio,
    critic_state, maps)`` in their shapes (values do not change the networks' cost)."""
    from semloco.geometry import MAP_SHAPE
    from semloco.rl import observation as ob

    parts = dict(ob.OBS_PARTS)
    return (torch.randn(n, parts["command"]), torch.randn(n, parts["behaviour"]), torch.randn(n, ob.PROPRIO_ENV_DIM),
            torch.randn(n, ob.CRITIC_STATE_DIM), torch.randn(n, 2, *MAP_SHAPE))
