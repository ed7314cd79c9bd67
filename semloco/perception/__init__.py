"""Perception: local elevation and semantic maps, a depth-noise model, Bayesian semantic fusion.

* :func:`sample_maps` / :func:`sample_map_layers`: ground-truth heading-frame maps from the
  env's obstacle boxes;
* :class:`SensorConfig`, :func:`noisy_elevation`: the simulated ToF elevation map and timing;
* :func:`bayes_update`, :func:`expected_cost`, :class:`SimulatedSegmenter`,
  :class:`SemanticFusion`: per-cell class beliefs and their expected fragility;
* :class:`TerrainMaps`: the TorchRL transform writing ``keys.MAPS`` and ``keys.MAPS_TRUE``.
"""

from semloco.perception.fusion import (
    SemanticFusion,
    SimulatedSegmenter,
    bayes_update,
    bayes_update_log,
    confusion_matrix,
    expected_cost,
)
from semloco.perception.maps import DEFAULT_GRID, MapGrid, MapLayers, sample_map_layers, sample_maps
from semloco.perception.noise import SensorConfig, edge_cells, noisy_elevation
from semloco.perception.synthetic import random_obstacles
from semloco.perception.transform import MODALITIES, SOURCES, TerrainMaps

__all__ = [
    "DEFAULT_GRID",
    "MODALITIES",
    "MapGrid",
    "MapLayers",
    "SOURCES",
    "SemanticFusion",
    "SensorConfig",
    "SimulatedSegmenter",
    "TerrainMaps",
    "bayes_update",
    "bayes_update_log",
    "confusion_matrix",
    "edge_cells",
    "expected_cost",
    "noisy_elevation",
    "random_obstacles",
    "sample_map_layers",
    "sample_maps",
]
