"""The benchmark's metrics as pure functions of logged tensors.

Definitions (the evaluation protocol is in :mod:`semloco.benchmark` and ``docs/evaluation.md``):

* **D**, distance before failure (m): the furthest base x reached along the track during the
  trial, clamped to ``[0, L]``; a trial that reaches the end counts the full track length ``L``.
  A trial fails by a fall (tilt or low base), trunk contact, leaving the track laterally or the
  time limit. D is the mean over trials.
* **S**, success (%): trials whose base reached ``x = L``.
* **C**, step collision rate (%): colliding footsteps / all footsteps · 100, pooled over trials.
  A *footstep* is one swing of one foot ended by its touchdown, the first step on which the foot
  bears load again (on the floor, or on an obstacle when obstacles are rigid) after at least
  ``min_air_steps`` policy steps without. Shorter lifts are contact chatter, not steps. A
  footstep *collides* when the foot touched an obstacle on any step of its swing or on its
  touchdown step (MuJoCo contacts with rigid obstacles; the foot sphere overlapping a box with
  virtual ones). A rigid obstacle brushed mid-swing (after the threshold) therefore ends that
  swing as a colliding footstep, and the rest of the swing counts as another footstep; the finer
  rules are those of :class:`FootstepCounter`.
* **C_weighted**, fragility-weighted C (%): every colliding footstep counts the largest
  fragility φ ∈ [0, 1] of the obstacles it touched instead of 1: the harm done per footstep.
* **leg_contact** (%): policy steps on which a hip, thigh or calf touched anything.
* **trunk_contact** (%): trials ended by a trunk (or head) contact.

Harm to the scene (movable obstacles only; :meth:`semloco.envs.Go2Env.scene_harm` at the end of
each trial, over the whole track layout; means per trial):

* **displaced**: obstacles whose centre moved more than 1 cm from where the layout put it;
* **displacement** (m): the sum of those obstacles' displacements;
* **displaced_weighted**: the sum of their fragilities φ (a phone pushed aside counts 1, a
  notebook 0.2);
* **tipped**: obstacles left on another face than the one they were placed on.

Bookkeeping of the simulation, summed over a cell's trials: **static_contact_steps** (movable:
steps on which the robot touched an obstacle the pool of free bodies had missed, immovable for
that step) and **physics_failures** (steps whose simulation diverged; with movable obstacles the
trial then ends as a fall).

Confidence intervals (95 %): D by the normal approximation (mean ± 1.96 standard errors over
trials); S by the Wilson score interval; the pooled ratios (C, C_weighted, leg_contact) by the
normal approximation of a ratio estimator clustered by trial (delta method), since footsteps of
one trial are not independent.

Shapes: ``T`` policy steps, ``N`` envs, 4 feet (``semloco.robot.LEGS`` order), ``K`` obstacle
slots, ``M`` trials.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from semloco.robot import FOOT_RADIUS

OUTCOMES: tuple[str, ...] = ("success", "fall", "trunk_contact", "off_track", "timeout")
"""Ways a trial ends; ``outcome`` tensors hold indices into this tuple."""
SUCCESS, FALL, TRUNK_CONTACT, OFF_TRACK, TIMEOUT = range(len(OUTCOMES))

Z_95 = 1.959963984540054
"""Two-sided 95 % quantile of the standard normal."""

TOUCH_MARGIN = 0.01
"""A foot sphere this close to a box (m) is taken to touch it, when attributing a contact."""


# ------------------------------------------------------------------------------ footsteps
def support_contact(foot_contact: torch.Tensor, foot_obstacle_contact: torch.Tensor, rigid: bool) -> torch.Tensor:
    """Feet bearing load, ``[..., 4]`` bool: on the floor, or on an obstacle when obstacles are
    ``rigid`` (a virtual obstacle carries nothing: the foot passes through it to the floor)."""
    if foot_contact.shape != foot_obstacle_contact.shape:
        raise ValueError(f"foot_obstacle_contact: shape {tuple(foot_obstacle_contact.shape)} differs from "
                         f"foot_contact's {tuple(foot_contact.shape)}")
    support = foot_contact.bool()
    return support | foot_obstacle_contact.bool() if rigid else support


def touched_cost(foot_pos: torch.Tensor, aabb: torch.Tensor, height: torch.Tensor, cost: torch.Tensor,
                 valid: torch.Tensor, margin: float = TOUCH_MARGIN) -> torch.Tensor:
    """Largest fragility of the boxes each foot sphere overlaps or comes within ``margin`` of.

    Args:
        foot_pos: ``[..., 4, 3]`` world foot-sphere centres (m).
        aabb: ``[..., K, 4]`` world footprints (x_min, y_min, x_max, y_max) (m).
        height: ``[..., K]`` box tops above the floor (boxes span ``z ∈ [0, height]``) (m).
        cost: ``[..., K]`` fragility φ ∈ [0, 1].
        valid: ``[..., K]`` bool, slot holds an obstacle.
        margin: extra distance beyond the foot radius that still counts as touching (m).

    Returns ``[..., 4]``, 0 where a foot is near no box.
    """
    if aabb.shape[-1] != 4 or foot_pos.shape[-1] != 3:
        raise ValueError(f"foot_pos must be [..., 4, 3] and aabb [..., K, 4], got {tuple(foot_pos.shape)} "
                         f"and {tuple(aabb.shape)}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    lo = torch.cat([aabb[..., :2], torch.zeros_like(height)[..., None]], -1)[..., None, :, :]  # [..., 1, K, 3]
    hi = torch.cat([aabb[..., 2:], height[..., None]], -1)[..., None, :, :]
    p = foot_pos[..., :, None, :]                                                          # [..., 4, 1, 3]
    gap = (p - torch.maximum(torch.minimum(p, hi), lo)).norm(dim=-1)                      # [..., 4, K]
    near = (gap < FOOT_RADIUS + margin) & valid[..., None, :].bool()
    phi = torch.where(near, cost[..., None, :].to(foot_pos.dtype), torch.zeros((), dtype=foot_pos.dtype))
    if phi.shape[-1] == 0:
        return torch.zeros(phi.shape[:-1], dtype=foot_pos.dtype)
    return phi.amax(-1)


@dataclass
class FootstepEvents:
    """Per-foot results of one policy step (or of a trajectory, with a leading time axis)."""

    touchdown: torch.Tensor
    """``[..., 4]`` bool: a footstep ended on this step."""
    colliding: torch.Tensor
    """``[..., 4]`` bool: that footstep touched an obstacle."""
    harm: torch.Tensor
    """``[..., 4]``: largest fragility touched by that footstep (0 if it did not collide)."""
    landed_on: torch.Tensor
    """``[..., 4]`` bool: that footstep touched an obstacle on its touchdown step (a subset of
    ``colliding``; the rest of ``colliding`` touched only during the swing)."""
    stance_contact: torch.Tensor
    """``[..., 4]`` bool: a foot bearing load began touching an obstacle on this step, or stands
    on after a lift-off too short to be a footstep that touched one (not a footstep's touch: C
    does not count it; a kicked or sliding stance foot, a foot that hops onto a box)."""


_NOT_LANDED = -(1 << 40)
"""``air_steps`` of a foot that has not borne load since the trial began."""


class FootstepCounter:
    """Streaming footstep segmentation for ``N`` envs (see the module docstring).

    Per-foot state: consecutive unsupported steps, whether the current swing touched an obstacle,
    the largest fragility it touched, and whether an obstacle contact has lasted since the foot's
    last supported step. Feed one policy step at a time with :meth:`update`; :meth:`reset` starts
    new trials.

    Rules, per foot, beyond the module docstring's definition:

    * its first support in a trial is the landing from the start pose, not a footstep;
    * a support shorter than the footstep threshold right after a lift-off (a brush or chatter)
      keeps the swing open; two supported steps in a row are stance, whose contacts are not
      counted;
    * a contact that continues without a break from a supported step (a foot leaving the box it
      stood on) belongs to that stance and is not counted again in the next swing, unless the
      swing lands while it lasts (a foot that never left a virtual box lands in it again).

    Example:
        >>> counter = FootstepCounter(num_envs=2)
        >>> events = counter.update(support, obstacle, cost)   # each [2, 4]
        >>> events.touchdown.shape
        torch.Size([2, 4])
    """

    def __init__(self, num_envs: int, min_air_steps: int = 2, num_feet: int = 4):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if min_air_steps < 1:
            raise ValueError(f"min_air_steps must be >= 1, got {min_air_steps}")
        self.min_air_steps = int(min_air_steps)
        self.air_steps = torch.full((num_envs, num_feet), _NOT_LANDED, dtype=torch.long)
        self.touched = torch.zeros(num_envs, num_feet, dtype=torch.bool)
        self.harm = torch.zeros(num_envs, num_feet)
        self.carried = torch.zeros(num_envs, num_feet, dtype=torch.bool)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Forget the swings of envs ``mask [N]`` (all when None)."""
        if mask is None:
            mask = torch.ones(self.air_steps.shape[0], dtype=torch.bool)
        self.air_steps[mask] = _NOT_LANDED
        self.touched[mask] = False
        self.harm[mask] = 0.0
        self.carried[mask] = False

    def update(self, support: torch.Tensor, obstacle: torch.Tensor, cost: torch.Tensor | None = None) -> FootstepEvents:
        """One policy step.

        Args:
            support: ``[N, 4]`` bool, feet bearing load at this step (:func:`support_contact`).
            obstacle: ``[N, 4]`` bool, feet that touched an obstacle during this step.
            cost: ``[N, 4]`` fragility of what each foot touched (:func:`touched_cost`); None
                counts every touch as fragility 1.
        """
        if support.shape != self.air_steps.shape or obstacle.shape != self.air_steps.shape:
            raise ValueError(f"support and obstacle must have shape {tuple(self.air_steps.shape)}, got "
                             f"{tuple(support.shape)} and {tuple(obstacle.shape)}")
        support, obstacle = support.bool(), obstacle.bool()
        phi = torch.ones_like(self.harm) if cost is None else cost.to(self.harm.dtype)
        zero = torch.zeros_like(self.harm)
        touchdown = support & (self.air_steps >= self.min_air_steps)
        # A touchdown on an obstacle always collides, even when the overlap never broke since the
        # foot lifted off inside the same (virtual) box or a cluster of them.
        new_touch = obstacle & (~self.carried | touchdown)
        touched = self.touched | new_touch
        harm = torch.maximum(self.harm, torch.where(new_touch, phi, zero))
        colliding = touchdown & touched
        standing = support & (self.air_steps == 0)          # supported on the step before too
        # A lift-off too short to be a footstep that goes on as stance hands its touches to the
        # stance (``self.touched`` is set at a standing step only after such a lift-off).
        events = FootstepEvents(touchdown, colliding, torch.where(colliding, harm, zero),
                                colliding & obstacle, standing & (new_touch | self.touched))
        # The swing window closes at a touchdown and stays shut through stance (a supported step
        # after a supported step, or the first landing).
        closed = support & (touchdown | (self.air_steps <= 0))
        self.touched = touched & ~closed
        self.harm = torch.where(closed, zero, harm)
        self.carried = obstacle & (support | self.carried)
        airborne = torch.where(self.air_steps < 0, self.air_steps, self.air_steps + 1)  # not landed: stays
        self.air_steps = torch.where(support, torch.zeros_like(self.air_steps), airborne)
        return events


