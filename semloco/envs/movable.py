"""Movable obstacles: the geometry and bookkeeping of ``obstacle_mode="movable"``, in pure torch.

In movable mode every obstacle is a box that the robot can push, tip over and leave displaced. Free
bodies cost far more than static world geoms in MuJoCo's CPU rollout (``benchmarks/
obstacle_representation.py``, ``benchmarks/movable_reach.py``), so only the few obstacles within
reach of the legs are free bodies, held in a small pool of ``P`` dynamic slots; the others stay
static world geoms where they lie. Each pass:

* :func:`leg_box_distance` measures how far every box is from the lower legs (foot spheres and
  calves) and :func:`box_box_distance` how far it is from the dynamic boxes that are still moving;
* :func:`plan_swaps` hands the nearest boxes within ``reach`` to free dynamic slots and gives back
  the slots of boxes farther than ``release`` that have come to rest (a hysteresis band, so a box
  at the edge does not flicker between the two).

An obstacle's pose is the centre ``pos [..., 3]`` and orientation ``quat [..., 4]`` (w, x, y, z) of a
box of body-frame half extents ``size [..., 3]`` (world frame, m). What the planner, the maps and
the metrics see is its world AABB (:func:`box_aabb`): a tipped or turned box is seen by the
footprint and height of its rotated extents.

Layouts of movable obstacles must not overlap (two free bodies that start inside each other push
apart explosively): :func:`separate_boxes` moves the boxes of a layout that overlap boxes of higher
priority to fresh candidate positions.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

TIPPED_ANGLE = math.pi / 4
"""A box whose own up axis leans more than this from world z has tipped over (rad)."""

SEPARATION_GAP = 0.004
"""Smallest gap between the footprints of two boxes of a movable layout (m)."""


# ------------------------------------------------------------------------------ box geometry
def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``q [..., 4]`` (w, x, y, z)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


def box_extents(quat: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """World-axis half extents ``[..., 3]`` of boxes of half extents ``size`` rotated by ``quat``."""
    return (quat_to_matrix(quat).abs() * size[..., None, :]).sum(-1)


def box_aabb(pos: torch.Tensor, quat: torch.Tensor, size: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What the env reports of a posed box: footprint centre ``xy [..., 2]``, footprint half extents
    ``half [..., 2]`` along world x, y, and ``height [...]``, the top of its AABB above the floor (m)."""
    ext = box_extents(quat, size)
    return pos[..., :2], ext[..., :2], pos[..., 2] + ext[..., 2]


def up_z(quat: torch.Tensor) -> torch.Tensor:
    """World z component of each box's own z axis, ``[...]`` (1 upright, 0 lying on a side)."""
    x, y = quat[..., 1], quat[..., 2]
    return 1 - 2 * (x * x + y * y)


def tipped(quat: torch.Tensor, angle: float = TIPPED_ANGLE) -> torch.Tensor:
    """Boxes resting on another face than the one they were placed on, ``[...]`` bool.

    Boxes are placed upright (identity orientation), so this is the lean of their own z axis."""
    return up_z(quat) < math.cos(angle)


