"""Ground-truth map sampling and the elevation sensor model."""

import math

import pytest
import torch

from semloco import keys
from semloco.envs.catalogue import class_index
from semloco.geometry import MAP_SHAPE, heading_to_world, map_cell_centres
from semloco.perception import (
    DEFAULT_GRID,
    MapGrid,
    SensorConfig,
    edge_cells,
    noisy_elevation,
    random_obstacles,
    sample_map_layers,
    sample_maps,
)


def one_box(pose, box, height=0.05, cost=0.7, label=3):
    return dict(
        base_pose=torch.tensor([pose], dtype=torch.float32),
        boxes=torch.tensor([[box]], dtype=torch.float32),
        box_height=torch.tensor([[height]]),
        box_cost=torch.tensor([[cost]]),
        box_valid=torch.tensor([[True]]),
        box_label=torch.tensor([[label]]),
    )


def lit_cells(layer):
    return {tuple(ij) for ij in (layer[0] != 0).nonzero().tolist()}


def dense_reference(pose, boxes, height, cost, valid, label):
    """Every cell against every box, highest top wins (ties: highest cost, then label)."""
    n = pose.shape[0]
    world = heading_to_world(map_cell_centres().reshape(1, -1, 2).expand(n, -1, -1), pose)
    x, y = world[..., 0, None], world[..., 1, None]
    b = boxes[:, None]
    inside = (x >= b[..., 0]) & (x <= b[..., 2]) & (y >= b[..., 1]) & (y <= b[..., 3]) & valid[:, None]
    # Rank boxes lexicographically by (height, cost, label) with a single float key.
    rank = (height * 1e6).round() * 1e4 + (cost * 1e3).round() * 10 + label
    key = torch.where(inside, rank[:, None].double(), -1.0)
    best = key.argmax(-1)
    covered = inside.any(-1)
    pick = lambda t: torch.where(covered, t.gather(1, best), torch.zeros((), dtype=t.dtype))
    shape = (n,) + MAP_SHAPE
    return pick(height).view(shape), pick(cost).view(shape), pick(label).view(shape)


# --------------------------------------------------------------------------- known cells
def test_grid_matches_geometry_cell_centres():
    assert torch.equal(DEFAULT_GRID.cell_centres(), map_cell_centres())
    fine = DEFAULT_GRID.subdivided(2)
    assert fine.shape == (60, 48)
    assert fine.cell_centres()[0, 0].tolist() == pytest.approx([-0.7375, -0.5875])


def test_single_box_lights_expected_cells_unrotated():
    # Robot at (1, 2) facing +x; box spans heading x in [0.12, 0.28], y in [-0.07, 0.07].
    # Cell centres x_i = -0.725 + 0.05 i inside: 0.125, 0.175, 0.225, 0.275 -> i = 17..20;
    # y_j = -0.575 + 0.05 j inside: -0.025, 0.025 -> j = 11, 12.
    s = one_box((1.0, 2.0, 0.0), (1.12, 1.93, 1.28, 2.07), height=0.05, cost=0.7, label=3)
    layers = sample_map_layers(**s)
    expected = {(i, j) for i in range(17, 21) for j in (11, 12)}
    assert lit_cells(layers.height) == expected
    assert lit_cells(layers.cost) == expected
    assert lit_cells(layers.label) == expected
    mask = torch.zeros(MAP_SHAPE, dtype=torch.bool)
    for i, j in expected:
        mask[i, j] = True
    assert torch.all(layers.height[0][mask] == 0.05)
    assert torch.all(layers.cost[0][mask] == 0.7)
    assert torch.all(layers.label[0][mask] == 3)
    maps = sample_maps(*(s[k] for k in ("base_pose", "boxes", "box_height", "box_cost", "box_valid")))
    assert maps.shape == (1, 2, 30, 24)
    assert torch.equal(maps[:, 0], layers.height) and torch.equal(maps[:, 1], layers.cost)


