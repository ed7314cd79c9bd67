"""Ground-truth local maps: obstacle boxes rasterised into the heading-frame grid.

Every env has a robot pose ``base_pose [N, 3] = (x, y, yaw)`` in its world and ``K`` obstacle
slots, each a world axis-aligned box ``(x_min, y_min, x_max, y_max)`` with a top height above the
floor, a semantic cost (fragility) and, optionally, a semantic class label. A map cell takes the
value of the box that covers its **centre** (closed intervals: a centre on a box edge is covered).

Overlaps: where several boxes cover a cell, the one with the **highest top** wins in every layer
(height, cost and label come from the same box), because that top surface is what a camera sees
and what a foot lands on. Among boxes of equal top height the highest cost wins, then the highest
label. Bare floor is height 0, cost 0, label 0 (``"floor"``).

Speed: a box covers only the few cells inside its footprint, so instead of testing every cell
against every box (``N × 720 × K``) each box gets the window of cell indices that its rotated
footprint can reach; the windows are enumerated as one flat ragged list of (box, cell) pairs,
each pair is tested exactly in the world frame, and the winners are found with
``scatter_reduce(amax)``. With numba installed, the same arithmetic runs as one compiled loop
(:mod:`semloco.native`; its twin ``semloco._native_kernels.raster``: keep the two in step), bit
for bit the same layers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from semloco import native
from semloco.geometry import MAP_RESOLUTION, MAP_SHAPE, MAP_X_RANGE, MAP_Y_RANGE

# Cell-index slack (in cells) when computing each box's candidate window, so that a cell centre
# lying exactly on a box edge is still tested; the exact inside test decides.
_WINDOW_SLACK = 1e-3
# Poses and valid boxes must lie within this distance of the world origin along x and y (m), so
# that no sum or product of the rasterisation overflows, in float32 either.
COORDINATE_LIMIT = 1e18


@dataclass(frozen=True)
class MapGrid:
    """A regular grid in the heading frame, sampled at cell centres, x-major.

    Cell ``(i, j)`` has its centre at ``(x_min + resolution (i + 0.5), y_min + resolution (j + 0.5))``.
    The default is the policy's 30 × 24 map of :mod:`semloco.geometry`.
    """

    shape: tuple[int, int] = MAP_SHAPE
    """Cells along heading x and y."""
    resolution: float = MAP_RESOLUTION
    """Cell size (m)."""
    x_min: float = MAP_X_RANGE[0]
    """Heading-frame x of the grid's back edge (m)."""
    y_min: float = MAP_Y_RANGE[0]
    """Heading-frame y of the grid's right edge (m)."""

    def __post_init__(self):
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"grid shape must be two positive ints, got {self.shape}")
        if not self.resolution > 0:
            raise ValueError(f"grid resolution must be > 0, got {self.resolution}")

    @property
    def num_cells(self) -> int:
        return self.shape[0] * self.shape[1]

    def subdivided(self, factor: int) -> "MapGrid":
        """The same window with each cell split into ``factor × factor`` sub-cells."""
        if factor < 1:
            raise ValueError(f"subdivision factor must be >= 1, got {factor}")
        return MapGrid(
            (self.shape[0] * factor, self.shape[1] * factor),
            self.resolution / factor, self.x_min, self.y_min,
        )

    def axes(self, dtype: torch.dtype = torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Heading-frame cell-centre coordinates along x ``[X]`` and y ``[Y]`` (m)."""
        nx, ny = self.shape
        xs = self.x_min + self.resolution * (torch.arange(nx, dtype=dtype, device=device) + 0.5)
        ys = self.y_min + self.resolution * (torch.arange(ny, dtype=dtype, device=device) + 0.5)
        return xs, ys

    def cell_centres(self, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """Heading-frame (x, y) of every cell centre, ``[X, Y, 2]`` (m)."""
        xs, ys = self.axes(dtype, device)
        gx, gy = torch.meshgrid(xs, ys, indexing="ij")
        return torch.stack([gx, gy], dim=-1)


DEFAULT_GRID = MapGrid()


class MapLayers(NamedTuple):
    """Per-cell ground truth on a :class:`MapGrid`, each ``[N, X, Y]``."""

    height: torch.Tensor
    """Top-surface height above the floor (m), 0 on bare floor."""
    cost: torch.Tensor
    """Semantic cost (fragility) of the covering box, 0 on bare floor."""
    label: torch.Tensor | None
    """Semantic class index (long) of the covering box, 0 on bare floor; ``None`` if no labels given."""


def _check_obstacle_shapes(base_pose, boxes, box_height, box_cost, box_valid, box_label):
    if base_pose.ndim != 2 or base_pose.shape[-1] != 3:
        raise ValueError(f"base_pose must be [N, 3] (x, y, yaw), got shape {tuple(base_pose.shape)}")
    n = base_pose.shape[0]
    if boxes.ndim != 3 or boxes.shape[0] != n or boxes.shape[-1] != 4:
        raise ValueError(
            f"boxes must be [N, K, 4] (x_min, y_min, x_max, y_max) with N = {n} from base_pose, "
            f"got shape {tuple(boxes.shape)}"
        )
    k = boxes.shape[1]
    named = {"box_height": box_height, "box_cost": box_cost, "box_valid": box_valid}
    if box_label is not None:
        named["box_label"] = box_label
    for name, t in named.items():
        if tuple(t.shape) != (n, k):
            raise ValueError(f"{name} must be [N, K] = [{n}, {k}] like boxes, got shape {tuple(t.shape)}")
    if box_valid.dtype != torch.bool:
        raise ValueError(f"box_valid must be a bool tensor, got {box_valid.dtype}")
    if box_label is not None and (box_label.dtype.is_floating_point or box_label.dtype == torch.bool):
        raise ValueError(f"box_label must be an integer tensor of class indices, got {box_label.dtype}")
    if not base_pose.is_floating_point():
        raise ValueError(f"base_pose must be a floating-point tensor, got {base_pose.dtype}")


def _check_obstacle_values(base_pose, boxes, box_height, box_cost, box_valid):
    if not bool(torch.isfinite(base_pose).all()):
        bad = (~torch.isfinite(base_pose)).any(-1).nonzero().flatten()[:8].tolist()
        raise ValueError(f"base_pose holds NaN or inf values (envs {bad})")
    if not bool((base_pose[:, :2].abs() < COORDINATE_LIMIT).all()):
        bad = (base_pose[:, :2].abs() >= COORDINATE_LIMIT).any(-1).nonzero().flatten()[:8].tolist()
        raise ValueError(f"base_pose x, y must lie within ±{COORDINATE_LIMIT:g} m of the origin (envs {bad})")
    # Only valid slots must hold sensible boxes; unused slots may carry anything. (NaN and inf
    # fail the distance test.)
    near = (boxes.abs() < COORDINATE_LIMIT).all(-1) & torch.isfinite(box_height) & torch.isfinite(box_cost)
    ordered = (boxes[..., 2] >= boxes[..., 0]) & (boxes[..., 3] >= boxes[..., 1])
    bad = box_valid & ~(near & ordered & (box_height >= 0))
    if bool(bad.any()):
        env, slot = bad.nonzero()[0].tolist()
        raise ValueError(
            f"valid obstacles need finite boxes within ±{COORDINATE_LIMIT:g} m of the origin, with "
            f"x_max >= x_min, y_max >= y_min and box_height >= 0; env {env} slot {slot} has box "
            f"{boxes[env, slot].tolist()}, height {float(box_height[env, slot])}, cost {float(box_cost[env, slot])}"
        )


def cell_world_xy(base_pose: torch.Tensor, grid: MapGrid = DEFAULT_GRID, cos: torch.Tensor | None = None,
                  sin: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """World x and y of every cell centre of ``grid`` in the heading frame of ``base_pose [N, 3]``,
    ``[N, X, Y]`` each (m); ``cos``, ``sin`` ``[N, 1]``: the yaw's, when the caller has them.

    This is semloco.geometry's heading_to_world (c·x − s·y + p_x, s·x + c·y + p_y) written
    separably over the grid axes: the same products and sums, so bit-identical to it (a cell is
    covered exactly when the world point other modules compute for it lies in the box), at a
    quarter of the cost."""
    if cos is None or sin is None:
        cos, sin = torch.cos(base_pose[:, 2:3]), torch.sin(base_pose[:, 2:3])
    xs, ys = grid.axes(base_pose.dtype, base_pose.device)
    c3, s3 = cos[:, :, None], sin[:, :, None]
    xs3, ys3 = xs[None, :, None], ys[None, None, :]
    return (c3 * xs3 - s3 * ys3) + base_pose[:, 0, None, None], (s3 * xs3 + c3 * ys3) + base_pose[:, 1, None, None]


def box_windows(base_pose: torch.Tensor, boxes: torch.Tensor, grid: MapGrid = DEFAULT_GRID,
                cos: torch.Tensor | None = None, sin: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The window of cells each box can cover, ``(i0, ni, j0, nj)``, each ``[N, K]`` long: the first
    cell index along heading x and the window's length, then the same along y (lengths 0 for a box
    outside the grid). The window holds the box's footprint rotated into the heading frame of
    ``base_pose [N, 3]`` (its bounding rectangle), with a little slack, so that a cell centre on a box
    edge is still tested; the exact inside test decides. ``cos``, ``sin`` ``[N, 1]``: the yaw's, when
    the caller has them."""
    res = grid.resolution
    if cos is None or sin is None:
        cos, sin = torch.cos(base_pose[:, 2:3]), torch.sin(base_pose[:, 2:3])
    # Each box's footprint in the heading frame: centre (u, v), half extents of its rotated
    # bounding rectangle (eu, ev); hence the range of cell indices it can reach.
    half_x = 0.5 * (boxes[..., 2] - boxes[..., 0])
    half_y = 0.5 * (boxes[..., 3] - boxes[..., 1])
    dx = 0.5 * (boxes[..., 0] + boxes[..., 2]) - base_pose[:, 0:1]
    dy = 0.5 * (boxes[..., 1] + boxes[..., 3]) - base_pose[:, 1:2]
    u = cos * dx + sin * dy
    v = -sin * dx + cos * dy
    ac, as_ = cos.abs(), sin.abs()
    eu = half_x * ac + half_y * as_
    ev = half_x * as_ + half_y * ac

    def index_window(centre, extent, lo, count):
        first = torch.ceil((centre - extent - lo) / res - 0.5 - _WINDOW_SLACK)
        last = torch.floor((centre + extent - lo) / res - 0.5 + _WINDOW_SLACK)
        # Clamp in float first so that far-away boxes cannot overflow the integer cast.
        first = first.clamp(0, count).long()
        last = last.clamp(-1, count - 1).long()
        return first, (last - first + 1).clamp(min=0)

    return (*index_window(u, eu, grid.x_min, grid.shape[0]), *index_window(v, ev, grid.y_min, grid.shape[1]))


def sample_map_layers(
    base_pose: torch.Tensor,
    boxes: torch.Tensor,
    box_height: torch.Tensor,
    box_cost: torch.Tensor,
    box_valid: torch.Tensor,
    box_label: torch.Tensor | None = None,
    grid: MapGrid = DEFAULT_GRID,
) -> MapLayers:
    """Rasterise world obstacle boxes into a heading-frame grid, per env.

    Args:
        base_pose: ``[N, 3]`` world (x, y, yaw) of the base (m, rad).
        boxes: ``[N, K, 4]`` world AABBs (x_min, y_min, x_max, y_max) (m).
        box_height: ``[N, K]`` top height above the floor (m), >= 0 for valid slots.
        box_cost: ``[N, K]`` semantic cost (fragility), expected in [0, 1].
        box_valid: ``[N, K]`` bool; invalid slots are ignored whatever they hold.
        box_label: optional ``[N, K]`` long class index into ``SEMANTIC_CLASSES``.
        grid: the heading-frame grid (default: the 30 × 24 policy map).

    Returns:
        :class:`MapLayers` with ``height``, ``cost`` ``[N, X, Y]`` (dtype of ``base_pose``) and
        ``label`` ``[N, X, Y]`` long (or ``None``). Overlaps resolve to the highest top.

    Raises:
        ValueError: mismatched shapes, a non-bool ``box_valid``, non-finite poses, or a valid
            box that is non-finite, inverted or of negative height; poses and valid boxes more
            than :data:`COORDINATE_LIMIT` (1e18 m) from the origin.
    """
    _check_obstacle_shapes(base_pose, boxes, box_height, box_cost, box_valid, box_label)
    n, k = box_valid.shape
    nx, ny = grid.shape
    dtype, device = base_pose.dtype, base_pose.device
    # The values are checked in the pose's dtype: a float64 box beyond float32's range is refused.
    boxes = boxes.to(dtype)
    box_height = box_height.to(dtype)
    box_cost = box_cost.to(dtype)
    compiled = native.applies(base_pose, boxes, box_height, box_cost, differentiable=True)
    if not compiled:
        _check_obstacle_values(base_pose, boxes, box_height, box_cost, box_valid)

    cos, sin = torch.cos(base_pose[:, 2:3]), torch.sin(base_pose[:, 2:3])
    if compiled:  # the same numbers, compiled; the kernel checks the values as it goes
        xs, ys = grid.axes(dtype, device)
        layers = native.map_layers(cos, sin, base_pose, boxes, box_height, box_cost, box_valid, box_label,
                                   xs, ys, grid.x_min, grid.y_min, grid.resolution, _WINDOW_SLACK,
                                   COORDINATE_LIMIT)
        if layers is None:  # a value the kernel refused: the same error as the PyTorch path's
            _check_obstacle_values(base_pose, boxes, box_height, box_cost, box_valid)
            raise AssertionError("the native kernel refused values that the PyTorch check accepts")
        return MapLayers(*layers)
    cell_wx, cell_wy = (w.reshape(-1) for w in cell_world_xy(base_pose, grid, cos, sin))

    i0, ni, j0, nj = box_windows(base_pose, boxes, grid, cos, sin)
    pairs_per_box = torch.where(box_valid, ni * nj, 0).reshape(-1)

    height = torch.zeros(n * nx * ny, dtype=dtype, device=device)
    cost = torch.zeros_like(height)
    label = None if box_label is None else torch.zeros(n * nx * ny, dtype=torch.long, device=device)

    cand = pairs_per_box.nonzero().squeeze(1)  # boxes that reach the window
    if cand.numel() > 0:
        counts = pairs_per_box.index_select(0, cand)
        total = int(counts.sum())
        # One table row per candidate box, gathered once per pair: integer fields ...
        first_pair = torch.cumsum(counts, 0) - counts
        env = torch.div(cand, k, rounding_mode="floor")
        int_rows = torch.stack([
            first_pair,
            (env * nx + i0.reshape(-1).index_select(0, cand)) * ny + j0.reshape(-1).index_select(0, cand),
            nj.reshape(-1).index_select(0, cand),
        ], dim=1)
        # ... and float fields (box bounds, top height).
        float_rows = torch.cat([boxes.reshape(-1, 4).index_select(0, cand),
                                box_height.reshape(-1, 1).index_select(0, cand)], dim=1)
        pair_box = torch.repeat_interleave(torch.arange(cand.numel(), device=device), counts,
                                           output_size=total)
        pi = int_rows.index_select(0, pair_box)
        pf = float_rows.index_select(0, pair_box)
        local = torch.arange(total, device=device) - pi[:, 0]
        row = torch.div(local, pi[:, 2], rounding_mode="floor")
        cell = pi[:, 1] + row * ny + (local - row * pi[:, 2])

        wx, wy = cell_wx.index_select(0, cell), cell_wy.index_select(0, cell)
        inside = (wx >= pf[:, 0]) & (wx <= pf[:, 2]) & (wy >= pf[:, 1]) & (wy <= pf[:, 3])

        # Only the pairs whose cell centre lies in the box go on (about half of them: the rest
        # fill the corners of the index window of a box yawed in the heading frame).
        keep = inside.nonzero().squeeze(1)
        cell = cell.index_select(0, keep)
        pair_height = pf[:, 4].index_select(0, keep)
        box = cand.index_select(0, pair_box.index_select(0, keep))

        # Highest top wins; then the highest cost among equal tops; then the highest label.
        height.scatter_reduce_(0, cell, pair_height, reduce="amax", include_self=True)
        top = pair_height == height.index_select(0, cell)
        pair_cost = torch.where(top, box_cost.reshape(-1).index_select(0, box), 0.0)
        cost.scatter_reduce_(0, cell, pair_cost, reduce="amax", include_self=True)
        if label is not None:
            winner = top & (pair_cost == cost.index_select(0, cell))
            pair_label = torch.where(winner, box_label.reshape(-1).long().index_select(0, box), 0)
            label.scatter_reduce_(0, cell, pair_label, reduce="amax", include_self=True)

    shape = (n, nx, ny)
    return MapLayers(height.view(shape), cost.view(shape), None if label is None else label.view(shape))


def sample_maps(
    base_pose: torch.Tensor,
    boxes: torch.Tensor,
    box_height: torch.Tensor,
    box_cost: torch.Tensor,
    box_valid: torch.Tensor,
) -> torch.Tensor:
    """Ground-truth ``[N, 2, 30, 24]`` maps in the heading frame of ``base_pose``.

    Channel 0: top-surface height above the floor (m, 0 on bare floor); channel 1: semantic cost
    (fragility) of the box covering the cell centre (0 on bare floor). Arguments as in
    :func:`sample_map_layers`; cells are x-major, centres from :func:`semloco.geometry.map_cell_centres`.

    Example:
        >>> pose = torch.tensor([[0.0, 0.0, 0.0]])
        >>> boxes = torch.tensor([[[0.2, -0.1, 0.3, 0.1]]])
        >>> m = sample_maps(pose, boxes, torch.tensor([[0.05]]), torch.tensor([[0.8]]),
        ...                 torch.tensor([[True]]))
        >>> m.shape, float(m[0, 0, 19, 12]), float(m[0, 1, 19, 12])
        (torch.Size([1, 2, 30, 24]), 0.05000000074505806, 0.800000011920929)
    """
    layers = sample_map_layers(base_pose, boxes, box_height, box_cost, box_valid)
    return torch.stack([layers.height, layers.cost], dim=1)
