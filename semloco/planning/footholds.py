"""The semantic-aware Raibert foothold planner: nominal footholds refined by a grid search.

Frames (see :mod:`semloco.geometry`): the heading frame has its origin at the base (x, y) and its
x axis along the base yaw; obstacles are axis-aligned boxes in the world frame; maps are
``[..., 30, 24]`` grids in the heading frame of the pose they were sampled at. Units: m, s, rad.
Leg order FL, FR, RL, RR.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal, NamedTuple

import torch

from semloco.geometry import MAP_RESOLUTION, MAP_SHAPE, MAP_X_RANGE, MAP_Y_RANGE, wrap_angle
from semloco.robot import FOOT_RADIUS, LEG_SIGN_Y, NUM_LEGS

DEFAULT_GRID_SIZE = 9
DEFAULT_RESOLUTION = 0.02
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
    """``[..., 4]`` bool, the chosen foothold is collision-free (False iff every candidate
    collides, as long as ``w_collision`` exceeds the largest directional cost on the grid)."""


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


def _check_grid(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, foot_radius):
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


def _per_leg_pose(name: str, pose: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """``[..., 3]`` or ``[..., 4, 3]`` pose → ``[B, 4, 3]`` for the flattened batch."""
    if pose.shape == (*batch, 3):
        return pose.reshape(-1, 1, 3).expand(-1, NUM_LEGS, 3)
    if pose.shape == (*batch, NUM_LEGS, 3):
        return pose.reshape(-1, NUM_LEGS, 3)
    raise ValueError(f"{name} must have shape {(*batch, 3)} or {(*batch, NUM_LEGS, 3)} to match "
                     f"raibert_xy, got {tuple(pose.shape)}")


def _select(raibert: torch.Tensor, table: _CandidateTable, collision: torch.Tensor,
            batch: torch.Size) -> FootholdSearch:
    """Best candidate per leg; ``raibert [B, 4, 2]``, ``collision [B, 4, C]`` bool, grid order."""
    key = collision * table.key_delta + table.key_free                            # [B, 4, C]
    leg_start = torch.arange(0, 2 * NUM_LEGS * table.offsets.shape[0], 2 * table.offsets.shape[0],
                             device=raibert.device)
    best = (key.amin(dim=-1) + leg_start).view(-1)                                # [B·4]
    target = raibert + table.offsets[table.by_key_grid[best]].view(-1, NUM_LEGS, 2)
    cost = table.by_key_cost[best]
    safe = ~table.by_key_collides[best]
    return FootholdSearch(target.reshape(*batch, NUM_LEGS, 2), cost.reshape(*batch, NUM_LEGS),
                          safe.reshape(*batch, NUM_LEGS))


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


def search_footholds(raibert_xy: torch.Tensor, base_pose: torch.Tensor, boxes: torch.Tensor,
                     box_valid: torch.Tensor, *, grid_size: int = DEFAULT_GRID_SIZE,
                     resolution: float = DEFAULT_RESOLUTION,
                     w_x_forward: float = DEFAULT_W_X_FORWARD,
                     w_x_backward: float = DEFAULT_W_X_BACKWARD, w_y: float = DEFAULT_W_Y,
                     w_collision: float = DEFAULT_W_COLLISION, foot_radius: float = FOOT_RADIUS,
                     method: Literal["auto", "culled", "dense"] = "auto") -> FootholdSearch:
    """Refine Raibert footholds by an M×M grid search against world obstacle boxes.

    Each leg's candidates are ``P + (a·r, b·r)``, ``a, b ∈ {-(M-1)/2 … (M-1)/2}``, in the heading
    frame of ``base_pose``; each is moved to the world and tested against the valid boxes dilated
    by ``foot_radius`` (boundary included). Cost
    ``J = w_x⁺·max(Δx, 0) + w_x⁻·max(-Δx, 0) + w_y·|Δy| + w_col·collision``; the argmin wins. Ties
    go to a collision-free candidate, then to the one nearest the Raibert point, then to the
    outward lateral step, then to the backward one.

    Args:
        raibert_xy: ``[..., 4, 2]`` Raibert footholds, heading frame (m).
        base_pose: ``[..., 3]`` world ``(x, y, yaw)`` of that heading frame, or ``[..., 4, 3]``
            one pose per leg (e.g. each foot's predicted touchdown pose).
        boxes: ``[..., K, 4]`` world AABBs ``(x_min, y_min, x_max, y_max)`` (m).
        box_valid: ``[..., K]`` bool.
        method: ``"culled"`` tests only the boxes near each leg's grid, one interval per grid
            row (fast for many envs); ``"dense"`` tests every candidate against every box (the
            reference, and faster for a handful of envs); ``"auto"`` picks by size. All exact.

    Returns:
        :class:`FootholdSearch` with ``target [..., 4, 2]`` (heading frame of the leg's pose),
        ``cost [..., 4]``, ``safe [..., 4]``.
    """
    _check_grid(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, foot_radius)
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
        tests = raibert.shape[0] * NUM_LEGS * grid_size**2 * flat_boxes.shape[1]
        method = "dense" if tests < _DENSE_BELOW else "culled"
    num_boxes = flat_boxes.shape[1]
    if method == "dense":
        def collide(e):
            world = _offsets_to_world(centre[e], c[e], s[e], table.offsets)          # [b, 4, C, 2]
            hit = box_collisions(world.flatten(1, 2), flat_boxes[e], valid[e], foot_radius)
            return hit.view(-1, NUM_LEGS, grid_size**2)
        per_env, budget = NUM_LEGS * grid_size**2 * num_boxes, _DENSE_CHUNK
    else:
        def collide(e):
            return _culled_box_collisions(centre[e], c[e], s[e], flat_boxes[e], valid[e],
                                          foot_radius, grid_size, resolution)
        per_env, budget = NUM_LEGS * num_boxes, _CULLED_CHUNK
    collision = _by_chunks(collide, raibert.shape[0], per_env, budget)
    return _select(raibert, table, collision, batch)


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
    inverse = 1.0 / step                                   # ±inf where step == 0
    t_low = (low - origin) * inverse
    t_high = (high - origin) * inverse
    lower, upper = torch.minimum(t_low, t_high), torch.maximum(t_low, t_high)
    flat = step == 0
    if bool(flat.any()):
        # The row runs parallel to the slab: inside for every j or for none (0·inf gave NaN
        # on an exact boundary).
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
                            foot_radius: float = FOOT_RADIUS) -> FootholdSearch:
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

    Returns:
        :class:`FootholdSearch`, target in frame F.
    """
    _check_grid(grid_size, resolution, w_x_forward, w_x_backward, w_y, w_collision, foot_radius)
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
                        foot_radius)
        return hit.view(-1, NUM_LEGS, grid_size**2)

    collision = _by_chunks(collide, raibert.shape[0], NUM_LEGS * grid_size**2, _MAP_CHUNK)
    return _select(raibert, table, collision, batch)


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