def box_inertia(mass: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """Principal moments ``[..., 3]`` of solid boxes of ``mass [...]`` (kg) and half extents ``size``
    (kg·m²): ``I_x = m (s_y² + s_z²) / 3`` and so on."""
    s2 = size.square()
    return mass[..., None] / 3.0 * torch.stack([s2[..., 1] + s2[..., 2], s2[..., 0] + s2[..., 2],
                                                s2[..., 0] + s2[..., 1]], -1)


# ------------------------------------------------------------------------------ distances
def _point_rect_distance(p: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Distance from points ``p [..., d]`` to boxes ``[lo, hi]`` (0 inside)."""
    return (p - torch.maximum(torch.minimum(p, hi), lo)).norm(dim=-1)


def _segment_rect_distance(a: torch.Tensor, b: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Exact distance in the plane from segments ``a–b [..., 2]`` to rectangles ``[lo, hi] [..., 2]``.

    Zero when the segment crosses the rectangle (Liang–Barsky clipping); otherwise the nearest of
    the two end points to the rectangle and the four corners to the segment."""
    d = b - a
    tiny = 1e-12
    inv = 1.0 / torch.where(d.abs() < tiny, torch.full_like(d, tiny), d)
    t0, t1 = (lo - a) * inv, (hi - a) * inv
    # A segment parallel to an axis crosses that slab everywhere or nowhere.
    inside_slab = (a >= lo) & (a <= hi)
    flat = d.abs() < tiny
    t_lo = torch.where(flat, torch.where(inside_slab, -math.inf, math.inf), torch.minimum(t0, t1))
    t_hi = torch.where(flat, torch.where(inside_slab, math.inf, -math.inf), torch.maximum(t0, t1))
    enter = t_lo.amax(-1).clamp_min(0.0)
    leave = t_hi.amin(-1).clamp_max(1.0)
    crosses = enter <= leave
    ends = torch.minimum(_point_rect_distance(a, lo, hi), _point_rect_distance(b, lo, hi))
    corners = torch.stack([lo, torch.stack([lo[..., 0], hi[..., 1]], -1), hi,
                           torch.stack([hi[..., 0], lo[..., 1]], -1)], -2)            # [..., 4, 2]
    dd = d.square().sum(-1, keepdim=True).clamp_min(tiny)                             # [..., 1]
    t = ((corners - a[..., None, :]) * d[..., None, :]).sum(-1) / dd
    nearest = a[..., None, :] + t.clamp(0.0, 1.0)[..., None] * d[..., None, :]
    corner = (corners - nearest).norm(dim=-1).amin(-1)
    return torch.where(crosses, torch.zeros_like(ends), torch.minimum(ends, corner))


def leg_box_distance(foot: torch.Tensor, knee: torch.Tensor, aabb: torch.Tensor, bottom: torch.Tensor,
                     height: torch.Tensor, valid: torch.Tensor, upto: float = math.inf,
                     leg_margin: torch.Tensor | None = None) -> torch.Tensor:
    """Distance from every box to the nearest lower leg, ``[N, K]`` (m; inf for empty slots).

    Args:
        foot: ``[N, L, 3]`` world foot-sphere centres.
        knee: ``[N, L, 3]`` world knee positions (the calf runs from the knee to the foot).
        aabb: ``[N, K, 4]`` world footprints (x_min, y_min, x_max, y_max).
        bottom, height: ``[N, K]`` bottom and top of each box's AABB (m).
        valid: ``[N, K]`` bool.
        upto: distances are exact below this; above it they may be any lower bound ≥ ``upto``
            (only the boxes near the legs, and the leg–box pairs that need it, are measured exactly).
        leg_margin: ``[N, L]`` subtracted from each leg's distances before the nearest leg is
            taken (how far that leg may travel before the next pass), or None.

    A box is measured against the foot centre in 3-D and against the part of the calf axis below
    the box's top, in the plane (a calf above a box cannot touch it; a calf beside a tall box can).
    Compare the result with the leg's radius plus a margin.
    """
    n, legs, _ = foot.shape
    margin = torch.zeros(n, legs) if leg_margin is None else leg_margin
    # Boxes farther than `upto` from the planar bounding box of all legs need no exact distance.
    pts = torch.cat([foot[..., :2], knee[..., :2]], 1)
    lo_l, hi_l = pts.amin(1)[:, None, :], pts.amax(1)[:, None, :]                     # [N, 1, 2]
    gap = torch.maximum(aabb[..., :2] - hi_l, lo_l - aabb[..., 2:]).clamp_min(0.0)
    bound = gap.square().sum(-1).sqrt() - margin.amax(1, keepdim=True)                 # [N, K]
    near = valid & (bound < upto)
    out = torch.where(valid, bound.clamp_min(upto if math.isfinite(upto) else 0.0), torch.full_like(bound, math.inf))
    if not near.any():
        return out
    c = int(near.sum(1).max())
    idx = torch.argsort((~near).to(torch.int8), dim=1, stable=True)[:, :c]            # near boxes first
    take = torch.gather(near, 1, idx)
    box = torch.gather(aabb, 1, idx[..., None].expand(-1, -1, 4))
    d = _leg_box_exact(foot, knee, box, torch.gather(bottom, 1, idx), torch.gather(height, 1, idx), upto, margin)
    return out.scatter(1, idx, torch.where(take, d, torch.gather(out, 1, idx)))


def _leg_box_exact(foot, knee, aabb, bottom, height, upto, margin):
    lo2, hi2 = aabb[:, None, :, :2], aabb[:, None, :, 2:]                            # [N, 1, C, 2]
    f = foot[:, :, None, :]                                                            # [N, L, 1, 3]
    near_xy = torch.maximum(torch.minimum(f[..., :2], hi2), lo2)
    planar = (f[..., :2] - near_xy).square().sum(-1).sqrt()                            # [N, L, C]
    fz = f[..., 2]
    dz = torch.maximum(bottom[:, None, :] - fz, fz - height[:, None, :]).clamp_min(0.0)
    d = torch.hypot(planar, dz)                                                        # the foot, in 3-D
    # The calf below the box top lies within its planar length of the foot: a lower bound first,
    # the exact segment distance only where that bound is below `upto` and the foot's is not.
    below = fz < height[:, None, :]
    span = (knee[..., :2] - foot[..., :2]).norm(dim=-1)[:, :, None]                    # [N, L, 1]
    m = margin[:, :, None]
    need = below & (planar - span < torch.minimum(d, upto + m))
    if need.any():
        nn, ll, kk = need.nonzero(as_tuple=True)
        fe, ke = foot[nn, ll], knee[nn, ll]
        h = height[nn, kk]
        t = ((h - fe[:, 2]) / (ke[:, 2] - fe[:, 2]).clamp_min(1e-6)).clamp(0.0, 1.0)
        top = fe[:, :2] + t[:, None] * (ke[:, :2] - fe[:, :2])
        calf = _segment_rect_distance(fe[:, :2], top, aabb[nn, kk, :2], aabb[nn, kk, 2:])
        d = d.index_put((nn, ll, kk), torch.minimum(d[nn, ll, kk], calf))
    lower = torch.where(below & ~need, (planar - span).clamp_min(0.0), torch.full_like(d, math.inf))
    return (torch.minimum(d, lower) - m).amin(1)


def box_box_distance(aabb_a: torch.Tensor, aabb_b: torch.Tensor) -> torch.Tensor:
    """Planar gap between footprints ``aabb_a [N, A, 4]`` and ``aabb_b [N, B, 4]``, ``[N, A, B]`` (m)."""
    gap_lo = aabb_b[:, None, :, :2] - aabb_a[:, :, None, 2:]
    gap_hi = aabb_a[:, :, None, :2] - aabb_b[:, None, :, 2:]
    return torch.maximum(gap_lo, gap_hi).clamp_min(0.0).norm(dim=-1)


# ------------------------------------------------------------------------------ the pool
def plan_swaps(dyn_slot: torch.Tensor, distance: torch.Tensor, at_rest: torch.Tensor, reach: float,
               release: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Which obstacle each dynamic slot holds after this pass.

    Args:
        dyn_slot: ``[N, P]`` long, obstacle slot held by each dynamic slot (-1 free).
        distance: ``[N, K]`` from each obstacle to what can push it (:func:`leg_box_distance`,
            :func:`box_box_distance`), inf for empty slots.
        at_rest: ``[N, P]`` bool, the dynamic slot's box has stopped moving.
        reach: obstacles nearer than this become dynamic (m).
        release: dynamic obstacles farther than this (≥ ``reach``) and at rest become static (m).

    Obstacles within reach are served nearest first, by free slots and then by slots whose box is
    at rest beyond ``reach`` (the farthest first); a box that keeps its slot keeps its index, and a
    box still moving is never frozen. Returns ``(new_slot [N, P], released [N, P], overflow [N])``:
    the new assignment, the dynamic slots whose box goes back to a static geom, and the obstacles
    within reach that found no slot (they stay static).
    """
    if release < reach:
        raise ValueError(f"release ({release}) must be >= reach ({reach})")
    n, p = dyn_slot.shape
    k = distance.shape[1]
    held = dyn_slot >= 0
    d_held = torch.where(held, torch.gather(distance, 1, dyn_slot.clamp_min(0)), torch.full_like(at_rest, 0.0,
                                                                                               dtype=distance.dtype))
    released = held & (d_held > release) & at_rest
    keep = held & ~released
    held_k = torch.zeros(n, k, dtype=torch.long).scatter_add_(1, dyn_slot.clamp_min(0), keep.long()) > 0
    want = (distance < reach) & ~held_k
    n_want = want.sum(1)
    order = torch.argsort(torch.where(want, distance, torch.full_like(distance, math.inf)), dim=1, stable=True)
    order = order[:, :p]
    if order.shape[1] < p:  # fewer obstacle slots than dynamic slots
        order = torch.cat([order, torch.zeros(n, p - order.shape[1], dtype=torch.long)], 1)
    # Slots to hand out, in order: free ones, then kept boxes at rest beyond reach, farthest first.
    free = ~keep
    yields = keep & at_rest & (d_held >= reach)
    rank = torch.where(free, torch.full_like(d_held, -1.0), torch.where(yields, -d_held.clamp_min(0.0) / (1 + release),
                                                                         torch.full_like(d_held, 1.0)))
    slot_order = torch.argsort(rank, dim=1, stable=True)
    n_free = (free | yields).sum(1)
    j = torch.arange(p)[None, :]
    pair = j < torch.minimum(n_free, n_want)[:, None]
    new_slot = torch.where(keep, dyn_slot, torch.full_like(dyn_slot, -1))
    fill = torch.where(pair, order, torch.gather(new_slot, 1, slot_order))
    new_slot = new_slot.scatter(1, slot_order, fill)
    released = held & (new_slot != dyn_slot)
    overflow = (n_want - n_free).clamp_min(0)
    return new_slot, released, overflow


# ------------------------------------------------------------------------------ layouts
def _overlaps(xy_a, half_a, xy_b, half_b, gap: float) -> torch.Tensor:
    """Footprints closer than ``gap``: ``[N, A, 2]`` against ``[N, B, 2]`` → ``[N, A, B]``."""
    ax, ay = xy_a.unbind(-1)
    bx, by = xy_b.unbind(-1)
    hax, hay = (half_a + gap).unbind(-1)
    hbx, hby = half_b.unbind(-1)
    dx = (ax[:, :, None] - bx[:, None, :]).abs_().sub_(hbx[:, None, :]) < hax[:, :, None]
    dy = (ay[:, :, None] - by[:, None, :]).abs_().sub_(hby[:, None, :]) < hay[:, :, None]
    return dx.logical_and_(dy)


def separate_boxes(xy: torch.Tensor, half: torch.Tensor, valid: torch.Tensor, movable: torch.Tensor,
                   propose: Callable[[torch.Tensor, int], tuple[torch.Tensor, torch.Tensor]],
                   candidates: int = 16, rounds: int = 4, gap: float = SEPARATION_GAP
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Move boxes off each other, greedily in index order.

    Args:
        xy, half: ``[N, L, 2]`` footprint centres and half extents (world axes, m).
        valid: ``[N, L]`` bool.
        movable: ``[N, L]`` bool, boxes that may be moved; the others are fixed.
        propose: ``propose(index [N], M)`` returns ``M`` fresh candidate centres ``[N, M, 2]`` for box
            ``index`` of each row and whether each obeys the layout's own rules ``[N, M]`` bool
            (inside its region, clear of the start pose).
        candidates: ``M``, candidates drawn per round.
        rounds: rounds of candidates before a box gives up.
        gap: smallest gap between two footprints (m).

    The movable boxes are placed one after the other in index order (batched over the rows): a box
    that overlaps no box placed before it (the fixed ones, then the movable ones of lower index)
    keeps its centre; otherwise it takes its first candidate that overlaps no box at all (so the
    boxes that were clear keep their places). Returns
    ``(xy, failed)``: the new centres, and ``[N, L]`` the movable boxes that found no room (left
    where they were; the caller drops or keeps them).
    """
    xy = xy.clone()
    n, l = valid.shape
    movable = movable & valid
    failed = torch.zeros_like(valid)
    if l == 0 or not movable.any():
        return xy, failed
    m = int(movable.sum(1).max())
    rows = torch.argsort((~movable).to(torch.int8), dim=1, stable=True)[:, :m]       # movable first, in order
    row_ok = torch.gather(movable, 1, rows)
    placed = valid & ~movable
    for r in range(m):
        e = row_ok[:, r].nonzero().squeeze(1)                                          # rows with an r-th box
        j = rows[e, r]
        hj = half[e, j][:, None, :]                                                    # [E, 1, 2]
        clash = (_overlaps(xy[e, j][:, None, :], hj, xy[e], half[e], gap)[:, 0] & placed[e]).any(-1)
        for _ in range(rounds):
            if not clash.any():
                break
            cand, ok = propose(rows[:, r], candidates)                                 # drawn for every row
            sel = clash.nonzero().squeeze(1)
            es, js = e[sel], j[sel]
            cand, ok = cand[es], ok[es]
            h = half[es, js][:, None, :].expand(-1, candidates, -1)
            # A new place must be clear of every box, placed or not: a box that was clear keeps its place.
            others = valid[es] & (torch.arange(l)[None, :] != js[:, None])
            hit = (_overlaps(cand, h, xy[es], half[es], gap) & others[:, None, :]).any(-1)
            free = ok & ~hit
            found = free.any(-1)
            first = torch.argmax(free.to(torch.int8), dim=-1)
            xy[es[found], js[found]] = cand[torch.arange(len(sel)), first][found]
            clash = clash.clone()
            clash[sel[found]] = False
        failed[e[clash], j[clash]] = True
        placed[e[~clash], j[~clash]] = True
    return xy, failed
