"""Optional compiled kernels for the busiest per-step loops of a CPU run.

The ground-truth maps (:func:`semloco.perception.sample_map_layers`), the planner's culled
collision test (:func:`semloco.planning.search_footholds`, ``method="culled"``) and its ranking of
the candidates are, in PyTorch, a few hundred small operations over ragged (box, cell) and
(leg, box, row) lists and ``[B, 4, M·M]`` candidate tables. Written as plain
loops and compiled by `numba <https://numba.pydata.org>`_, they do the same float arithmetic in the
same order, so they give the same numbers **bit for bit** (``tests/test_native.py`` checks this on
random scenes), in about a quarter of the time on a CPU (``benchmarks/native_kernels.py``).

numba is optional: ``pip install -c constraints.txt -e ".[native]"``. Without it, on a non-CPU
device, for tensors that need gradients, or with ``SEMLOCO_NATIVE=0`` in the environment, the
PyTorch code runs, and nothing else changes. The kernels compile on their first call (about a
second per dtype; numba caches them on disk for later processes).

Example:
    >>> import semloco.native as native
    >>> with native.use(False):        # the PyTorch path, whatever is installed
    ...     assert not native.enabled()
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
from functools import lru_cache

import torch

_ENV_FLAG = "SEMLOCO_NATIVE"
_wanted = os.environ.get(_ENV_FLAG, "1").strip().lower() not in ("0", "false", "no", "off")


def available() -> bool:
    """Whether numba is installed (the kernels can run)."""
    return importlib.util.find_spec("numba") is not None


def enabled() -> bool:
    """Whether the kernels run where they apply: numba installed and not switched off (by
    ``SEMLOCO_NATIVE=0`` or :func:`use`)."""
    return _wanted and available()


@contextlib.contextmanager
def use(flag: bool):
    """Switch the kernels on or off inside a ``with`` block (for comparisons and tests). Switching
    them on without numba installed raises ``RuntimeError``."""
    global _wanted
    if flag and not available():
        raise RuntimeError("the native kernels need numba: pip install -c constraints.txt -e '.[native]'")
    previous, _wanted = _wanted, bool(flag)
    try:
        yield
    finally:
        _wanted = previous


def applies(*tensors: torch.Tensor) -> bool:
    """Whether a call on these tensors takes the native path: enabled, every tensor on the CPU
    and none needing a gradient."""
    return enabled() and all(t.device.type == "cpu" and not t.requires_grad for t in tensors)


def _array(t: torch.Tensor):
    """A NumPy view of a CPU tensor (a contiguous copy if it is not contiguous)."""
    return t.detach().contiguous().numpy()


# ----------------------------------------------------------------------------------- maps
def map_layers(cos: torch.Tensor, sin: torch.Tensor, base_pose: torch.Tensor, boxes: torch.Tensor,
               box_height: torch.Tensor, box_cost: torch.Tensor, box_valid: torch.Tensor,
               box_label: torch.Tensor | None, xs: torch.Tensor, ys: torch.Tensor, x_min: float,
               y_min: float, resolution: float, slack: float
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The rasterisation of :func:`semloco.perception.sample_map_layers` (inputs of checked
    shapes, one dtype): per cell ``[N, X, Y]`` the height, cost and (with labels) label of the
    covering box with the highest top, then the highest cost, then the highest label; 0 on bare
    floor. ``None`` when a pose is not finite or a valid box is not finite, inverted or of negative
    height (the caller raises).

    ``cos``, ``sin`` ``[N, 1]`` of the yaw, ``xs [X]``, ``ys [Y]`` the grid's heading-frame cell
    centres (m), ``slack`` the window slack in cells."""
    dtype = base_pose.dtype
    n, nx, ny = base_pose.shape[0], xs.shape[0], ys.shape[0]
    height = torch.zeros(n, nx, ny, dtype=dtype)
    cost = torch.zeros_like(height)
    label = None if box_label is None else torch.zeros(n, nx, ny, dtype=torch.long)
    labels_in = torch.zeros(1, 1, dtype=torch.long) if box_label is None else box_label.long()
    labels_out = torch.zeros(1, 1, 1, dtype=torch.long) if label is None else label
    # The scalars in the data's dtype, so that float32 data is computed in float32 as in PyTorch.
    params = torch.tensor([x_min, y_min, resolution, slack, 0.5], dtype=dtype)
    accepted = _kernels().raster(
        _array(cos.reshape(-1)), _array(sin.reshape(-1)), _array(base_pose[:, 0]), _array(base_pose[:, 1]),
        _array(boxes), _array(box_height), _array(box_cost), _array(box_valid), _array(labels_in),
        box_label is not None, _array(xs), _array(ys), params.numpy(),
        height.numpy(), cost.numpy(), labels_out.numpy(),
    )
    return (height, cost, label) if accepted else None


