"""The ground-truth maps over fixed-size tables, eager and compiled, against the kept code.

    python benchmarks/maps_padded.py                  # the cpu preset's stage-1 task env, N = 256
    python benchmarks/maps_padded.py --slack 4        # tables 4 cells wider than this step needs

:func:`semloco.perception.sample_map_layers` enumerates the (box, cell) pairs of a step as one
ragged list (``nonzero``, ``repeat_interleave``): its sizes depend on the data, which is where
``torch.compile`` splits its graphs. The formulation here has none: each env's valid box slots are
gathered into a table of ``KV`` rows (``topk`` of the valid flags), each box gets a window of
``WX × WY`` cells from its first reachable cell, and out-of-window or invalid pairs are masked.
A second form tests every cell against each of the ``KV`` gathered slots and takes two
max-reductions, with no scatter at all. The cell-centre arithmetic is the kept code's, so the
layers must come out bit-identical (checked before timing). ``KV``, ``WX`` and ``WY`` are the smallest that hold the captured step (the most
valid slots of an env, the widest windows), plus ``--slack`` cells: the most favourable fixed
sizes for this step. A real env would need bounds that hold every step.

Rows: thread CPU ms per call on one captured step (``sample_map_layers`` with the transform's
arguments, after 10 warm-up steps of an open-loop trot), median of interleaved calls, and the ratio
to the first row: the kept code (with class labels when the transform asks for them; the
fixed-size forms compute the height and cost layers only), then each fixed-size form in eager mode
and compiled (``dynamic=False``; the compile time is printed).
"""

from __future__ import annotations

import argparse
import time

import torch

from _common import load_average, machine, step_open_loop
from semloco.perception import transform as maps_transform
from semloco.perception.maps import _WINDOW_SLACK, MapGrid, sample_map_layers
from semloco.rl.config import preset
from semloco.rl.task import make_env


def windows(base_pose, boxes, grid: MapGrid):
    """Each box's first cell index and window length along heading x and y, ``[N, K]`` each: the
    kept code's arithmetic."""
    res = grid.resolution
    cos, sin = torch.cos(base_pose[:, 2:3]), torch.sin(base_pose[:, 2:3])
    half_x = 0.5 * (boxes[..., 2] - boxes[..., 0])
    half_y = 0.5 * (boxes[..., 3] - boxes[..., 1])
    dx = 0.5 * (boxes[..., 0] + boxes[..., 2]) - base_pose[:, 0:1]
    dy = 0.5 * (boxes[..., 1] + boxes[..., 3]) - base_pose[:, 1:2]
    u, v = cos * dx + sin * dy, -sin * dx + cos * dy
    eu = half_x * cos.abs() + half_y * sin.abs()
    ev = half_x * sin.abs() + half_y * cos.abs()

    def window(centre, extent, lo, count):
        first = torch.ceil((centre - extent - lo) / res - 0.5 - _WINDOW_SLACK)
        last = torch.floor((centre + extent - lo) / res - 0.5 + _WINDOW_SLACK)
        first, last = first.clamp(0, count).long(), last.clamp(-1, count - 1).long()
        return first, (last - first + 1).clamp(min=0)

    return (*window(u, eu, grid.x_min, grid.shape[0]), *window(v, ev, grid.y_min, grid.shape[1]))


def padded_layers(base_pose, boxes, box_height, box_cost, box_valid, *, grid: MapGrid, kv: int, wx: int, wy: int):
    """Height and cost layers ``[N, X, Y]`` over fixed-size tables (see the module docstring)."""
    n = box_valid.shape[0]
    nx, ny = grid.shape
    slot = torch.topk(box_valid.to(torch.int8), kv, dim=1, sorted=False).indices            # [N, KV]
    valid = box_valid.gather(1, slot)
    box = boxes.gather(1, slot[..., None].expand(-1, -1, 4))
    height, cost = box_height.gather(1, slot), box_cost.gather(1, slot)
    i0, ni, j0, nj = windows(base_pose, box, grid)
    a, b = torch.arange(wx), torch.arange(wy)
    in_window = (a[:, None] < ni[..., None, None]) & (b[None, :] < nj[..., None, None]) & valid[..., None, None]
    i = (i0[..., None, None] + a[:, None]).clamp(max=nx - 1)                                 # [N, KV, WX, 1]
    j = (j0[..., None, None] + b[None, :]).clamp(max=ny - 1)                                 # [N, KV, 1, WY]
    xs, ys = grid.axes(base_pose.dtype, base_pose.device)
    x, y = xs[i], ys[j]
    c, s = torch.cos(base_pose[:, 2:3])[..., None, None], torch.sin(base_pose[:, 2:3])[..., None, None]
    world_x = (c * x - s * y) + base_pose[:, 0, None, None, None]
    world_y = (s * x + c * y) + base_pose[:, 1, None, None, None]
    edge = box[..., None, None, :]
    inside = in_window & (world_x >= edge[..., 0]) & (world_x <= edge[..., 2]) \
        & (world_y >= edge[..., 1]) & (world_y <= edge[..., 3])
    cell = ((torch.arange(n, device=i.device)[:, None, None, None] * nx + i) * ny + j).reshape(-1)
    pair_height = torch.where(inside, height[..., None, None], -1.0).reshape(-1)
    top_height = torch.zeros(n * nx * ny, dtype=base_pose.dtype, device=base_pose.device)
    top_height.scatter_reduce_(0, cell, pair_height, reduce="amax", include_self=True)
    top = inside.reshape(-1) & (pair_height == top_height[cell])
    pair_cost = torch.where(top, cost[..., None, None].expand_as(inside).reshape(-1), 0.0)
    top_cost = torch.zeros_like(top_height).scatter_reduce_(0, cell, pair_cost, reduce="amax", include_self=True)
    return top_height.view(n, nx, ny), top_cost.view(n, nx, ny)


