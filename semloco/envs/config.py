"""Typed, frozen configuration of :class:`semloco.envs.Go2Env`.

Configs are validated at construction; a bad value raises ``ValueError`` naming the field.
Derive variants with :func:`dataclasses.replace`, never by mutation.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

from semloco.envs.catalogue import CLASS_NAMES, class_index, max_half_diagonal
from semloco.geometry import MAP_WINDOW_RADIUS

OBSTACLE_MODES = ("none", "virtual", "rigid", "movable")
PHYSICAL_MODES = ("rigid", "movable")
"""Modes whose obstacles the robot can touch (MuJoCo contacts): static in ``rigid``, pushable in
``movable``."""
LAYOUTS = ("disk", "track")


DEFAULT_REACH_MARGIN = 0.03
"""See :attr:`EnvConfig.reach_margin`."""


def dynamic_slots_for(density: float) -> int:
    """Free bodies P a movable env needs at ``density`` (obstacles/m²): ``ceil(4 + 0.48 ρ)``, 9 at
    10 /m² and 16 at 25 /m².

    Measured by ``benchmarks/movable_reach.py`` (the track, the blind walk and a trained policy,
    16 trials each): the obstacles within the default reach of the legs number at most 8–9 at
    10 /m² and 13–16 at 25 /m² over every step (p99.9: 7, and 11–13); the rest of the pool holds
    boxes still sliding or tumbling from a kick. Every slot costs physics even when parked (its six
    dofs) and a held box more (its contacts), so the pool is no larger than that.
    """
    return max(4, math.ceil(4 + 0.48 * density))


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ValueError(f"{name}: {msg}")


@dataclass(frozen=True)
class DomainRandomization:
    """Per-env physical randomisation, sampled at each reset (reproducible under the env seed).

    Every range is ``(low, high)``; a feature is off when its range is the nominal point.
    """

    floor_friction: tuple[float, float] = (1.0, 1.0)
    """Sliding friction of the floor (nominal 1.0; the feet have 0.8 and MuJoCo takes the max)."""
    added_base_mass: tuple[float, float] = (0.0, 0.0)
    """Mass added to the base (kg)."""
    com_offset: tuple[float, float] = (0.0, 0.0)
    """Uniform offset of the base centre of mass along each axis (m)."""
    motor_strength: tuple[float, float] = (1.0, 1.0)
    """Scale of every actuator's torque limit."""
    gain_scatter: tuple[float, float] = (1.0, 1.0)
    """Per-joint multiplicative scatter of kp and kd."""
    action_latency_prob: float = 0.0
    """Probability that an env applies its previous action (one policy step of latency)."""
    push_interval_s: float = 0.0
    """Seconds between random pushes (0 disables)."""
    push_velocity: float = 0.0
    """Maximum base xy velocity change of a push (m/s)."""

    def __post_init__(self):
        for name in ("floor_friction", "added_base_mass", "com_offset", "motor_strength", "gain_scatter"):
            lo, hi = getattr(self, name)
            _check(lo <= hi, f"DomainRandomization.{name}", f"low {lo} > high {hi}")
        _check(self.floor_friction[0] > 0, "DomainRandomization.floor_friction", "must be > 0")
        _check(self.motor_strength[0] > 0, "DomainRandomization.motor_strength", "must be > 0")
        _check(self.gain_scatter[0] > 0, "DomainRandomization.gain_scatter", "must be > 0")
        _check(0.0 <= self.action_latency_prob <= 1.0, "DomainRandomization.action_latency_prob",
               "must lie in [0, 1]")
        _check(self.push_interval_s >= 0, "DomainRandomization.push_interval_s", "must be >= 0")
        _check(self.push_velocity >= 0, "DomainRandomization.push_velocity", "must be >= 0")

    @property
    def changes_model(self) -> bool:
        """Whether any per-env ``MjModel`` field differs from nominal."""
        return any(
            getattr(self, n)[0] != nom or getattr(self, n)[1] != nom
            for n, nom in (("floor_friction", 1.0), ("added_base_mass", 0.0), ("com_offset", 0.0),
                           ("motor_strength", 1.0), ("gain_scatter", 1.0))
        )

    @classmethod
    def training(cls) -> "DomainRandomization":
        """The ranges used for training policies meant to leave simulation."""
        return cls(floor_friction=(0.5, 1.25), added_base_mass=(-1.0, 2.0), com_offset=(-0.02, 0.02),
                   motor_strength=(0.9, 1.1), gain_scatter=(0.9, 1.1), action_latency_prob=0.2,
                   push_interval_s=8.0, push_velocity=0.5)


