"""The ground-truth maps over fixed-size tables, eager and compiled, against the kept code.

    python benchmarks/maps_padded.py                  # the cpu preset's stage-1 task env, N = 256
    python benchmarks/maps_padded.py --slack 3        # tables 3 cells wider than this step needs

:func:`semloco.perception.sample_map_layers` enumerates the (box, cell) pairs of a step as one
ragged list (``nonzero``, ``repeat_interleave``): its sizes depend on the data, which is where
``torch.compile`` splits its graphs. The first formulation here has none: each env's valid box
slots are gathered into a table of ``KV`` rows (``topk`` of the valid flags), each box gets a
window of ``WX × WY`` cells from its first reachable cell, and out-of-window or invalid pairs are
masked. A second form tests every cell against each of the ``KV`` gathered slots and takes two
max-reductions, with no scatter at all. The cell-centre and window arithmetic is the kept code's (``cell_world_xy``, ``box_windows``), so the
layers must come out bit-identical; that is checked before timing, and the script prints how many
cells the step covers, how many two or more boxes cover, and how many of those tie on the top
height, so that the check is seen to cover overlaps. ``KV``, ``WX`` and ``WY`` are the smallest
that hold the captured step (the most valid slots of an env, the widest windows), plus ``--slack``
cells: the most favourable fixed sizes for this step. A real env would need bounds that hold every
step.

Rows: thread CPU ms per call on one captured step (``sample_map_layers`` with the transform's
arguments, after 10 warm-up steps of an open-loop trot), median of interleaved calls, and the ratio
to the first row: the kept code (with class labels when the transform asks for them; the
fixed-size forms compute the height and cost layers only), the kept code compiled (its graphs
split at ``nonzero``), then each fixed-size form in eager mode and compiled (``dynamic=False``; the
time of each first, compiling call is printed). Last, the planner's search on the same step, the
kept culled method against its fixed-size collision test (``method="dense"``, every candidate
against every box slot), with their results compared.

Everything here is the PyTorch code (semloco's optional compiled kernels are switched off);
``benchmarks/native_kernels.py`` times those against it.
"""

from __future__ import annotations

import argparse
import logging
import time

import torch

from _common import add_task_env_arguments, capture_step, interleaved_thread_ms, load_average, machine, task_from_arguments
from semloco import native
from semloco.perception.maps import MapGrid, MapLayers, box_windows, cell_world_xy, sample_map_layers
from semloco.planning import search_footholds
from semloco.rl.task import make_env


def padded_layers(base_pose, boxes, box_height, box_cost, box_valid, *, grid: MapGrid, kv: int, wx: int, wy: int):
    """Height and cost layers ``[N, X, Y]`` over fixed-size tables (see the module docstring)."""
    n = box_valid.shape[0]
    nx, ny = grid.shape
    slot = torch.topk(box_valid.to(torch.int8), kv, dim=1, sorted=False).indices            # [N, KV]
    valid = box_valid.gather(1, slot)
    box = boxes.gather(1, slot[..., None].expand(-1, -1, 4))
    height, cost = box_height.gather(1, slot), box_cost.gather(1, slot)
    i0, ni, j0, nj = box_windows(base_pose, box, grid)
    a, b = torch.arange(wx), torch.arange(wy)
    in_window = (a[:, None] < ni[..., None, None]) & (b[None, :] < nj[..., None, None]) & valid[..., None, None]
    i = (i0[..., None, None] + a[:, None]).clamp(0, nx - 1)                                 # [N, KV, WX, 1]
    j = (j0[..., None, None] + b[None, :]).clamp(0, ny - 1)                                 # [N, KV, 1, WY]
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


def cells_inside(base_pose, box, valid, grid: MapGrid) -> torch.Tensor:
    """``[N, X, Y, K]`` bool: which valid boxes ``box [N, 1, 1, K, 4]`` cover each cell centre."""
    world_x, world_y = (w[..., None] for w in cell_world_xy(base_pose, grid))               # [N, X, Y, 1]
    return valid[:, None, None] & (world_x >= box[..., 0]) & (world_x <= box[..., 2]) \
        & (world_y >= box[..., 1]) & (world_y <= box[..., 3])


def dense_layers(base_pose, boxes, box_height, box_cost, box_valid, *, grid: MapGrid, kv: int):
    """Height and cost layers ``[N, X, Y]``: every cell against each of the env's ``KV`` gathered
    box slots, two max-reductions over the slots, no scatter."""
    slot = torch.topk(box_valid.to(torch.int8), kv, dim=1, sorted=False).indices
    valid = box_valid.gather(1, slot)
    box = boxes.gather(1, slot[..., None].expand(-1, -1, 4))[:, None, None]                  # [N, 1, 1, KV, 4]
    height, cost = box_height.gather(1, slot)[:, None, None], box_cost.gather(1, slot)[:, None, None]
    inside = cells_inside(base_pose, box, valid, grid)
    pair_height = torch.where(inside, height, 0.0)
    top_height = pair_height.amax(-1)
    top_cost = torch.where(inside & (pair_height == top_height[..., None]), cost, 0.0).amax(-1)
    return top_height, top_cost


