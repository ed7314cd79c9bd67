"""The policy observation O_t ∈ R¹⁵¹³ and where each part lives in it.

    O_t = [command 3, behaviour 13, proprioception 57, maps 1440]
    proprioception = [v̂ 3, ω 3, g 3, q - q₀ 12, q̇ 12, a_{t-1} 12, a_{t-2} 12]
    maps = elevation 30×24 then semantic 30×24, each flattened x-major

The env side (:class:`semloco.rl.transforms.PolicyObservation`) writes each part under its own
key; v̂ is not an env quantity but the velocity estimator's output, so the actor assembles O_t
(:func:`assemble_observation`) after running the estimator on the rest of proprioception.
Research code can therefore drop or swap a part by key, and a robot-side program feeds the
exported policy the same parts (``semloco.rl.export`` writes this layout to JSON).
"""

from __future__ import annotations

import torch

from semloco.geometry import MAP_SHAPE

# Keys written by PolicyObservation / PrivilegedObservation.
OBS_COMMAND = "obs_command"            # [N, 3]
OBS_BEHAVIOUR = "obs_behaviour"        # [N, 13]
OBS_PROPRIO = "obs_proprio"            # [N, 54]  proprioception without v̂
OBS_MAPS = "obs_maps"                  # [N, 2, 30, 24]
CRITIC_STATE = "critic_state"          # [N, CRITIC_STATE_DIM] privileged state
CRITIC_MAPS = "critic_maps"            # [N, 2, 30, 24] noiseless maps
LIN_VEL_TARGET = "lin_vel_target"      # [N, 3] true body-frame velocity, the estimator's label
OBS_FOOTHOLDS = "obs_footholds"        # [N, 12] optional: where each foot is to land (FOOTHOLD_PARTS)

MAP_CELLS = MAP_SHAPE[0] * MAP_SHAPE[1]

PROPRIO_PARTS: tuple[tuple[str, int], ...] = (
    ("lin_vel_estimate", 3), ("ang_vel", 3), ("projected_gravity", 3), ("joint_pos", 12),
    ("joint_vel", 12), ("last_action", 12), ("second_last_action", 12),
)
"""Parts of the 57-dim proprioception, in order (v̂ first)."""
PROPRIO_DIM = sum(n for _, n in PROPRIO_PARTS)
PROPRIO_ENV_DIM = PROPRIO_DIM - 3
"""Proprioception as the env writes it: without v̂."""

OBS_PARTS: tuple[tuple[str, int], ...] = (
    ("command", 3), ("behaviour", 13), ("proprioception", PROPRIO_DIM), ("maps", 2 * MAP_CELLS),
)
OBS_DIM = sum(n for _, n in OBS_PARTS)
assert OBS_DIM == 1513


def _offsets(parts, start=0) -> dict[str, slice]:
    out, at = {}, start
    for name, size in parts:
        out[name] = slice(at, at + size)
        at += size
    return out


OBS_SLICES: dict[str, slice] = _offsets(OBS_PARTS)
"""Slice of each top-level part in O_t."""
PROPRIO_SLICES: dict[str, slice] = _offsets(PROPRIO_PARTS, OBS_SLICES["proprioception"].start)
"""Slice of each proprioception part in O_t."""
MAP_SLICES: dict[str, slice] = {
    "elevation": slice(OBS_SLICES["maps"].start, OBS_SLICES["maps"].start + MAP_CELLS),
    "semantic": slice(OBS_SLICES["maps"].start + MAP_CELLS, OBS_DIM),
}
VECTOR_DIM = OBS_SLICES["maps"].start
"""Entries of O_t before the maps (73): the part that goes to the MLP directly."""

FOOTHOLD_PARTS: tuple[tuple[str, int], ...] = (("target_minus_foot", 8), ("target_safe", 4))
"""The optional ``obs_footholds`` part (``ObservationConfig(footholds=True)``): per foot (FL, FR, RL,
RR) the planner's target minus the foot's position, heading frame (x, y) × ``foothold_scale``,
then the four safe flags (0/1). Appended after O_t's 73 vector entries when the actor uses it."""
FOOTHOLD_DIM = sum(n for _, n in FOOTHOLD_PARTS)

CRITIC_STATE_PARTS: tuple[tuple[str, int], ...] = (
    ("lin_vel", 3), ("base_height", 1), ("foot_target", 8), ("foot_target_safe", 4),
    ("foot_contact", 4), ("swing", 4), ("swing_progress", 4), ("body_contact", 13),
)
CRITIC_STATE_DIM = sum(n for _, n in CRITIC_STATE_PARTS)


def assemble_observation(command: torch.Tensor, behaviour: torch.Tensor, lin_vel_estimate: torch.Tensor,
                         proprio: torch.Tensor, maps: torch.Tensor) -> torch.Tensor:
    """O_t ``[N, 1513]`` from its parts: ``[N,3]``, ``[N,13]``, ``[N,3]``, ``[N,54]``, ``[N,2,30,24]``."""
    n = command.shape[:-1]
    return torch.cat([command, behaviour, lin_vel_estimate, proprio, maps.reshape(*n, 2 * MAP_CELLS)], -1)


def layout_description() -> dict:
    """The layout as plain data (for the deployment JSON and the docs)."""
    return {
        "dim": OBS_DIM,
        "parts": {k: [v.start, v.stop] for k, v in OBS_SLICES.items()},
        "proprioception": {k: [v.start, v.stop] for k, v in PROPRIO_SLICES.items()},
        "maps": {k: [v.start, v.stop] for k, v in MAP_SLICES.items()},
        "map_shape": [2, *MAP_SHAPE],
        "map_order": "channel (elevation, semantic), then x (forward, 30) major, then y (left, 24)",
    }