# ------------------------------------------------------------------------------- planner
def culled_collisions(centre: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, boxes: torch.Tensor,
                      valid: torch.Tensor, dilation: float, grid_size: int, resolution: float) -> torch.Tensor:
    """The planner's culled collision test (``semloco.planning.footholds._culled_box_collisions``):
    ``[B, 4, M·M]`` bool (grid order), whether each candidate of each leg's ``M × M`` grid (centre
    ``[B, 4, 2]`` world, yaw ``cos``, ``sin`` ``[B, 4]``, step ``resolution``) lies in a valid box
    ``boxes [B, K, 4]`` grown by ``dilation`` (m)."""
    dtype = centre.dtype
    m = grid_size
    out = torch.zeros(centre.shape[0], centre.shape[1], m * m, dtype=torch.bool)
    half = (m - 1) // 2 * resolution
    # The scalars as PyTorch's operations see them: Python floats cast to the data's dtype; the
    # rows' offsets computed by the same operations as there.
    params = torch.tensor([dilation, resolution, half, 1e-5], dtype=dtype)
    along = torch.arange(m, dtype=dtype) * resolution - half
    _kernels().culled(_array(centre), _array(cos), _array(sin), _array(boxes), _array(valid), m,
                      params.numpy(), along.numpy(), out.numpy())
    return out


def least_keys(collision: torch.Tensor, key_free: torch.Tensor, key_delta: torch.Tensor, outcomes: int,
               unreachable: torch.Tensor | None, blocked: torch.Tensor | None) -> torch.Tensor:
    """The ranking step of the planner's search (``semloco.planning.footholds._select``): per leg,
    ``[B, 4]`` int64, the least key ``key_free + collides·key_delta + tier·outcomes`` over its
    candidates, where the tier counts 2 for a collision, 1 for a blocked swing and 4 for an
    unreachable candidate. ``collision``, ``unreachable``, ``blocked`` ``[B, 4, C]`` bool (the last
    two may be ``None``); ``key_free``, ``key_delta`` ``[4, C]`` int."""
    none = torch.zeros(1, 1, 1, dtype=torch.bool)
    out = torch.empty(collision.shape[:2], dtype=torch.int64)
    _kernels().least(_array(collision), _array(key_free.long()), _array(key_delta.long()), outcomes,
                     _array(none if unreachable is None else unreachable), unreachable is not None,
                     _array(none if blocked is None else blocked), blocked is not None, out.numpy())
    return out


