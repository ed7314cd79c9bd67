"""Raibert footholds and the semantic grid search: hand-computed cases, invariances, bad input."""

from __future__ import annotations

import math

import pytest
import torch

from semloco.geometry import MAP_SHAPE, heading_to_world, rotate_2d
from semloco.planning import (
    box_collisions,
    elevation_above_ground,
    map_collisions,
    nominal_footholds,
    predict_base_pose,
    raibert_footholds,
    search_footholds,
    search_footholds_on_map,
)
from semloco.planning.footholds import search_method
from semloco.planning.transforms import FootholdPlannerConfig

NOMINAL = nominal_footholds(torch.tensor(0.28), torch.tensor(0.45))   # FL (0.225, 0.14) …
F, D = torch.tensor(2.0), torch.tensor(0.75)                          # T/2 = d/(2f) = 0.1875 s
NO_BOX = (torch.zeros(1, 4), torch.zeros(1, dtype=torch.bool))


def raibert(command):
    return raibert_footholds(NOMINAL, torch.tensor(command), F, D)


def boxes_of(*rows):
    boxes = torch.tensor(rows, dtype=torch.float32)
    return boxes, torch.ones(len(rows), dtype=torch.bool)


def around(point, half_x, half_y):
    """World box (x_min, y_min, x_max, y_max) centred on ``point``."""
    x, y = float(point[0]), float(point[1])
    return (x - half_x, y - half_y, x + half_x, y + half_y)


# ------------------------------------------------------------------------------------ Raibert
def test_raibert_linear_offsets_match_hand_values():
    p = raibert((0.4, 0.1, 0.0))
    expected = NOMINAL + torch.tensor([0.1875 * 0.4, 0.1875 * 0.1])
    torch.testing.assert_close(p, expected)
    torch.testing.assert_close(p[0], torch.tensor([0.3, 0.15875]))


def test_raibert_yaw_rate_steps_front_feet_left_and_rear_feet_right_when_turning_left():
    p = raibert((0.0, 0.0, 1.0)) - NOMINAL          # ω_z > 0: counter-clockwise
    lateral = 0.1875 * 1.0 * 0.225
    torch.testing.assert_close(p[:, 0], torch.zeros(4))
    torch.testing.assert_close(p[:, 1], torch.tensor([lateral, lateral, -lateral, -lateral]))
    right_turn = raibert((0.0, 0.0, -1.0)) - NOMINAL
    assert (right_turn[:2, 1] < 0).all() and (right_turn[2:, 1] > 0).all()


def test_raibert_broadcasts_per_env_frequency_and_duty():
    nominal = NOMINAL.expand(3, 4, 2)
    command = torch.tensor([[0.4, 0.0, 0.0]]).expand(3, 3)
    p = raibert_footholds(nominal, command, torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.5, 0.75, 0.6]))
    stance_half = torch.tensor([0.25, 0.1875, 0.1])
    torch.testing.assert_close(p[:, 0, 0], 0.225 + 0.4 * stance_half)


def test_raibert_rejects_bad_input():
    with pytest.raises(ValueError, match="nominal_xy"):
        raibert_footholds(torch.zeros(3, 2), torch.zeros(3), F, D)
    with pytest.raises(ValueError, match="command"):
        raibert_footholds(NOMINAL, torch.zeros(2), F, D)
    with pytest.raises(ValueError, match="frequency"):
        raibert_footholds(NOMINAL, torch.zeros(3), torch.tensor(0.0), D)
    with pytest.raises(ValueError, match="duty"):
        raibert_footholds(NOMINAL, torch.zeros(3), F, torch.tensor(1.0))
    with pytest.raises(ValueError, match="broadcast"):
        raibert_footholds(NOMINAL.expand(3, 4, 2), torch.zeros(2, 3), F, D)


# ------------------------------------------------------------------------------------ touchdown pose
def test_predict_base_pose_straight_line_and_exact_arc():
    start = torch.tensor([1.0, 2.0, 0.0])
    torch.testing.assert_close(predict_base_pose(start, torch.tensor([0.4, 0.0, 0.0]), 0.5),
                               torch.tensor([1.2, 2.0, 0.0]))
    # v = 1 m/s, ω = 1 rad/s for a quarter turn: a unit-radius arc centred one metre to the left.
    arc = predict_base_pose(torch.zeros(3), torch.tensor([1.0, 0.0, 1.0]), math.pi / 2)
    torch.testing.assert_close(arc, torch.tensor([1.0, 1.0, math.pi / 2]))
    # Sideways velocity, base facing +y: moves along -x.
    side = predict_base_pose(torch.tensor([0.0, 0.0, math.pi / 2]), torch.tensor([0.0, 0.5, 0.0]), 2.0)
    torch.testing.assert_close(side, torch.tensor([-1.0, 0.0, math.pi / 2]))