@dataclass(frozen=True)
class TrackConfig:
    """The evaluation track: a straight ``length × width`` strip, the robot starting at x = 0."""

    length: float = 10.0
    """Track length along world x (m)."""
    width: float = 2.0
    """Track width, centred on y = 0 (m)."""
    layout_seed: int = 0
    """Seed of the layout family: layout i of density ρ depends only on (layout_seed, ρ, i)."""
    start_clearance: float = 0.45
    """No obstacle within this distance ahead of / behind the start pose's x (m)."""

    def __post_init__(self):
        _check(self.length > 0, "TrackConfig.length", "must be > 0")
        _check(self.width > 0, "TrackConfig.width", "must be > 0")
        _check(self.start_clearance >= 0, "TrackConfig.start_clearance", "must be >= 0")


@dataclass(frozen=True)
class EnvConfig:
    """Configuration of a batch of Go2 environments."""

    num_envs: int = 16
    """Batch size N."""
    seed: int = 0
    """Seed of every random draw of the env (layouts, resets, randomisation)."""
    nthread: int = field(default_factory=lambda: os.cpu_count() or 1)
    """Threads of MuJoCo's rollout pool (0 steps on the calling thread)."""
    episode_length_s: float = 20.0
    """Truncation time (s)."""
    obstacle_mode: str = "virtual"
    """``"none"``, ``"virtual"`` (obstacles only in the state, never collide: stage 1),
    ``"movable"`` (rigid bodies the robot can push away and tip over: stage 2 and the benchmark) or
    ``"rigid"`` (immovable static boxes that collide with the robot only)."""
    density: float = 10.0
    """Obstacles per m² of the layout. Per-env densities up to ``max_density`` can be set at
    run time (:meth:`Go2Env.set_density`) for a curriculum."""
    max_density: float | None = None
    """Largest density the pool must hold (defaults to ``density``)."""
    max_obstacles: int | None = None
    """Obstacle slots K per env; default: enough for ``max_density`` over the layout disk."""
    obstacle_classes: tuple[str, ...] = CLASS_NAMES
    """Catalogue classes a layout draws from (semloco.envs.catalogue)."""
    layout: str = "disk"
    """``"disk"``: obstacles fill a disk around the robot and are recycled ahead of it as it
    walks (training); ``"track"``: the fixed evaluation track of :class:`TrackConfig`."""
    layout_radius: float = 1.35
    """Radius of the obstacle disk around the robot (m). Obstacles are recycled only beyond it,
    so it must exceed the map window's circumradius plus the largest object's half-diagonal."""
    recycle_interval: int = 5
    """Policy steps between obstacle recycling / streaming passes."""
    dynamic_slots: int | None = None
    """Movable mode: free bodies P per env, holding the obstacles within reach of the legs (the
    others are static geoms); default :attr:`required_dynamic_slots`."""
    reach_margin: float = DEFAULT_REACH_MARGIN
    """Movable mode: an obstacle closer to a lower leg than the foot radius, plus the leg's travel
    until the next pass predicted from its speed (``|v| · 20 ms``), plus this becomes a free body
    (m). It covers what the prediction misses (the legs' acceleration within a step)."""
    release_margin: float = 0.02
    """Movable mode: a free body goes back to a static geom once it is farther than the reach plus
    this from every leg, and at rest (m)."""
    separate_obstacles: bool | None = None
    """Layouts without overlapping boxes (overlaps redrawn); default True in movable mode (free
    bodies cannot start inside each other), False otherwise (the published static layouts)."""
    track: TrackConfig = TrackConfig()
    """Evaluation-track geometry (used when ``layout == "track"``)."""
    init_yaw_range: float = math.pi
    """Initial base yaw drawn from ``[-init_yaw_range, init_yaw_range]`` (disk layout; 0 on the
    track)."""
    init_joint_noise: float = 0.05
    """Uniform noise on the initial joint angles (rad)."""
    max_tilt: float = 1.0
    """Terminate when |roll| or |pitch| exceeds this (rad)."""
    min_base_height: float = 0.12
    """Terminate when the base falls below this height (m)."""
    terminate_on_trunk_contact: bool = True
    """Terminate when the trunk or head touches anything."""
    clip_actions: float = 10.0
    """Actions are clipped to ``[-clip_actions, clip_actions]`` before scaling."""
    domain_randomization: DomainRandomization = DomainRandomization()
    """Physical randomisation (off by default)."""
    device: str = "cpu"
    """Device of the output tensors (simulation always runs on CPU)."""

    def __post_init__(self):
        _check(isinstance(self.num_envs, int) and self.num_envs >= 1, "num_envs", "must be an int >= 1")
        _check(self.nthread >= 0, "nthread", "must be >= 0")
        _check(math.isfinite(self.episode_length_s) and self.episode_length_s > 0, "episode_length_s",
               f"must be a finite number of seconds > 0, got {self.episode_length_s}")
        _check(self.obstacle_mode in OBSTACLE_MODES, "obstacle_mode",
               f"{self.obstacle_mode!r} is not one of {OBSTACLE_MODES}")
        _check(self.layout in LAYOUTS, "layout", f"{self.layout!r} is not one of {LAYOUTS}")
        _check(math.isfinite(self.density) and self.density >= 0, "density",
               f"must be a finite number >= 0 obstacles/m², got {self.density}")
        if self.max_density is not None:
            _check(self.max_density >= self.density, "max_density", "must be >= density")
        _check(isinstance(self.obstacle_classes, (tuple, list)), "obstacle_classes",
               f"expected a tuple of class names, got the {type(self.obstacle_classes).__name__} "
               f"{self.obstacle_classes!r} (write ({self.obstacle_classes!r},) for one class)")
        for name in self.obstacle_classes:
            try:
                class_index(name)
            except ValueError as e:
                raise ValueError(f"obstacle_classes: {e}") from None
        _check(len(self.obstacle_classes) > 0, "obstacle_classes", "must name at least one class")
        min_radius = MAP_WINDOW_RADIUS + max_half_diagonal(self.obstacle_classes) + 0.05
        _check(self.layout_radius >= min_radius, "layout_radius",
               f"{self.layout_radius} m is too small: recycled obstacles would show in the map window; "
               f"need >= {min_radius:.3f} m (window circumradius + largest half-diagonal + 5 cm)")
        _check(self.recycle_interval >= 1, "recycle_interval", "must be >= 1")
        _check(self.reach_margin >= 0, "reach_margin", f"must be >= 0 m, got {self.reach_margin}")
        _check(self.release_margin >= 0, "release_margin", f"must be >= 0 m, got {self.release_margin}")
        if self.dynamic_slots is not None:
            _check(isinstance(self.dynamic_slots, int) and self.dynamic_slots >= 0, "dynamic_slots",
                   f"must be an int >= 0, got {self.dynamic_slots!r}")
            if self.obstacle_mode == "movable":
                need = self.required_dynamic_slots
                _check(self.dynamic_slots >= need, "dynamic_slots",
                       f"P = {self.dynamic_slots} free bodies are too few for density {self.pool_density} /m²: "
                       f"the legs reach up to {need} obstacles at once (need >= {need}, "
                       f"benchmarks/movable_reach.py)")
            else:
                _check(self.dynamic_slots == 0, "dynamic_slots",
                       f"free bodies exist only in movable mode (obstacle_mode={self.obstacle_mode!r})")
        _check(self.max_tilt > 0, "max_tilt", "must be > 0")
        _check(self.clip_actions > 0, "clip_actions", "must be > 0")
        need = self.required_obstacles
        if self.max_obstacles is not None:
            _check(self.max_obstacles >= 0, "max_obstacles", "must be >= 0")
            _check(self.max_obstacles >= need, "max_obstacles",
                   f"K = {self.max_obstacles} slots cannot hold density {self.pool_density} /m² "
                   f"over the {self.layout} layout: need at least {need}")

    @property
    def pool_density(self) -> float:
        return self.density if self.max_density is None else self.max_density

    @property
    def layout_area(self) -> float:
        """Area whose obstacles are held in the pool at once (m²)."""
        r = self.layout_radius
        disk = math.pi * r**2
        half = 0.5 * self.track.width
        if self.layout == "track" and half < r:  # the disk clipped to the strip, largest when centred
            cap = r**2 * math.acos(half / r) - half * math.sqrt(r**2 - half**2)
            return disk - 2.0 * cap
        return disk

    @property
    def required_obstacles(self) -> int:
        """Slots needed for ``pool_density``: the mean count plus a 4-sigma Poisson margin."""
        if self.obstacle_mode == "none" or self.pool_density == 0:
            return 0
        mean = self.pool_density * self.layout_area
        if self.layout == "disk":
            return math.ceil(mean)  # the disk layout places exactly round(ρ·A) obstacles
        return math.ceil(mean + 4.0 * math.sqrt(mean) + 1)

    @property
    def physical_obstacles(self) -> bool:
        """Whether the robot can touch the obstacles (``rigid`` or ``movable``)."""
        return self.obstacle_mode in PHYSICAL_MODES

    @property
    def separate(self) -> bool:
        """Whether layouts are drawn without overlapping boxes (:attr:`separate_obstacles`)."""
        if self.separate_obstacles is None:
            return self.obstacle_mode == "movable"
        return bool(self.separate_obstacles)

    @property
    def required_dynamic_slots(self) -> int:
        """Free bodies needed at ``pool_density`` (0 outside movable mode): :func:`dynamic_slots_for`."""
        if self.obstacle_mode != "movable" or self.pool_density == 0:
            return 0
        return dynamic_slots_for(self.pool_density)

    @property
    def num_dynamic(self) -> int:
        """P, the free-body slots per env."""
        if self.obstacle_mode != "movable":
            return 0
        return self.required_dynamic_slots if self.dynamic_slots is None else self.dynamic_slots

    @property
    def num_obstacles(self) -> int:
        """K, the obstacle slots per env."""
        if self.max_obstacles is not None:
            return self.max_obstacles
        return max(1, self.required_obstacles)  # one parked slot keeps [N, K] tensors non-empty

    @property
    def episode_steps(self) -> int:
        from semloco.robot import POLICY_DT

        return int(round(self.episode_length_s / POLICY_DT))