def test_single_box_lights_expected_cells_yawed_30_degrees():
    # Robot at (0.5, -0.3), yaw 30°. A heading cell (x, y) sits at world
    # (0.5 + x cos30 - y sin30, -0.3 + x sin30 + y cos30). Box (0.80, -0.20, 0.92, -0.10), i.e.
    # (0.30..0.42, 0.10..0.20) relative to the robot. Hand check of the nearby centres
    # (relative world coordinates):
    #   (22, 10): h(0.375, -0.075) -> (0.3623, 0.1225) inside
    #   (22, 11): h(0.375, -0.025) -> (0.3373, 0.1658) inside
    #   (23, 10): h(0.425, -0.075) -> (0.4056, 0.1475) inside
    #   (23, 11): h(0.425, -0.025) -> (0.3806, 0.1908) inside
    #   (21, 10): h(0.325, -0.075) -> (0.3190, 0.0975) below y_min: out
    #   (21, 11): h(0.325, -0.025) -> (0.2940, 0.1408) left of x_min: out
    #   (22, 12): h(0.375,  0.025) -> (0.3123, 0.2092) above y_max: out
    s = one_box((0.5, -0.3, math.radians(30)), (0.80, -0.20, 0.92, -0.10), height=0.012, cost=0.6,
                label=class_index("cable"))
    layers = sample_map_layers(**s)
    expected = {(22, 10), (22, 11), (23, 10), (23, 11)}
    assert lit_cells(layers.height) == expected
    assert lit_cells(layers.cost) == expected
    assert lit_cells(layers.label) == expected
    assert layers.height[0, 22, 10] == pytest.approx(0.012)
    assert layers.cost[0, 23, 11] == pytest.approx(0.6)
    assert int(layers.label[0, 23, 10]) == class_index("cable")


def test_centre_on_box_edge_is_covered():
    # Cell (20, 12) has its centre at heading (0.275, 0.025); the box's corner is that very point
    # (taken from the grid itself, so that it is the same float).
    cx, cy = map_cell_centres()[20, 12].tolist()
    s = one_box((0.0, 0.0, 0.0), (cx, cy, cx + 0.02, cy + 0.02))
    assert lit_cells(sample_map_layers(**s).height) == {(20, 12)}


def test_box_larger_than_window_covers_every_cell():
    s = one_box((0.0, 0.0, 0.7), (-5.0, -5.0, 5.0, 5.0), height=0.1)
    layers = sample_map_layers(**s)
    assert torch.all(layers.height == 0.1)


def test_boxes_outside_the_window_and_invalid_slots_leave_bare_floor():
    s = one_box((0.0, 0.0, 0.0), (2.0, 2.0, 2.3, 2.3))
    assert torch.all(sample_map_layers(**s).height == 0)
    s = one_box((0.0, 0.0, 0.0), (0.0, 0.0, 0.3, 0.3))
    s["box_valid"][:] = False
    s["boxes"][:] = float("nan")  # unused slots may hold anything
    layers = sample_map_layers(**s)
    assert torch.all(layers.height == 0) and torch.all(layers.cost == 0) and torch.all(layers.label == 0)


def test_overlap_highest_top_wins_in_every_layer():
    pose = torch.zeros(1, 3)
    # A low, very fragile phone partly under a taller, sturdier box.
    boxes = torch.tensor([[[0.0, 0.0, 0.2, 0.2], [0.1, 0.1, 0.3, 0.3]]])
    height = torch.tensor([[0.008, 0.10]])
    cost = torch.tensor([[1.0, 0.5]])
    label = torch.tensor([[2, 9]])
    layers = sample_map_layers(pose, boxes, height, cost, torch.ones(1, 2, dtype=torch.bool), label)
    # Heading x = world x here; cell (i, j) centre (-0.725 + 0.05 i, -0.575 + 0.05 j).
    only_phone, both, only_box = (15, 12), (17, 14), (19, 17)  # (0.025, 0.025), (0.125, 0.125), (0.225, 0.275)
    assert [layers.height[0][c].item() for c in (only_phone, both, only_box)] == pytest.approx([0.008, 0.1, 0.1])
    assert [layers.cost[0][c].item() for c in (only_phone, both, only_box)] == pytest.approx([1.0, 0.5, 0.5])
    assert [layers.label[0][c].item() for c in (only_phone, both, only_box)] == [2, 9, 9]
    # Equal tops: the higher cost wins, and the label comes from the same box.
    height = torch.tensor([[0.05, 0.05]])
    layers = sample_map_layers(pose, boxes, height, cost, torch.ones(1, 2, dtype=torch.bool), label)
    assert layers.cost[0][both].item() == pytest.approx(1.0)
    assert layers.label[0][both].item() == 2