def count_covers(base_pose, boxes, box_height, box_valid, grid: MapGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Per cell ``[N, X, Y]``: how many valid boxes cover its centre, and whether two of them share
    the highest top (the tie the cost breaks). Every cell against every slot: slow, for the check."""
    inside = cells_inside(base_pose, boxes[:, None, None], box_valid, grid)
    tops = torch.where(inside, box_height[:, None, None], -1.0)
    highest = tops.amax(-1, keepdim=True)
    ties = ((tops == highest) & inside).sum(-1) > 1
    return inside.sum(-1), ties


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_task_env_arguments(p)
    p.add_argument("--slack", type=int, default=0, help="cells added to each window side of the tables")
    p.add_argument("--reps", type=int, default=30)
    a = p.parse_args()
    if a.slack < 0 or a.reps < 1:
        p.error("--slack must be >= 0 and --reps >= 1")
    torch.set_num_threads(1)
    with native.use(False):
        run(a)


def run(a):
    _, task = task_from_arguments(a)
    env = make_env(task)
    try:
        (pose, boxes, height, cost, valid, label, grid), search = capture_step(env, task.env.num_envs)
    finally:
        env.close()
    if not bool(valid.any()):
        raise SystemExit("the captured step has no valid obstacle: nothing to rasterise")
    n = valid.shape[0]
    i0, ni, j0, nj = box_windows(pose, boxes, grid)
    kv = int(valid.sum(1).max())
    wx = int(ni[valid].max()) + a.slack
    wy = int(nj[valid].max()) + a.slack
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"preset {a.preset}, stage {a.stage + 1}, N = {n}, K = {valid.shape[1]} slots; tables KV = {kv}, "
          f"window {wx} × {wy} cells: {n * kv * wx * wy:,} pairs")

    def current():
        return sample_map_layers(pose, boxes, height, cost, valid, label, grid)

    reference = current()
    # What the check below covers: covered cells, and cells that several boxes cover.
    cover = count_covers(pose, boxes, height, valid, grid)
    print(f"the step's layers: {int((reference.height > 0).sum()):,} of {reference.height.numel():,} cells "
          f"covered, {int((cover[0] > 1).sum()):,} by two or more boxes, {int(cover[1].sum()):,} of them "
          f"with two boxes of the same top")

    # The kept code breaks the graph at its data-dependent sizes (and its input checks); that is
    # expected here, so Dynamo's warnings about it are silenced.
    logging.getLogger("torch._dynamo").setLevel(logging.ERROR)
    kept_compiled = torch.compile(sample_map_layers, dynamic=False)
    padded_compiled = torch.compile(padded_layers, dynamic=False)
    dense_compiled = torch.compile(dense_layers, dynamic=False)
    padded_kw = dict(grid=grid, kv=kv, wx=wx, wy=wy)
    rows = {
        "sample_map_layers (kept" + (", with labels)" if label is not None else ")"): current,
        "sample_map_layers, compiled (graph breaks)":
            lambda: kept_compiled(pose, boxes, height, cost, valid, label, grid),
        "padded windows, eager": lambda: padded_layers(pose, boxes, height, cost, valid, **padded_kw),
        "padded windows, compiled": lambda: padded_compiled(pose, boxes, height, cost, valid, **padded_kw),
        "cells × KV slots, eager": lambda: dense_layers(pose, boxes, height, cost, valid, grid=grid, kv=kv),
        "cells × KV slots, compiled": lambda: dense_compiled(pose, boxes, height, cost, valid, grid=grid, kv=kv),
    }
    for name, fn in rows.items():
        t = time.perf_counter()
        out = fn()
        first_s = time.perf_counter() - t
        h, c = (out.height, out.cost) if isinstance(out, MapLayers) else out
        if not (torch.equal(h, reference.height) and torch.equal(c, reference.cost)):
            raise SystemExit(f"{name}: the layers differ from sample_map_layers'")
        if "compiled" in name:
            print(f"{name}: {first_s:.1f} s to compile")
    print("every form gives the kept layers bit for bit")
    ms = interleaved_thread_ms(rows, a.reps)
    base = next(iter(ms.values()))
    for name, value in ms.items():
        print(f"{name:<48} {value:>8.2f} ms {value / base:>6.2f}")

    if search is not None:
        # The planner's own fixed-size collision test: every candidate against every box slot.
        args, kwargs = search
        culled, dense = ({**kwargs, "method": m} for m in ("culled", "dense"))
        same = [torch.equal(x, y) for x, y in zip(search_footholds(*args, **culled), search_footholds(*args, **dense))]
        print(f"planner search_footholds on the same step: culled and dense agree on targets, costs and "
              f"safe flags: {all(same)}")
        ms = interleaved_thread_ms({"culled": lambda: search_footholds(*args, **culled),
                        "dense": lambda: search_footholds(*args, **dense)}, max(3, a.reps // 5))
        print(f"{'search_footholds, culled (kept)':<48} {ms['culled']:>8.2f} ms {1.0:>6.2f}")
        print(f"{'search_footholds, dense (all slots)':<48} {ms['dense']:>8.2f} ms {ms['dense'] / ms['culled']:>6.2f}")


if __name__ == "__main__":
    main()
