"""Optional compiled kernels for the busiest per-step loops of a CPU run.

The ground-truth maps (:func:`semloco.perception.sample_map_layers`), the planner's culled
collision test (:func:`semloco.planning.search_footholds`, ``method="culled"``) and its ranking of
the candidates are, in PyTorch, a few hundred small operations over ragged (box, cell) and
(leg, box, row) lists and ``[B, 4, M·M]`` candidate tables. Written as plain loops and compiled by
`numba <https://numba.pydata.org>`_ (:mod:`semloco._native_kernels`), they do the same float
arithmetic in the same order, so they give the same numbers **bit for bit**
(``tests/test_native.py`` checks this on random scenes), the maps and the collision test in about
a fifth of the time on a CPU (``benchmarks/native_kernels.py``).

numba is optional: ``pip install -c constraints.txt -e ".[native]"``. Without it (or with numba
failing to import, or ``NUMBA_DISABLE_JIT`` set), on a non-CPU device, for dtypes other than
float32 and float64, for maps that need gradients, or with ``SEMLOCO_NATIVE=0`` in the environment
(read at import), the PyTorch code runs, and nothing else changes. The kernels compile on their
first call in a process (1–2 s), or load from numba's disk cache.

Example:
    >>> import semloco.native as native
    >>> with native.use(False):        # the PyTorch path, whatever is installed
    ...     assert not native.enabled()
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import warnings
from functools import lru_cache

import torch

_ENV_FLAG = "SEMLOCO_NATIVE"


def _wanted_by_environment() -> bool:
    value = os.environ.get(_ENV_FLAG, "1").strip().lower()
    if value in ("0", "false", "no", "off"):
        return False
    if value not in ("", "1", "true", "yes", "on"):
        warnings.warn(f"{_ENV_FLAG}={value!r} is not one of 0/1, false/true, no/yes, off/on: "
                      "the native kernels stay on", stacklevel=2)
    return True


_DEFAULT = _wanted_by_environment()
# use()'s switch: per thread and per asyncio task, like torch.no_grad (None: the default above).
_override: contextvars.ContextVar[bool | None] = contextvars.ContextVar("semloco_native", default=None)
_FLOATS = (torch.float32, torch.float64)


@lru_cache(maxsize=None)
def available() -> bool:
    """Whether the kernels can run: numba imports (and ``NUMBA_DISABLE_JIT`` is not set)."""
    try:
        import numba
    except Exception:  # not installed, or installed but broken (e.g. built for another NumPy)
        return False
    return not numba.config.DISABLE_JIT


def enabled() -> bool:
    """Whether the kernels run where they apply: numba available and not switched off (by
    ``SEMLOCO_NATIVE=0`` or, in this thread, :func:`use`)."""
    flag = _override.get()
    return (_DEFAULT if flag is None else flag) and available()


@contextlib.contextmanager
def use(flag: bool):
    """Switch the kernels on or off inside a ``with`` block, in the calling thread (for
    comparisons and tests). Switching them on without numba raises ``RuntimeError``."""
    if flag and not available():
        raise RuntimeError("the native kernels need numba: pip install -c constraints.txt -e '.[native]'")
    token = _override.set(bool(flag))
    try:
        yield
    finally:
        _override.reset(token)


def applies(*tensors: torch.Tensor, differentiable: bool = False) -> bool:
    """Whether a call on these tensors takes the native path: enabled, every tensor on the CPU,
    every floating-point one float32 or float64 and, for a ``differentiable`` result, none
    needing a gradient (the kernels give no gradient)."""
    return enabled() and all(
        t.device.type == "cpu" and (t.dtype in _FLOATS or not t.is_floating_point())
        and not (differentiable and t.requires_grad) for t in tensors)


def _array(t: torch.Tensor):
    """A NumPy view of a CPU tensor (a contiguous copy if it is not contiguous)."""
    return t.detach().contiguous().numpy()


def _kernels():
    """The compiled kernels' module (numba imported only here)."""
    from semloco import _native_kernels

    return _native_kernels


# ----------------------------------------------------------------------------------- maps
def map_layers(cos: torch.Tensor, sin: torch.Tensor, base_pose: torch.Tensor, boxes: torch.Tensor,
               box_height: torch.Tensor, box_cost: torch.Tensor, box_valid: torch.Tensor,
               box_label: torch.Tensor | None, xs: torch.Tensor, ys: torch.Tensor, x_min: float,
               y_min: float, resolution: float, slack: float, limit: float
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None:
    """The rasterisation of :func:`semloco.perception.sample_map_layers` (inputs of checked
    shapes, one dtype): per cell ``[N, X, Y]`` the height, cost and (with labels) label of the
    covering box with the highest top, then the highest cost, then the highest label; 0 on bare
    floor. ``None`` for values the PyTorch path refuses (a pose, or a valid box, beyond ``limit``
    metres from the origin or not finite; an inverted box; a non-finite or negative height; a
    non-finite cost): the caller raises.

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
    # In the order of _native_kernels.MAP_X_MIN … MAP_LIMIT.
    params = torch.tensor([x_min, y_min, resolution, slack, 0.5, limit], dtype=dtype)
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
    # In the order of _native_kernels.GRID_DILATION … GRID_PAD.
    params = torch.tensor([dilation, resolution, half, 1e-5], dtype=dtype)
    along = torch.arange(m, dtype=dtype) * resolution - half
    accepted = _kernels().culled(_array(centre), _array(cos), _array(sin), _array(boxes), _array(valid), m,
                                 params.numpy(), along.numpy(), out.numpy())
    if not accepted:  # a guard: the PyTorch path would index with the NaN
        raise ValueError("the planner's collision test met a NaN interval: poses or boxes too far from "
                         "the origin for the dtype's range")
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