def test_predict_base_pose_is_continuous_at_zero_yaw_rate_and_composes():
    start = torch.tensor([0.3, -0.2, 0.5])
    tiny = predict_base_pose(start, torch.tensor([0.5, 0.2, 1e-7]), 0.4)
    zero = predict_base_pose(start, torch.tensor([0.5, 0.2, 0.0]), 0.4)
    torch.testing.assert_close(tiny, zero)
    command = torch.tensor([0.5, -0.1, 0.8])
    twice = predict_base_pose(predict_base_pose(start, command, 0.15), command, 0.25)
    torch.testing.assert_close(twice, predict_base_pose(start, command, 0.4))


# ------------------------------------------------------------------------------------ grid search
def test_no_obstacle_keeps_the_raibert_points():
    p = raibert((0.4, 0.0, 0.2))
    res = search_footholds(p, torch.tensor([1.0, -1.0, 0.4]), *NO_BOX)
    torch.testing.assert_close(res.target, p)
    assert torch.equal(res.cost, torch.zeros(4)) and res.safe.all()


def test_box_on_the_raibert_point_shortens_the_stride_first():
    p = raibert((0.4, 0.0, 0.0))                               # FL at (0.3, 0.14)
    boxes = boxes_of(around(p[0], 0.01, 0.01))                 # dilated: ±0.032 m
    res = search_footholds(p, torch.zeros(3), *boxes, margin=0.0)
    # Δx ∈ {-0.02, 0, 0.02} collide; Δx = -0.04 costs 0.5·0.04 = 0.02, less than any Δy ≠ 0.
    torch.testing.assert_close(res.target[0], torch.tensor([0.26, 0.14]))
    torch.testing.assert_close(res.cost, torch.tensor([0.02, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(res.target[1:], p[1:])
    assert res.safe.all()


def test_box_on_the_raibert_point_with_a_yawed_base():
    pose = torch.tensor([1.0, -2.0, 0.7])
    p = raibert((0.4, 0.0, 0.0))
    world = heading_to_world(p, pose)
    res = search_footholds(p, pose, *boxes_of(around(world[0], 0.01, 0.01)), margin=0.0)
    # In world, Δx = -0.04 moves by (-0.0306, -0.0258): still within the dilated ±0.032 box;
    # Δx = -0.06 moves by (-0.0459, -0.0387): free, cost 0.5·0.06 = 0.03.
    torch.testing.assert_close(res.target[0], torch.tensor([0.24, 0.14]))
    torch.testing.assert_close(res.cost[0], torch.tensor(0.03))


def test_forward_step_is_preferred_to_a_sideways_one():
    p = raibert((0.4, 0.0, 0.0))
    # A box behind and over the Raibert point: the stride can only be lengthened or moved aside.
    x, y = p[0].tolist()
    res = search_footholds(p, torch.zeros(3), *boxes_of((x - 0.2, y - 0.01, x + 0.01, y + 0.01)), margin=0.0)
    torch.testing.assert_close(res.target[0], torch.tensor([x + 0.04, y]))  # +0.032 edge → +0.04
    torch.testing.assert_close(res.cost[0], torch.tensor(0.04))


def test_long_obstacle_across_the_stride_forces_a_sideways_step_outward():
    p = raibert((0.4, 0.0, 0.0))
    cable_fl = around(p[0], 0.3, 0.005)                        # along x, dilated ±0.027 in y
    cable_fr = around(p[1], 0.3, 0.005)
    res = search_footholds(p, torch.zeros(3), *boxes_of(cable_fl, cable_fr), margin=0.0)
    # Δy = ±0.04 tie (cost 0.4): equal distance, so the outward side wins (left leg +y, right -y).
    torch.testing.assert_close(res.target[0], p[0] + torch.tensor([0.0, 0.04]))
    torch.testing.assert_close(res.target[1], p[1] + torch.tensor([0.0, -0.04]))
    torch.testing.assert_close(res.cost[:2], torch.tensor([0.4, 0.4]))
    assert res.safe.all()


def test_ties_go_to_the_candidate_nearest_the_raibert_point():
    p = raibert((0.0, 0.0, 0.0))
    # Equal weights forward and backward: Δx = ±0.04 would tie; w_x⁺ = 2 w_x⁻ makes
    # Δx = +0.02 (cost 0.02) and Δx = -0.04 (cost 0.02) tie: the nearer, +0.02, wins.
    x, y = p[0].tolist()
    res = search_footholds(p, torch.zeros(3), *boxes_of((x - 0.03, y - 0.01, x - 0.023, y + 0.01)),
                           foot_radius=0.0, margin=0.0)
    assert res.cost[0] == 0.0                                  # centre still free
    res = search_footholds(p, torch.zeros(3), *boxes_of((x - 0.025, y - 0.01, x + 0.005, y + 0.01)),
                           foot_radius=0.0, margin=0.0)
    # Blocked: Δx ∈ {-0.02, 0}. Candidates of cost 0.02: Δx = +0.02 (1 step) and -0.04 (2 steps).
    torch.testing.assert_close(res.target[0], torch.tensor([x + 0.02, y]))
    torch.testing.assert_close(res.cost[0], torch.tensor(0.02))


def test_a_wall_across_the_whole_grid_is_unsafe():
    p = raibert((0.4, 0.0, 0.0))                               # FL grid x ∈ [0.22, 0.38], y ∈ [0.06, 0.22]
    wall = (0.1, 0.0, 0.5, 0.4)                                # FR's grid stays clear (y ≤ -0.04)
    res = search_footholds(p, torch.zeros(3), *boxes_of(wall))
    assert res.safe.tolist() == [False, True, True, True]
    torch.testing.assert_close(res.target[0], p[0])            # all collide: the nominal point
    torch.testing.assert_close(res.cost[0], torch.tensor(1000.0))


def test_invalid_boxes_are_ignored():
    p = raibert((0.4, 0.0, 0.0))
    boxes = torch.tensor([around(p[0], 0.01, 0.01)])
    res = search_footholds(p, torch.zeros(3), boxes, torch.tensor([False]))
    torch.testing.assert_close(res.target, p)


def random_scene(n, generator, dtype=torch.float64):
    """Poses, Raibert points and boxes crowded around the feet."""
    pose = torch.empty(n, 3, dtype=dtype)
    pose[:, :2] = 4 * torch.rand(n, 2, generator=generator, dtype=dtype) - 2
    pose[:, 2] = (2 * torch.rand(n, generator=generator, dtype=dtype) - 1) * math.pi
    command = torch.stack([0.6 * torch.rand(n, generator=generator, dtype=dtype),
                           0.2 * torch.rand(n, generator=generator, dtype=dtype) - 0.1,
                           torch.rand(n, generator=generator, dtype=dtype) - 0.5], -1)
    p = raibert_footholds(NOMINAL.to(dtype).expand(n, 4, 2), command, F.to(dtype), D.to(dtype))
    k = 24
    centre = pose[:, None, :2] + 0.7 * (2 * torch.rand(n, k, 2, generator=generator, dtype=dtype) - 1)
    half = 0.005 + 0.11 * torch.rand(n, k, 2, generator=generator, dtype=dtype)
    boxes = torch.cat([centre - half, centre + half], -1)
    valid = torch.rand(n, k, generator=generator) < 0.9
    return p, pose, boxes, valid


def rotate_scene(pose, boxes, quarter_turns, pivot, shift):
    """Rotate poses and world boxes by a multiple of 90° about ``pivot``, then translate."""
    angle = torch.tensor(quarter_turns * math.pi / 2, dtype=pose.dtype)
    xy = rotate_2d(pose[:, :2] - pivot, angle) + pivot + shift
    new_pose = torch.cat([xy, (pose[:, 2:] + angle + math.pi) % (2 * math.pi) - math.pi], -1)
    corners = torch.stack([boxes[..., :2], boxes[..., 2:]], -2)              # [N, K, 2, 2]
    moved = rotate_2d(corners - pivot, angle) + pivot + shift
    new_boxes = torch.cat([moved.amin(-2), moved.amax(-2)], -1)
    return new_pose, new_boxes


@pytest.mark.parametrize("quarter_turns", [1, 2, -1])
def test_rotating_scene_and_base_together_rotates_targets_and_keeps_costs(quarter_turns):
    generator = torch.Generator().manual_seed(7)
    p, pose, boxes, valid = random_scene(400, generator)
    pivot = torch.tensor([0.3, -0.8], dtype=torch.float64)
    shift = torch.tensor([5.0, 2.0], dtype=torch.float64)
    res = search_footholds(p, pose, boxes, valid)
    assert (res.cost > 0).float().mean() > 0.1 and (~res.safe).any()  # the scene matters
    pose_r, boxes_r = rotate_scene(pose, boxes, quarter_turns, pivot, shift)
    res_r = search_footholds(p, pose_r, boxes_r, valid)
    torch.testing.assert_close(res_r.target, res.target)              # heading frame: unchanged
    torch.testing.assert_close(res_r.cost, res.cost)
    assert torch.equal(res_r.safe, res.safe)
    world = heading_to_world(res.target, pose)
    angle = torch.tensor(quarter_turns * math.pi / 2, dtype=torch.float64)
    torch.testing.assert_close(heading_to_world(res_r.target, pose_r),
                               rotate_2d(world - pivot, angle) + pivot + shift)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_culled_search_equals_the_dense_reference(dtype):
    generator = torch.Generator().manual_seed(11)
    p, pose, boxes, valid = random_scene(300, generator, dtype)
    pose[:60, 2] = torch.tensor([0.0, math.pi / 2, -math.pi / 2, math.pi], dtype=dtype).repeat(15)
    for kwargs in ({}, {"grid_size": 5, "resolution": 0.05, "foot_radius": 0.0}, {"grid_size": 1},
                   {"grid_size": 11, "resolution": 0.015, "w_collision": 0.3}):
        culled = search_footholds(p, pose, boxes, valid, method="culled", **kwargs)
        dense = search_footholds(p, pose, boxes, valid, method="dense", **kwargs)
        assert torch.equal(culled.target, dense.target)
        assert torch.equal(culled.cost, dense.cost)
        assert torch.equal(culled.safe, dense.safe)


def test_per_leg_poses_and_extra_batch_dims():
    generator = torch.Generator().manual_seed(3)
    p, pose, boxes, valid = random_scene(12, generator)
    shared = search_footholds(p, pose, boxes, valid)
    per_leg = search_footholds(p, pose[:, None].expand(12, 4, 3), boxes, valid)
    assert torch.equal(shared.target, per_leg.target)
    grid = search_footholds(p.view(3, 4, 4, 2), pose.view(3, 4, 3), boxes.view(3, 4, -1, 4),
                            valid.view(3, 4, -1))
    assert grid.target.shape == (3, 4, 4, 2) and grid.cost.shape == grid.safe.shape == (3, 4, 4)
    assert torch.equal(grid.target.view(12, 4, 2), shared.target)
    single = search_footholds(p[5], pose[5], boxes[5], valid[5])
    assert torch.equal(single.target, shared.target[5])


def test_box_collisions_include_the_dilated_boundary():
    boxes = torch.tensor([[0.0, 0.0, 0.5, 0.5]])
    points = torch.tensor([[0.75, 0.25], [0.7501, 0.25], [-0.25, -0.25], [0.25, 0.76]])
    inside = box_collisions(points, boxes, torch.tensor([True]), foot_radius=0.25)
    assert inside.tolist() == [True, False, True, False]


# ------------------------------------------------------------------------------------ map search
def map_with(cells, value=1.0):
    grid = torch.zeros(*MAP_SHAPE)
    for i, j in cells:
        grid[i, j] = value
    return grid


def far_legs(fl_xy):
    """Raibert points with FL at ``fl_xy`` and the other legs far from it."""
    return torch.tensor([fl_xy, (0.275, -0.375), (-0.325, 0.375), (-0.325, -0.375)])


def test_map_search_matches_hand_values_and_the_box_search():
    p = far_legs((0.275, 0.125))                               # the centre of cell (20, 14)
    grid = map_with([(20, 14)])                                # cell x ∈ [0.25, 0.30], y ∈ [0.10, 0.15]
    res = search_footholds_on_map(p, grid, threshold=0.5, margin=0.0)
    # The foot square (±0.022) overlaps the cell for |Δx| < 0.047: Δx = -0.06 is the cheapest.
    torch.testing.assert_close(res.target[0], torch.tensor([0.215, 0.125]))
    torch.testing.assert_close(res.cost, torch.tensor([0.03, 0.0, 0.0, 0.0]))
    boxed = search_footholds(p, torch.zeros(3), *boxes_of((0.25, 0.10, 0.30, 0.15)), margin=0.0)
    torch.testing.assert_close(boxed.target, res.target)
    bare_point = search_footholds_on_map(p, grid, threshold=0.5, foot_radius=0.0, margin=0.0)
    torch.testing.assert_close(bare_point.target[0], torch.tensor([0.235, 0.125]))


def test_map_threshold_decides_what_is_an_obstacle():
    p = far_legs((0.275, 0.125))
    grid = map_with([(20, 14)], value=0.05)
    assert search_footholds_on_map(p, grid, threshold=0.1).cost[0] == 0
    assert search_footholds_on_map(p, grid, threshold=0.01).cost[0] > 0


def test_map_search_in_a_frame_moved_relative_to_the_map():
    grid = map_with([(20, 14)])
    direct = search_footholds_on_map(far_legs((0.275, 0.125)), grid, threshold=0.5)
    # The same map point seen from a frame 0.1 m ahead of the map frame.
    moved = search_footholds_on_map(far_legs((0.175, 0.125)), grid, threshold=0.5,
                                    frame_pose=torch.tensor([0.1, 0.0, 0.0]))
    torch.testing.assert_close(moved.target[0] + torch.tensor([0.1, 0.0]), direct.target[0])
    torch.testing.assert_close(moved.cost, direct.cost)


def test_map_collisions_outside_the_window_are_free_and_batched():
    full = torch.ones(2, *MAP_SHAPE)
    points = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.76, 0.0], [0.74, 0.59]]]).expand(2, 4, 2)
    hits = map_collisions(points, full, threshold=0.5, foot_radius=0.0)
    assert hits.tolist() == [[True, False, False, True]] * 2
    assert map_collisions(points, full, threshold=0.5, foot_radius=0.03)[0, 2]  # reaches in


