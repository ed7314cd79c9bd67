"""The optional compiled kernels (semloco.native) against the PyTorch code, on one real step.

    python benchmarks/native_kernels.py                              # the cpu preset's stage-1 task env, N = 256
    python benchmarks/native_kernels.py --set task.map_source=sensor  # maps with class labels
    python benchmarks/native_kernels.py --training 12                 # two trainers, iterations alternating
    python benchmarks/native_kernels.py --envs 1 4 16                 # also the search on the first n envs

One step of the task env is captured after 10 warm-up steps of an open-loop trot: the arguments
of its ``sample_map_layers`` and ``search_footholds`` calls. Each is then run with the kernels off
(PyTorch) and on (numba), the results compared bit for bit (the script stops if they differ), and
timed: thread CPU ms per call, median of interleaved calls, and the ratio native ÷ PyTorch. The
planner's culled collision test, the part of its search that the kernel replaces, is also timed
alone. ``--envs n …`` also times the search on the captured step's first ``n`` envs, the sizes the
planner searches in a partial reset (a few envs at a time), where a call's fixed costs weigh most.

``--training K`` then builds two trainers of the preset's stage 1 from the same seed and runs
their iterations alternately, one with the kernels on and one with them off (each with its own
copy of torch's global random state), so that the VM's moving speed hits both alike. It checks
that every iteration's training metrics agree exactly (the two runs are the same run) and prints
the median wall-clock seconds of an iteration each way, after one warm-up iteration (the first
compiles the kernels). Needs numba (``pip install -c constraints.txt -e ".[native]"``).
"""

from __future__ import annotations

import argparse
import time

import torch

from _common import add_task_env_arguments, capture_step, interleaved_thread_ms, load_average, machine, task_from_arguments
from semloco import native
from semloco.perception import sample_map_layers
from semloco.planning import footholds, search_footholds
from semloco.rl.task import make_env


def switched(flag: bool, fn):
    """``fn`` run with the kernels on (``True``) or off."""
    def call():
        with native.use(flag):
            return fn()
    return call


def compare(name: str, fn, reps: int) -> None:
    """Check that ``fn`` gives the same tensors both ways, then print both timings and their ratio."""
    off, on = switched(False, fn), switched(True, fn)
    t = time.perf_counter()
    compiled = on()
    first_s = time.perf_counter() - t
    reference = off()
    pairs = [(a, b) for a, b in zip(reference, compiled) if a is not None or b is not None]
    if not all(isinstance(a, torch.Tensor) and torch.equal(a, b) for a, b in pairs):
        raise SystemExit(f"{name}: the native kernel's results differ from PyTorch's")
    ms = interleaved_thread_ms({"torch": off, "native": on}, reps)
    print(f"{name:<44} {ms['torch']:>8.2f} {ms['native']:>8.2f} {ms['native'] / ms['torch']:>7.2f}"
          f"   (first call {first_s:.2f} s; the same {len(pairs)} tensors bit for bit)")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_task_env_arguments(p)
    p.add_argument("--reps", type=int, default=30, help="interleaved calls per timing (median)")
    p.add_argument("--training", type=int, default=0, metavar="K",
                   help="also K alternating iterations of two trainers, kernels on and off")
    p.add_argument("--envs", type=int, nargs="+", default=[], metavar="N",
                   help="also the search on the captured step's first N envs")
    a = p.parse_args()
    if a.reps < 1 or a.training < 0 or any(n < 1 for n in a.envs):
        p.error("--reps and every --envs must be >= 1 and --training >= 0")
    if not native.available():
        raise SystemExit("numba is not installed: pip install -c constraints.txt -e '.[native]'")
    torch.set_num_threads(1)
    _, task = task_from_arguments(a)
    env = make_env(task)
    try:
        with native.use(False):
            (pose, boxes, height, cost, valid, label, grid), search = capture_step(env, task.env.num_envs)
    finally:
        env.close()
    import numba

    print(f"machine: {machine()}; numba {numba.__version__}; load average {load_average()}")
    print(f"preset {a.preset}, stage {a.stage + 1}, N = {valid.shape[0]}, K = {valid.shape[1]} slots, "
          f"{int(valid.sum()) / valid.shape[0]:.1f} valid per env, grid {grid.shape}"
          + (", with class labels" if label is not None else ""))
    print(f"{'thread CPU ms per call (median)':<44} {'PyTorch':>8} {'native':>8} {'ratio':>7}")
    compare("sample_map_layers", lambda: sample_map_layers(pose, boxes, height, cost, valid, label, grid), a.reps)
    if search is None:
        print("the planner did not search this step: no planner rows")
    else:
        compare_planner(search, a.reps, a.envs)
    if a.training:
        compare_training(a)