@lru_cache(maxsize=None)
def _kernels():
    """Compile (once per process) and return the kernels; numba imported only here."""
    import numba
    import numpy as np

    jit = numba.njit(cache=True, nogil=True)

    @jit
    def raster(cos, sin, px, py, boxes, height, cost, valid, labels, has_label, xs, ys, params,
               out_h, out_c, out_l):
        x_min, y_min, res, slack, half = params[0], params[1], params[2], params[3], params[4]
        zero = params[4] - params[4]
        nx, ny = xs.shape[0], ys.shape[0]
        for n in range(valid.shape[0]):
            c, s = cos[n], sin[n]
            if not (np.isfinite(c) and np.isfinite(s) and np.isfinite(px[n]) and np.isfinite(py[n])):
                return False
            ac, as_ = abs(c), abs(s)
            for k in range(valid.shape[1]):
                if not valid[n, k]:
                    continue
                b0, b1, b2, b3 = boxes[n, k, 0], boxes[n, k, 1], boxes[n, k, 2], boxes[n, k, 3]
                h, co = height[n, k], cost[n, k]
                if not (np.isfinite(b0) and np.isfinite(b1) and np.isfinite(b2) and np.isfinite(b3)
                        and np.isfinite(h) and np.isfinite(co) and b2 >= b0 and b3 >= b1 and h >= zero):
                    return False
                # The box's footprint in the heading frame: centre (u, v), the half extents of its
                # rotated bounding rectangle (eu, ev); hence the window of cells it can reach
                # (maps.box_windows).
                hx, hy = half * (b2 - b0), half * (b3 - b1)
                dx, dy = half * (b0 + b2) - px[n], half * (b1 + b3) - py[n]
                u, v = c * dx + s * dy, -s * dx + c * dy
                eu, ev = hx * ac + hy * as_, hx * as_ + hy * ac
                i0 = int(min(max(np.ceil((u - eu - x_min) / res - half - slack), 0.0), float(nx)))
                i1 = int(min(max(np.floor((u + eu - x_min) / res - half + slack), -1.0), float(nx - 1)))
                j0 = int(min(max(np.ceil((v - ev - y_min) / res - half - slack), 0.0), float(ny)))
                j1 = int(min(max(np.floor((v + ev - y_min) / res - half + slack), -1.0), float(ny - 1)))
                lab = labels[n, k] if has_label else 0
                for i in range(i0, i1 + 1):
                    cx, sx = c * xs[i], s * xs[i]
                    for j in range(j0, j1 + 1):
                        # The cell centre in the world, as maps.cell_world_xy computes it.
                        wx = (cx - s * ys[j]) + px[n]
                        wy = (sx + c * ys[j]) + py[n]
                        if not (wx >= b0 and wx <= b2 and wy >= b1 and wy <= b3):
                            continue
                        # What the three scatter-amax passes give, box by box: the highest top,
                        # then among equal tops the highest cost (floor 0 included), then among
                        # those the highest label (0 included).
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

    @jit
    def slab(origin, low, high, step, one):
        """The interval of real j with low <= origin + j·step <= high (footholds._slab_interval)."""
        if step == 0:
            if origin >= low and origin <= high:
                return -np.inf, np.inf
            return np.inf, -np.inf
        inverse = one / step
        t_low, t_high = (low - origin) * inverse, (high - origin) * inverse
        return min(t_low, t_high), max(t_low, t_high)

    @jit
    def culled(centre, cos, sin, boxes, valid, m, params, alongs, out):
        dilation, res, half, eps = params[0], params[1], params[2], params[3]
        one = eps / eps
        diff = np.zeros(m + 1, np.int32)
        near = np.empty(boxes.shape[1], np.int64)
        for env in range(cos.shape[0]):
            for leg in range(cos.shape[1]):
                cx, cy, c, s = centre[env, leg, 0], centre[env, leg, 1], cos[env, leg], sin[env, leg]
                # Cull: the boxes whose dilated AABB meets the AABB of the leg's rotated grid,
                # padded against rounding as in the PyTorch test.
                extent = half * (abs(c) + abs(s)) + eps * (one + (abs(cx) + abs(cy)))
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
                        first = min(max(np.ceil(max(lo_x, lo_y)), 0.0), float(m))
                        stop = min(max(np.floor(min(hi_x, hi_y)), -1.0), float(m - 1)) + 1.0
                        if first < stop:
                            diff[int(first)] += 1
                            diff[int(stop)] -= 1
                    covering = 0
                    for j in range(m):
                        covering += diff[j]
                        out[env, leg, row * m + j] = covering > 0

    @jit
    def least(collision, key_free, key_delta, outcomes, unreachable, has_unreachable, blocked, has_blocked, out):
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

    class Kernels:
        pass

    kernels = Kernels()
    kernels.raster, kernels.culled, kernels.least = raster, culled, least
    return kernels
