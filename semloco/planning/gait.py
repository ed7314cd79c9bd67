"""The gait clock: behaviour parameters, per-foot phases, contact schedule and swing references.

Conventions (see ``docs/planning.md``):

* A gait phase ``t ∈ [0, 1)`` advances by ``f · dt`` per step (``f`` in Hz, ``dt`` in s).
* Foot phases follow the offset parameterisation ``(p, o, b)``::

      FL = t + p + o + b,   FR = t + o,   RL = t + b,   RR = t + p      (mod 1)

  in the leg order of :data:`semloco.robot.LEGS`. A foot with a larger offset is ahead in its
  cycle, so it lifts off earlier.
* **Each foot's cycle starts with stance**: the foot is down for ``φ ∈ [0, d)`` and swings for
  ``φ ∈ [d, 1)``; touchdown is the wrap from 1 back to 0. The *normalised* foot phase ψ stretches
  the stance part onto ``[0, 0.5)`` and the swing part onto ``[0.5, 1)``, so the foot clock
  ``sin(2π ψ)`` is positive in stance and negative in swing whatever the duty.
* Swing progress ``φ_swing = (φ - d) / (1 - d)`` runs 0 → 1 over a swing and is 0 in stance.

With ``(p, o, b) = (0.5, 0.75, 0)`` the foot phases are RL 0, FL 0.25, RR 0.5, FR 0.75: four
feet a quarter cycle apart, lifting off in the order FR, RR, FL, RL (a hind foot is followed by
the fore foot of the other side, the diagonal-sequence walk). ``(0.5, 0.25, 0)`` gives the
lateral sequence RL, FL, RR, FR. With duty 0.75 either keeps exactly three feet down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from semloco.robot import LEG_SIGN_X, LEG_SIGN_Y, LEGS

# ---------------------------------------------------------------------------- B_t layout
BEHAVIOUR_FIELDS: tuple[str, ...] = (
    ("base_height", "swing_height", "phase_offset_p", "phase_offset_o", "phase_offset_b")
    + tuple(f"clock_{leg}" for leg in LEGS)
    + ("frequency", "duty", "stance_width", "stance_length")
)
"""Name of every entry of the behaviour vector B_t, in order."""
BEHAVIOUR_DIM = len(BEHAVIOUR_FIELDS)
BASE_HEIGHT_INDEX = 0
SWING_HEIGHT_INDEX = 1
PHASE_OFFSETS_SLICE = slice(2, 5)
FOOT_CLOCKS_SLICE = slice(5, 9)
FREQUENCY_INDEX = 9
DUTY_INDEX = 10
STANCE_WIDTH_INDEX = 11
STANCE_LENGTH_INDEX = 12

WALK_DIAGONAL_SEQUENCE: tuple[float, float, float] = (0.5, 0.75, 0.0)
"""Offsets (p, o, b) of the four-beat walk used by default (lift-off order FR, RR, FL, RL)."""
WALK_LATERAL_SEQUENCE: tuple[float, float, float] = (0.5, 0.25, 0.0)
"""Offsets (p, o, b) of the lateral-sequence four-beat walk (lift-off order RL, FL, RR, FR)."""
TROT: tuple[float, float, float] = (0.5, 0.0, 0.0)
"""Offsets (p, o, b) of a trot (diagonal pairs FL+RR and FR+RL)."""


@dataclass(frozen=True)
class BehaviourParams:
    """The commanded gait, i.e. B_t without its four foot clocks.

    Units: metres, Hz; ``phase_offsets`` are fractions of a cycle; ``duty`` is the stance
    fraction of a cycle.
    """

    base_height: float = 0.30
    """Base height target (m). The Go2 with kp 20 stands at about 0.25–0.30 m."""
    swing_height: float = 0.08
    """Apex of the swing-foot reference above the floor, ``s_feet`` (m)."""
    phase_offsets: tuple[float, float, float] = WALK_DIAGONAL_SEQUENCE
    """Offsets ``(p, o, b)`` of the foot phases (cycles)."""
    frequency: float = 2.0
    """Gait frequency ``f`` (Hz)."""
    duty: float = 0.75
    """Stance fraction ``d`` of each foot's cycle."""
    stance_width: float = 0.28
    """Lateral distance between left and right feet (m)."""
    stance_length: float = 0.45
    """Longitudinal distance between front and rear feet (m)."""

    def __post_init__(self):
        check_behaviour_values(
            base_height=self.base_height, swing_height=self.swing_height,
            frequency=self.frequency, duty=self.duty, stance_width=self.stance_width,
            stance_length=self.stance_length,
        )
        if len(self.phase_offsets) != 3:
            raise ValueError(f"phase_offsets must hold 3 values (p, o, b), got {self.phase_offsets!r}")

    def to_vector(self, gait_phase: float = 0.0, dtype: torch.dtype = torch.float32,
                  device=None) -> torch.Tensor:
        """B_t ``[13]`` at ``gait_phase`` (the foot clocks are the only phase-dependent part)."""
        t = torch.tensor(gait_phase, dtype=dtype, device=device)
        offsets = torch.tensor(self.phase_offsets, dtype=dtype, device=device)
        duty = torch.tensor(self.duty, dtype=dtype, device=device)
        clocks = foot_clocks(foot_phases(t, offsets), duty)
        scalar = lambda v: torch.tensor(v, dtype=dtype, device=device)  # noqa: E731
        return pack_behaviour(
            scalar(self.base_height), scalar(self.swing_height), offsets, clocks,
            scalar(self.frequency), duty, scalar(self.stance_width), scalar(self.stance_length),
        )


