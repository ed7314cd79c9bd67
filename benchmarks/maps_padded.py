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

When numba is installed (it is not a dependency of semloco), one more row times the kept code's
arithmetic as a plain compiled loop (:func:`native_layers`), and the planner's culled collision
test, the largest part of its search, is timed against a native loop of its own
(:func:`native_collisions`): what code outside PyTorch's operators could give.
"""

from __future__ import annotations

import argparse
import logging
import time

import torch

from _common import (add_task_env_arguments, interleaved_thread_ms, load_average, machine, step_open_loop,
                     task_from_arguments)
from semloco.perception import transform as maps_transform
from semloco.perception.maps import _WINDOW_SLACK, MapGrid, MapLayers, box_windows, cell_world_xy, sample_map_layers
from semloco.planning import footholds, search_footholds
from semloco.planning import transforms as planner_transform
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


def native_layers():
    """``fn(base_pose, boxes, box_height, box_cost, box_valid, grid) -> (height, cost)``: the kept
    code's windows and inside tests as one plain loop over envs, boxes and window cells, compiled by
    numba (``None`` when numba is not installed). The same float32 operations in the same order, so
    the layers must come out bit-identical; the running maximum keeps the highest top and, among
    equal tops, the highest cost, as the two scatters do."""
    try:
        import numba
    except ImportError:
        return None
    import math

    import numpy as np

    @numba.njit(cache=False)
    def raster(cos, sin, px, py, boxes, height, cost, valid, xs, ys, x_min, y_min, res, slack, out_h, out_c):
        half = np.float32(0.5)
        nx, ny = xs.shape[0], ys.shape[0]
        for n in range(valid.shape[0]):
            c, s = cos[n], sin[n]
            ac, as_ = abs(c), abs(s)
            for k in range(valid.shape[1]):
                if not valid[n, k]:
                    continue
                b0, b1, b2, b3 = boxes[n, k, 0], boxes[n, k, 1], boxes[n, k, 2], boxes[n, k, 3]
                hx, hy = half * (b2 - b0), half * (b3 - b1)
                dx, dy = half * (b0 + b2) - px[n], half * (b1 + b3) - py[n]
                u, v = c * dx + s * dy, -s * dx + c * dy
                eu, ev = hx * ac + hy * as_, hx * as_ + hy * ac
                i0 = int(min(max(math.ceil((u - eu - x_min) / res - half - slack), 0.0), float(nx)))
                i1 = int(min(max(math.floor((u + eu - x_min) / res - half + slack), -1.0), float(nx - 1)))
                j0 = int(min(max(math.ceil((v - ev - y_min) / res - half - slack), 0.0), float(ny)))
                j1 = int(min(max(math.floor((v + ev - y_min) / res - half + slack), -1.0), float(ny - 1)))
                h, co = height[n, k], cost[n, k]
                for i in range(i0, i1 + 1):
                    cx, sx = c * xs[i], s * xs[i]
                    for j in range(j0, j1 + 1):
                        wx = (cx - s * ys[j]) + px[n]
                        wy = (sx + c * ys[j]) + py[n]
                        if wx >= b0 and wx <= b2 and wy >= b1 and wy <= b3:
                            if h > out_h[n, i, j]:
                                out_h[n, i, j], out_c[n, i, j] = h, co
                            elif h == out_h[n, i, j] and co > out_c[n, i, j]:
                                out_c[n, i, j] = co

    def layers(base_pose, boxes, box_height, box_cost, box_valid, grid: MapGrid):
        f32 = np.float32
        xs, ys = grid.axes(base_pose.dtype, base_pose.device)
        out_h = base_pose.new_zeros(base_pose.shape[0], *grid.shape)
        out_c = torch.zeros_like(out_h)
        raster(torch.cos(base_pose[:, 2]).numpy(), torch.sin(base_pose[:, 2]).numpy(),
               base_pose[:, 0].contiguous().numpy(), base_pose[:, 1].contiguous().numpy(), boxes.numpy(),
               box_height.numpy(), box_cost.numpy(), box_valid.numpy(), xs.numpy(), ys.numpy(),
               f32(grid.x_min), f32(grid.y_min), f32(grid.resolution), f32(_WINDOW_SLACK), out_h.numpy(), out_c.numpy())
        return out_h, out_c

    layers.version = numba.__version__
    return layers


def native_collisions():
    """``fn(centre, c, s, boxes, valid, dilation, grid_size, resolution) -> [B, 4, M·M]`` bool: the
    planner's culled collision test (``semloco.planning.footholds._culled_box_collisions``) as a
    plain loop over envs, legs, grid rows and the boxes near each leg, compiled by numba (``None``
    without numba). The same float32 operations, intervals and difference array, so the masks must
    come out the same."""
    try:
        import numba
    except ImportError:
        return None
    import math

    import numpy as np

    @numba.njit(cache=False)
    def culled(centre, cos, sin, boxes, valid, dilation, m, res, half, eps, out):
        one = np.float32(1.0)
        diff = np.zeros(m + 1, np.int16)
        near = np.empty(boxes.shape[1], np.int64)
        for env in range(cos.shape[0]):
            for leg in range(cos.shape[1]):
                cx, cy, c, s = centre[env, leg, 0], centre[env, leg, 1], cos[env, leg], sin[env, leg]
                extent = half * (abs(c) + abs(s)) + eps * (one + (abs(cx) + abs(cy)))
                num_near = 0  # the boxes whose dilated AABB meets the leg's grid's AABB
                for k in range(boxes.shape[1]):
                    if (valid[env, k] and boxes[env, k, 0] - dilation <= cx + extent
                            and boxes[env, k, 2] + dilation >= cx - extent
                            and boxes[env, k, 1] - dilation <= cy + extent
                            and boxes[env, k, 3] + dilation >= cy - extent):
                        near[num_near] = k
                        num_near += 1
                for row in range(m):
                    along = np.float32(row) * res - half
                    corner_x = cx + along * c + half * s
                    corner_y = cy + along * s - half * c
                    diff[:] = 0
                    for q in range(num_near):
                        k = near[q]
                        # the interval of j along the row inside the box's x slab, then its y slab
                        lower, upper = slab(corner_x, boxes[env, k, 0] - dilation, boxes[env, k, 2] + dilation,
                                            -res * s, one)
                        lower_y, upper_y = slab(corner_y, boxes[env, k, 1] - dilation, boxes[env, k, 3] + dilation,
                                                res * c, one)
                        first = min(max(math.ceil(max(lower, lower_y)), 0.0), float(m))
                        stop = min(max(math.floor(min(upper, upper_y)), -1.0), float(m - 1)) + 1.0
                        if first < stop:
                            diff[int(first)] += 1
                            diff[int(stop)] -= 1
                    covering = 0
                    for j in range(m):
                        covering += diff[j]
                        out[env, leg, row * m + j] = covering > 0

    @numba.njit(cache=False)
    def slab(origin, low, high, step, one):
        """``_slab_interval`` for one row and one box."""
        if step == 0:
            inside = origin >= low and origin <= high
            return (-np.inf, np.inf) if inside else (np.inf, -np.inf)
        inverse = one / step
        t_low, t_high = (low - origin) * inverse, (high - origin) * inverse
        return min(t_low, t_high), max(t_low, t_high)

    def collisions(centre, c, s, boxes, valid, dilation, grid_size, resolution):
        f32 = np.float32
        out = np.zeros((centre.shape[0], centre.shape[1], grid_size * grid_size), np.bool_)
        culled(centre.numpy(), c.numpy(), s.numpy(), boxes.numpy(), valid.numpy(), f32(dilation), grid_size,
               f32(resolution), f32((grid_size - 1) // 2 * resolution), f32(1e-5), out)
        return torch.from_numpy(out)

    return collisions


def count_covers(base_pose, boxes, box_height, box_valid, grid: MapGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Per cell ``[N, X, Y]``: how many valid boxes cover its centre, and whether two of them share
    the highest top (the tie the cost breaks). Every cell against every slot: slow, for the check."""
    inside = cells_inside(base_pose, boxes[:, None, None], box_valid, grid)
    tops = torch.where(inside, box_height[:, None, None], -1.0)
    highest = tops.amax(-1, keepdim=True)
    ties = ((tops == highest) & inside).sum(-1) > 1
    return inside.sum(-1), ties


