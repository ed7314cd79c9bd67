"""Sensor models for the simulated maps: a ToF-like elevation map and its timing.

The elevation a real robot sees is the true top-surface height plus

* per-cell Gaussian noise (``elevation_noise_std``, of the order of 1 cm for a ToF camera at
  ~1 m),
* a per-frame offset shared by all cells of one env's map (``elevation_offset_std``: odometry
  and floor-plane drift),
* cells lost at object edges (``edge_dropout_prob``): where the true height jumps by more than
  ``edge_height_threshold`` between 4-neighbours (mixed and flying pixels, specular rims). A lost
  cell is **missing**; the observation has no NaN in it, so a missing cell reads
  ``missing_elevation`` (default 0 m, the floor, which is what an in-painted map shows).

With noise of about 1 cm, objects lower than that (a phone lying flat, a cable) do not stand out
of the elevation map, while the semantic channel, coming from the camera image, keeps them.

Timing: the perception front end produces a frame every ``update_period`` policy steps (5 at
50 Hz gives the real robot's 10 Hz) and the policy sees it ``latency_steps`` later; in between
the last frame is held. Everything is off by default, so the defaults reproduce ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class SensorConfig:
    """Parameters of the simulated perception pipeline (all off by default)."""

    elevation_noise_std: float = 0.0
    """Per-cell Gaussian elevation noise, one draw per cell per frame (m)."""
    elevation_offset_std: float = 0.0
    """Per-frame elevation offset, one draw per env per frame (m)."""
    edge_dropout_prob: float = 0.0
    """Probability that a cell at an object edge is missing in a frame."""
    edge_height_threshold: float = 0.005
    """A cell is an edge cell if its true height differs from a 4-neighbour's by more (m)."""
    missing_elevation: float = 0.0
    """Value written into missing elevation cells (m above the floor)."""
    update_period: int = 1
    """Policy steps between two perception frames (5 → 10 Hz at a 50 Hz policy)."""
    latency_steps: int = 0
    """Policy steps between capturing a frame and the policy seeing it."""
    segmenter_accuracy: float = 1.0
    """Probability that the simulated segmenter labels a point with its true class."""
    points_per_cell: int = 1
    """Segmented points per map cell along each axis (2 → 4 points per cell per frame)."""
    fusion_grid_size: int = 48
    """Side of the per-env world-aligned fusion grid, in map cells."""
    fusion_min_probability: float = 1e-4
    """Floor on fused class probabilities, so a belief can still change when objects move."""
    seed: int = 0
    """Seed of the pipeline's ``torch.Generator`` (noise and segmenter draws)."""

    def __post_init__(self):
        for name in ("elevation_noise_std", "elevation_offset_std", "edge_height_threshold"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.edge_dropout_prob <= 1.0:
            raise ValueError(f"edge_dropout_prob must be in [0, 1], got {self.edge_dropout_prob}")
        if not 0.0 < self.segmenter_accuracy <= 1.0:
            raise ValueError(f"segmenter_accuracy must be in (0, 1], got {self.segmenter_accuracy}")
        if not 0.0 < self.fusion_min_probability < 1.0:
            raise ValueError(
                f"fusion_min_probability must be in (0, 1), got {self.fusion_min_probability}"
            )
        for name in ("update_period", "points_per_cell", "fusion_grid_size"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an int >= 1, got {getattr(self, name)}")
        if int(self.latency_steps) != self.latency_steps or self.latency_steps < 0:
            raise ValueError(f"latency_steps must be an int >= 0, got {self.latency_steps}")

    @classmethod
    def realistic(cls, **overrides) -> "SensorConfig":
        """Plausible values for a head-mounted RGB-ToF module on a Go2 (not measured figures).

        1 cm cell noise, 5 mm frame offset, 30 % of edge cells lost, 10 Hz frames arriving
        60 ms late, an 80 %-accurate segmenter with one point per cell (``points_per_cell=2``
        fuses 4 points per cell per frame at about 4 times the cost).
        """
        values = dict(
            elevation_noise_std=0.01, elevation_offset_std=0.005, edge_dropout_prob=0.3,
            update_period=5, latency_steps=3, segmenter_accuracy=0.8, points_per_cell=1,
        )
        values.update(overrides)
        return cls(**values)


def edge_cells(height: torch.Tensor, threshold: float) -> torch.Tensor:
    """Cells whose height differs from a 4-neighbour's by more than ``threshold``.

    ``height [..., X, Y]`` (m) → bool ``[..., X, Y]``; the map border has no outside neighbour.
    """
    edge = torch.zeros(height.shape, dtype=torch.bool, device=height.device)
    step_x = (height[..., 1:, :] - height[..., :-1, :]).abs() > threshold
    step_y = (height[..., :, 1:] - height[..., :, :-1]).abs() > threshold
    edge[..., 1:, :] |= step_x
    edge[..., :-1, :] |= step_x
    edge[..., :, 1:] |= step_y
    edge[..., :, :-1] |= step_y
    return edge


def noisy_elevation(
    height: torch.Tensor, config: SensorConfig, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """One simulated elevation frame from the true heights.

    Args:
        height: ``[M, X, Y]`` true top-surface height above the floor (m).
        config: noise parameters (:class:`SensorConfig`).
        generator: RNG; the same generator state gives the same frame.

    Returns:
        ``(elevation [M, X, Y], missing [M, X, Y] bool)``; missing cells hold
        ``config.missing_elevation``.
    """
    if height.ndim != 3:
        raise ValueError(f"height must be [M, X, Y], got shape {tuple(height.shape)}")
    elevation = height
    if config.elevation_noise_std > 0:
        noise = torch.randn(height.shape, generator=generator, dtype=height.dtype, device=height.device)
        elevation = elevation + config.elevation_noise_std * noise
    if config.elevation_offset_std > 0:
        offset = torch.randn(height.shape[0], 1, 1, generator=generator, dtype=height.dtype,
                             device=height.device)
        elevation = elevation + config.elevation_offset_std * offset
    if config.edge_dropout_prob > 0:
        draw = torch.rand(height.shape, generator=generator, dtype=height.dtype, device=height.device)
        missing = edge_cells(height, config.edge_height_threshold) & (draw < config.edge_dropout_prob)
        elevation = torch.where(missing, torch.full_like(elevation, config.missing_elevation), elevation)
    else:
        missing = torch.zeros(height.shape, dtype=torch.bool, device=height.device)
    return elevation, missing
