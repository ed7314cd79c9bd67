"""Where each foot can be put: a reachable-region table per leg, for the foothold planner's veto.

The table is built once per process from :class:`semloco.kinematics.Go2Kinematics` (closed-form
leg IK under the joint ranges, knee above the floor) on a regular grid of ground points in the
heading frame (level base) and of base heights: ~0.5 s for the default grid. The closed form counts
a target that only a refinement would reach as unreachable, so the table errs on the safe side.

A *cell* of the table spans one grid step in x, y and base height; it is reachable only when all
eight of its corners are, and a point looks up the cell it lies in: a point is called reachable
only when the corners of the cell around it all are, which leaves the table's boundary up to a
cell inside the IK's (the tests and ``analysis/reachability.py`` compare the two). Points outside
the table are unreachable.

Frames and units: heading frame (x forward, y left, origin under the base), metres; base heights
above the floor (m). Leg order FL, FR, RL, RR.

Example:
    >>> table = load_reach_table()
    >>> xy = torch.tensor([[[0.19, 0.14], [0.19, -0.14], [-0.19, 0.14], [-0.19, -0.14]]])
    >>> table.lookup(xy[..., None, :], torch.tensor([0.28]))          # [1, 4, 1]
    tensor([[[True], [True], [True], [True]]])
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch

from semloco.robot import NUM_LEGS

DEFAULT_X_RANGE = (-0.60, 0.60)
"""Heading-frame x extent of the table (m)."""
DEFAULT_Y_RANGE = (-0.45, 0.45)
"""Heading-frame y extent of the table (m)."""
DEFAULT_HEIGHT_RANGE = (0.18, 0.38)
"""Base heights covered (m): the behaviour ranges sample 0.25–0.32."""
DEFAULT_STEP = 0.01
"""Grid step in x and y (m)."""
DEFAULT_HEIGHT_STEP = 0.01
"""Grid step in base height (m)."""


@dataclass(frozen=True)
class ReachTable:
    """Reachable cells per leg on a regular (height, x, y) grid.

    ``cells[leg, k, i, j]`` says whether the whole cell ``[h_k, h_{k+1}] × [x_i, x_{i+1}] ×
    [y_j, y_{j+1}]`` is reachable, with ``h_k = h0 + k·height_step``, ``x_i = x0 + i·step``,
    ``y_j = y0 + j·step``.
    """

    cells: torch.Tensor
    """``[4, H, X, Y]`` bool."""
    x0: float
    y0: float
    h0: float
    step: float
    height_step: float

    @classmethod
    def from_corners(cls, corners: torch.Tensor, x0: float, y0: float, h0: float, step: float,
                     height_step: float) -> "ReachTable":
        """Cells from reachability at the grid points ``corners [4, H+1, X+1, Y+1]`` (bool): a
        cell is reachable iff its eight corners are."""
        c = corners.bool()
        cells = (c[:, :-1, :-1, :-1] & c[:, 1:, :-1, :-1] & c[:, :-1, 1:, :-1] & c[:, :-1, :-1, 1:]
                 & c[:, 1:, 1:, :-1] & c[:, 1:, :-1, 1:] & c[:, :-1, 1:, 1:] & c[:, 1:, 1:, 1:])
        return cls(cells, float(x0), float(y0), float(h0), float(step), float(height_step))

    def lookup(self, xy: torch.Tensor, base_height: torch.Tensor | float) -> torch.Tensor:
        """Whether each leg reaches ground point ``xy [..., 4, P, 2]`` (heading frame, m) with the
        base at ``base_height`` (scalar, ``[...]`` or ``[..., 4]``, m), level. → ``[..., 4, P]``."""
        if xy.ndim < 3 or xy.shape[-3] != NUM_LEGS or xy.shape[-1] != 2:
            raise ValueError(f"xy must have shape [..., {NUM_LEGS}, P, 2], got {tuple(xy.shape)}")
        height = torch.as_tensor(base_height, dtype=xy.dtype, device=xy.device)
        batch = xy.shape[:-3]
        if height.shape == batch:
            height = height[..., None]
        height = height.expand(*batch, NUM_LEGS)[..., None]                     # [..., 4, 1]
        if not (torch.isfinite(xy).all() and torch.isfinite(height).all()):
            raise ValueError("xy and base_height must be finite")
        _, nh, nx, ny = self.cells.shape
        i = torch.floor((xy[..., 0] - self.x0) / self.step)
        j = torch.floor((xy[..., 1] - self.y0) / self.step)
        k = torch.floor((height - self.h0) / self.height_step).expand_as(i)
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny) & (k >= 0) & (k < nh)
        leg = torch.arange(NUM_LEGS, device=xy.device).view(NUM_LEGS, 1).expand_as(i)
        flat = (((leg * nh + k.clamp(0, nh - 1)) * nx + i.clamp(0, nx - 1)) * ny
                + j.clamp(0, ny - 1)).long()
        cells = self.cells.to(xy.device).reshape(-1)
        return inside & cells[flat]


def build_reach_table(kinematics=None, *, x_range=DEFAULT_X_RANGE, y_range=DEFAULT_Y_RANGE,
                      height_range=DEFAULT_HEIGHT_RANGE, step: float = DEFAULT_STEP,
                      height_step: float = DEFAULT_HEIGHT_STEP) -> ReachTable:
    """Evaluate :meth:`Go2Kinematics.reachable` (closed form) on every grid point and build the
    cells (:meth:`ReachTable.from_corners`)."""
    from semloco.kinematics import Go2Kinematics

    kin = kinematics if kinematics is not None else Go2Kinematics()
    xs = torch.arange(round((x_range[1] - x_range[0]) / step) + 1, dtype=torch.float64) * step + x_range[0]
    ys = torch.arange(round((y_range[1] - y_range[0]) / step) + 1, dtype=torch.float64) * step + y_range[0]
    hs = (torch.arange(round((height_range[1] - height_range[0]) / height_step) + 1, dtype=torch.float64)
          * height_step + height_range[0])
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    points = torch.stack([gx, gy], -1).reshape(-1, 1, 2).expand(-1, NUM_LEGS, 2)
    corners = torch.zeros(NUM_LEGS, len(hs), len(xs), len(ys), dtype=torch.bool)
    for k, h in enumerate(hs.tolist()):
        targets = kin.heading_targets_to_base(points, h)
        mask = kin.reachable(targets, base_height=h, method="closed_form").mask     # [P, 4]
        corners[:, k] = mask.T.reshape(NUM_LEGS, len(xs), len(ys))
    return ReachTable.from_corners(corners, x_range[0], y_range[0], height_range[0], step, height_step)


@lru_cache(maxsize=1)
def load_reach_table() -> ReachTable:
    """The table on the default grid, built on first use and kept for the process."""
    return build_reach_table()
