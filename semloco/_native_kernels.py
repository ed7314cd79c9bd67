"""The numba kernels behind :mod:`semloco.native` (imported only when they run).

Each kernel repeats the arithmetic of a PyTorch function operation for operation, in the same
order and the same dtype, so that the results agree bit for bit. **Keep each in step with its
PyTorch twin** (named in its docstring): reordering a sum or a product there changes the last bits
here, and ``tests/test_native.py`` then fails. Scalars arrive in arrays of the data's dtype (a
Python float mixed with float32 data would promote to float64 inside numba, where PyTorch computes
in float32). The kernels sit at module level so that numba's disk cache finds them in every process.
"""

from __future__ import annotations

import numba
import numpy as np

# error_model="numpy": IEEE division (x / 0 gives ±inf or NaN, as in PyTorch), not ZeroDivisionError.
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")

# The layout of the scalar arrays the wrappers in semloco.native pass.
MAP_X_MIN, MAP_Y_MIN, MAP_RESOLUTION, MAP_SLACK, MAP_ONE_HALF, MAP_LIMIT = range(6)
GRID_DILATION, GRID_RESOLUTION, GRID_HALF_WIDTH, GRID_PAD = range(4)


@_jit
def raster(cos, sin, px, py, boxes, height, cost, valid, labels, has_label, xs, ys, params,
           out_h, out_c, out_l):
    """``semloco.perception.maps.sample_map_layers`` (with ``box_windows`` and ``cell_world_xy``)
    into ``out_h``, ``out_c``, ``out_l`` ``[N, X, Y]`` (zeros on entry). Returns False, leaving
    the outputs partly written, at the first value ``_check_obstacle_values`` refuses: a pose or a
    valid box beyond ``params[MAP_LIMIT]`` (NaN and inf included), an inverted box, a non-finite or
    negative height, a non-finite cost."""
    x_min, y_min, res = params[MAP_X_MIN], params[MAP_Y_MIN], params[MAP_RESOLUTION]
    slack, one_half, limit = params[MAP_SLACK], params[MAP_ONE_HALF], params[MAP_LIMIT]
    zero = one_half - one_half
    nx, ny = xs.shape[0], ys.shape[0]
    for n in range(valid.shape[0]):
        c, s = cos[n], sin[n]
        if not (np.isfinite(c) and np.isfinite(s) and abs(px[n]) < limit and abs(py[n]) < limit):
            return False
        ac, as_ = abs(c), abs(s)
        for k in range(valid.shape[1]):
            if not valid[n, k]:
                continue
            b0, b1, b2, b3 = boxes[n, k, 0], boxes[n, k, 1], boxes[n, k, 2], boxes[n, k, 3]
            h, co = height[n, k], cost[n, k]
            if not (abs(b0) < limit and abs(b1) < limit and abs(b2) < limit and abs(b3) < limit
                    and np.isfinite(h) and np.isfinite(co) and b2 >= b0 and b3 >= b1 and h >= zero):
                return False
            # The box's footprint in the heading frame: centre (u, v), the half extents of its
            # rotated bounding rectangle (eu, ev); hence the window of cells it can reach.
            hx, hy = one_half * (b2 - b0), one_half * (b3 - b1)
            dx, dy = one_half * (b0 + b2) - px[n], one_half * (b1 + b3) - py[n]
            u, v = c * dx + s * dy, -s * dx + c * dy
            eu, ev = hx * ac + hy * as_, hx * as_ + hy * ac
            first_i = np.ceil((u - eu - x_min) / res - one_half - slack)
            last_i = np.floor((u + eu - x_min) / res - one_half + slack)
            first_j = np.ceil((v - ev - y_min) / res - one_half - slack)
            last_j = np.floor((v + ev - y_min) / res - one_half + slack)
            if np.isnan(first_i) or np.isnan(last_i) or np.isnan(first_j) or np.isnan(last_j):
                return False  # cannot happen within the limit; never index with a NaN
            i0, i1 = int(min(max(first_i, 0.0), float(nx))), int(min(max(last_i, -1.0), float(nx - 1)))
            j0, j1 = int(min(max(first_j, 0.0), float(ny))), int(min(max(last_j, -1.0), float(ny - 1)))
            lab = labels[n, k] if has_label else 0
            for i in range(i0, i1 + 1):
                cx, sx = c * xs[i], s * xs[i]
                for j in range(j0, j1 + 1):
                    # The cell centre in the world, as cell_world_xy computes it.
                    wx = (cx - s * ys[j]) + px[n]
                    wy = (sx + c * ys[j]) + py[n]
                    if not (wx >= b0 and wx <= b2 and wy >= b1 and wy <= b3):
                        continue
                    # What the three scatter-amax passes give, box by box: the highest top, then
                    # among equal tops the highest cost (the floor's 0 included), then among those
                    # the highest label (0 included).
                    if h > out_h[n, i, j]:
                        out_h[n, i, j] = h
                        out_c[n, i, j] = zero
                        if has_label:
                            out_l[n, i, j] = 0
                    if h == out_h[n, i, j]:
                        if co > out_c[n, i, j]:
                            out_c[n, i, j] = co
                            if has_label:
                                out_l[n, i, j] = max(lab, 0)
                        elif co == out_c[n, i, j] and has_label and lab > out_l[n, i, j]:
                            out_l[n, i, j] = lab
    return True


