"""What one core's network pass loses when the other core works too: alone, two threads, two processes.

    python benchmarks/core_sharing.py                  # cpu preset's networks, minibatch 1 536
    python benchmarks/core_sharing.py --networks paper

With ``ppo.critic_beside_actor`` the actor's and the critic's forward + backward passes run in two
threads, one per core, and each takes longer than it does alone. This tells apart the two reasons
it could: the GIL (a thread waits while the other runs Python; its CPU time stays, its wall clock
grows) and the cores themselves (shared caches, memory bandwidth, or two vCPUs on one physical
core: the CPU time itself grows). It times one forward + backward of the actor (estimator, map
CNN, MLP) on a minibatch of random inputs, one torch thread each:

* alone, in this process;
* two copies at once, in two threads of this process;
* two copies at once, in two processes (no GIL shared).

Each copy calls the pass over the same window of wall clock (both start at a barrier and stop at
the same deadline, so neither runs its last calls alone), and the script prints each copy's
milliseconds per call, wall clock and thread CPU (copy 0 the faster of a pair): the median of
``--reps`` ÷ 5 rounds of a 1.5 s window, each round running the three arrangements in turn.
"""

from __future__ import annotations

import multiprocessing as mp
import statistics
import threading
import time

import torch

from _common import load_average, machine, network_minibatch_arguments, random_network_inputs
from semloco.rl.networks import Actor

WARMUP = 3
WINDOW_S = 1.5


def actor_pass(networks, n: int):
    """A fresh actor and a function running its forward + backward on ``n`` random rows."""
    net = Actor(networks)
    command, behaviour, proprio, _, maps = random_network_inputs(n)
    args = (command, behaviour, proprio, maps)

    def call():
        net.zero_grad(set_to_none=True)
        loc, v_hat, _ = net.forward_with_features(*args)
        (loc.square().sum() + v_hat.square().sum()).backward()
    return call


def timed(call, start=None) -> tuple[float, float]:
    """(wall, thread CPU) ms per call, calling ``call`` from the warm-up's end until ``WINDOW_S``
    later; ``start``: a barrier to wait at first, so that two copies share the window (the
    monotonic clock is the same in every process of the machine)."""
    torch.set_num_threads(1)
    for _ in range(WARMUP):
        call()
    if start is not None:
        start.wait()
    wall, cpu = time.perf_counter(), time.thread_time()
    deadline, calls = wall + WINDOW_S, 0
    while calls == 0 or time.perf_counter() < deadline:
        call()
        calls += 1
    return 1e3 * (time.perf_counter() - wall) / calls, 1e3 * (time.thread_time() - cpu) / calls


def two_threads(networks, n: int) -> list[tuple[float, float]]:
    calls, out = [actor_pass(networks, n) for _ in range(2)], [None, None]
    start = threading.Barrier(2)

    def run(i):
        out[i] = timed(calls[i], start)
    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def _process(networks, n: int, start, results) -> None:
    results.put(timed(actor_pass(networks, n), start))


def two_processes(networks, n: int) -> list[tuple[float, float]]:
    # fork: this process runs torch on one thread, so no OpenMP pool exists to be lost in the child
    ctx = mp.get_context("fork")
    start, results = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_process, args=(networks, n, start, results)) for _ in range(2)]
    for p in procs:
        p.start()
    out = [results.get() for _ in procs]
    for p in procs:
        p.join()
        if p.exitcode != 0:
            raise SystemExit(f"a timing process exited with code {p.exitcode}")
    return sorted(out)


def main():
    a, networks = network_minibatch_arguments(__doc__)
    rounds = max(1, a.reps // 5)
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"networks: {a.networks}; minibatch {a.batch}; actor forward + backward, ms per call "
          f"(wall / thread CPU), median of {rounds} rounds of a {WINDOW_S} s window")
    rows: dict[str, list[list[tuple[float, float]]]] = {"alone": [], "two threads": [], "two processes": []}
    alone_pass = actor_pass(networks, a.batch)
    for _ in range(rounds):
        rows["alone"].append([timed(alone_pass)])
        rows["two threads"].append(sorted(two_threads(networks, a.batch)))
        rows["two processes"].append(two_processes(networks, a.batch))
    base_wall = statistics.median(r[0][0] for r in rows["alone"])
    base_cpu = statistics.median(r[0][1] for r in rows["alone"])
    print(f"{'arrangement':<15} {'copy':>5} {'wall ms':>9} {'CPU ms':>9} {'wall ÷ alone':>13} {'CPU ÷ alone':>12}")
    for name, runs in rows.items():
        for copy in range(len(runs[0])):
            wall = statistics.median(r[copy][0] for r in runs)
            cpu = statistics.median(r[copy][1] for r in runs)
            print(f"{name:<15} {copy:>5} {wall:>9.2f} {cpu:>9.2f} {wall / base_wall:>13.2f} {cpu / base_cpu:>12.2f}")


if __name__ == "__main__":
    main()