def test_elevation_above_ground_removes_the_map_datum():
    elevation = torch.full((2, *MAP_SHAPE), -0.31)
    elevation[:, 3, 4] += 0.05
    above = elevation_above_ground(elevation)
    assert above[0, 3, 4] == pytest.approx(0.05, abs=1e-6)
    assert above.abs().sum() == pytest.approx(0.1, abs=1e-5)


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("grid_size", [8, 0, -1, 2])
def test_grid_size_must_be_odd_and_positive(grid_size):
    with pytest.raises(ValueError, match="grid_size"):
        search_footholds(raibert((0.4, 0, 0)), torch.zeros(3), *NO_BOX, grid_size=grid_size)


@pytest.mark.parametrize("resolution", [-0.02, 0.0, float("nan")])
def test_resolution_must_be_positive(resolution):
    with pytest.raises(ValueError, match="resolution"):
        search_footholds(raibert((0.4, 0, 0)), torch.zeros(3), *NO_BOX, resolution=resolution)
    with pytest.raises(ValueError, match="resolution"):
        search_footholds_on_map(raibert((0.4, 0, 0)), torch.zeros(*MAP_SHAPE), threshold=0.5,
                                resolution=resolution)


def test_mismatched_shapes_raise_clear_errors():
    p = raibert((0.4, 0, 0))
    with pytest.raises(ValueError, match="raibert_xy"):
        search_footholds(p[:3], torch.zeros(3), *NO_BOX)
    with pytest.raises(ValueError, match="base_pose"):
        search_footholds(p, torch.zeros(2), *NO_BOX)
    with pytest.raises(ValueError, match="base_pose"):
        search_footholds(p, torch.zeros(2, 3), *NO_BOX)
    with pytest.raises(ValueError, match="box_valid"):
        search_footholds(p, torch.zeros(3), torch.zeros(2, 4), torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="box_valid"):
        search_footholds(p, torch.zeros(3), torch.zeros(2, 4), torch.zeros(2))
    with pytest.raises(ValueError, match="boxes"):
        search_footholds(p, torch.zeros(3), torch.zeros(2, 3), torch.zeros(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="boxes batch"):
        search_footholds(p, torch.zeros(3), torch.zeros(5, 2, 4), torch.zeros(5, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="grid_map"):
        search_footholds_on_map(p, torch.zeros(24, 30), threshold=0.5)
    with pytest.raises(ValueError, match="method"):
        search_footholds(p, torch.zeros(3), *NO_BOX, method="fast")
    with pytest.raises(ValueError, match="foot_radius"):
        search_footholds(p, torch.zeros(3), *NO_BOX, foot_radius=-0.01)
    with pytest.raises(ValueError, match="w_y"):
        search_footholds(p, torch.zeros(3), *NO_BOX, w_y=-1.0)


# ------------------------------------------------------------------------------------ safety margin
def _box_distance(points, boxes, valid):
    """Euclidean distance ``[N, 4]`` from each point ``[N, 4, 2]`` (world) to its nearest valid box."""
    lo, hi = boxes[:, None, :, :2], boxes[:, None, :, 2:]
    gap = (points[:, :, None, :] - torch.maximum(torch.minimum(points[:, :, None, :], hi), lo)).norm(dim=-1)
    return torch.where(valid[:, None, :], gap, torch.full_like(gap, math.inf)).amin(-1)


def test_a_box_inside_the_margin_moves_the_target_clear_of_it():
    p = raibert((0.4, 0.0, 0.0))                               # FL at (0.3, 0.14)
    box = boxes_of((0.332, 0.12, 0.40, 0.16))                  # 3.2 cm ahead: outside the foot radius
    bare = search_footholds(p, torch.zeros(3), *box, margin=0.0)
    torch.testing.assert_close(bare.target, p)                 # the radius alone leaves it where it is
    res = search_footholds(p, torch.zeros(3), *box, margin=0.028)
    # dilated by 0.05: x ≥ 0.282 collides, so Δx = -0.02 (x = 0.28, cost 0.5·0.02) is the cheapest
    torch.testing.assert_close(res.target[0], torch.tensor([0.28, 0.14]))
    torch.testing.assert_close(res.cost, torch.tensor([0.01, 0.0, 0.0, 0.0]))
    assert 0.332 - float(res.target[0, 0]) >= 0.05 and res.safe.all()


@pytest.mark.parametrize("margin", [0.0, 0.018, 0.028])
def test_every_safe_target_keeps_the_foot_radius_plus_margin_from_every_box(margin):
    generator = torch.Generator().manual_seed(5)
    p, pose, boxes, valid = random_scene(400, generator)
    res = search_footholds(p, pose, boxes, valid, margin=margin)
    clearance = _box_distance(heading_to_world(res.target, pose), boxes, valid)
    assert res.safe.float().mean() > 0.5 and (res.cost > 0).float().mean() > 0.1   # the scene matters
    assert (clearance[res.safe] >= 0.022 + margin - 1e-9).all()


# ------------------------------------------------------------------------------------ reach veto
def _table_without(points_xy, radius=0.011):
    """A reach table where every cell is reachable except those within ``radius`` of the given
    heading-frame points ``[4, 2]`` (one per leg)."""
    from semloco.planning.reach import ReachTable

    step = 0.005
    xs = torch.arange(-0.6, 0.6, step) + 0.5 * step
    ys = torch.arange(-0.45, 0.45, step) + 0.5 * step
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    centre = torch.stack([gx, gy], -1)                                        # [X, Y, 2]
    blocked = (centre[None] - points_xy[:, None, None, :]).norm(dim=-1) < radius  # [4, X, Y]
    cells = (~blocked)[:, None].expand(4, 2, *blocked.shape[1:]).clone()
    return ReachTable(cells, -0.6, -0.45, 0.2, step, 0.1)


def test_an_unreachable_raibert_point_is_replaced_by_the_cheapest_reachable_candidate():
    from semloco.planning import ReachCheck

    p = raibert((0.4, 0.0, 0.0))
    reach = ReachCheck(_table_without(p), base_height=0.25)
    res = search_footholds(p, torch.zeros(3), *NO_BOX, margin=0.0, reach=reach)
    # the four neighbours at ±0.02 are outside the blocked disk; Δx = -0.02 costs 0.01, the least
    torch.testing.assert_close(res.target, p + torch.tensor([-0.02, 0.0]))
    torch.testing.assert_close(res.cost, torch.full((4,), 0.01))
    assert res.safe.all()


def test_a_reachable_collision_beats_an_unreachable_free_candidate_and_is_unsafe():
    from semloco.planning import ReachCheck
    from semloco.planning.reach import ReachTable

    p = raibert((0.4, 0.0, 0.0))
    only = torch.zeros(4, 2, 240, 180, dtype=torch.bool)          # 5 mm cells, nothing reachable ...
    i, j = (int(torch.floor((p[0, k] - lo) / 0.005)) for k, lo in ((0, -0.6), (1, -0.45)))
    only[0, :, i, j] = True                                       # ... but FL's Raibert point
    reach = ReachCheck(ReachTable(only, -0.6, -0.45, 0.2, 0.005, 0.1), base_height=0.25)
    box = boxes_of(around(p[0], 0.01, 0.01))
    res = search_footholds(p, torch.zeros(3), *box, margin=0.0, reach=reach)
    torch.testing.assert_close(res.target[0], p[0])               # reachable, though it collides
    assert res.safe.tolist() == [False, False, False, False]      # FL collides, the others are out of reach
    torch.testing.assert_close(res.cost, torch.tensor([1000.0, 1000.0, 1000.0, 1000.0]))


@pytest.mark.parametrize("method", ["culled", "dense"])
def test_an_unreachable_candidate_is_never_chosen_while_a_reachable_one_exists(method):
    from semloco.planning import ReachCheck
    from semloco.planning.reach import load_reach_table

    generator = torch.Generator().manual_seed(3)
    p, pose, boxes, valid = random_scene(300, generator)
    p = p * 1.6                                                   # far strides: some candidates out of reach
    height = 0.22 + 0.1 * torch.rand(300, generator=generator, dtype=torch.float64)
    table = load_reach_table()
    res = search_footholds(p, pose, boxes, valid, method=method, reach=ReachCheck(table, height))
    plain = search_footholds(p, pose, boxes, valid, method=method)
    chosen_ok = table.lookup(res.target[..., None, :], height)[..., 0]
    assert (~table.lookup(plain.target[..., None, :], height)[..., 0]).any()   # the veto has work to do
    assert chosen_ok[res.safe].all() and (res.cost < 1000).sum() == res.safe.sum()
    offsets = torch.stack(torch.meshgrid(*(torch.arange(-6, 7, dtype=torch.float64) * 0.02,) * 2,
                                         indexing="ij"), -1).reshape(-1, 2)
    any_ok = table.lookup(p[..., None, :] + offsets, height).any(-1)
    assert chosen_ok[any_ok].all()                                # never unreachable when avoidable


def test_the_reach_table_never_calls_reachable_what_the_leg_ik_cannot_reach():
    from semloco.kinematics import Go2Kinematics
    from semloco.planning.reach import load_reach_table

    generator = torch.Generator().manual_seed(2)
    kin, table = Go2Kinematics(), load_reach_table()
    xy = torch.rand(4000, 4, 2, generator=generator, dtype=torch.float64) * torch.tensor([1.1, 0.8]) \
        - torch.tensor([0.55, 0.4])
    height = 0.2 + 0.16 * torch.rand(4000, generator=generator, dtype=torch.float64)
    says = table.lookup(xy[..., None, :], height)[..., 0]
    ik = kin.reachable(kin.heading_targets_to_base(xy, height), base_height=height).mask
    assert says.float().mean() > 0.15                             # the table covers the legs' reach
    assert not (says & ~ik).any()                                 # and never more
    assert (ik & ~says).float().mean() < 0.05                     # conservative by about a cell


# ------------------------------------------------------------------------------------ swing corridor
def test_corridor_height_is_the_tallest_box_the_swing_passes_over():
    from semloco.planning import corridor_height

    start = torch.tensor([[[0.0, 0.0], [0.0, 0.3], [0.0, -0.3], [0.0, 0.6]]])
    end = torch.tensor([[[0.3, 0.0], [0.3, 0.3], [0.0, -0.3], [0.3, 0.9]]])
    boxes = torch.tensor([[[0.10, -0.02, 0.14, 0.02],      # on FL's line, 8 cm tall
                           [0.20, -0.10, 0.25, -0.01],     # 1 cm beside FL's line: within the foot radius
                           [0.10, 0.33, 0.14, 0.40],       # 3 cm beside FR's line: clear of it
                           [0.10, 0.70, 0.14, 0.74]]])     # across RR's diagonal
    height = torch.tensor([[0.08, 0.12, 0.20, 0.05]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    got = corridor_height(start, end, boxes, height, valid, radius=0.022)
    # FL meets both of its boxes (the taller counts); FR passes 3 cm > 2.2 cm beside its box; RL does
    # not move and stands clear; RR's line crosses y ∈ [0.68, 0.76] at x ∈ [0.08, 0.16]
    torch.testing.assert_close(got, torch.tensor([[0.12, 0.0, 0.0, 0.05]]))
    valid[0, 1] = False
    torch.testing.assert_close(corridor_height(start, end, boxes, height, valid)[0, 0], torch.tensor(0.08))


def test_swing_detour_passes_tall_boxes_on_the_nearer_side():
    from semloco.planning import swing_detour

    # four swings of 20 cm along +x; a 10 cm tall box across each, placed differently
    start = torch.tensor([[[0.0, 0.0], [0.0, 0.5], [0.0, -0.5], [0.0, 1.0]]], dtype=torch.float64)
    end = start + torch.tensor([0.2, 0.0], dtype=torch.float64)
    boxes = torch.tensor([[[0.08, -0.03, 0.12, 0.05],      # FL: more of it to the left → pass right
                           [0.08, 0.46, 0.12, 0.52],       # FR: more of it to the right → pass left
                           [0.08, -0.70, 0.12, -0.30],     # RL: 40 cm wide, past max_shift either way
                           [0.08, 0.94, 0.12, 1.06]]],     # RR: only 4 cm tall
                         dtype=torch.float64)
    height = torch.tensor([[0.10, 0.10, 0.10, 0.04]], dtype=torch.float64)
    valid = torch.ones(1, 4, dtype=torch.bool)
    got = swing_detour(start, end, boxes, height, valid, min_height=0.06, radius=0.04, max_shift=0.12)
    # FL: right edge -0.03 - 0.04 (grown) → 7 cm to the right; FR: left edge 0.52 + 0.04 - 0.5 → 6 cm
    expected = torch.tensor([[[0.0, -0.07], [0.0, 0.06], [0.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    torch.testing.assert_close(got, expected)
    # a box that the grown corridor misses (9 cm beside the line, its grown edge 5 cm) needs no detour
    clear = torch.tensor([[[0.08, 0.09, 0.12, 0.20]]], dtype=torch.float64)
    off = swing_detour(start[:, :1], end[:, :1], clear, height[:, :1], valid[:, :1], 0.06, 0.04, 0.12)
    torch.testing.assert_close(off, torch.zeros(1, 1, 2, dtype=torch.float64))
    # no boxes at all
    none = swing_detour(start, end, torch.zeros(1, 0, 4, dtype=torch.float64), torch.zeros(1, 0, dtype=torch.float64),
                        torch.zeros(1, 0, dtype=torch.bool), 0.06, 0.04, 0.12)
    torch.testing.assert_close(none, torch.zeros_like(start))


def test_swing_detour_rotates_with_the_scene():
    from semloco.planning import swing_detour

    # boxes are axis-aligned: rotate by a quarter turn, which keeps them so
    start = torch.tensor([[[0.0, 0.0]]], dtype=torch.float64)
    end = torch.tensor([[[0.2, 0.02]]], dtype=torch.float64)
    boxes = torch.tensor([[[0.08, -0.02, 0.12, 0.06]]], dtype=torch.float64)
    height, valid = torch.full((1, 1), 0.1, dtype=torch.float64), torch.ones(1, 1, dtype=torch.bool)
    base = swing_detour(start, end, boxes, height, valid, 0.06, 0.03, 0.15)
    assert base.norm() > 0.04
    quarter = lambda p: torch.stack([-p[..., 1], p[..., 0]], -1)  # noqa: E731
    x0, y0, x1, y1 = boxes.unbind(-1)
    turned_boxes = torch.stack([-y1, x0, -y0, x1], -1)
    turned = swing_detour(quarter(start), quarter(end), turned_boxes, height, valid, 0.06, 0.03, 0.15)
    torch.testing.assert_close(turned, quarter(base))
    # the offset is perpendicular to the swing
    assert abs(float((base * (end - start)).sum())) < 1e-12


def test_search_method_is_the_auto_choice_and_a_row_planned_alone_with_it_matches_its_batch():
    """``search_method`` is what ``method="auto"`` picks (hand-counted candidate × box tests against
    100 000), and a row searched alone with its batch's method gives the batch's answer, also for
    dilated box edges placed exactly on candidates, where float rounding may split the methods."""
    assert search_method(1, 24) == "dense"       # 1 × 4 × 169 × 24 = 16 224 tests
    assert search_method(6, 24) == "dense"       # 97 344
    assert search_method(7, 24) == "culled"      # 113 568
    kw = FootholdPlannerConfig().search_kwargs()
    dilation = kw["foot_radius"] + kw["margin"]
    g = torch.Generator().manual_seed(3)
    n = 256
    pose = torch.cat([20 * torch.rand(n, 2, generator=g) - 10,
                      (2 * torch.rand(n, 1, generator=g) - 1) * math.pi], -1)
    r = 0.2 * (2 * torch.rand(n, 4, 2, generator=g) - 1)
    # One box per env whose dilated edge runs through one grid candidate of the front-left leg.
    a, b = torch.randint(-6, 7, (2, n), generator=g).float() * kw["resolution"]
    leg = heading_to_world((r[:, 0] + torch.stack([a, b], -1))[:, None], pose)[:, 0]
    box = torch.cat([leg - 0.05, leg + 0.05], -1)
    side = torch.randint(0, 4, (n,), generator=g)
    rows = torch.arange(n)
    box[rows, side] = leg[rows, side % 2] + torch.where(side < 2, dilation, -dilation)
    boxes = box[:, None].repeat(1, 24, 1)
    valid = torch.zeros(n, 24, dtype=torch.bool)
    valid[:, 0] = True
    whole = search_footholds(r, pose, boxes, valid, **kw)             # auto: culled for 256 envs
    method = search_method(n, 24)
    for i in range(n):
        one = search_footholds(r[i:i + 1], pose[i:i + 1], boxes[i:i + 1], valid[i:i + 1], method=method, **kw)
        assert torch.equal(one.target[0], whole.target[i]) and torch.equal(one.safe[0], whole.safe[i])