@_jit
def slab(origin, low, high, step, one):
    """``semloco.planning.footholds._slab_interval`` for one row and one box: the interval of real
    ``j`` with ``low <= origin + j·step <= high``."""
    inverse = one / step
    if not np.isfinite(inverse):  # the row runs parallel to the slab (to rounding): all j or none
        if origin >= low and origin <= high:
            return -np.inf, np.inf
        return np.inf, -np.inf
    t_low, t_high = (low - origin) * inverse, (high - origin) * inverse
    return min(t_low, t_high), max(t_low, t_high)


@_jit
def culled(centre, cos, sin, boxes, valid, m, params, alongs, out):
    """``semloco.planning.footholds._culled_box_collisions`` into ``out [B, 4, M·M]`` (False on
    entry). Returns False at a row whose interval is NaN (coordinates near float overflow)."""
    dilation, res = params[GRID_DILATION], params[GRID_RESOLUTION]
    half, pad = params[GRID_HALF_WIDTH], params[GRID_PAD]
    one = pad / pad
    diff = np.zeros(m + 1, np.int32)  # PyTorch counts in int16: the same below 32 767 boxes on a row
    near = np.empty(boxes.shape[1], np.int64)
    for env in range(cos.shape[0]):
        for leg in range(cos.shape[1]):
            cx, cy, c, s = centre[env, leg, 0], centre[env, leg, 1], cos[env, leg], sin[env, leg]
            # Cull: the boxes whose grown AABB meets the AABB of the leg's rotated grid, padded
            # against rounding as in the PyTorch test.
            extent = half * (abs(c) + abs(s)) + pad * (one + (abs(cx) + abs(cy)))
            num_near = 0
            for k in range(boxes.shape[1]):
                if (valid[env, k] and boxes[env, k, 0] - dilation <= cx + extent
                        and boxes[env, k, 2] + dilation >= cx - extent
                        and boxes[env, k, 1] - dilation <= cy + extent
                        and boxes[env, k, 3] + dilation >= cy - extent):
                    near[num_near] = k
                    num_near += 1
            if num_near == 0:
                continue
            for row in range(m):
                # Row a starts (j = 0) at heading offset (a·r - half, -half) from the centre;
                # along it x = corner_x - j·r·sin, y = corner_y + j·r·cos.
                along = alongs[row]
                corner_x = cx + along * c + half * s
                corner_y = cy + along * s - half * c
                diff[:] = 0
                for q in range(num_near):
                    k = near[q]
                    lo_x, hi_x = slab(corner_x, boxes[env, k, 0] - dilation, boxes[env, k, 2] + dilation,
                                      -res * s, one)
                    lo_y, hi_y = slab(corner_y, boxes[env, k, 1] - dilation, boxes[env, k, 3] + dilation,
                                      res * c, one)
                    lower, upper = max(lo_x, lo_y), min(hi_x, hi_y)
                    if np.isnan(lower) or np.isnan(upper):
                        return False
                    first = min(max(np.ceil(lower), 0.0), float(m))
                    stop = min(max(np.floor(upper), -1.0), float(m - 1)) + 1.0
                    if first < stop:
                        diff[int(first)] += 1
                        diff[int(stop)] -= 1
                covering = 0
                for j in range(m):
                    covering += diff[j]
                    out[env, leg, row * m + j] = covering > 0
    return True


@_jit
def least(collision, key_free, key_delta, outcomes, unreachable, has_unreachable, blocked, has_blocked, out):
    """The keys of ``semloco.planning.footholds._select``: per (env, leg) into ``out [B, 4]`` the
    least ``key_free + collides·key_delta + tier·outcomes`` over the candidates."""
    for env in range(collision.shape[0]):
        for leg in range(collision.shape[1]):
            best = np.iinfo(np.int64).max
            for g in range(collision.shape[2]):
                key = key_free[leg, g]
                if collision[env, leg, g]:
                    key += key_delta[leg, g] + 2 * outcomes
                if has_blocked and blocked[env, leg, g]:
                    key += outcomes
                if has_unreachable and unreachable[env, leg, g]:
                    key += 4 * outcomes
                best = min(best, key)
            out[env, leg] = best