def capture_step(env, n: int) -> tuple[tuple, tuple]:
    """The arguments of the maps' and the planner's calls in one step of ``env`` after 10 warm-up
    steps of an open-loop trot: ``(sample_map_layers args, (search_footholds args, kwargs))``."""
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


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_task_env_arguments(p)
    p.add_argument("--slack", type=int, default=0, help="cells added to each window side of the tables")
    p.add_argument("--reps", type=int, default=30)
    a = p.parse_args()
    if a.slack < 0 or a.reps < 1:
        p.error("--slack must be >= 0 and --reps >= 1")
    torch.set_num_threads(1)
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
    native = native_layers()
    if native is None:
        print("numba is not installed: no row for the native loop (pip install numba to add it)")
    elif pose.dtype != torch.float32 or label is not None:
        print("the native loop handles float32 height and cost layers only: no row for it")
    else:
        rows[f"native loop (numba {native.version})"] = lambda: native(pose, boxes, height, cost, valid, grid)
    for name, fn in rows.items():
        t = time.perf_counter()
        out = fn()
        first_s = time.perf_counter() - t
        h, c = (out.height, out.cost) if isinstance(out, MapLayers) else out
        if not (torch.equal(h, reference.height) and torch.equal(c, reference.cost)):
            raise SystemExit(f"{name}: the layers differ from sample_map_layers'")
        if "compiled" in name or "native" in name:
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
        native_culled = native_collisions()
        if native_culled is not None:
            # The collision test alone, the largest part of the culled search, kept against native.
            raibert_xy, base_pose, boxes_, box_valid = args[:4]
            batch = raibert_xy.shape[:-2]
            raibert = raibert_xy.reshape(-1, 4, 2)
            leg_pose = footholds._per_leg_pose("base_pose", base_pose.to(raibert.dtype), batch)
            centre, c, s = footholds._grid_world(leg_pose, raibert)
            flat = (centre, c, s, boxes_.reshape(raibert.shape[0], -1, 4), box_valid.reshape(raibert.shape[0], -1),
                    kwargs["foot_radius"] + kwargs["margin"], kwargs["grid_size"], kwargs["resolution"])
            kept_mask, native_mask = footholds._culled_box_collisions(*flat), native_culled(*flat)
            print(f"the culled collision test, kept and as a native loop: the same masks: "
                  f"{torch.equal(kept_mask, native_mask)} ({int(kept_mask.sum()):,} colliding candidates)")
            ms = interleaved_thread_ms({"kept": lambda: footholds._culled_box_collisions(*flat),
                            "native": lambda: native_culled(*flat)}, a.reps)
            print(f"{'culled collision test (kept)':<48} {ms['kept']:>8.2f} ms {1.0:>6.2f}")
            print(f"{'culled collision test, native loop (numba)':<48} {ms['native']:>8.2f} ms "
                  f"{ms['native'] / ms['kept']:>6.2f}")


if __name__ == "__main__":
    main()
