"""Go2 kinematics: Pinocchio/torch FK against MuJoCo, IK, reachability, centroidal momentum."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from semloco import robot
from semloco.geometry import quat_rotate
from semloco.kinematics import Go2Kinematics, rpy_to_matrix


@pytest.fixture(scope="module")
def kin() -> Go2Kinematics:
    return Go2Kinematics()


@pytest.fixture(scope="module")
def mj():
    model = mujoco.MjModel.from_xml_path(str(robot.asset_path("go2.xml")))
    return model, mujoco.MjData(model)


def random_joint_pos(n: int, seed: int, lo=None, hi=None) -> torch.Tensor:
    lower, upper = robot.joint_limits(torch.float64)
    lower = lower if lo is None else torch.tensor(lo, dtype=torch.float64).repeat(4)
    upper = upper if hi is None else torch.tensor(hi, dtype=torch.float64).repeat(4)
    g = torch.Generator().manual_seed(seed)
    return lower + (upper - lower) * torch.rand(n, robot.NUM_JOINTS, generator=g, dtype=torch.float64)


def random_quat(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def walking_region_pose(n: int, seed: int) -> torch.Tensor:
    """Configurations with the feet below the hips, knees backwards (the standing family)."""
    return random_joint_pos(n, seed, lo=(-0.6, 0.5, -2.0), hi=(0.6, 1.4, -0.9))


# ---------------------------------------------------------------------------- model
def test_model_matches_robot_constants(kin):
    lower, upper = robot.joint_limits(torch.float64)
    assert torch.allclose(kin.lower, lower) and torch.allclose(kin.upper, upper)
    expected_hips = torch.tensor(robot.HIP_OFFSET, dtype=torch.float64).expand(4, 3).clone()
    expected_hips[:, 0] *= torch.tensor(robot.LEG_SIGN_X, dtype=torch.float64)
    expected_hips[:, 1] *= torch.tensor(robot.LEG_SIGN_Y, dtype=torch.float64)
    assert torch.allclose(kin.hip_offset, expected_hips)


# ---------------------------------------------------------------------------- forward kinematics
def test_foot_fk_matches_mujoco_sites(kin, mj):
    model, data = mj
    q = random_joint_pos(100, seed=1)
    site_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in robot.FOOT_SITES]
    expected = np.empty((100, 4, 3))
    for n in range(100):
        data.qpos[:] = 0.0
        data.qpos[3] = 1.0  # base at the origin with identity orientation: world = base frame
        data.qpos[7:] = q[n].numpy()
        mujoco.mj_kinematics(model, data)
        expected[n] = data.site_xpos[site_ids]
    expected = torch.from_numpy(expected)
    assert (kin.foot_positions(q) - expected).abs().max() <= 1e-6
    assert (kin.foot_positions_pinocchio(q) - expected).abs().max() <= 1e-6


def test_fk_is_batched_over_leading_dims_and_keeps_dtype(kin):
    q = random_joint_pos(24, seed=2)
    flat = kin.foot_positions(q)
    shaped = kin.foot_positions(q.reshape(2, 3, 4, 12).float())
    assert shaped.shape == (2, 3, 4, 4, 3) and shaped.dtype == torch.float32
    assert torch.allclose(shaped.reshape(24, 4, 3).double(), flat, atol=1e-6)


def test_default_stance_feet_are_under_the_hips(kin):
    feet = kin.foot_positions(robot.default_joint_pos(torch.float64))
    # abduction ±0.1 rad swings the feet out by about the 0.3 m leg times 0.1
    assert torch.all(torch.sign(feet[:, 1]) == torch.tensor(robot.LEG_SIGN_Y, dtype=torch.float64))
    assert torch.all((feet[:, 2] > -0.34) & (feet[:, 2] < -0.25))


def test_leg_jacobians_match_pinocchio_and_finite_differences(kin):
    q = random_joint_pos(30, seed=3)
    jac = kin.leg_jacobians(q)
    assert jac.shape == (30, 4, 3, 3)
    assert torch.allclose(jac, kin.leg_jacobians_pinocchio(q), atol=1e-10)
    eps = 1e-6
    for k in range(3):
        dq = torch.zeros(12, dtype=torch.float64)
        dq[k::3] = eps
        fd = (kin.foot_positions(q + dq) - kin.foot_positions(q - dq)) / (2 * eps)
        assert torch.allclose(jac[..., k], fd, atol=1e-7)


def test_world_feet_follow_the_base_pose(kin):
    q = random_joint_pos(5, seed=4)
    quat = random_quat(5, seed=5)
    pos = torch.randn(5, 3, dtype=torch.float64)
    world = kin.world_foot_positions(pos, quat, q)
    expected = quat_rotate(quat[:, None].expand(5, 4, 4), kin.foot_positions(q)) + pos[:, None]
    assert torch.allclose(world, expected)


# ---------------------------------------------------------------------------- inverse kinematics
def test_ik_recovers_joint_angles_of_fk_targets(kin):
    q = walking_region_pose(300, seed=6)
    res = kin.inverse_kinematics(kin.foot_positions(q))
    assert res.residual.max() < 1e-9
    assert (res.joint_pos - q).abs().max() < 1e-6


def test_ik_anywhere_in_range_reaches_the_target_and_picks_the_branch_near_the_guess(kin):
    q = random_joint_pos(300, seed=7)
    targets = kin.foot_positions(q)
    res = kin.inverse_kinematics(targets)
    assert res.residual.max() < 1e-9
    lower, upper = robot.joint_limits(torch.float64)
    assert torch.all((res.joint_pos >= lower - 1e-12) & (res.joint_pos <= upper + 1e-12))
    near = kin.inverse_kinematics(targets, q_init=q + 1e-3)
    assert (near.joint_pos - q).abs().max() < 1e-6


def test_reachable_on_fk_targets_with_margin(kin):
    q = walking_region_pose(200, seed=8)
    res = kin.reachable(kin.foot_positions(q))
    assert res.mask.all()
    assert res.mask.shape == (200, 4) and res.joint_solution.shape == (200, 12)
    assert res.residual.shape == (200, 4) and res.margin.shape == (200, 4)
    assert torch.allclose(res.joint_solution, q, atol=1e-6)
    lower, upper = robot.joint_limits(torch.float64)
    expected_margin = torch.minimum(q - lower, upper - q).reshape(200, 4, 3).amin(-1)
    assert torch.allclose(res.margin, expected_margin, atol=1e-6)


@pytest.mark.parametrize("method", ["dls", "casadi"])
def test_targets_half_a_metre_from_the_hip_are_unreachable(kin, method):
    g = torch.Generator().manual_seed(9)
    direction = torch.randn(20, 4, 3, generator=g, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    targets = kin.hip_offset + 0.5 * direction
    res = kin.reachable(targets, method=method)
    assert not res.mask.any()
    # the longest leg (thigh offset ⊕ thigh ⊕ calf) is under 0.44 m
    assert res.residual.min() > 0.5 - 0.44


def test_ik_clamps_to_joint_ranges_for_targets_out_of_reach(kin):
    targets = kin.hip_offset + torch.tensor([0.0, 0.0, -0.6], dtype=torch.float64)
    res = kin.inverse_kinematics(targets[None])
    lower, upper = robot.joint_limits(torch.float64)
    assert torch.all((res.joint_pos >= lower) & (res.joint_pos <= upper))
    # straight down: the closest approach is the leg stretched as far as the knee range allows
    assert torch.allclose(res.joint_pos.reshape(4, 3)[:, 2], torch.full((4,), upper[2].item(),
                                                                        dtype=torch.float64))


def test_casadi_and_dls_agree_on_a_grid(kin):
    """Sagittal grid through each hip: the two paths agree everywhere (tolerance 1 mm)."""
    feet0 = kin.foot_positions(robot.default_joint_pos(torch.float64))
    xs = torch.linspace(-0.4, 0.4, 9, dtype=torch.float64)
    zs = torch.linspace(-0.48, 0.08, 8, dtype=torch.float64)
    gx, gz = torch.meshgrid(xs, zs, indexing="ij")
    targets = feet0.expand(gx.numel(), 4, 3).clone()
    targets[..., 0] += gx.reshape(-1, 1)
    targets[..., 2] = gz.reshape(-1, 1)
    dls = kin.reachable(targets, base_height=0.3)
    exact = kin.reachable(targets, base_height=0.3, method="casadi")
    assert 0.2 < exact.mask.float().mean() < 0.8  # the grid straddles the boundary
    disagree = dls.mask != exact.mask
    # a disagreement may only sit on the boundary: one path's residual within 1 mm of the tolerance
    near_boundary = ((dls.residual - 1e-3).abs() < 1e-3) | ((exact.residual - 1e-3).abs() < 1e-3)
    assert not (disagree & ~near_boundary).any()
    assert disagree.float().mean() < 0.02
    both = dls.mask & exact.mask
    assert (exact.residual[both] < 1e-6).all()


def test_closed_form_path_agrees_with_dls_off_the_tolerance_band(kin):
    g = torch.Generator().manual_seed(21)
    feet0 = kin.foot_positions(robot.default_joint_pos(torch.float64))
    targets = feet0 + 0.15 * torch.randn(3000, 4, 3, generator=g, dtype=torch.float64)
    fast = kin.reachable(targets, base_height=0.3, method="closed_form")
    full = kin.reachable(targets, base_height=0.3)
    # the closed form misses only targets the refinement brings within the 1 mm tolerance
    differ = fast.mask != full.mask
    assert not (fast.mask & ~full.mask).any()
    assert (full.residual[differ] <= 1e-3).all()
    reached = (kin.foot_positions(fast.joint_solution) - targets).norm(dim=-1)
    assert (reached[fast.mask] <= 1e-3).all()


def test_knee_constraints_cut_the_region(kin):
    feet0 = kin.foot_positions(robot.default_joint_pos(torch.float64))
    # a front foot pulled up to the hip's height, 0.3 m ahead, folds the knee below the foot
    high = feet0.clone()
    high[:, 2] = 0.0
    high[:, 0] = kin.hip_offset[:, 0] + 0.3
    free = kin.reachable(high[None], knee_clearance=-10.0)
    constrained = kin.reachable(high[None])
    assert free.mask[0, :2].all() and not constrained.mask[0, :2].any()
    assert (constrained.knee_clearance[0, :2] < 0).all()
    # the rear legs cannot swing that far forwards at all (thigh range starts at -0.52 rad)
    assert not free.mask[0, 2:].any()
    # the floor constraint only applies when the base height is known
    low_base = kin.reachable(feet0[None], base_height=0.12)
    assert kin.reachable(feet0[None]).mask.all() and not low_base.mask.any()


def test_heading_targets_to_base_level_and_tilted(kin):
    xy = torch.tensor([[0.2, 0.15], [0.2, -0.15], [-0.2, 0.15], [-0.2, -0.15]], dtype=torch.float64)
    level = kin.heading_targets_to_base(xy, base_height=0.3)
    assert torch.allclose(level[:, :2], xy)
    assert torch.allclose(level[:, 2], torch.full((4,), robot.FOOT_RADIUS - 0.3, dtype=torch.float64))
    rpy = torch.tensor([0.1, -0.2, 1.3], dtype=torch.float64)
    tilted = kin.heading_targets_to_base(xy, base_height=0.3, base_rpy=rpy)
    # back to the heading frame with the roll/pitch rotation: the yaw is not used
    rot = rpy_to_matrix(torch.tensor([0.1, -0.2, 0.0], dtype=torch.float64))
    back = tilted @ rot.T + torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)
    assert torch.allclose(back[:, :2], xy) and torch.allclose(back[:, 2], torch.full((4,), robot.FOOT_RADIUS, dtype=torch.float64))


def test_reachability_is_invariant_to_the_frame_it_is_posed_in(kin):
    """A stance posed in the heading frame with a tilted base is reachable iff the same joint
    solution reaches it: the tilt only changes which way 'up' is for the knee constraints."""
    q = walking_region_pose(50, seed=10)
    feet = kin.foot_positions(q)
    rpy = torch.tensor([0.15, -0.1, 0.0], dtype=torch.float64)
    res = kin.reachable(feet, base_rpy=rpy)
    assert res.mask.all() and torch.allclose(res.joint_solution, q, atol=1e-6)


def test_mirror_symmetry_of_left_and_right_legs(kin):
    q = walking_region_pose(40, seed=11)
    feet = kin.foot_positions(q)
    mirrored_q = q.reshape(40, 4, 3)[:, [1, 0, 3, 2]].clone()
    mirrored_q[..., 0] *= -1
    mirrored = kin.foot_positions(mirrored_q.reshape(40, 12))[:, [1, 0, 3, 2]]
    mirrored[..., 1] *= -1
    assert torch.allclose(mirrored, feet, atol=1e-12)


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "bad",
    [torch.zeros(5, 3, 3), torch.zeros(4, 2), torch.full((2, 4, 3), float("nan"))],
)
def test_bad_targets_raise(kin, bad):
    with pytest.raises(ValueError, match="foot_targets"):
        kin.reachable(bad)
    with pytest.raises(ValueError, match="foot_targets"):
        kin.inverse_kinematics(bad)


def test_bad_joint_pos_and_options_raise(kin):
    with pytest.raises(ValueError, match=r"q must have shape \[\.\.\., 12\]"):
        kin.foot_positions(torch.zeros(3, 11))
    with pytest.raises(ValueError, match="NaN"):
        kin.foot_positions(torch.full((12,), float("nan")))
    feet = kin.foot_positions(robot.default_joint_pos())[None]
    with pytest.raises(ValueError, match="method"):
        kin.reachable(feet, method="newton")
    with pytest.raises(ValueError, match="base_rpy"):
        kin.reachable(feet, base_rpy=torch.zeros(2))
    with pytest.raises(ValueError, match="foothold_xy"):
        kin.heading_targets_to_base(torch.zeros(4, 3), base_height=0.3)
    with pytest.raises(ValueError, match="base_height"):
        kin.heading_targets_to_base(torch.zeros(4, 2), base_height=-0.3)


# ---------------------------------------------------------------------------- centroidal momentum
def composite_inertia_from_mujoco(model, data, base_pos, base_quat, joint_pos):
    """I about the CoM (world axes) and the CoM, summed by hand over MuJoCo's bodies."""
    data.qpos[:3] = base_pos
    data.qpos[3:7] = base_quat
    data.qpos[7:] = joint_pos
    mujoco.mj_kinematics(model, data)
    masses = model.body_mass[1:]
    coms = data.xipos[1:]
    com = (masses[:, None] * coms).sum(0) / masses.sum()
    inertia = np.zeros((3, 3))
    for b in range(1, model.nbody):
        rot = data.ximat[b].reshape(3, 3)
        d = data.xipos[b] - com
        inertia += rot @ np.diag(model.body_inertia[b]) @ rot.T
        inertia += model.body_mass[b] * (d @ d * np.eye(3) - np.outer(d, d))
    return inertia, com