# --------------------------------------------------------------------------- invariants
def random_scene(n=32, k=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = random_obstacles(n, k, density=15.0, radius=1.0, generator=g)
    pose = torch.cat([0.3 * torch.randn(n, 2, generator=g), 2 * math.pi * torch.rand(n, 1, generator=g)], 1)
    return pose, obs


def layers_of(pose, obs, boxes=None):
    return sample_map_layers(
        pose, obs[keys.OBSTACLE_AABB] if boxes is None else boxes, obs[keys.OBSTACLE_HEIGHT],
        obs[keys.OBSTACLE_COST], obs[keys.OBSTACLE_VALID], obs[keys.OBSTACLE_LABEL],
    )


def test_matches_dense_reference_on_random_scenes():
    pose, obs = random_scene()
    obs[keys.OBSTACLE_VALID][:, -4:] = False  # some free slots
    layers = layers_of(pose, obs)
    h, c, lab = dense_reference(pose, obs[keys.OBSTACLE_AABB], obs[keys.OBSTACLE_HEIGHT],
                                obs[keys.OBSTACLE_COST], obs[keys.OBSTACLE_VALID], obs[keys.OBSTACLE_LABEL])
    assert (layers.height > 0).any()
    assert torch.equal(layers.height, h)
    assert torch.equal(layers.cost, c)
    assert torch.equal(layers.label, lab)


def test_cell_world_coordinates_are_heading_to_worlds_bit_for_bit():
    from semloco.perception.maps import cell_world_xy

    pose, _ = random_scene(seed=3)
    wx, wy = cell_world_xy(pose)
    world = heading_to_world(map_cell_centres().reshape(1, -1, 2).expand(pose.shape[0], -1, -1), pose)
    assert wx.shape == wy.shape == (pose.shape[0],) + MAP_SHAPE
    assert torch.equal(wx.reshape(pose.shape[0], -1), world[..., 0])
    assert torch.equal(wy.reshape(pose.shape[0], -1), world[..., 1])


def test_every_cell_a_box_covers_lies_in_its_window():
    from semloco.perception.maps import box_windows, cell_world_xy

    pose, obs = random_scene(seed=4)
    boxes = obs[keys.OBSTACLE_AABB]
    i0, ni, j0, nj = box_windows(pose, boxes)
    wx, wy = (w[..., None] for w in cell_world_xy(pose))                        # [N, X, Y, 1]
    b = boxes[:, None, None]
    inside = (wx >= b[..., 0]) & (wx <= b[..., 2]) & (wy >= b[..., 1]) & (wy <= b[..., 3])   # [N, X, Y, K]
    i = torch.arange(MAP_SHAPE[0])[None, :, None, None]
    j = torch.arange(MAP_SHAPE[1])[None, None, :, None]
    in_window = (i >= i0[:, None, None]) & (i < (i0 + ni)[:, None, None]) \
        & (j >= j0[:, None, None]) & (j < (j0 + nj)[:, None, None])
    assert inside.any()
    assert not (inside & ~in_window).any()
    # a box far outside the grid gets an empty window
    far = torch.tensor([[[50.0, 50.0, 50.2, 50.2]]]).expand(pose.shape[0], 1, 4)
    assert (box_windows(pose, far)[1] * box_windows(pose, far)[3] == 0).all()


def test_translating_the_scene_leaves_the_maps_unchanged():
    pose, obs = random_scene(seed=1)
    shift = torch.tensor([0.75, -0.5])  # exactly representable: no rounding at cell edges
    moved = pose.clone()
    moved[:, :2] += shift
    a = layers_of(pose, obs)
    b = layers_of(moved, obs, obs[keys.OBSTACLE_AABB] + shift.repeat(2))
    assert torch.equal(a.label, b.label)
    assert torch.allclose(a.height, b.height)


def test_rotating_the_scene_by_90_degrees_leaves_the_maps_unchanged():
    pose, obs = random_scene(seed=2)
    a = layers_of(pose, obs)
    # Rotate world by +90°: (x, y) -> (-y, x); an AABB stays an AABB.
    bx = obs[keys.OBSTACLE_AABB]
    rotated_boxes = torch.stack([-bx[..., 3], bx[..., 0], -bx[..., 1], bx[..., 2]], -1)
    rotated_pose = torch.stack([-pose[:, 1], pose[:, 0], pose[:, 2] + math.pi / 2], -1)
    b = layers_of(rotated_pose, obs, rotated_boxes)
    # Rounding can move a centre that lies (nearly) on an edge; allow a handful of such cells.
    assert (a.label != b.label).sum() <= 2
    assert (a.label > 0).sum() > 100


def test_turning_the_robot_around_flips_the_map():
    # Cell centres are symmetric about the base, x_i = -x_{29-i} and y_j = -y_{23-j}.
    pose, obs = random_scene(seed=3)
    turned = pose.clone()
    turned[:, 2] += math.pi
    a, b = layers_of(pose, obs), layers_of(turned, obs)
    assert (a.label != b.label.flip(-1, -2)).sum() <= 2


# --------------------------------------------------------------------------- bad input
def test_bad_input_raises_clear_errors():
    s = one_box((0.0, 0.0, 0.0), (0.1, 0.1, 0.2, 0.2))
    args = lambda **kw: {**s, **kw}
    with pytest.raises(ValueError, match="base_pose"):
        sample_map_layers(**args(base_pose=torch.zeros(1, 2)))
    with pytest.raises(ValueError, match="boxes"):
        sample_map_layers(**args(boxes=torch.zeros(2, 1, 4)))
    with pytest.raises(ValueError, match="box_height"):
        sample_map_layers(**args(box_height=torch.zeros(1, 2)))
    with pytest.raises(ValueError, match="box_cost"):
        sample_map_layers(**args(box_cost=torch.zeros(1)))
    with pytest.raises(ValueError, match="box_valid"):
        sample_map_layers(**args(box_valid=torch.ones(1, 1)))
    with pytest.raises(ValueError, match="box_label"):
        sample_map_layers(**args(box_label=torch.zeros(1, 1)))
    with pytest.raises(ValueError, match="NaN"):
        sample_map_layers(**args(base_pose=torch.tensor([[0.0, float("nan"), 0.0]])))
    with pytest.raises(ValueError, match="valid obstacles"):
        sample_map_layers(**args(boxes=torch.tensor([[[0.2, 0.1, 0.1, 0.2]]])))  # x_max < x_min
    with pytest.raises(ValueError, match="valid obstacles"):
        sample_map_layers(**args(boxes=torch.tensor([[[0.1, float("nan"), 0.2, 0.2]]])))
    with pytest.raises(ValueError, match="valid obstacles"):
        sample_map_layers(**args(box_height=torch.tensor([[-0.01]])))
    with pytest.raises(ValueError, match="resolution"):
        MapGrid(resolution=0.0)


# --------------------------------------------------------------------------- sensor model
def test_defaults_reproduce_ground_truth_exactly():
    h = torch.rand(4, 30, 24)
    elevation, missing = noisy_elevation(h, SensorConfig(), torch.Generator().manual_seed(0))
    assert torch.equal(elevation, h) and not missing.any()


def test_noise_with_seed_is_reproducible():
    cfg = SensorConfig(elevation_noise_std=0.01, elevation_offset_std=0.005, edge_dropout_prob=0.5)
    pose, obs = random_scene(n=8, seed=4)
    h = layers_of(pose, obs).height
    a = noisy_elevation(h, cfg, torch.Generator().manual_seed(7))
    b = noisy_elevation(h, cfg, torch.Generator().manual_seed(7))
    c = noisy_elevation(h, cfg, torch.Generator().manual_seed(8))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0])