def dense_layers(base_pose, boxes, box_height, box_cost, box_valid, *, grid: MapGrid, kv: int):
    """Height and cost layers ``[N, X, Y]``: every cell against each of the env's ``KV`` gathered
    box slots, two max-reductions over the slots, no scatter."""
    slot = torch.topk(box_valid.to(torch.int8), kv, dim=1, sorted=False).indices
    valid = box_valid.gather(1, slot)
    box = boxes.gather(1, slot[..., None].expand(-1, -1, 4))[:, None, None]                  # [N, 1, 1, KV, 4]
    height, cost = box_height.gather(1, slot)[:, None, None], box_cost.gather(1, slot)[:, None, None]
    xs, ys = grid.axes(base_pose.dtype, base_pose.device)
    c, s = torch.cos(base_pose[:, 2:3])[:, :, None], torch.sin(base_pose[:, 2:3])[:, :, None]
    x, y = xs[None, :, None], ys[None, None, :]
    world_x = ((c * x - s * y) + base_pose[:, 0, None, None])[..., None]                     # [N, X, Y, 1]
    world_y = ((s * x + c * y) + base_pose[:, 1, None, None])[..., None]
    inside = valid[:, None, None] & (world_x >= box[..., 0]) & (world_x <= box[..., 2]) \
        & (world_y >= box[..., 1]) & (world_y <= box[..., 3])
    pair_height = torch.where(inside, height, 0.0)
    top_height = pair_height.amax(-1)
    top_cost = torch.where(inside & (pair_height == top_height[..., None]), cost, 0.0).amax(-1)
    return top_height, top_cost


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--slack", type=int, default=0, help="cells added to each window side of the tables")
    p.add_argument("--reps", type=int, default=30)
    a = p.parse_args()
    if a.slack < 0 or a.reps < 1:
        p.error("--slack must be >= 0 and --reps >= 1")
    torch.set_num_threads(1)
    task = preset(a.preset).stage_task(0)
    env = make_env(task)
    n = task.env.num_envs
    captured = []
    kept = maps_transform.sample_map_layers

    def capture(*args):
        captured.append(args)
        return kept(*args)

    td = step_open_loop(env, env.reset(), n, 10)
    maps_transform.sample_map_layers = capture
    try:
        step_open_loop(env, td, n, 1, start=10)
    finally:
        maps_transform.sample_map_layers = kept
    pose, boxes, height, cost, valid, label, grid = captured[-1]
    if not bool(valid.any()):
        raise SystemExit("the captured step has no valid obstacle: nothing to rasterise")
    i0, ni, j0, nj = windows(pose, boxes, grid)
    kv = int(valid.sum(1).max())
    wx = int(ni[valid].max()) + a.slack
    wy = int(nj[valid].max()) + a.slack
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"preset {a.preset}, stage 1, N = {n}, K = {valid.shape[1]} slots; tables KV = {kv}, "
          f"window {wx} × {wy} cells: {n * kv * wx * wy:,} pairs")

    def current():
        return sample_map_layers(pose, boxes, height, cost, valid, label, grid)

    def eager():
        return padded_layers(pose, boxes, height, cost, valid, grid=grid, kv=kv, wx=wx, wy=wy)

    compiled_fn = torch.compile(padded_layers, dynamic=False)
    compiled_dense_fn = torch.compile(dense_layers, dynamic=False)

    def compiled():
        return compiled_fn(pose, boxes, height, cost, valid, grid=grid, kv=kv, wx=wx, wy=wy)

    def dense():
        return dense_layers(pose, boxes, height, cost, valid, grid=grid, kv=kv)

    def compiled_dense():
        return compiled_dense_fn(pose, boxes, height, cost, valid, grid=grid, kv=kv)

    reference = current()
    t = time.perf_counter()
    outputs = {"padded windows, eager": eager(), "padded windows, compiled": compiled(),
               "cells × KV slots, eager": dense(), "cells × KV slots, compiled": compiled_dense()}
    compile_s = time.perf_counter() - t
    for name, (h, c) in outputs.items():
        if not (torch.equal(h, reference.height) and torch.equal(c, reference.cost)):
            raise AssertionError(f"{name}: the layers differ from sample_map_layers'")
    print(f"compile (both forms): {compile_s:.1f} s; every fixed-size form gives the kept layers bit for bit")
    kept_name = "sample_map_layers (kept" + (", with labels)" if label is not None else ")")
    rows = {kept_name: current, "padded windows, eager": eager, "padded windows, compiled": compiled,
            "cells × KV slots, eager": dense, "cells × KV slots, compiled": compiled_dense}
    times = {name: [] for name in rows}
    for _ in range(a.reps):
        for name, fn in rows.items():
            t = time.thread_time()
            fn()
            times[name].append(time.thread_time() - t)
    base = None
    for name, ts in times.items():
        ms = 1e3 * sorted(ts)[len(ts) // 2]
        base = base or ms
        print(f"{name:<44} {ms:>8.2f} ms {ms / base:>6.2f}")


if __name__ == "__main__":
    main()