def test_centroidal_momentum_at_rest_is_zero(kin):
    q = random_joint_pos(6, seed=12)
    zeros3 = torch.zeros(6, 3, dtype=torch.float64)
    h = kin.centroidal_momentum(torch.randn(6, 3, dtype=torch.float64), random_quat(6, seed=13), q,
                                zeros3, zeros3, torch.zeros(6, 12, dtype=torch.float64))
    assert h.shape == (6, 6)
    assert h.abs().max() < 1e-12


def test_centroidal_momentum_of_a_spinning_base_is_inertia_times_omega(kin, mj):
    model, data = mj
    q = random_joint_pos(5, seed=14)
    quat = random_quat(5, seed=15)
    pos = torch.randn(5, 3, dtype=torch.float64)
    omega_body = torch.randn(5, 3, dtype=torch.float64)
    zeros = torch.zeros(5, 3, dtype=torch.float64)
    h = kin.centroidal_momentum(pos, quat, q, zeros, omega_body, torch.zeros(5, 12, dtype=torch.float64))
    inertia_pin, com_pin = kin.centroidal_inertia(pos, quat, q)
    omega_world = quat_rotate(quat, omega_body)
    for n in range(5):
        inertia, com = composite_inertia_from_mujoco(model, data, pos[n].numpy(), quat[n].numpy(),
                                                     q[n].numpy())
        assert np.allclose(inertia_pin[n].numpy(), inertia, atol=1e-9)
        assert np.allclose(com_pin[n].numpy(), com, atol=1e-12)
        assert np.allclose(h[n, 3:].numpy(), inertia @ omega_world[n].numpy(), atol=1e-9)
        # the base spins about its own origin, so the CoM moves with ω × (com − base)
        v_com = np.cross(omega_world[n].numpy(), com - pos[n].numpy())
        assert np.allclose(h[n, :3].numpy(), model.body_mass[1:].sum() * v_com, atol=1e-9)


def test_centroidal_momentum_of_a_translating_robot(kin):
    q = random_joint_pos(3, seed=16)
    quat = random_quat(3, seed=17)
    v_body = torch.tensor([[0.4, 0.0, 0.0]] * 3, dtype=torch.float64)
    zeros = torch.zeros(3, 3, dtype=torch.float64)
    h = kin.centroidal_momentum(zeros, quat, q, v_body, zeros, torch.zeros(3, 12, dtype=torch.float64))
    assert torch.allclose(h[:, :3], kin.total_mass * quat_rotate(quat, v_body))
    assert h[:, 3:].abs().max() < 1e-12
    assert math.isclose(kin.total_mass, 15.206408, rel_tol=1e-9)


def test_centroidal_momentum_bad_shapes_raise(kin):
    with pytest.raises(ValueError, match="base_pos"):
        kin.centroidal_momentum(torch.zeros(2, 3), torch.zeros(3, 4), torch.zeros(2, 12),
                                torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 12))
