"""Obstacle layouts: sampling from the catalogue, recycling around a walking robot, and the track.

Pure torch functions on explicit tensors (no MuJoCo here). An obstacle is an axis-aligned box in
the env's world frame described by its footprint centre ``xy``, footprint half extents ``half``
(along world x and y), top ``height`` above the floor, semantic ``label`` and fragility ``cost``.
A batch of obstacles is an :class:`Obstacles` of tensors with leading shape ``[N, K]``.

Two layouts:

* **disk** (training): ``round(ρ · π R²)`` obstacles uniform over a disk of radius ``R`` around the
  robot, none under its start footprint. Obstacles that the robot leaves behind (centre farther
  than ``R``) are recycled into the crescent the disk gained as it moved, so the density around
  the robot stays ρ however far it walks, and a recycled obstacle never lands inside the map
  window (``R`` exceeds the window's circumradius plus the largest half-diagonal).
* **track** (evaluation): a fixed ``length × width`` strip whose layout *i* at density ρ depends
  only on ``(layout_seed, ρ, i)``; the K slots stream the part of it within ``R`` of the robot.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, fields

import torch

from semloco.geometry import MAP_WINDOW_RADIUS, rotate_2d

START_KEEPOUT_HALF = (0.42, 0.26)
"""Half extents (heading frame, m) of the rectangle around a start pose kept free of obstacles:
the Go2's trunk, head and feet at the stand pose with a few centimetres of margin."""

RECYCLE_CANDIDATES = 6
"""Candidate positions a recycled box of a separated layout gets per pass (the first is the one an
overlapping layout would use)."""

PARKED_Z = -5.0
"""Height at which empty slots are parked in the MuJoCo model (far below the floor)."""


@dataclass
class Obstacles:
    """A batch of axis-aligned obstacle boxes, leading shape ``[N, K]``."""

    xy: torch.Tensor
    """Footprint centre, world (m), ``[N, K, 2]``."""
    half: torch.Tensor
    """Footprint half extents along world x, y (m), ``[N, K, 2]``."""
    height: torch.Tensor
    """Top-surface height above the floor (m), ``[N, K]``."""
    label: torch.Tensor
    """Semantic class (``SEMANTIC_CLASSES`` index), ``[N, K]`` long."""
    cost: torch.Tensor
    """Fragility φ ∈ [0, 1], ``[N, K]``."""
    valid: torch.Tensor
    """Slot holds an obstacle, ``[N, K]`` bool."""

    @property
    def aabb(self) -> torch.Tensor:
        """``[N, K, 4]`` world (x_min, y_min, x_max, y_max)."""
        return torch.cat([self.xy - self.half, self.xy + self.half], dim=-1)

    def where(self, mask: torch.Tensor, other: "Obstacles") -> "Obstacles":
        """Slot-wise ``other`` where ``mask [N, K]`` else ``self``."""
        out = {}
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            m = mask.reshape(mask.shape + (1,) * (a.dim() - mask.dim()))
            out[f.name] = torch.where(m, b, a)
        return Obstacles(**out)

    def gather(self, index: torch.Tensor) -> "Obstacles":
        """Obstacles ``index [N, K']`` (long, along dim 1); ``index < 0`` gives an empty slot."""
        safe = index.clamp_min(0)
        out = {}
        for f in fields(self):
            a = getattr(self, f.name)
            idx = safe.reshape(safe.shape + (1,) * (a.dim() - 2)).expand(safe.shape + a.shape[2:])
            out[f.name] = torch.gather(a, 1, idx)
        out["valid"] = out["valid"] & (index >= 0)
        return Obstacles(**out)

    def index_envs(self, env_mask: torch.Tensor) -> "Obstacles":
        return Obstacles(**{f.name: getattr(self, f.name)[env_mask] for f in fields(self)})

    def assign_envs(self, env_mask: torch.Tensor, other: "Obstacles") -> None:
        """In place: rows ``env_mask [N]`` take ``other`` (leading shape ``[mask.sum(), K]``)."""
        for f in fields(self):
            getattr(self, f.name)[env_mask] = getattr(other, f.name)

    @classmethod
    def empty(cls, n: int, k: int, device=None) -> "Obstacles":
        z = lambda *s: torch.zeros(n, k, *s, device=device)
        return cls(z(2), z(2), z(), torch.zeros(n, k, dtype=torch.long, device=device), z(),
                   torch.zeros(n, k, dtype=torch.bool, device=device))