def count_footsteps(support: torch.Tensor, obstacle: torch.Tensor, cost: torch.Tensor | None = None,
                    episode_start: torch.Tensor | None = None, min_air_steps: int = 2) -> FootstepEvents:
    """Footstep events of whole trajectories.

    Args:
        support: ``[T, N, 4]`` bool, feet bearing load (:func:`support_contact`).
        obstacle: ``[T, N, 4]`` bool, feet touching an obstacle during each step.
        cost: ``[T, N, 4]`` fragility touched (:func:`touched_cost`); None: every touch counts 1.
        episode_start: ``[T, N]`` bool, a new trial begins at this step (its feet start supported).
        min_air_steps: shortest swing counted as a footstep (policy steps).

    A foot's first support of a trajectory (or trial) is its landing from the start pose, not a
    footstep. Returns :class:`FootstepEvents` ``[T, N, 4]``.
    """
    if support.dim() != 3:
        raise ValueError(f"support must be [T, N, 4], got {tuple(support.shape)}")
    t_len, n, feet = support.shape
    counter = FootstepCounter(n, min_air_steps, feet)
    out = []
    for t in range(t_len):
        if episode_start is not None:
            counter.reset(episode_start[t].bool())
        out.append(counter.update(support[t], obstacle[t], None if cost is None else cost[t]))
    return FootstepEvents(*(torch.stack([getattr(e, f.name) for e in out]) for f in fields(FootstepEvents)))