def check_behaviour_values(**values: float) -> None:
    """Raise ``ValueError`` naming the first behaviour value outside its valid range."""
    positive = ("base_height", "frequency", "stance_width", "stance_length")
    for name, value in values.items():
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        if name in positive and value <= 0:
            raise ValueError(f"{name} must be > 0, got {value}")
        if name == "swing_height" and value < 0:
            raise ValueError(f"swing_height must be >= 0, got {value}")
        if name == "duty" and not 0.0 < value < 1.0:
            raise ValueError(f"duty must lie in (0, 1), got {value}")


class BehaviourFields(NamedTuple):
    """Views of the parts of B_t ``[..., 13]``."""

    base_height: torch.Tensor       # [...]
    swing_height: torch.Tensor      # [...]
    phase_offsets: torch.Tensor     # [..., 3]
    foot_clocks: torch.Tensor       # [..., 4]
    frequency: torch.Tensor         # [...]
    duty: torch.Tensor              # [...]
    stance_width: torch.Tensor      # [...]
    stance_length: torch.Tensor     # [...]


def pack_behaviour(base_height, swing_height, phase_offsets, clocks, frequency, duty,
                   stance_width, stance_length) -> torch.Tensor:
    """Assemble B_t ``[..., 13]`` from scalars ``[...]``, offsets ``[..., 3]`` and clocks ``[..., 4]``."""
    scalars = torch.broadcast_tensors(base_height, swing_height, frequency, duty, stance_width,
                                      stance_length, phase_offsets[..., 0], clocks[..., 0])
    batch = scalars[0].shape
    h, s, f, d, w, length = (x.unsqueeze(-1) for x in scalars[:6])
    return torch.cat([h, s, phase_offsets.expand(*batch, 3), clocks.expand(*batch, 4),
                      f, d, w, length], dim=-1)


def split_behaviour(behaviour: torch.Tensor) -> BehaviourFields:
    """Split B_t ``[..., 13]`` into its named parts (views, no copy)."""
    if behaviour.shape[-1:] != (BEHAVIOUR_DIM,):
        raise ValueError(f"behaviour must have shape [..., {BEHAVIOUR_DIM}], got {tuple(behaviour.shape)}")
    b = behaviour
    return BehaviourFields(
        b[..., BASE_HEIGHT_INDEX], b[..., SWING_HEIGHT_INDEX], b[..., PHASE_OFFSETS_SLICE],
        b[..., FOOT_CLOCKS_SLICE], b[..., FREQUENCY_INDEX], b[..., DUTY_INDEX],
        b[..., STANCE_WIDTH_INDEX], b[..., STANCE_LENGTH_INDEX],
    )


# ---------------------------------------------------------------------------- the clock
def advance_phase(phase: torch.Tensor, frequency: torch.Tensor | float, dt: float) -> torch.Tensor:
    """Gait phase after ``dt`` seconds at ``frequency`` Hz, wrapped to ``[0, 1)``."""
    return torch.remainder(phase + frequency * dt, 1.0)


def foot_phases(gait_phase: torch.Tensor, phase_offsets: torch.Tensor) -> torch.Tensor:
    """Per-foot phases ``[..., 4]`` (FL, FR, RL, RR) in ``[0, 1)``.

    ``gait_phase [...]``, ``phase_offsets [..., 3]`` = ``(p, o, b)``.
    """
    if phase_offsets.shape[-1:] != (3,):
        raise ValueError(f"phase_offsets must have shape [..., 3], got {tuple(phase_offsets.shape)}")
    p, o, b = phase_offsets.unbind(-1)
    t = gait_phase
    return torch.remainder(torch.stack(torch.broadcast_tensors(t + p + o + b, t + o, t + b, t + p), -1), 1.0)