def compare_planner(search, reps: int, subsets: list[int]) -> None:
    """The planner's rows: the whole search, then its culled collision test alone, then the search
    on the first ``n`` envs for each ``n`` in ``subsets``."""
    args, kwargs = search
    culled = {**kwargs, "method": "culled"}
    compare("search_footholds (culled)", lambda: search_footholds(*args, **culled), reps)
    # The collision test alone: the arguments search_footholds hands it.
    raibert_xy, base_pose, boxes_, box_valid = args[:4]
    raibert = raibert_xy.reshape(-1, 4, 2)
    leg_pose = footholds._per_leg_pose("base_pose", base_pose.to(raibert.dtype), raibert_xy.shape[:-2])
    centre, c, s = footholds._grid_world(leg_pose, raibert)
    flat = (centre, c, s, boxes_.reshape(raibert.shape[0], -1, 4), box_valid.reshape(raibert.shape[0], -1),
            kwargs["foot_radius"] + kwargs["margin"], kwargs["grid_size"], kwargs["resolution"])
    mask = footholds._culled_box_collisions(*flat)
    if not torch.equal(mask, native.culled_collisions(*flat)):
        raise SystemExit("the culled collision test: the native kernel's masks differ from PyTorch's")
    ms = interleaved_thread_ms({"torch": lambda: footholds._culled_box_collisions(*flat),
                                "native": lambda: native.culled_collisions(*flat)}, reps)
    print(f"{'  of which the culled collision test':<44} {ms['torch']:>8.2f} {ms['native']:>8.2f} "
          f"{ms['native'] / ms['torch']:>7.2f}   ({int(mask.sum()):,} colliding candidates, the same masks)")
    n_envs = args[0].shape[0]
    for n in subsets:
        def first(x, n=min(n, n_envs)):
            return x[:n].contiguous() if torch.is_tensor(x) and x.dim() > 0 and x.shape[0] == n_envs else x
        part_args, part_kwargs = [first(x) for x in args], {k: first(v) for k, v in culled.items()}
        compare(f"search_footholds on the first {min(n, n_envs)} env(s)",
                lambda a=part_args, k=part_kwargs: search_footholds(*a, **k), reps)


# Metrics that are clocks or loads, not training numbers: they differ between the two trainers.
_TIMING = ("time/", "steps_per_s", "collect_s", "update_s", "load")


def compare_training(a) -> None:
    from semloco.rl.config import apply_overrides, preset
    from semloco.rl.ppo import PPOTrainer

    cfg = apply_overrides(preset(a.preset), a.overrides)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    task = cfg.stage_task(a.stage)
    trainers, states = {}, {}
    for flag in (True, False):
        torch.manual_seed(cfg.seed)
        trainers[flag] = PPOTrainer(task, cfg.ppo, cfg.networks, workers=cfg.workers,
                                    async_collection=cfg.async_collection)
        states[flag] = torch.get_rng_state()
    seconds = {True: [], False: []}
    try:
        for i in range(a.training + 1):
            metrics = {}
            for flag in ((True, False) if i % 2 == 0 else (False, True)):
                torch.set_rng_state(states[flag])
                with native.use(flag):
                    t = time.perf_counter()
                    m = trainers[flag].iteration()
                    if i:  # the first iteration compiles the kernels: a warm-up
                        seconds[flag].append(time.perf_counter() - t)
                states[flag] = torch.get_rng_state()
                metrics[flag] = {k: v for k, v in m.items() if not any(t in k for t in _TIMING)}
            if metrics[True] != metrics[False]:
                differ = sorted(k for k in metrics[True] if metrics[True][k] != metrics[False].get(k))
                raise SystemExit(f"iteration {i}: the two trainers' metrics differ ({', '.join(differ[:6])})")
    finally:
        for trainer in trainers.values():
            trainer.close()
    on, off = (sorted(seconds[f])[len(seconds[f]) // 2] for f in (True, False))
    steps = trainers[True].env_steps // (a.training + 1)
    print(f"training, {a.training} alternating iterations of {steps:,} steps after a warm-up: the same metrics "
          f"every iteration; median s per iteration: PyTorch {off:.3f}, native {on:.3f}, ratio {on / off:.3f} "
          f"({steps / off:,.0f} → {steps / on:,.0f} steps/s); load average {load_average()}")


if __name__ == "__main__":
    main()