# ------------------------------------------------------------------------------ trials
def track_distance(base_x: torch.Tensor, length: float, success: torch.Tensor | None = None,
                   mask: torch.Tensor | None = None) -> torch.Tensor:
    """Distance before failure per trial, ``[N]`` (m).

    Args:
        base_x: ``[T, N]`` base x along the track (m), the start at 0.
        length: track length L (m).
        success: ``[N]`` bool, trials that reached the end (they count L); default: ``max x ≥ L``.
        mask: ``[T, N]`` bool, steps belonging to the trial (default all).
    """
    if length <= 0:
        raise ValueError(f"length must be > 0, got {length}")
    x = base_x if mask is None else torch.where(mask.bool(), base_x, torch.full_like(base_x, -math.inf))
    furthest = x.amax(0).clamp(0.0, length)
    if success is not None:
        furthest = torch.where(success.bool(), torch.full_like(furthest, length), furthest)
    return furthest


def classify_outcome(reached_end: torch.Tensor, terminated: torch.Tensor, trunk_contact: torch.Tensor,
                     off_track: torch.Tensor, truncated: torch.Tensor) -> torch.Tensor:
    """Outcome index (:data:`OUTCOMES`) of trials ending now, ``[N]`` long, from ``[N]`` bools.

    Precedence when several hold on the same step: success, then trunk contact, fall, leaving the
    track, time limit. Trials where none holds get -1 (still running).
    """
    out = torch.full(reached_end.shape, -1, dtype=torch.long)
    for flag, code in ((truncated, TIMEOUT), (off_track, OFF_TRACK), (terminated & ~trunk_contact, FALL),
                       (terminated & trunk_contact, TRUNK_CONTACT), (reached_end, SUCCESS)):
        out = torch.where(flag.bool(), torch.full_like(out, code), out)
    return out