def test_noise_statistics_match_the_config():
    cfg = SensorConfig(elevation_noise_std=0.01, elevation_offset_std=0.02)
    h = torch.zeros(2000, 30, 24)
    elevation, _ = noisy_elevation(h, cfg, torch.Generator().manual_seed(0))
    offset = elevation.mean((1, 2))  # per-frame offset (+ a 0.01/sqrt(720) residual)
    assert offset.std().item() == pytest.approx(0.02, rel=0.05)
    cell = elevation - offset[:, None, None]
    assert cell.std().item() == pytest.approx(0.01, rel=0.02)


def test_edge_dropout_hits_only_edges_and_fills_the_missing_value():
    h = torch.zeros(1, 30, 24)
    h[0, 10:14, 8:12] = 0.05  # a 4 x 4 block: its 12 rim cells and the 16 floor cells around are edges
    edges = edge_cells(h, 0.005)
    assert int(edges.sum()) == 12 + 16
    assert not edges[0, 11:13, 9:11].any()  # interior
    cfg = SensorConfig(edge_dropout_prob=1.0, missing_elevation=-0.5)
    elevation, missing = noisy_elevation(h, cfg, torch.Generator().manual_seed(0))
    assert torch.equal(missing, edges)
    assert torch.all(elevation[missing] == -0.5)
    assert torch.equal(elevation[~missing], h[~missing])


