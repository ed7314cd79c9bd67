"""Reward terms against hand-computed values, and the multiplicative combination."""

from __future__ import annotations

import math

import pytest
import torch

from semloco.rl import rewards as R


def test_velocity_tracking_hand_computed():
    v = torch.tensor([[0.3, 0.1]])
    c = torch.tensor([[0.4, 0.0]])
    # ‖(−0.1, 0.1)‖² = 0.02 → exp(−0.02/0.25); yaw error 0.2 → exp(−0.04/0.25)
    expected = math.exp(-0.02 / 0.25) + math.exp(-0.04 / 0.25)
    got = R.velocity_tracking_exp(v, c, torch.tensor([0.5]), torch.tensor([0.3]), sigma_lin=0.25, sigma_ang=0.25)
    assert got.item() == pytest.approx(expected, rel=1e-6)
    assert R.lin_vel_xy_exp(c, c, 0.25).item() == 1.0


def test_foothold_tracking_counts_swing_feet_only():
    foot = torch.zeros(1, 4, 2)
    target = torch.tensor([[[0.1, 0.0], [0.0, 0.0], [0.0, 0.2], [5.0, 5.0]]])
    swing = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    got = R.foothold_tracking_exp(foot, target, swing, sigma=0.01)
    assert got.item() == pytest.approx(math.exp(-0.01 / 0.01) + 1.0, rel=1e-6)


def test_clearance_penalty_is_zero_above_and_quadratic_below_the_reference():
    ref = torch.full((1, 4), 0.10)
    swing = torch.ones(1, 4)
    above = torch.tensor([[0.10, 0.12, 0.5, 0.2]])
    assert R.foot_clearance_relu(above, ref, swing).item() == 0.0
    for d in (0.01, 0.02, 0.04):
        below = torch.tensor([[0.10 - d, 0.2, 0.2, 0.2]])
        assert R.foot_clearance_relu(below, ref, swing).item() == pytest.approx(d * d, rel=1e-5)
    # stance feet never cost, however low
    assert R.foot_clearance_relu(torch.zeros(1, 4), ref, torch.zeros(1, 4)).item() == 0.0
    # the strict ablation costs on both sides
    assert R.foot_height_l2(torch.full((1, 4), 0.13), ref, swing).item() == pytest.approx(4 * 0.03**2, rel=1e-5)


def test_penalty_terms_hand_computed():
    tau = torch.tensor([[1.0, -2.0] + [0.0] * 10])
    assert R.joint_torque_l2(tau).item() == 5.0
    assert R.action_rate_l2(torch.ones(1, 12), torch.zeros(1, 12)).item() == 12.0
    contact = torch.tensor([[True, True, False, False]])
    swing = torch.tensor([[0.0, 1.0, 1.0, 0.0]])
    # FL ok (stance, down), FR down in swing, RL ok (swing, up), RR up in stance → 2
    assert R.gait_contact_mismatch(contact, swing).item() == 2.0
    assert R.orientation_l2(torch.tensor([[0.1, -0.2, -0.97]])).item() == pytest.approx(0.05)
    q = torch.zeros(1, 12)
    q[0, 0] = 0.95
    lo, hi = -torch.ones(12), torch.ones(12)
    assert R.joint_limit_relu(q, lo, hi, soft_fraction=0.9).item() == pytest.approx(0.05, abs=1e-6)
    slip = R.foot_slip_l2(torch.tensor([[[0.1, 0.0], [0.3, 0.4], [1.0, 1.0], [0.0, 0.0]]]),
                          torch.tensor([[True, True, False, True]]))
    assert slip.item() == pytest.approx(0.01 + 0.25)


def test_multiplicative_reward_is_bounded_by_primary():
    g = torch.Generator().manual_seed(0)
    primary = torch.rand(1000, generator=g) * 3
    penalty = torch.rand(1000, generator=g) * 5
    r = R.combine(primary, penalty, penalty_scale=1.0)
    assert (r <= primary).all() and (r >= 0).all()
    assert torch.allclose(R.combine(primary, torch.zeros(1000), 1.0), primary)
    assert R.combine(torch.tensor([2.0]), torch.tensor([1.0]), 0.5).item() == pytest.approx(2 * math.exp(-0.5))


def test_reward_config_validation():
    with pytest.raises(ValueError, match="unknown inputs"):
        R.RewardTerm(R.joint_torque_l2, 1.0, ("torques",))
    with pytest.raises(ValueError, match="weight"):
        R.RewardTerm(R.joint_torque_l2, -1.0, ("torque",))
    cfg = R.RewardConfig().with_weight("foothold_tracking_exp", 0.0)
    assert dict((t.name, t.weight) for t in cfg.primary)["foothold_tracking_exp"] == 0.0
    with pytest.raises(ValueError, match="no reward term"):
        R.RewardConfig().with_weight("nope", 1.0)


def test_touchdown_reward_pays_landing_feet_for_where_they_landed():
    foot = torch.zeros(1, 4, 2)
    target = torch.tensor([[[0.02, 0.0], [0.0, 0.0], [0.0, 0.0], [0.3, 0.0]]])
    landed = torch.tensor([[1.0, 1.0, 0.0, 1.0]])
    got = R.foothold_touchdown_exp(foot, target, landed, sigma=0.0004)
    # FL 2 cm off: e^-1; FR on target: 1; RL not landing; RR 30 cm off: ~0
    assert got.item() == pytest.approx(math.exp(-1.0) + 1.0, rel=1e-5)


def test_late_swing_tracking_ignores_the_early_swing():
    foot = torch.zeros(1, 4, 2)
    target = torch.tensor([[[0.05, 0.0]] * 4])
    progress = torch.tensor([[0.2, 0.59, 0.6, 0.9]])
    got = R.foothold_late_swing_exp(foot, target, progress, sigma=0.0025, start=0.6)
    assert got.item() == pytest.approx(2 * math.exp(-1.0), rel=1e-5)


def test_the_reward_transform_detects_touchdowns_after_two_steps_in_the_air():
    from tensordict import TensorDict

    from semloco import keys
    from semloco.rl.transforms import MultiplicativeReward

    t = MultiplicativeReward()
    contacts = [[1, 1, 1, 1], [0, 1, 1, 1], [1, 1, 1, 1], [0, 1, 1, 1], [0, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1]]
    seen = [t._touchdown(TensorDict({keys.FOOT_CONTACT: torch.tensor([c], dtype=torch.bool)}, [1]))[0, 0].item()
            for c in contacts]
    assert seen == [0, 0, 0, 0, 0, 1, 0]          # one step up is chatter; two steps up, then down, a landing