@dataclass
class TrialRecords:
    """One row per trial, every field ``[M]``."""

    layout_index: torch.Tensor
    """Track layout of the trial (long)."""
    outcome: torch.Tensor
    """Index into :data:`OUTCOMES` (long)."""
    distance: torch.Tensor
    """Distance before failure (m)."""
    duration_s: torch.Tensor
    """Simulated time until the trial ended (s)."""
    policy_steps: torch.Tensor
    """Policy steps taken (long)."""
    footsteps: torch.Tensor
    """Footsteps of all feet (long)."""
    colliding_footsteps: torch.Tensor
    """Footsteps that touched an obstacle (long)."""
    harm: torch.Tensor
    """Sum over colliding footsteps of the largest fragility each touched."""
    leg_contact_steps: torch.Tensor
    """Policy steps with a hip, thigh or calf contact (long)."""
    displaced: torch.Tensor
    """Obstacles displaced by more than 1 cm by the end of the trial (long; 0 unless movable)."""
    displacement: torch.Tensor
    """Their summed displacement (m)."""
    displaced_fragility: torch.Tensor
    """Their summed fragility φ."""
    tipped: torch.Tensor
    """Obstacles tipped over by the end of the trial (long)."""
    static_contact_steps: torch.Tensor
    """Movable obstacles: steps on which the robot touched one that was a static geom (long)."""
    physics_failures: torch.Tensor
    """Steps whose simulation diverged (long; the trial then ends as a fall with movable obstacles)."""

    @classmethod
    def empty(cls, m: int) -> "TrialRecords":
        long = lambda: torch.zeros(m, dtype=torch.long)  # noqa: E731
        return cls(long(), torch.full((m,), -1, dtype=torch.long), torch.zeros(m), torch.zeros(m), long(), long(),
                   long(), torch.zeros(m), long(), long(), torch.zeros(m), torch.zeros(m), long(), long(), long())

    def __len__(self) -> int:
        return int(self.outcome.shape[0])

    def as_dict(self) -> dict[str, list]:
        return {f.name: getattr(self, f.name).tolist() for f in fields(self)}

    @classmethod
    def cat(cls, parts: list["TrialRecords"]) -> "TrialRecords":
        return cls(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(cls)})


# ------------------------------------------------------------------------------ statistics
def mean_ci(x: torch.Tensor, z: float = Z_95) -> tuple[float, float, float]:
    """Mean and its normal-approximation interval ``mean ± z·s/√n`` (s with Bessel's correction);
    the interval collapses to the mean for one sample, everything is NaN for none."""
    x = x.double().flatten()
    n = x.numel()
    if n == 0:
        return (math.nan,) * 3
    m = float(x.mean())
    half = z * float(x.std(unbiased=True)) / math.sqrt(n) if n > 1 else 0.0
    return m, m - half, m + half