def swing_mask(foot_phase: torch.Tensor, duty: torch.Tensor | float) -> torch.Tensor:
    """Scheduled swing ``[..., 4]`` bool: ``φ ≥ d`` (stance comes first in each cycle)."""
    return foot_phase >= _per_foot(duty, foot_phase)


def normalised_foot_phase(foot_phase: torch.Tensor, duty: torch.Tensor | float) -> torch.Tensor:
    """ψ ``[..., 4]``: stance ``[0, d)`` stretched onto ``[0, 0.5)``, swing ``[d, 1)`` onto ``[0.5, 1)``."""
    d = _per_foot(duty, foot_phase)
    stance = 0.5 * foot_phase / d
    swing = 0.5 + 0.5 * (foot_phase - d) / (1.0 - d)
    return torch.where(foot_phase < d, stance, swing)


def foot_clocks(foot_phase: torch.Tensor, duty: torch.Tensor | float) -> torch.Tensor:
    """The 4 foot clocks of B_t, ``sin(2π ψ)`` ``[..., 4]``: > 0 in stance, < 0 in swing."""
    return torch.sin(2.0 * torch.pi * normalised_foot_phase(foot_phase, duty))


def swing_progress(foot_phase: torch.Tensor, duty: torch.Tensor | float) -> torch.Tensor:
    """φ_swing ``[..., 4]`` = ``(φ - d)/(1 - d)`` in swing (0 at lift-off → 1 at touchdown), 0 in stance."""
    d = _per_foot(duty, foot_phase)
    return torch.clamp((foot_phase - d) / (1.0 - d), min=0.0, max=1.0)


def time_to_touchdown(foot_phase: torch.Tensor, frequency: torch.Tensor | float) -> torch.Tensor:
    """Seconds until each foot's next touchdown ``[..., 4]``: ``(1 - φ) / f``."""
    return (1.0 - foot_phase) / _per_foot(frequency, foot_phase)


def swing_height_reference(phi_swing: torch.Tensor, s_feet: torch.Tensor | float,
                           delta_z: float = 0.02) -> torch.Tensor:
    """Lower bound for the swing-foot height (m): ``s_feet·√sin(π φ_swing) + δz``.

    Rises fast after lift-off and stays near the apex for most of the swing. ``phi_swing`` in
    ``[0, 1]``; ``s_feet`` broadcasts against it.
    """
    return s_feet * torch.sqrt(torch.clamp(torch.sin(torch.pi * phi_swing), min=0.0)) + delta_z


def swing_height_reference_strict(phi_swing: torch.Tensor, s_feet: torch.Tensor | float) -> torch.Tensor:
    """The plain sine profile ``s_feet·sin(π φ_swing)`` (m) of the strict-tracking ablation."""
    return s_feet * torch.clamp(torch.sin(torch.pi * phi_swing), min=0.0)


# ---------------------------------------------------------------------------- stance geometry
def nominal_footholds(stance_width: torch.Tensor | float, stance_length: torch.Tensor | float
                      ) -> torch.Tensor:
    """Nominal foot (x, y) in the heading frame ``[..., 4, 2]`` from width/length ``[...]`` (m).

    FL = (l/2, w/2), FR = (l/2, -w/2), RL = (-l/2, w/2), RR = (-l/2, -w/2).
    """
    w = torch.as_tensor(stance_width)
    length = torch.as_tensor(stance_length)
    w, length = torch.broadcast_tensors(w, length)
    if not w.is_floating_point():
        w, length = w.to(torch.get_default_dtype()), length.to(torch.get_default_dtype())
    sx = torch.tensor(LEG_SIGN_X, dtype=w.dtype, device=w.device)
    sy = torch.tensor(LEG_SIGN_Y, dtype=w.dtype, device=w.device)
    return torch.stack([0.5 * length[..., None] * sx, 0.5 * w[..., None] * sy], dim=-1)


def _per_foot(value: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor | float:
    """Give a per-env value ``[...]`` a trailing foot axis so it broadcasts against ``[..., 4]``."""
    if isinstance(value, torch.Tensor) and value.ndim > 0:
        return value.unsqueeze(-1)
    return value