def sample_shapes(shape: tuple[int, ...], table: dict[str, torch.Tensor],
                  generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Draw classes ∝ ``table["prob"]`` and sizes uniformly in their ranges.

    Returns ``half [*shape, 2]`` (world x/y half extents, long side along x or y at random),
    ``height``, ``label`` and ``cost`` of shape ``shape``.
    """
    n = math.prod(shape)
    cls = (torch.multinomial(table["prob"], n, replacement=True, generator=generator) if n
           else torch.zeros(0, dtype=torch.long)).reshape(shape)
    u = torch.rand(shape + (4,), generator=generator)

    def draw(name, ui):
        lo, hi = table[name][cls, 0], table[name][cls, 1]
        return lo + ui * (hi - lo)

    length, width, height = draw("length", u[..., 0]), draw("width", u[..., 1]), draw("height", u[..., 2])
    along_x = u[..., 3] < 0.5
    half = 0.5 * torch.stack([torch.where(along_x, length, width), torch.where(along_x, width, length)], -1)
    return {"half": half, "height": height, "label": table["label"][cls], "cost": table["fragility"][cls]}


def _overlaps_keepout(xy: torch.Tensor, half: torch.Tensor, start_pose: torch.Tensor) -> torch.Tensor:
    """Conservative test: box (``xy``, ``half`` ``[N, K, 2]``) may touch the keep-out rectangle of
    ``start_pose [N, 3]`` (the box is grown to its bounding circle)."""
    local = rotate_2d(xy - start_pose[:, None, :2], -start_pose[:, None, 2])
    r = half.norm(dim=-1)
    kx, ky = START_KEEPOUT_HALF
    return (local[..., 0].abs() < kx + r) & (local[..., 1].abs() < ky + r)


def sample_disk_layout(start_pose: torch.Tensor, density: torch.Tensor, num_slots: int, radius: float,
                       table: dict[str, torch.Tensor], generator: torch.Generator,
                       rejection_rounds: int = 16, separate: bool = False) -> Obstacles:
    """A disk layout around each start pose.

    Args:
        start_pose: ``[N, 3]`` world (x, y, yaw) of the robots.
        density: ``[N]`` obstacles per m²; env i holds ``round(density_i · π radius²)`` obstacles,
            at most ``num_slots``.
        num_slots: K.
        radius: disk radius R (m).
        table: :func:`semloco.envs.catalogue.class_table`.
        generator: the env's generator.

    Obstacles are uniform over the disk; those that would touch the start keep-out rectangle are
    redrawn (up to ``rejection_rounds`` times, then left empty). With ``separate`` (movable
    obstacles, which must not start inside each other) boxes overlapping a lower-index box are then
    redrawn too (:func:`semloco.envs.movable.separate_boxes`; those that find no room are left
    empty).
    """
    n = start_pose.shape[0]
    count = torch.round(density * math.pi * radius**2).long().clamp(max=num_slots)
    valid = torch.arange(num_slots)[None, :] < count[:, None]
    shapes = sample_shapes((n, num_slots), table, generator)
    xy = torch.zeros(n, num_slots, 2)
    todo = valid.clone()

    def candidates():
        u = torch.rand(n, num_slots, 2, generator=generator)
        r = radius * torch.sqrt(u[..., 0])
        th = 2 * math.pi * u[..., 1]
        return start_pose[:, None, :2] + torch.stack([r * torch.cos(th), r * torch.sin(th)], -1)

    for _ in range(rejection_rounds):
        xy = torch.where(todo[..., None], candidates(), xy)
        todo = todo & _overlaps_keepout(xy, shapes["half"], start_pose)
        if not todo.any():
            break
    valid = valid & ~todo
    if separate:
        from semloco.envs.movable import separate_boxes

        def propose(index: torch.Tensor, m: int):
            u = torch.rand(n, m, 2, generator=generator)
            r, th = radius * torch.sqrt(u[..., 0]), 2 * math.pi * u[..., 1]
            cand = start_pose[:, None, :2] + torch.stack([r * torch.cos(th), r * torch.sin(th)], -1)
            h = shapes["half"][torch.arange(n), index][:, None, :].expand(-1, m, -1)
            return cand, ~_overlaps_keepout(cand, h, start_pose)

        xy, failed = separate_boxes(xy, shapes["half"], valid, valid, propose)
        valid = valid & ~failed
    return Obstacles(xy=xy, valid=valid, **shapes)


def recycle_disk(obstacles: Obstacles, robot_xy: torch.Tensor, moved: torch.Tensor, radius: float,
                 table: dict[str, torch.Tensor], generator: torch.Generator, *, separate: bool = False,
                 pinned: torch.Tensor | None = None) -> tuple[Obstacles, torch.Tensor]:
    """Recycle obstacles the robot left behind into the crescent ahead of it.

    Args:
        obstacles: current layout ``[N, K]``.
        robot_xy: ``[N, 2]`` world position now.
        moved: ``[N, 2]`` displacement since the last recycling pass.
        radius: disk radius R (m).

    Returns the new layout and the ``[N, K]`` mask of recycled slots. A recycled obstacle gets a
    new class and size and a centre at distance ``R - u·|Δ|·cos θ`` in direction ``θ`` from the
    motion (``θ`` drawn with density ∝ cos θ: the shape of the crescent the disk swept), pushed
    out if needed so that it stays clear of the map window.

    ``pinned [N, K]`` slots are never recycled (movable obstacles held as free bodies). With
    ``separate`` a recycled box takes the first of :data:`RECYCLE_CANDIDATES` positions in the
    crescent that overlaps no other box; one that finds none keeps its old obstacle, which the next
    pass tries again.
    """
    n, k = obstacles.valid.shape
    dist = (obstacles.xy - robot_xy[:, None, :]).norm(dim=-1)
    out = obstacles.valid & (dist > radius)
    if pinned is not None:
        out &= ~pinned
    if not out.any():
        return obstacles, out
    step = moved.norm(dim=-1, keepdim=True)  # [N, 1]
    heading = torch.atan2(moved[:, 1], moved[:, 0])[:, None]
    # A robot that has not moved (it was pushed, or turned) refills uniformly around the rim.
    still = step < 1e-4

    def crescent(u: torch.Tensor, half: torch.Tensor, env: torch.Tensor | None = None) -> torch.Tensor:
        """Centres ``[N, K, 2]`` from ``u [N, K, 2+]`` (or ``[E, M, 2]`` for the envs ``env [E]``)."""
        at = (lambda t: t) if env is None else (lambda t: t[env])  # noqa: E731
        rel = torch.asin(2 * u[..., 0] - 1)  # density ∝ cos(rel) on (-π/2, π/2)
        theta = torch.where(at(still), 2 * math.pi * u[..., 0], at(heading) + rel)
        depth = torch.where(at(still), torch.zeros_like(rel), u[..., 1] * at(step) * torch.cos(rel))
        clear = MAP_WINDOW_RADIUS + half.norm(dim=-1) + 0.01
        r = torch.maximum(radius - depth, clear)
        return at(robot_xy)[:, None, :] + torch.stack([r * torch.cos(theta), r * torch.sin(theta)], -1)

    u = torch.rand(n, k, 3, generator=generator)
    shapes = sample_shapes((n, k), table, generator)
    xy = crescent(u, shapes["half"])
    fresh = Obstacles(xy=xy, valid=torch.ones_like(out), **shapes)
    merged = obstacles.where(out, fresh)
    if separate:
        from semloco.envs.movable import SEPARATION_GAP, _overlaps

        # One round of candidates for every recycled box, tested against the boxes that stay near
        # the rim (nothing else can reach the crescent) and against the recycled boxes placed before
        # it; a box with no clear candidate keeps its old obstacle until the next pass.
        en, ek = out.nonzero(as_tuple=True)                                            # E recycled boxes
        half_e = merged.half[en, ek]
        reach = float(step.max()) + 2.0 * float(0.5 * torch.hypot(table["length"][:, 1], table["width"][:, 1]).max())
        rel = obstacles.xy - robot_xy[:, None, :]
        ahead = (rel * torch.cat([torch.cos(heading), torch.sin(heading)], -1)[:, None, :]).sum(-1)
        rim = obstacles.valid & ~out & (rel.norm(dim=-1) > radius - reach - SEPARATION_GAP)
        rim &= (ahead > -reach) | still  # the crescent lies ahead of the robot
        c = max(1, int(rim.sum(1).max()))
        fix = torch.argsort((~rim).to(torch.int8), dim=1, stable=True)[:, :c]
        g2 = lambda t, i: torch.gather(t, 1, i[..., None].expand(-1, -1, t.shape[-1]))  # noqa: E731
        fix_ok, fix_xy, fix_half = torch.gather(rim, 1, fix)[en], g2(obstacles.xy, fix)[en], g2(obstacles.half, fix)[en]
        cands = RECYCLE_CANDIDATES
        extra = crescent(torch.rand(len(en), cands - 1, 2, generator=generator),
                         half_e[:, None, :].expand(-1, cands - 1, -1), en)
        cand = torch.cat([merged.xy[en, ek][:, None, :], extra], 1)                   # [E, M, 2]
        hit = _overlaps(cand, half_e[:, None, :].expand(-1, cands, -1), fix_xy, fix_half, SEPARATION_GAP)
        clear = ~(hit & fix_ok[:, None, :]).any(-1)                                    # [E, M]
        first = torch.argmax(clear.to(torch.int8), dim=-1)
        found = clear.any(-1)
        chosen = cand[torch.arange(len(en)), first]
        # Recycled boxes of one pass must not overlap each other either (the one in the lower slot
        # stays): compare them within each env, padded to the largest count.
        count = out.sum(1)
        row = torch.arange(len(en)) - (torch.cumsum(count, 0) - count)[en]            # rank within its env
        m = int(count.max())
        pad = lambda t, fill: torch.full((n, m) + t.shape[1:], fill, dtype=t.dtype).index_put((en, row), t)  # noqa
        p_xy, p_half, p_found = pad(chosen, 0.0), pad(half_e, 0.0), pad(found, False)
        pair = _overlaps(p_xy, p_half, p_xy, p_half, SEPARATION_GAP) & p_found[:, None, :]
        pair &= torch.arange(m)[None, :, None] > torch.arange(m)[None, None, :]
        found &= ~pair.any(-1)[en, row]
        merged.xy = merged.xy.index_put((en, ek), torch.where(found[:, None], chosen, merged.xy[en, ek]))
        out = out.index_put((en, ek), found)
        merged = obstacles.where(out, merged)
    return merged, out


def track_layout_seed(layout_seed: int, density: float, index: int) -> int:
    """Seed of layout ``index`` at ``density``: a hash, identical in every process."""
    key = f"semloco-track/{layout_seed}/{density:.6g}/{index}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") & ((1 << 63) - 1)


def sample_track_layout(density: float, index: int, *, length: float, width: float, layout_seed: int,
                        start_clearance: float, table: dict[str, torch.Tensor], separate: bool = False) -> Obstacles:
    """Layout ``index`` of the evaluation track at ``density``, shape ``[1, L]``.

    ``L = round(density · length · width)`` obstacles with centres uniform over
    ``x ∈ [0, length], y ∈ [-width/2, width/2]``; none touches ``|x| < start_clearance`` around the
    start pose at the origin (those are redrawn). Depends only on its arguments.

    ``separate`` (movable obstacles) then redraws, from a second seeded stream, the boxes that
    overlap a lower-index box: every box that overlaps nothing keeps its place, so the layout is
    the overlapping one with its overlaps resolved; boxes that find no room are left out (at
    25 /m² a few percent, :func:`semloco.envs.movable.separate_boxes`).
    """
    g = torch.Generator().manual_seed(track_layout_seed(layout_seed, density, index))
    count = int(round(density * length * width))
    shapes = sample_shapes((1, count), table, g)
    xy = torch.empty(1, count, 2)
    todo = torch.ones(1, count, dtype=torch.bool)
    for _ in range(64):
        u = torch.rand(1, count, 2, generator=g)
        cand = torch.stack([u[..., 0] * length, (u[..., 1] - 0.5) * width], -1)
        xy = torch.where(todo[..., None], cand, xy)
        todo = todo & (xy[..., 0] - shapes["half"][..., 0] < start_clearance)  # x ≥ 0 always
        if not todo.any():
            break
    valid = ~todo
    if separate and count:
        from semloco.envs.movable import separate_boxes

        g2 = torch.Generator().manual_seed(track_layout_seed(layout_seed, density, index) ^ 0x5E9A)

        def propose(index: torch.Tensor, m: int):
            u = torch.rand(1, m, 2, generator=g2)
            cand = torch.stack([u[..., 0] * length, (u[..., 1] - 0.5) * width], -1)
            return cand, cand[..., 0] - shapes["half"][0, index, 0][:, None] >= start_clearance

        xy, failed = separate_boxes(xy, shapes["half"], valid, valid, propose, candidates=32, rounds=8)
        valid = valid & ~failed
    return Obstacles(xy=xy, valid=valid, **shapes)


def stream_slots(slot_index: torch.Tensor, layout_xy: torch.Tensor, layout_valid: torch.Tensor,
                 robot_xy: torch.Tensor, radius: float, pinned: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Update which layout obstacles occupy the K slots: those with centre within ``radius``.

    Args:
        slot_index: ``[N, K]`` long, layout index held by each slot (-1 empty).
        layout_xy: ``[N, L, 2]`` world centres of the full layout.
        layout_valid: ``[N, L]`` bool.
        robot_xy: ``[N, 2]``.

    Returns the new ``slot_index`` and the number of in-range obstacles that found no free slot
    ``[N]`` (0 when K is large enough). Obstacles that stay in range keep their slot, so nothing
    the robot can see ever jumps; ``pinned [N, K]`` slots (movable obstacles held as free bodies)
    keep theirs wherever the obstacle is.
    """
    n, k = slot_index.shape
    inside = layout_valid & ((layout_xy - robot_xy[:, None, :]).norm(dim=-1) < radius)  # [N, L]
    held = slot_index >= 0
    held_inside = held & torch.gather(inside, 1, slot_index.clamp_min(0))
    if pinned is not None:
        held_inside |= held & pinned
    shown = _scatter_or(inside.shape, slot_index, held_inside)
    to_add = inside & ~shown
    free = ~held_inside
    # Pair the j-th free slot with the j-th obstacle to add (both in index order).
    free_order = torch.argsort((~free).to(torch.int8), dim=1, stable=True)  # free slots first
    add_order = torch.argsort((~to_add).to(torch.int8), dim=1, stable=True)[:, :k]
    n_free = free.sum(1, keepdim=True)
    n_add = to_add.sum(1, keepdim=True)
    j = torch.arange(k)[None, :]
    pair = j < torch.minimum(n_free, n_add)
    new_index = torch.where(held_inside, slot_index, torch.full_like(slot_index, -1))
    fill = torch.where(pair, torch.gather(add_order, 1, j.expand(n, -1).clamp(max=add_order.shape[1] - 1)),
                       torch.full_like(slot_index, -1))
    slot_of_j = free_order  # j-th free slot
    new_index = new_index.scatter(1, slot_of_j, torch.where(pair, fill, torch.gather(new_index, 1, slot_of_j)))
    overflow = (n_add - n_free).clamp_min(0).squeeze(1)
    return new_index, overflow


def _scatter_or(shape, index: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    out = torch.zeros(shape, dtype=torch.long)
    out.scatter_add_(1, index.clamp_min(0), mask.long())
    return out > 0