def wilson_ci(successes: int, n: int, z: float = Z_95) -> tuple[float, float, float]:
    """Proportion ``successes / n`` and its Wilson score interval (fractions in [0, 1])."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return (math.nan,) * 3
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return p, lo, hi


def ratio_ci(numerator: torch.Tensor, denominator: torch.Tensor, z: float = Z_95) -> tuple[float, float, float]:
    """Pooled ratio ``Σ num / Σ den`` over clusters (trials) and its interval by the delta method:
    ``Var ≈ Σ (num_i − R·den_i)² / (n (n − 1) mean(den)²)``, its low end clipped at 0 for
    non-negative data. NaN when ``Σ den = 0``."""
    num, den = numerator.double().flatten(), denominator.double().flatten()
    if num.shape != den.shape:
        raise ValueError(f"numerator and denominator must have the same shape, got {tuple(num.shape)} "
                         f"and {tuple(den.shape)}")
    n = num.numel()
    total = float(den.sum())
    if n == 0 or total == 0:
        return (math.nan,) * 3
    r = float(num.sum()) / total
    if n < 2:
        return r, r, r
    residual = num - r * den
    var = float(residual.square().sum()) / (n * (n - 1) * float(den.mean()) ** 2)
    half = z * math.sqrt(var)
    low = r - half
    if bool((num >= 0).all()) and bool((den >= 0).all()):
        low = max(0.0, low)  # a ratio of counts is never negative
    return r, low, r + half


HARM_METRICS = ("displaced", "displacement", "displaced_weighted", "tipped")
"""Summary keys of the harm done to the scene (module docstring), per trial."""


def summarize(records: TrialRecords, length: float, movable: bool = False) -> dict:
    """The table entry of one (policy, density): D, S, C and the rest, with 95 % intervals.

    Percentages are in %, D in m; ``*_ci`` are ``[low, high]``; undefined values (C without any
    footstep) are NaN. ``outcomes`` gives the percentage of trials ending each way. The harm
    metrics (:data:`HARM_METRICS`, means per trial with normal intervals) are NaN unless the
    obstacles were ``movable`` (static ones cannot be displaced).
    """
    m = len(records)
    if m == 0:
        raise ValueError("records: no trials to summarise")
    if (records.outcome < 0).any():
        raise ValueError("records: some trials have no outcome (they did not finish)")
    pct = lambda t: [100.0 * v for v in t]  # noqa: E731
    d, d_lo, d_hi = mean_ci(records.distance)
    s, s_lo, s_hi = pct(wilson_ci(int((records.outcome == SUCCESS).sum()), m))
    c, c_lo, c_hi = pct(ratio_ci(records.colliding_footsteps, records.footsteps))
    w, w_lo, w_hi = pct(ratio_ci(records.harm, records.footsteps))
    leg, leg_lo, leg_hi = pct(ratio_ci(records.leg_contact_steps, records.policy_steps))
    trunk, trunk_lo, trunk_hi = pct(wilson_ci(int((records.outcome == TRUNK_CONTACT).sum()), m))
    harm = {}
    for key, t in zip(HARM_METRICS, (records.displaced, records.displacement, records.displaced_fragility,
                                     records.tipped)):
        v, lo, hi = mean_ci(t) if movable else (math.nan,) * 3
        harm[key], harm[f"{key}_ci"] = v, [lo, hi]
    return {
        "D": d, "S": s, "C": c, "C_weighted": w, "leg_contact": leg, "trunk_contact": trunk,
        "D_ci": [d_lo, d_hi], "S_ci": [s_lo, s_hi], "C_ci": [c_lo, c_hi], "C_weighted_ci": [w_lo, w_hi],
        "leg_contact_ci": [leg_lo, leg_hi], "trunk_contact_ci": [trunk_lo, trunk_hi],
        "trials": m, "footsteps": int(records.footsteps.sum()),
        "colliding_footsteps": int(records.colliding_footsteps.sum()),
        "mean_duration_s": float(records.duration_s.double().mean()),
        "track_length": float(length),
        "outcomes": {name: 100.0 * float((records.outcome == i).sum()) / m for i, name in enumerate(OUTCOMES)},
        **harm,
        "static_contact_steps": int(records.static_contact_steps.sum()) if movable else None,
        "physics_failures": int(records.physics_failures.sum()),
    }