def test_flat_objects_vanish_in_noisy_elevation_but_tall_ones_stand_out():
    # 256 maps, each with a phone (8 mm) and a mug (10 cm), 1 cm ToF-like noise.
    n = 256
    boxes = torch.tensor([[0.10, -0.20, 0.25, -0.13], [0.30, 0.10, 0.39, 0.19]]).expand(n, 2, 4)
    height = torch.tensor([0.008, 0.10]).expand(n, 2)
    cost = torch.tensor([1.0, 0.8]).expand(n, 2)
    label = torch.tensor([class_index("smartphone"), class_index("mug")]).expand(n, 2)
    layers = sample_map_layers(torch.zeros(n, 3), boxes, height, cost, torch.ones(n, 2, dtype=torch.bool), label)
    sigma = 0.01
    elevation, _ = noisy_elevation(layers.height, SensorConfig(elevation_noise_std=sigma),
                                   torch.Generator().manual_seed(0))
    stands_out = elevation > 3 * sigma
    phone, mug = layers.label == class_index("smartphone"), layers.label == class_index("mug")
    floor = layers.label == 0
    assert stands_out[phone].float().mean() < 0.05           # lost in the noise
    assert stands_out[mug].float().mean() > 0.99              # clearly visible
    assert stands_out[floor].float().mean() < 0.01
    assert torch.all(layers.cost[phone] == 1.0)               # the semantic channel keeps it


def test_sensor_config_rejects_bad_values():
    with pytest.raises(ValueError, match="elevation_noise_std"):
        SensorConfig(elevation_noise_std=-1.0)
    with pytest.raises(ValueError, match="update_period"):
        SensorConfig(update_period=0)
    with pytest.raises(ValueError, match="latency_steps"):
        SensorConfig(latency_steps=-1)
    with pytest.raises(ValueError, match="segmenter_accuracy"):
        SensorConfig(segmenter_accuracy=0.0)
    with pytest.raises(ValueError, match="edge_dropout_prob"):
        SensorConfig(edge_dropout_prob=1.5)
