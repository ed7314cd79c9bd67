"""The obstacle catalogue: everyday indoor clutter as boxes with realistic sizes and a fragility.

Each class has ranges for its footprint (length ≥ width, metres), its height and a fragility
(the semantic cost φ ∈ [0, 1]: how much harm a footstep on it does). Obstacles are axis-aligned
boxes in the env's world frame, their long side along x or y at random. ``weight`` is the
relative frequency of the class in a sampled layout.

Each class also has the two physical figures of a movable obstacle (``obstacle_mode="movable"``):
a bulk density (mass ÷ bounding-box volume, kg/m³; hollow things like mugs and boxes are light for
their size) and a sliding friction coefficient against the floor. A phone of 15 × 7.3 × 0.8 cm then
weighs 0.20 kg, a power bank 0.30 kg, a mug 0.34 kg, a 17.5 × 14 × 10 cm box 0.37 kg.

Semantic classes (the label space of the segmenter and of :mod:`semloco.perception` fusion) are
``("floor",) + class names``; class 0, bare floor, costs 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ObstacleClass:
    """One kind of object."""

    name: str
    """Class name, also its semantic label."""
    length: tuple[float, float]
    """Range of the long side of the footprint (m)."""
    width: tuple[float, float]
    """Range of the short side of the footprint (m)."""
    height: tuple[float, float]
    """Range of the top-surface height above the floor (m)."""
    fragility: float
    """Semantic cost φ ∈ [0, 1]."""
    weight: float = 1.0
    """Relative sampling frequency in a layout."""
    bulk_density: float = 500.0
    """Mass per unit bounding-box volume (kg/m³) of a movable obstacle of this class."""
    friction: float = 0.5
    """Sliding friction coefficient against the floor of a movable obstacle."""


CATALOGUE: tuple[ObstacleClass, ...] = (
    ObstacleClass("cable", (0.30, 0.50), (0.006, 0.012), (0.006, 0.012), 0.6, 1.0, bulk_density=1500.0, friction=0.8),
    ObstacleClass("smartphone", (0.140, 0.165), (0.068, 0.078), (0.007, 0.009), 1.0, 1.0,
                  bulk_density=2300.0, friction=0.4),
    ObstacleClass("power_bank", (0.090, 0.150), (0.060, 0.075), (0.015, 0.028), 0.9, 1.0,
                  bulk_density=1750.0, friction=0.45),
    ObstacleClass("tablet", (0.200, 0.250), (0.140, 0.170), (0.006, 0.008), 1.0, 0.5, bulk_density=2000.0, friction=0.4),
    ObstacleClass("pen", (0.130, 0.150), (0.008, 0.012), (0.008, 0.012), 0.3, 0.7, bulk_density=800.0, friction=0.35),
    ObstacleClass("notebook", (0.180, 0.210), (0.130, 0.150), (0.005, 0.012), 0.2, 0.7, bulk_density=850.0, friction=0.45),
    ObstacleClass("stapler", (0.120, 0.160), (0.030, 0.045), (0.040, 0.060), 0.4, 0.5, bulk_density=800.0, friction=0.6),
    ObstacleClass("mug", (0.080, 0.095), (0.080, 0.095), (0.090, 0.110), 0.8, 0.5, bulk_density=450.0, friction=0.5),
    ObstacleClass("small_box", (0.100, 0.250), (0.080, 0.200), (0.050, 0.150), 0.5, 1.0, bulk_density=150.0, friction=0.5),
)
"""Default catalogue. Heights below ~2 cm (cable, phone, tablet, pen, notebook, most power
banks) are what a ToF elevation map loses in its noise."""

CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in CATALOGUE)
SEMANTIC_CLASSES: tuple[str, ...] = ("floor",) + CLASS_NAMES
"""Label space of the semantic map: index 0 is bare floor, index k ≥ 1 is ``CATALOGUE[k-1]``."""


def max_half_diagonal(names: tuple[str, ...] | None = None) -> float:
    """Largest footprint half-diagonal over the classes ``names`` (default: all) (m)."""
    names = CLASS_NAMES if names is None else tuple(names)
    return max(0.5 * (c.length[1] ** 2 + c.width[1] ** 2) ** 0.5
               for c in CATALOGUE if c.name in names)


def class_index(name: str) -> int:
    """Semantic label of a class name (1-based; 0 is floor). Raises ``ValueError`` if unknown."""
    try:
        return SEMANTIC_CLASSES.index(name)
    except ValueError:
        raise ValueError(
            f"unknown obstacle class {name!r}; known classes: {', '.join(CLASS_NAMES)}"
        ) from None


def semantic_class_costs(dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Fragility φ(c) per semantic class, ``[len(SEMANTIC_CLASSES)]`` (floor first, 0)."""
    return torch.tensor([0.0] + [c.fragility for c in CATALOGUE], dtype=dtype, device=device)


def semantic_class_physics(dtype: torch.dtype = torch.float64) -> dict[str, torch.Tensor]:
    """Bulk density (kg/m³) and floor friction per semantic class, ``[len(SEMANTIC_CLASSES)]`` each
    (index 0, bare floor, holds placeholders that no obstacle uses)."""
    return {
        "bulk_density": torch.tensor([1.0] + [c.bulk_density for c in CATALOGUE], dtype=dtype),
        "friction": torch.tensor([1.0] + [c.friction for c in CATALOGUE], dtype=dtype),
    }


def class_table(names: tuple[str, ...] | None = None, dtype: torch.dtype = torch.float32,
                device=None) -> dict[str, torch.Tensor]:
    """Per-class tensors for batched sampling, restricted to ``names`` (default: all).

    Returns ``label [C] long`` (semantic label), ``length``/``width``/``height [C, 2]`` ranges,
    ``fragility [C]`` and ``prob [C]`` (normalised weights).
    """
    names = CLASS_NAMES if names is None else tuple(names)
    if len(names) == 0:
        raise ValueError("obstacle_classes must name at least one class")
    classes = [CATALOGUE[class_index(n) - 1] for n in names]
    f = lambda attr: torch.tensor([getattr(c, attr) for c in classes], dtype=dtype, device=device)
    w = f("weight")
    return {
        "label": torch.tensor([class_index(n) for n in names], dtype=torch.long, device=device),
        "length": f("length"),
        "width": f("width"),
        "height": f("height"),
        "fragility": f("fragility"),
        "prob": w / w.sum(),
    }
