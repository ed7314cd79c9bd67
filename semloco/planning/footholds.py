"""The semantic-aware Raibert foothold planner: nominal footholds refined by a grid search.

Frames (see :mod:`semloco.geometry`): the heading frame has its origin at the base (x, y) and its
x axis along the base yaw; obstacles are axis-aligned boxes in the world frame; maps are
``[..., 30, 24]`` grids in the heading frame of the pose they were sampled at. Units: m, s, rad.
Leg order FL, FR, RL, RR.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING, Literal, NamedTuple

import torch

from semloco import native
from semloco.geometry import (
    MAP_RESOLUTION,
    MAP_SHAPE,
    MAP_X_RANGE,
    MAP_Y_RANGE,
    world_to_heading,
    wrap_angle,
)
from semloco.robot import FOOT_RADIUS, LEG_SIGN_Y, NUM_LEGS

if TYPE_CHECKING:
    from semloco.planning.reach import ReachTable

DEFAULT_GRID_SIZE = 13
DEFAULT_RESOLUTION = 0.02
DEFAULT_SAFETY_MARGIN = 0.028
DEFAULT_W_X_FORWARD = 1.0
DEFAULT_W_X_BACKWARD = 0.5
DEFAULT_W_Y = 10.0
DEFAULT_W_COLLISION = 1000.0


class FootholdSearch(NamedTuple):
    """Result of a foothold search."""

    target: torch.Tensor
    """``[..., 4, 2]`` chosen foothold, in the frame of the Raibert points (m)."""
    cost: torch.Tensor
    """``[..., 4]`` its cost J (directional deviation + collision penalty)."""
    safe: torch.Tensor
    """``[..., 4]`` bool, the chosen foothold is collision-free and reachable (False iff every
    candidate collides or is out of the leg's reach, as long as ``w_collision`` exceeds the
    largest directional cost on the grid)."""


class ReachCheck(NamedTuple):
    """The reachability veto of a search: candidates a leg cannot reach are never chosen while a
    reachable one exists (:mod:`semloco.planning.reach`)."""

    table: "ReachTable"
    """Reachable-region table per leg (:func:`semloco.planning.reach.load_reach_table`)."""
    base_height: torch.Tensor | float
    """Base height above the floor at touchdown (and lift-off), scalar, ``[...]`` or ``[..., 4]`` (m)."""
    liftoff_pose: torch.Tensor | None = None
    """Pose ``(x, y, yaw)`` of the base at the foot's lift-off, in the heading frame of its touchdown
    pose, ``[..., 3]`` or ``[..., 4, 3]``: the candidate must stay reachable through the stance.
    ``None`` checks the touchdown only."""


# ---------------------------------------------------------------------------- Raibert heuristic
def raibert_footholds(nominal_xy: torch.Tensor, command: torch.Tensor,
                      frequency: torch.Tensor | float, duty: torch.Tensor | float) -> torch.Tensor:
    """Raibert footholds ``[..., 4, 2]`` in the heading frame.

    ``P = P_nom + T/2·(v_x, v_y) + (0, T/2·ω_z·x_nom)`` with the stance time ``T = d / f``.

    Args:
        nominal_xy: ``[..., 4, 2]`` nominal stance footholds (m), heading frame.
        command: ``[..., 3]`` = ``(v_x, v_y, ω_z)`` (m/s, rad/s), heading frame.
        frequency: ``[...]`` gait frequency (Hz), > 0.
        duty: ``[...]`` stance fraction, in (0, 1).
    """
    _check_legs_xy("nominal_xy", nominal_xy)
    if command.shape[-1:] != (3,):
        raise ValueError(f"command must have shape [..., 3], got {tuple(command.shape)}")
    frequency = torch.as_tensor(frequency, dtype=nominal_xy.dtype, device=nominal_xy.device)
    duty = torch.as_tensor(duty, dtype=nominal_xy.dtype, device=nominal_xy.device)
    _check_finite(nominal_xy=nominal_xy, command=command, frequency=frequency, duty=duty)
    if bool((frequency <= 0).any()):
        raise ValueError("frequency must be > 0")
    if bool(((duty <= 0) | (duty >= 1)).any()):
        raise ValueError("duty must lie in (0, 1)")
    try:
        torch.broadcast_shapes(nominal_xy.shape[:-2], command.shape[:-1], frequency.shape, duty.shape)
    except RuntimeError:
        raise ValueError(
            f"batch shapes do not broadcast: nominal_xy {tuple(nominal_xy.shape)}, command "
            f"{tuple(command.shape)}, frequency {tuple(frequency.shape)}, duty {tuple(duty.shape)}"
        ) from None
    half_stance = (0.5 * duty / frequency)[..., None]                     # [..., 1]
    v_xy = command[..., None, :2]                                         # [..., 1, 2]
    yaw_rate = command[..., 2:3]                                          # [..., 1]
    lateral = half_stance * yaw_rate * nominal_xy[..., 0]                 # [..., 4]
    linear = half_stance[..., None] * v_xy
    return nominal_xy + linear + torch.stack([torch.zeros_like(lateral), lateral], dim=-1)


def predict_base_pose(base_pose: torch.Tensor, command: torch.Tensor,
                      duration: torch.Tensor | float) -> torch.Tensor:
    """Planar pose ``[..., 3]`` after following ``command`` for ``duration`` seconds.

    The command ``(v_x, v_y, ω_z)`` is a constant twist in the (rotating) heading frame, so the
    base moves on a circular arc; integrated exactly (no small-angle approximation). Inputs
    broadcast: ``base_pose [..., 3]`` world ``(x, y, yaw)``, ``command [..., 3]``, ``duration [...]``.
    """
    if base_pose.shape[-1:] != (3,) or command.shape[-1:] != (3,):
        raise ValueError(f"base_pose and command must have shape [..., 3], got "
                         f"{tuple(base_pose.shape)} and {tuple(command.shape)}")
    tau = torch.as_tensor(duration, dtype=base_pose.dtype, device=base_pose.device)
    _check_finite(base_pose=base_pose, command=command, duration=tau)
    vx, vy, wz = command.unbind(-1)
    theta = wz * tau
    along = tau * torch.sinc(theta / torch.pi)                         # ∫ cos(ω t) dt
    half = 0.5 * theta
    across = tau * torch.sin(half) * torch.sinc(half / torch.pi)       # ∫ sin(ω t) dt
    dx_h = along * vx - across * vy
    dy_h = across * vx + along * vy
    yaw = base_pose[..., 2]
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([base_pose[..., 0] + c * dx_h - s * dy_h,
                        base_pose[..., 1] + s * dx_h + c * dy_h,
                        wrap_angle(yaw + theta)], dim=-1)


# ---------------------------------------------------------------------------- collision tests
def box_collisions(points_xy: torch.Tensor, boxes: torch.Tensor, box_valid: torch.Tensor,
                   foot_radius: float = FOOT_RADIUS) -> torch.Tensor:
    """Which world points lie inside a valid box dilated by ``foot_radius`` (boundary included).

    Dense reference test, every point against every box. ``points_xy [..., P, 2]`` world,
    ``boxes [..., K, 4]`` world ``(x_min, y_min, x_max, y_max)``, ``box_valid [..., K]`` bool
    → ``[..., P]`` bool.
    """
    _check_boxes(boxes, box_valid)
    if points_xy.shape[-1:] != (2,):
        raise ValueError(f"points_xy must have shape [..., P, 2], got {tuple(points_xy.shape)}")
    _check_finite(points_xy=points_xy, foot_radius=torch.as_tensor(float(foot_radius)))
    x = points_xy[..., :, None, 0]
    y = points_xy[..., :, None, 1]
    b = boxes[..., None, :, :]
    inside = ((x >= b[..., 0] - foot_radius) & (x <= b[..., 2] + foot_radius)
              & (y >= b[..., 1] - foot_radius) & (y <= b[..., 3] + foot_radius))
    return (inside & box_valid[..., None, :]).any(-1)


def map_collisions(points_xy: torch.Tensor, grid_map: torch.Tensor, threshold: float,
                   foot_radius: float = 0.0) -> torch.Tensor:
    """Which points have an obstacle cell (value > ``threshold``) under their foot.

    The foot is the square of half-side ``foot_radius`` around the point (the same dilation as
    :func:`box_collisions`); a point collides if that square overlaps any obstacle cell. Cells
    are those of :func:`semloco.geometry.map_cell_centres`; outside the map counts as free.
    Exact for any radius (summed-area table, 4 look-ups per point).

    ``points_xy [..., P, 2]`` in the map's heading frame, ``grid_map [..., 30, 24]`` → ``[..., P]``.
    """
    if grid_map.shape[-2:] != MAP_SHAPE:
        raise ValueError(f"grid_map must have shape [..., {MAP_SHAPE[0]}, {MAP_SHAPE[1]}], "
                         f"got {tuple(grid_map.shape)}")
    if points_xy.shape[-1:] != (2,) or points_xy.shape[:-2] != grid_map.shape[:-2]:
        raise ValueError(f"points_xy must have shape [..., P, 2] with the batch of grid_map "
                         f"{tuple(grid_map.shape[:-2])}, got {tuple(points_xy.shape)}")
    if not (math.isfinite(foot_radius) and foot_radius >= 0):
        raise ValueError(f"foot_radius must be a finite value >= 0, got {foot_radius}")
    _check_finite(points_xy=points_xy, grid_map=grid_map, threshold=torch.as_tensor(float(threshold)))
    batch = grid_map.shape[:-2]
    maps = grid_map.reshape(-1, *MAP_SHAPE)
    pts = points_xy.reshape(maps.shape[0], -1, 2)

    def hits(e):
        cells = (pts[e] - pts.new_tensor([MAP_X_RANGE[0], MAP_Y_RANGE[0]])) / MAP_RESOLUTION
        return _map_hits(cells[..., 0], cells[..., 1], maps[e], threshold, foot_radius)

    hit = _by_chunks(hits, maps.shape[0], pts.shape[1], _MAP_CHUNK)
    return hit.reshape(*batch, points_xy.shape[-2])


def _map_hits(u: torch.Tensor, v: torch.Tensor, maps: torch.Tensor, threshold: float,
              foot_radius: float) -> torch.Tensor:
    """Map look-up for points given in cell units from the map corner, ``u, v [B, P]``
    (``u = (x - x_min) / 0.05``); ``maps [B, 30, 24]`` → ``[B, P]`` bool."""
    nx, ny = MAP_SHAPE
    stride = ny + 1
    obstacle = (maps > threshold).to(torch.int32)
    table = torch.nn.functional.pad(obstacle.cumsum(1).cumsum(2), (1, 0, 1, 0)).view(maps.shape[0], -1)
    reach = foot_radius / MAP_RESOLUTION
    # Cells [first, stop) covered by the foot square, clipped to the map (outside is free).
    i0 = torch.floor(u - reach).clamp_(0, nx).to(torch.int64).mul_(stride)
    i1 = torch.floor(u + (reach + 1.0)).clamp_(0, nx).to(torch.int64).mul_(stride)
    j0 = torch.floor(v - reach).clamp_(0, ny).to(torch.int64)
    j1 = torch.floor(v + (reach + 1.0)).clamp_(0, ny).to(torch.int64)
    count = (table.gather(1, i1 + j1) - table.gather(1, i0 + j1)
             - table.gather(1, i1 + j0) + table.gather(1, i0 + j0))
    return count > 0


def elevation_above_ground(elevation: torch.Tensor) -> torch.Tensor:
    """Elevation map ``[..., 30, 24]`` minus its per-map median, the ground level (m).

    Makes the elevation-map planner independent of the map's vertical datum (floor or base);
    valid while bare floor covers more than half the window, as in every layout we train on.
    """
    ground = elevation.flatten(-2).median(dim=-1).values
    return elevation - ground[..., None, None]


def corridor_height(start_xy: torch.Tensor, end_xy: torch.Tensor, boxes: torch.Tensor, height: torch.Tensor,
                    box_valid: torch.Tensor, radius: float = FOOT_RADIUS) -> torch.Tensor:
    """Height of the tallest box a foot would pass over on the straight line from ``start_xy`` to
    ``end_xy`` (its swing), 0 where the corridor is clear: what a swing has to clear.

    A box counts when its footprint, grown by ``radius`` on every side, meets the segment (slab
    test, boundary included). ``start_xy``, ``end_xy`` ``[..., L, 2]`` world (m); ``boxes [..., K, 4]``
    world footprints, ``height``, ``box_valid [..., K]`` → ``[..., L]`` (m).
    """
    _check_swings(start_xy, end_xy, boxes, height, box_valid)
    a = start_xy[..., :, None, :]                                                  # [..., L, 1, 2]
    d = (end_xy - start_xy)[..., :, None, :]
    b = boxes[..., None, :, :].to(start_xy.dtype)                                  # [..., 1, K, 4]
    hit = _segments_meet_boxes(a, d, b[..., :2] - radius, b[..., 2:] + radius)
    crossed = hit & box_valid[..., None, :].bool()                                 # [..., L, K]
    tall = torch.where(crossed, height[..., None, :].to(start_xy.dtype), torch.zeros((), dtype=start_xy.dtype))
    return tall.amax(-1) if tall.shape[-1] else torch.zeros(tall.shape[:-1], dtype=start_xy.dtype)


def swing_detour(start_xy: torch.Tensor, end_xy: torch.Tensor, boxes: torch.Tensor, height: torch.Tensor,
                 box_valid: torch.Tensor, min_height: float, radius: float, max_shift: float) -> torch.Tensor:
    """Sideways offset at mid-swing that takes a straight swing around the tall boxes it crosses.

    A swing runs from ``start_xy`` to ``end_xy`` ``[..., L, 2]`` (world, m). Every valid box at least
    ``min_height`` tall (m) whose footprint, grown by ``radius`` on every side, spans the swing's line
    within its length (the footprint's extents along and across the swing, taken from its corners,
    so a box at an angle to the swing counts by its bounding rectangle in the swing's frame) must be
    passed on one side: the offset, perpendicular to the swing, that clears all of them to
    the left is the largest left extent of their grown footprints across the swing, to the right
    the largest right extent. The smaller of the two is returned as a world vector ``[..., L, 2]``
    (m); zero where no such box is crossed or where even the smaller offset exceeds ``max_shift``
    (a box too wide to walk around: the swing stays straight). ``boxes [..., K, 4]`` world
    footprints, ``height``, ``box_valid [..., K]``.
    """
    _check_swings(start_xy, end_xy, boxes, height, box_valid)
    if not (radius >= 0 and max_shift >= 0):
        raise ValueError(f"radius and max_shift must be >= 0, got {radius} and {max_shift}")
    dtype = start_xy.dtype
    d = end_xy - start_xy
    length = d.norm(dim=-1, keepdim=True)
    along_unit = d / length.clamp_min(1e-9)
    left_unit = torch.stack([-along_unit[..., 1], along_unit[..., 0]], -1)
    b = boxes.to(dtype)
    x0, y0, x1, y1 = b.unbind(-1)
    corners = torch.stack([torch.stack(c, -1) for c in ((x0, y0), (x1, y0), (x0, y1), (x1, y1))], -2)  # [..., K, 4, 2]
    rel = corners[..., None, :, :, :] - start_xy[..., :, None, None, :]                        # [..., L, K, 4, 2]
    along = (rel * along_unit[..., :, None, None, :]).sum(-1)
    across = (rel * left_unit[..., :, None, None, :]).sum(-1)
    a_lo, a_hi = along.amin(-1) - radius, along.amax(-1) + radius                             # [..., L, K]
    c_lo, c_hi = across.amin(-1) - radius, across.amax(-1) + radius
    tall = box_valid & (height.to(dtype) >= min_height)
    crossed = tall[..., None, :] & (a_hi >= 0) & (a_lo <= length) & (c_lo <= 0) & (c_hi >= 0)
    zero = torch.zeros((), dtype=dtype)
    if crossed.shape[-1] == 0:
        return torch.zeros_like(start_xy)
    left = torch.where(crossed, c_hi, zero).amax(-1)                                          # >= 0
    right = torch.where(crossed, c_lo, zero).amin(-1)                                         # <= 0
    shift = torch.where(left <= -right, left, right)
    shift = torch.where(shift.abs() <= max_shift, shift, zero)
    return shift[..., None] * left_unit


def _check_swings(start_xy, end_xy, boxes, height, box_valid) -> None:
    """Shapes and finiteness of straight swings ``[..., L, 2]`` against boxes ``[..., K, 4]``."""
    _check_boxes(boxes, box_valid)
    if start_xy.shape != end_xy.shape or start_xy.shape[-1:] != (2,):
        raise ValueError(f"start_xy and end_xy must have the same shape [..., L, 2], got "
                         f"{tuple(start_xy.shape)} and {tuple(end_xy.shape)}")
    if height.shape != box_valid.shape:
        raise ValueError(f"height must have shape {tuple(box_valid.shape)}, got {tuple(height.shape)}")
    _check_finite(start_xy=start_xy, end_xy=end_xy, boxes=boxes[box_valid], height=height[box_valid])


def _segments_meet_boxes(a: torch.Tensor, d: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Whether segments ``a + t·d``, ``t ∈ [0, 1]``, meet boxes ``[lo, hi]`` (slab test, boundary
    included); every argument ``[..., 2]``, broadcast → ``[...]``."""
    parallel = d.abs() < 1e-12
    inside = (a >= lo) & (a <= hi)
    safe_d = torch.where(parallel, torch.ones_like(d), d)
    t1, t2 = (lo - a) / safe_d, (hi - a) / safe_d
    inf = torch.full_like(t1, torch.inf)
    t_lo = torch.where(parallel, torch.where(inside, -inf, inf), torch.minimum(t1, t2))
    t_hi = torch.where(parallel, torch.where(inside, inf, -inf), torch.maximum(t1, t2))
    return t_lo.amax(-1).clamp_min(0.0) <= t_hi.amin(-1).clamp_max(1.0)


class SwingCheck(NamedTuple):
    """The swing veto of a search: a candidate whose straight swing from where the foot lifts off
    passes over a box taller than ``step_height`` counts as colliding (the foot would have to
    step over it, higher than the gait lifts)."""

    start_xy: torch.Tensor
    """``[..., 4, 2]`` world point each foot swings from (its lift-off) (m)."""
    height: torch.Tensor
    """``[..., K]`` box tops above the floor (m), for the boxes of the search."""
    step_height: float
    """Boxes up to this tall (m) are stepped over; taller ones must not lie on the swing's way."""


# ---------------------------------------------------------------------------- grid search
class _CandidateTable(NamedTuple):
    """The static part of a search: candidates in grid order ``g = (a + h)·M + (b + h)`` and the
    rank of every (candidate, collides) outcome, per leg.

    The minimum of J with its tie-breaks is found as the minimum of an integer key:
    ``key = key_free + collides · key_delta``; each key names one outcome, whose candidate,
    cost and collision flag are looked up in the ``by_key_*`` tables (flattened ``[4 · 2C]``).
    """

    offsets: torch.Tensor         # [C, 2] heading-frame (Δx, Δy)
    key_free: torch.Tensor        # [4, C] int32
    key_delta: torch.Tensor       # [4, C] int32
    by_key_grid: torch.Tensor     # [4 · 2C] int64
    by_key_cost: torch.Tensor     # [4 · 2C]
    by_key_collides: torch.Tensor  # [4 · 2C] bool


@lru_cache(maxsize=32)
def _candidate_table(grid_size: int, resolution: float, w_x_forward: float, w_x_backward: float,
                     w_y: float, w_collision: float, dtype: torch.dtype, device: torch.device
                     ) -> _CandidateTable:
    """Rank every outcome by (J, collision-free first, distance to the Raibert point, outward
    lateral step first, backward before forward). J is compared to within 1e-9 of the largest
    cost, so that costs equal on paper (0.5·0.04 and 1.0·0.02) tie whatever the float type."""
    half = (grid_size - 1) // 2
    steps = range(-half, half + 1)
    cells = [(a, b) for a in steps for b in steps]              # grid order
    num = len(cells)
    direction = [w_x_forward * max(a * resolution, 0.0) + w_x_backward * max(-a * resolution, 0.0)
                 + w_y * abs(b * resolution) for a, b in cells]
    scale = max(max(direction) + w_collision, 1e-12)
    key_free, key_delta, by_grid, by_cost, by_collides = [], [], [], [], []
    for side in LEG_SIGN_Y:
        outcomes = [(g, hit) for hit in (0, 1) for g in range(num)]

        def rank(outcome, side=side):
            g, hit = outcome
            a, b = cells[g]
            cost = direction[g] + hit * w_collision
            return (round(cost / scale, 9), hit, a * a + b * b, -side * b, a)

        outcomes.sort(key=rank)
        key_of = {outcome: k for k, outcome in enumerate(outcomes)}
        free = [key_of[(g, 0)] for g in range(num)]
        key_free.append(free)
        key_delta.append([key_of[(g, 1)] - free[g] for g in range(num)])
        by_grid += [g for g, _ in outcomes]
        by_cost += [direction[g] + hit * w_collision for g, hit in outcomes]
        by_collides += [bool(hit) for _, hit in outcomes]
    offsets = torch.tensor([(a * resolution, b * resolution) for a, b in cells], dtype=dtype,
                           device=device)
    return _CandidateTable(
        offsets,
        torch.tensor(key_free, dtype=torch.int32, device=device),
        torch.tensor(key_delta, dtype=torch.int32, device=device),
        torch.tensor(by_grid, dtype=torch.int64, device=device),
        torch.tensor(by_cost, dtype=dtype, device=device),
        torch.tensor(by_collides, dtype=torch.bool, device=device),
    )


def _table(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, dtype, device):
    return _candidate_table(grid_size, float(resolution), float(w_x_forward), float(w_x_backward),
                            float(w_y), float(w_collision), dtype, device)


def _check_grid(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, foot_radius,
                margin=0.0):
    if isinstance(grid_size, bool) or not isinstance(grid_size, int):
        raise ValueError(f"grid_size must be an odd int >= 1, got {grid_size!r}")
    if grid_size < 1 or grid_size % 2 == 0:
        raise ValueError(f"grid_size must be an odd int >= 1 (the grid is centred on the Raibert "
                         f"point), got {grid_size}")
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be a finite value > 0 (m), got {resolution}")
    for name, value in (("w_x_forward", w_x_forward), ("w_x_backward", w_x_backward),
                        ("w_y", w_y), ("w_collision", w_collision)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite value >= 0, got {value}")
    if not (math.isfinite(foot_radius) and foot_radius >= 0):
        raise ValueError(f"foot_radius must be a finite value >= 0 (m), got {foot_radius}")
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite value >= 0 (m), got {margin}")


def _per_leg_pose(name: str, pose: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """``[..., 3]`` or ``[..., 4, 3]`` pose → ``[B, 4, 3]`` for the flattened batch."""
    if pose.shape == (*batch, 3):
        return pose.reshape(-1, 1, 3).expand(-1, NUM_LEGS, 3)
    if pose.shape == (*batch, NUM_LEGS, 3):
        return pose.reshape(-1, NUM_LEGS, 3)
    raise ValueError(f"{name} must have shape {(*batch, 3)} or {(*batch, NUM_LEGS, 3)} to match "
                     f"raibert_xy, got {tuple(pose.shape)}")


def _select(raibert: torch.Tensor, table: _CandidateTable, collision: torch.Tensor,
            batch: torch.Size, unreachable: torch.Tensor | None = None, w_collision: float = 0.0,
            blocked: torch.Tensor | None = None) -> FootholdSearch:
    """Best candidate per leg; ``raibert [B, 4, 2]``, ``collision [B, 4, C]`` bool, grid order
    (``semloco._native_kernels.least`` is the compiled twin of the keys' minimum).

    Candidates rank in tiers, each tier by J and the tie-breaks: free ones, then free ones whose
    swing is ``blocked [B, 4, C]``, then colliding ones; candidates ``unreachable [B, 4, C]`` come
    after every reachable one. A blocked or unreachable choice costs ``w_collision`` more than its
    J, and only a first-tier choice is safe."""
    outcomes = 2 * table.offsets.shape[0]
    if native.applies(collision):  # the same integer keys, compiled
        raw = native.least_keys(collision, table.key_free, table.key_delta, outcomes, unreachable, blocked)
    else:
        tier = 2 * collision.to(torch.int32)
        if blocked is not None:
            tier = tier + blocked.to(torch.int32)
        if unreachable is not None:
            tier = tier + 4 * unreachable.to(torch.int32)
        key = collision * table.key_delta + table.key_free + tier * outcomes        # [B, 4, C]
        raw = key.amin(dim=-1)                                                    # [B, 4]
    leg_start = torch.arange(0, NUM_LEGS * outcomes, outcomes, device=raibert.device)
    best = (raw % outcomes + leg_start).view(-1)                                  # [B·4]
    chosen_tier = (raw // outcomes).view(-1)
    flagged = (chosen_tier % 2 == 1) | (chosen_tier >= 4)                         # blocked or out of reach
    target = raibert + table.offsets[table.by_key_grid[best]].view(-1, NUM_LEGS, 2)
    cost = table.by_key_cost[best] + flagged * w_collision
    safe = ~table.by_key_collides[best] & ~flagged
    return FootholdSearch(target.reshape(*batch, NUM_LEGS, 2), cost.reshape(*batch, NUM_LEGS),
                          safe.reshape(*batch, NUM_LEGS))


def _unreachable(raibert: torch.Tensor, offsets: torch.Tensor, reach: ReachCheck | None,
                 batch: torch.Size) -> torch.Tensor | None:
    """``[B, 4, C]`` bool: candidates ``raibert [B, 4, 2] + offsets [C, 2]`` (heading frame of each
    leg's pose) that the leg cannot reach at touchdown or, when given, at lift-off."""
    if reach is None:
        return None
    if not isinstance(reach, ReachCheck):
        raise ValueError(f"reach must be a ReachCheck or None, got {type(reach).__name__}")
    num = raibert.shape[0]
    height = torch.as_tensor(reach.base_height, dtype=raibert.dtype, device=raibert.device)
    if height.shape not in ((), batch, (*batch, NUM_LEGS)):
        raise ValueError(f"reach.base_height must be a scalar or have shape {tuple(batch)} or "
                         f"{(*batch, NUM_LEGS)}, got {tuple(height.shape)}")
    height = (height[..., None] if height.shape == batch else height).expand(*batch, NUM_LEGS)
    _check_finite(**{"reach.base_height": height})
    height = height.reshape(num, NUM_LEGS)
    candidates = raibert[:, :, None, :] + offsets                                 # [B, 4, C, 2]
    out = ~reach.table.lookup(candidates, height)
    if reach.liftoff_pose is not None:
        lift = _per_leg_pose("reach.liftoff_pose", reach.liftoff_pose.to(raibert.dtype), batch)
        _check_finite(**{"reach.liftoff_pose": lift})
        out |= ~reach.table.lookup(world_to_heading(candidates, lift), height)
    return out


def reach_vetoes(raibert_xy: torch.Tensor, reach: ReachCheck, *, grid_size: int = DEFAULT_GRID_SIZE,
                 resolution: float = DEFAULT_RESOLUTION) -> torch.Tensor:
    """The reachability veto of a search, ``[..., 4, M·M]`` bool (grid order): which candidates
    around ``raibert_xy [..., 4, 2]`` the legs cannot reach (:class:`ReachCheck`). It does not depend
    on the pose or the obstacles; pass it to the searches as ``vetoed``."""
    _check_legs_xy("raibert_xy", raibert_xy)
    batch = raibert_xy.shape[:-2]
    offsets = _table(grid_size, resolution, 0.0, 0.0, 0.0, 0.0, raibert_xy.dtype, raibert_xy.device).offsets
    raibert = raibert_xy.reshape(-1, NUM_LEGS, 2)
    return _unreachable(raibert, offsets, reach, batch).reshape(*batch, NUM_LEGS, -1)


def _vetoes(raibert, table, reach, vetoed, batch):
    """``[B, 4, C]`` veto from a precomputed mask or a :class:`ReachCheck` (not both), or None."""
    if vetoed is None:
        return _unreachable(raibert, table.offsets, reach, batch)
    if reach is not None:
        raise ValueError("give reach or vetoed, not both")
    if vetoed.shape != (*batch, NUM_LEGS, table.offsets.shape[0]) or vetoed.dtype != torch.bool:
        raise ValueError(f"vetoed must be a bool tensor of shape {(*batch, NUM_LEGS, table.offsets.shape[0])}, "
                         f"got {vetoed.dtype} {tuple(vetoed.shape)}")
    return vetoed.reshape(raibert.shape[0], NUM_LEGS, -1)


def _grid_world(pose: torch.Tensor, raibert: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World centres ``[B, 4, 2]`` and (cos, sin) ``[B, 4]`` of each leg's candidate grid."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    px, py = raibert.unbind(-1)
    centre = torch.stack([pose[..., 0] + c * px - s * py, pose[..., 1] + s * px + c * py], -1)
    return centre, c, s


def _offsets_to_world(centre, c, s, offsets):
    """World candidates ``[B, 4, C, 2]`` = centre ``[B, 4, 2]`` + R(yaw)·offsets ``[C, 2]``."""
    ox, oy = offsets.unbind(-1)
    c, s = c[..., None], s[..., None]
    return torch.stack([centre[..., 0, None] + c * ox - s * oy,
                        centre[..., 1, None] + s * ox + c * oy], -1)


# Below this many candidate × box tests the dense test is cheaper than culling (fewer ops).
_DENSE_BELOW = 100_000


def search_method(num_envs: int, num_boxes: int, grid_size: int = DEFAULT_GRID_SIZE) -> str:
    """The method ``search_footholds(method="auto")`` uses for a batch of ``num_envs`` envs with
    ``num_boxes`` box slots each: ``"dense"`` below :data:`_DENSE_BELOW` candidate × box tests,
    else ``"culled"``."""
    tests = num_envs * NUM_LEGS * grid_size**2 * num_boxes
    return "dense" if tests < _DENSE_BELOW else "culled"


def search_footholds(raibert_xy: torch.Tensor, base_pose: torch.Tensor, boxes: torch.Tensor,
                     box_valid: torch.Tensor, *, grid_size: int = DEFAULT_GRID_SIZE,
                     resolution: float = DEFAULT_RESOLUTION,
                     w_x_forward: float = DEFAULT_W_X_FORWARD,
                     w_x_backward: float = DEFAULT_W_X_BACKWARD, w_y: float = DEFAULT_W_Y,
                     w_collision: float = DEFAULT_W_COLLISION, foot_radius: float = FOOT_RADIUS,
                     margin: float = DEFAULT_SAFETY_MARGIN, reach: ReachCheck | None = None,
                     swing: SwingCheck | None = None, vetoed: torch.Tensor | None = None,
                     method: Literal["auto", "culled", "dense"] = "auto") -> FootholdSearch:
    """Refine Raibert footholds by an M×M grid search against world obstacle boxes.

    Each leg's candidates are ``P + (a·r, b·r)``, ``a, b ∈ {-(M-1)/2 … (M-1)/2}``, in the heading
    frame of ``base_pose``; each is moved to the world and tested against the valid boxes dilated
    by ``foot_radius + margin`` (boundary included). Cost
    ``J = w_x⁺·max(Δx, 0) + w_x⁻·max(-Δx, 0) + w_y·|Δy| + w_col·collision``; the argmin wins. Ties
    go to a collision-free candidate, then to the one nearest the Raibert point, then to the
    outward lateral step, then to the backward one. With ``reach``, candidates the leg cannot reach
    are vetoed: ranked after every reachable candidate, colliding or not. With ``swing``, a
    candidate whose straight swing from the foot's lift-off point passes over a box taller than
    ``swing.step_height`` (grown by the foot radius) ranks after every free candidate and before
    every colliding one (better a high step than a step on the box); either veto makes it unsafe.

    Because every step away from the Raibert point costs, the argmin of an avoidance lands on the
    dilated boundary: ``margin`` is the room left for the tracking error of whoever steps there
    (a target chosen safe lies at least ``foot_radius + margin`` from every box).

    Args:
        raibert_xy: ``[..., 4, 2]`` Raibert footholds, heading frame (m).
        base_pose: ``[..., 3]`` world ``(x, y, yaw)`` of that heading frame, or ``[..., 4, 3]``
            one pose per leg (e.g. each foot's predicted touchdown pose).
        boxes: ``[..., K, 4]`` world AABBs ``(x_min, y_min, x_max, y_max)`` (m).
        box_valid: ``[..., K]`` bool.
        foot_radius, margin: the boxes are dilated by their sum (m).
        reach: the reachability veto (:class:`ReachCheck`), or None.
        swing: the swing veto (:class:`SwingCheck`), or None.
        vetoed: ``[..., 4, M·M]`` bool, the reachability veto computed beforehand by
            :func:`reach_vetoes` (it depends on the Raibert points and the gait only, not on the
            pose or the obstacles, so a caller can keep it while they stay the same); instead of
            ``reach``.
        method: ``"culled"`` tests only the boxes near each leg's grid, one interval per grid
            row (fast for many envs); ``"dense"`` tests every candidate against every box (the
            reference, and faster for a handful of envs); ``"auto"`` picks by size
            (:func:`search_method`). Both are exact in real arithmetic; in float32 they can
            disagree on a candidate that lies on a dilated box edge to rounding (2 of 2 000
            random scenes differ by one candidate), so a caller that plans some rows of a batch
            and wants the whole batch's numbers passes the whole batch's method.

    Returns:
        :class:`FootholdSearch` with ``target [..., 4, 2]`` (heading frame of the leg's pose),
        ``cost [..., 4]``, ``safe [..., 4]``.
    """
    _check_grid(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, foot_radius, margin)
    _check_legs_xy("raibert_xy", raibert_xy)
    batch = raibert_xy.shape[:-2]
    _check_boxes(boxes, box_valid)
    if boxes.shape[:-2] != batch:
        raise ValueError(f"boxes batch shape {tuple(boxes.shape[:-2])} does not match raibert_xy "
                         f"batch shape {tuple(batch)}")
    if method not in ("auto", "culled", "dense"):
        raise ValueError(f"method must be 'auto', 'culled' or 'dense', got {method!r}")
    _check_finite(raibert_xy=raibert_xy, base_pose=base_pose)
    dtype, device = raibert_xy.dtype, raibert_xy.device
    pose = _per_leg_pose("base_pose", base_pose.to(dtype), batch)
    raibert = raibert_xy.reshape(-1, NUM_LEGS, 2)
    flat_boxes = boxes.to(dtype).reshape(raibert.shape[0], -1, 4)
    valid = box_valid.reshape(raibert.shape[0], -1)
    table = _table(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, dtype, device)
    centre, c, s = _grid_world(pose, raibert)
    if method == "auto":
        method = search_method(raibert.shape[0], flat_boxes.shape[1], grid_size)
    num_boxes = flat_boxes.shape[1]
    dilation = foot_radius + margin
    if method == "culled" and native.applies(centre, flat_boxes):  # the same masks, compiled
        collision = native.culled_collisions(centre, c, s, flat_boxes, valid, dilation, grid_size, resolution)
    elif method == "dense":
        def collide(e):
            world = _offsets_to_world(centre[e], c[e], s[e], table.offsets)          # [b, 4, C, 2]
            hit = box_collisions(world.flatten(1, 2), flat_boxes[e], valid[e], dilation)
            return hit.view(-1, NUM_LEGS, grid_size**2)
        collision = _by_chunks(collide, raibert.shape[0], NUM_LEGS * grid_size**2 * num_boxes, _DENSE_CHUNK)
    else:
        def collide(e):
            return _culled_box_collisions(centre[e], c[e], s[e], flat_boxes[e], valid[e],
                                          dilation, grid_size, resolution)
        collision = _by_chunks(collide, raibert.shape[0], NUM_LEGS * num_boxes, _CULLED_CHUNK)
    blocked = (None if swing is None else
               _swing_blocked(centre, c, s, table.offsets, swing, flat_boxes, valid, batch, foot_radius))
    unreachable = _vetoes(raibert, table, reach, vetoed, batch)
    return _select(raibert, table, collision, batch, unreachable, w_collision, blocked)


def _swing_blocked(centre, c, s, offsets, swing: SwingCheck, boxes, valid, batch, radius) -> torch.Tensor:
    """``[B, 4, C]`` bool: candidates whose straight swing from ``swing.start_xy`` meets a valid box
    taller than ``swing.step_height`` grown by ``radius``. Only (leg, box) pairs whose boxes
    overlap the region the leg's swings can cover are tested."""
    if not isinstance(swing, SwingCheck):
        raise ValueError(f"swing must be a SwingCheck or None, got {type(swing).__name__}")
    num, k = boxes.shape[:2]
    start = swing.start_xy.to(centre.dtype)
    if start.shape != (*batch, NUM_LEGS, 2):
        raise ValueError(f"swing.start_xy must have shape {(*batch, NUM_LEGS, 2)}, got {tuple(start.shape)}")
    height = swing.height.to(centre.dtype)
    if height.shape != (*batch, k):
        raise ValueError(f"swing.height must have shape {(*batch, k)}, got {tuple(height.shape)}")
    if not (math.isfinite(swing.step_height) and swing.step_height >= 0):
        raise ValueError(f"swing.step_height must be a finite value >= 0 (m), got {swing.step_height}")
    _check_finite(**{"swing.start_xy": start})
    start = start.reshape(num, NUM_LEGS, 2)
    tall = valid & (height.reshape(num, k) > swing.step_height)
    blocked = torch.zeros(num * NUM_LEGS, offsets.shape[0], dtype=torch.bool, device=centre.device)
    if not bool(tall.any()):
        return blocked.view(num, NUM_LEGS, -1)
    half = offsets.abs().amax()
    extent = (half * (c.abs() + s.abs()))[..., None]                                 # [B, 4, 1]
    lo = torch.minimum(start, centre - extent)                                       # [B, 4, 2]
    hi = torch.maximum(start, centre + extent)
    grown = boxes + boxes.new_tensor([-radius, -radius, radius, radius])
    g = grown[:, None]                                                               # [B, 1, K, 4]
    near = ((g[..., 0] <= hi[..., 0, None]) & (g[..., 2] >= lo[..., 0, None])
            & (g[..., 1] <= hi[..., 1, None]) & (g[..., 3] >= lo[..., 1, None]) & tall[:, None, :])
    leg_row, box = near.view(num * NUM_LEGS, k).nonzero(as_tuple=True)
    if leg_row.numel():
        ends = _offsets_to_world(centre, c, s, offsets).view(num * NUM_LEGS, -1, 2)[leg_row]   # [P, C, 2]
        a = start.view(-1, 2)[leg_row][:, None, :]                                             # [P, 1, 2]
        pair = grown.view(-1, 4)[(leg_row // NUM_LEGS) * k + box][:, None, :]                  # [P, 1, 4]
        hit = _segments_meet_boxes(a, ends - a, pair[..., :2], pair[..., 2:])                  # [P, C]
        blocked.index_put_((leg_row,), hit, accumulate=True)           # OR over the boxes of a leg
    return blocked.view(num, NUM_LEGS, -1)


# Elements of the largest temporary per chunk of envs, measured on a 2-core CPU: the map
# look-ups run fastest with chunks that stay in cache; the culled search does not gain from
# chunking; the dense reference is chunked to bound its memory.
_MAP_CHUNK = 1 << 16
_CULLED_CHUNK = 1 << 22
_DENSE_CHUNK = 1 << 21


def _by_chunks(fn, num_envs: int, per_env: int, budget: int) -> torch.Tensor:
    """``fn(env_slice)`` over chunks of the batch, concatenated along the env axis."""
    size = max(1, budget // max(1, per_env))
    if num_envs <= size:
        return fn(slice(None))
    return torch.cat([fn(slice(i, i + size)) for i in range(0, num_envs, size)], dim=0)


def _culled_box_collisions(centre, c, s, boxes, valid, foot_radius, grid_size, resolution):
    """Exact collisions ``[B, 4, C]`` (grid order) without testing every candidate × box pair.

    1. Cull: keep the (env, leg, box) triples whose dilated box overlaps the world AABB of the
       leg's yaw-rotated grid.
    2. For each kept triple and each grid row ``a`` (fixed Δx), the candidates of the row lie on
       the world line ``corner_a + j·r·e_y`` (``e_y`` the heading y axis, ``j = 0 … M-1``); the
       ``j`` inside the box form one interval, found in O(1) from the x and y slab constraints.
    3. Scatter the intervals into a per-row difference array; its running sum counts the boxes
       covering each candidate.

    ``semloco._native_kernels.culled`` is the compiled twin: keep the two in step.
    """
    num_batch, num_boxes = boxes.shape[:2]
    m = grid_size
    half = (m - 1) // 2 * resolution
    dilated = boxes + boxes.new_tensor([-foot_radius, -foot_radius, foot_radius, foot_radius])
    # World half-extent of the yaw-rotated grid, padded (conservatively) against rounding.
    extent = (half * (c.abs() + s.abs()) + 1e-5 * (1.0 + centre.abs().sum(-1)))[..., None]
    cx, cy = centre[..., 0, None], centre[..., 1, None]                            # [B, 4, 1]
    d = dilated[:, None]                                                           # [B, 1, K, 4]
    near = ((d[..., 0] <= cx + extent) & (d[..., 2] >= cx - extent)
            & (d[..., 1] <= cy + extent) & (d[..., 3] >= cy - extent) & valid[:, None, :])
    leg_row, box = near.view(num_batch * NUM_LEGS, num_boxes).nonzero(as_tuple=True)
    diff = torch.zeros(num_batch * NUM_LEGS * m, m + 1, dtype=torch.int16, device=centre.device)
    if leg_row.numel():
        legs = torch.stack([centre[..., 0], centre[..., 1], c, s], -1).view(-1, 4)[leg_row]  # [P, 4]
        pair_box = dilated.view(-1, 4)[(leg_row // NUM_LEGS) * num_boxes + box]            # [P, 4]
        px, py, pc, ps = legs[:, :, None].unbind(1)                                  # [P, 1] each
        # Row a starts (j = 0) at heading offset (a·r - half, -half) from the grid centre.
        along = torch.arange(m, dtype=centre.dtype, device=centre.device) * resolution - half
        corner_x = px + along * pc + half * ps                                       # [P, M]
        corner_y = py + along * ps - half * pc
        # Along a row: x = corner_x - j·r·sin(yaw), y = corner_y + j·r·cos(yaw).
        jx_lo, jx_hi = _slab_interval(corner_x, pair_box[:, 0, None], pair_box[:, 2, None], -resolution * ps)
        jy_lo, jy_hi = _slab_interval(corner_y, pair_box[:, 1, None], pair_box[:, 3, None], resolution * pc)
        first = torch.ceil(torch.maximum(jx_lo, jy_lo)).clamp_(0, m)
        stop = torch.floor(torch.minimum(jx_hi, jy_hi)).clamp_(-1, m - 1).add_(1)
        weight = (first < stop).to(torch.int16)
        base = (leg_row * (m * (m + 1)))[:, None] + torch.arange(0, m * (m + 1), m + 1, device=centre.device)
        flat = diff.view(-1)
        flat.index_add_(0, (base + first.to(torch.int64)).view(-1), weight.view(-1))
        flat.index_add_(0, (base + stop.to(torch.int64)).view(-1), weight.view(-1).neg())
    covered = diff[:, :m].cumsum(-1, dtype=torch.int16) > 0                         # [B*4*M, M]
    return covered.view(num_batch, NUM_LEGS, m * m)


def _slab_interval(origin, low, high, step):
    """Real interval ``[lower, upper]`` of ``j`` with ``low <= origin + j·step <= high``
    (empty when lower > upper); ``origin [P, M]``, the rest ``[P, 1]``."""
    inverse = 1.0 / step                      # ±inf where step == 0 (or is below ~1e-38)
    t_low = (low - origin) * inverse
    t_high = (high - origin) * inverse
    lower, upper = torch.minimum(t_low, t_high), torch.maximum(t_low, t_high)
    flat = ~torch.isfinite(inverse)
    if bool(flat.any()):
        # The row runs parallel to the slab (to rounding): inside for every j or for none (0·inf
        # gave NaN on an exact boundary). semloco._native_kernels.slab is the compiled twin.
        inside = flat & (origin >= low) & (origin <= high)
        outside = flat & ~inside
        lower = lower.masked_fill(inside, -torch.inf).masked_fill(outside, torch.inf)
        upper = upper.masked_fill(inside, torch.inf).masked_fill(outside, -torch.inf)
    return lower, upper


def search_footholds_on_map(raibert_xy: torch.Tensor, grid_map: torch.Tensor, *, threshold: float,
                            frame_pose: torch.Tensor | None = None,
                            grid_size: int = DEFAULT_GRID_SIZE,
                            resolution: float = DEFAULT_RESOLUTION,
                            w_x_forward: float = DEFAULT_W_X_FORWARD,
                            w_x_backward: float = DEFAULT_W_X_BACKWARD, w_y: float = DEFAULT_W_Y,
                            w_collision: float = DEFAULT_W_COLLISION,
                            foot_radius: float = FOOT_RADIUS, margin: float = DEFAULT_SAFETY_MARGIN,
                            reach: ReachCheck | None = None, vetoed: torch.Tensor | None = None) -> FootholdSearch:
    """The grid search of :func:`search_footholds` against a map instead of boxes.

    Cells with ``grid_map > threshold`` are obstacles (see :func:`map_collisions`): pass the
    semantic cost channel for the semantic planner, or :func:`elevation_above_ground` of the
    elevation channel for the elevation-only ablation.

    Args:
        raibert_xy: ``[..., 4, 2]`` Raibert footholds (m) in a heading frame F.
        grid_map: ``[..., 30, 24]`` map sampled in the heading frame of the map pose.
        threshold: obstacle threshold on the map values.
        frame_pose: pose of F relative to the map frame, ``[..., 3]`` or ``[..., 4, 3]`` (e.g. each
            foot's predicted touchdown pose in the current heading frame); ``None``: F is the map
            frame.
        foot_radius, margin: obstacle cells are dilated by their sum (m).
        reach: the reachability veto (:class:`ReachCheck`, poses relative to F), or None.
        vetoed: the same veto computed beforehand (:func:`reach_vetoes`), instead of ``reach``.

    Returns:
        :class:`FootholdSearch`, target in frame F.
    """
    _check_grid(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, foot_radius, margin)
    _check_legs_xy("raibert_xy", raibert_xy)
    batch = raibert_xy.shape[:-2]
    if grid_map.shape != (*batch, *MAP_SHAPE):
        raise ValueError(f"grid_map must have shape {(*batch, *MAP_SHAPE)} to match raibert_xy, "
                         f"got {tuple(grid_map.shape)}")
    _check_finite(raibert_xy=raibert_xy, grid_map=grid_map, threshold=torch.as_tensor(float(threshold)),
                  **({} if frame_pose is None else {"frame_pose": frame_pose}))
    dtype, device = raibert_xy.dtype, raibert_xy.device
    raibert = raibert_xy.reshape(-1, NUM_LEGS, 2)
    if frame_pose is None:
        pose = torch.zeros(raibert.shape[0], NUM_LEGS, 3, dtype=dtype, device=device)
    else:
        pose = _per_leg_pose("frame_pose", frame_pose.to(dtype), batch)
    table = _table(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, dtype, device)
    centre, c, s = _grid_world(pose, raibert)
    maps = grid_map.reshape(-1, *MAP_SHAPE)
    # Candidates straight in cell units from the map corner: u = (x - x_min) / cell.
    corner = centre.new_tensor([MAP_X_RANGE[0], MAP_Y_RANGE[0]])
    centre_cells = (centre - corner) / MAP_RESOLUTION                           # [B, 4, 2]
    offsets_cells = table.offsets / MAP_RESOLUTION                              # [C, 2]

    def collide(e):
        cells = _offsets_to_world(centre_cells[e], c[e], s[e], offsets_cells)    # [b, 4, C, 2]
        hit = _map_hits(cells[..., 0].flatten(1), cells[..., 1].flatten(1), maps[e], threshold,
                        foot_radius + margin)
        return hit.view(-1, NUM_LEGS, grid_size**2)

    collision = _by_chunks(collide, raibert.shape[0], NUM_LEGS * grid_size**2, _MAP_CHUNK)
    unreachable = _vetoes(raibert, table, reach, vetoed, batch)
    return _select(raibert, table, collision, batch, unreachable, w_collision)


# ---------------------------------------------------------------------------- input checks
def _check_legs_xy(name: str, xy: torch.Tensor) -> None:
    if not isinstance(xy, torch.Tensor) or xy.ndim < 2 or xy.shape[-2:] != (NUM_LEGS, 2):
        shape = tuple(xy.shape) if isinstance(xy, torch.Tensor) else type(xy).__name__
        raise ValueError(f"{name} must have shape [..., {NUM_LEGS}, 2], got {shape}")
    if not xy.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {xy.dtype}")


def _check_boxes(boxes: torch.Tensor, box_valid: torch.Tensor) -> None:
    if boxes.ndim < 2 or boxes.shape[-1] != 4:
        raise ValueError(f"boxes must have shape [..., K, 4], got {tuple(boxes.shape)}")
    if box_valid.shape != boxes.shape[:-1]:
        raise ValueError(f"box_valid must have shape {tuple(boxes.shape[:-1])} to match boxes, "
                         f"got {tuple(box_valid.shape)}")
    if box_valid.dtype != torch.bool:
        raise ValueError(f"box_valid must be a bool tensor, got {box_valid.dtype}")
    # Only valid slots must hold finite boxes; unused slots may carry anything (as in sample_maps).
    # One reduction when every slot is finite (the usual case); the exact test only otherwise.
    if boxes.numel() and not math.isfinite(float(boxes.sum())):
        bad = box_valid & ~torch.isfinite(boxes).all(-1)
    else:
        bad = None
    if bad is not None and bool(bad.any()):
        index = tuple(bad.nonzero()[0].tolist())
        raise ValueError(f"boxes holds NaN or inf values in a valid slot (index {index}: "
                         f"{boxes[index].tolist()})")


def _check_finite(**tensors: torch.Tensor) -> None:
    """``ValueError`` naming the first argument holding NaN or inf (a NaN pose or target would
    otherwise compare as collision-free and be called safe)."""
    for name, t in tensors.items():
        t = torch.as_tensor(t)
        # One reduction per tensor; a non-finite sum (NaN, inf, or an overflow) gets the exact test.
        if t.is_floating_point() and t.numel() and not math.isfinite(float(t.sum())):
            where = (~torch.isfinite(t)).nonzero()
            if where.numel() or t.ndim == 0:
                first = tuple(where[0].tolist()) if where.numel() else ()
                raise ValueError(f"{name} holds NaN or inf values (first at index {first})")
