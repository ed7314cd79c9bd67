"""Gait clock and the semantic-aware Raibert foothold planner.

Pure functions on tensors (:mod:`semloco.planning.gait`, :mod:`semloco.planning.footholds`) and
the TorchRL transforms that run them each step (:mod:`semloco.planning.transforms`, imported
lazily so that the functions do not pull in TorchRL).
"""

from __future__ import annotations

from semloco.planning.footholds import (
    FootholdSearch,
    ReachCheck,
    SwingCheck,
    box_collisions,
    corridor_height,
    elevation_above_ground,
    map_collisions,
    predict_base_pose,
    raibert_footholds,
    reach_vetoes,
    search_footholds,
    search_footholds_on_map,
    swing_detour,
)
from semloco.planning.gait import (
    BEHAVIOUR_DIM,
    BEHAVIOUR_FIELDS,
    TROT,
    WALK_DIAGONAL_SEQUENCE,
    WALK_LATERAL_SEQUENCE,
    BehaviourFields,
    BehaviourParams,
    advance_phase,
    foot_clocks,
    foot_phases,
    nominal_footholds,
    normalised_foot_phase,
    pack_behaviour,
    split_behaviour,
    swing_height_reference,
    swing_height_reference_strict,
    swing_mask,
    swing_progress,
    time_to_touchdown,
)

_TRANSFORMS = ("GaitClock", "GaitClockConfig", "BehaviourRanges", "FootholdPlanner",
               "FootholdPlannerConfig")

__all__ = [
    "BEHAVIOUR_DIM", "BEHAVIOUR_FIELDS", "TROT", "WALK_DIAGONAL_SEQUENCE", "WALK_LATERAL_SEQUENCE",
    "BehaviourFields", "BehaviourParams", "FootholdSearch", "ReachCheck", "SwingCheck", "advance_phase", "box_collisions", "corridor_height", "swing_detour",
    "elevation_above_ground", "foot_clocks", "foot_phases", "map_collisions", "nominal_footholds",
    "normalised_foot_phase", "pack_behaviour", "predict_base_pose", "raibert_footholds", "reach_vetoes",
    "search_footholds", "search_footholds_on_map", "split_behaviour", "swing_height_reference",
    "swing_height_reference_strict", "swing_mask", "swing_progress", "time_to_touchdown",
    *_TRANSFORMS,
]


def __getattr__(name):  # lazy: the pure functions should not import TorchRL
    if name in _TRANSFORMS:
        from semloco.planning import transforms

        return getattr(transforms, name)
    raise AttributeError(f"module 'semloco.planning' has no attribute {name!r}")
