"""Synthetic obstacle layouts from the catalogue, for tests, benchmarks and figures.

The environment owns the layouts used in training and evaluation; this sampler produces the
same kind of tensors (the ``obstacle_*`` keys of :mod:`semloco.keys`) without building a
simulator, so the perception code can be exercised and measured on its own.
"""

from __future__ import annotations

import math

import torch

from semloco import keys
from semloco.envs.catalogue import class_table


def random_obstacles(
    num_envs: int,
    num_slots: int,
    *,
    density: float = 15.0,
    radius: float = 1.3,
    centre: torch.Tensor | None = None,
    classes: tuple[str, ...] | None = None,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device=None,
) -> dict[str, torch.Tensor]:
    """Sample catalogue obstacles uniformly over a disk around each env's ``centre``.

    Every env gets ``min(num_slots, round(density · π radius²))`` obstacles in its first slots;
    the rest are invalid (zeros). Sizes are uniform in the class ranges, the long side along
    world x or y at random, classes drawn by the catalogue weights.

    Args:
        num_envs, num_slots: batch size ``N`` and slots per env ``K``.
        density: obstacles per m² of the disk.
        radius: disk radius (m); obstacle centres lie inside it.
        centre: ``[N, 2]`` world disk centres (default: the origin).
        classes: catalogue class names to draw from (default: all).
        generator: torch RNG for reproducible layouts.

    Returns:
        ``{keys.OBSTACLE_AABB: [N, K, 4], OBSTACLE_HEIGHT, OBSTACLE_COST: [N, K],
        OBSTACLE_LABEL: [N, K] long, OBSTACLE_VALID: [N, K] bool}``.
    """
    if num_envs < 1 or num_slots < 1:
        raise ValueError(f"num_envs and num_slots must be >= 1, got {num_envs}, {num_slots}")
    if density < 0 or radius <= 0:
        raise ValueError(f"density must be >= 0 and radius > 0, got {density}, {radius}")
    table = class_table(classes, dtype=dtype, device=device)
    shape = (num_envs, num_slots)

    def uniform(*size):
        return torch.rand(*size, generator=generator, dtype=dtype, device=device)

    cls = torch.multinomial(table["prob"], num_envs * num_slots, replacement=True,
                            generator=generator).view(shape)

    def in_range(r):
        lo, hi = r[cls, 0], r[cls, 1]
        return lo + (hi - lo) * uniform(*shape)

    length, width, height = in_range(table["length"]), in_range(table["width"]), in_range(table["height"])
    along_x = uniform(*shape) < 0.5
    size_x = torch.where(along_x, length, width)
    size_y = torch.where(along_x, width, length)

    r = radius * uniform(*shape).sqrt()
    phi = 2 * math.pi * uniform(*shape)
    cx, cy = r * torch.cos(phi), r * torch.sin(phi)
    if centre is not None:
        cx = cx + centre[:, 0:1].to(dtype)
        cy = cy + centre[:, 1:2].to(dtype)

    count = min(num_slots, round(density * math.pi * radius**2))
    valid = torch.zeros(shape, dtype=torch.bool, device=device)
    valid[:, :count] = True
    aabb = torch.stack([cx - size_x / 2, cy - size_y / 2, cx + size_x / 2, cy + size_y / 2], dim=-1)
    zero = torch.zeros((), dtype=dtype, device=device)
    return {
        keys.OBSTACLE_AABB: torch.where(valid[..., None], aabb, zero),
        keys.OBSTACLE_HEIGHT: torch.where(valid, height, zero),
        keys.OBSTACLE_COST: torch.where(valid, table["fragility"][cls], zero),
        keys.OBSTACLE_LABEL: torch.where(valid, table["label"][cls], 0),
        keys.OBSTACLE_VALID: valid,
    }
