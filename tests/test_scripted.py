"""The scripted walk: foot trajectories, IK targets, the TorchRL policy contract, and walking."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from semloco import keys, robot
from semloco.envs import EnvConfig, Go2Env
from semloco.geometry import quat_to_rpy, wrap_angle
from semloco.planning import foot_phases, raibert_footholds
from semloco.planning.transforms import FootholdPlannerConfig
from semloco.scripted import ScriptedWalk, ScriptedWalkConfig, make_scripted_env


@pytest.fixture(scope="module")
def walk() -> ScriptedWalk:
    return ScriptedWalk()


def plain(walk: ScriptedWalk, **changes) -> ScriptedWalk:
    """The walk without sway, lead, bias and preload: the bare geometric trajectory."""
    fields = dict(sway_gain=(0.0, 0.0), phase_lead=0.0, forward_bias=0.0, speed_gain=1.0,
                  stance_depth=0.0)
    return walk.with_config(**{**fields, **changes})


def phases(n: int) -> torch.Tensor:
    return torch.arange(n, dtype=torch.float64) / n


def forward_command(n: int, v: float = 0.4) -> torch.Tensor:
    c = torch.zeros(n, 3, dtype=torch.float64)
    c[:, 0] = v
    return c


# ---------------------------------------------------------------------------- trajectories
def test_three_feet_down_at_every_phase(walk):
    _, swing = walk.foot_targets(phases(400), forward_command(400))
    assert torch.all((~swing).sum(-1) == 3)


def test_stance_sweeps_back_at_the_commanded_speed(walk):
    w = plain(walk)
    c = w.config
    t = phases(2000)
    targets, swing = w.foot_targets(t, forward_command(2000, 0.4))
    dt_phase = 1.0 / 2000
    dx = (targets[1:, :, 0] - targets[:-1, :, 0]) / (dt_phase / c.frequency)      # m/s
    stance_both = ~swing[1:] & ~swing[:-1]
    assert torch.allclose(dx[stance_both], torch.full_like(dx[stance_both], -0.4), atol=1e-6)
    # lateral and vertical position do not move in stance
    dy = targets[1:, :, 1:] - targets[:-1, :, 1:]
    assert dy[stance_both].abs().max() < 1e-12


def test_swing_lands_on_the_raibert_point_and_lifts_by_the_apex(walk):
    w = plain(walk)
    c = w.config
    n = 4000
    t = phases(n)
    command = forward_command(n, 0.3)
    targets, swing = w.foot_targets(t, command)
    nominal = w.nominal_xy().expand(n, 4, 2)
    raibert = raibert_footholds(nominal, command, c.frequency, c.duty)
    phi = foot_phases(t, torch.tensor(c.phase_offsets, dtype=torch.float64))
    # first stance sample after touchdown (φ just above 0) is the Raibert point
    just_down = phi < 1.0 / n * c.frequency * 2
    assert (targets[..., :2][just_down] - raibert[just_down]).abs().max() < 1e-3
    # apex at mid-swing: s_feet · gain above the stance foot height
    progress = (phi - c.duty) / (1 - c.duty)
    mid = swing & ((progress - 0.5).abs() < 1e-3)
    stance_z = robot.FOOT_RADIUS - c.base_height
    apex = targets[..., 2][mid] - stance_z
    assert torch.allclose(apex, torch.full_like(apex, c.swing_height * c.swing_height_gain), atol=1e-6)
    assert torch.all(targets[..., 2][swing] >= stance_z - 1e-12)


def test_sway_moves_the_base_towards_the_support_triangle(walk):
    w = plain(walk, sway_gain=(1.0, 1.0), sway_lead=0.0)
    c = w.config
    # FL swings alone at mid-swing when its phase is (1 + d) / 2
    offsets = torch.tensor(c.phase_offsets, dtype=torch.float64)
    t = torch.tensor([(0.5 * (1 + c.duty) - offsets.sum()) % 1.0], dtype=torch.float64)
    phi = foot_phases(t, offsets)
    sway = w.sway_offset(phi)
    centroid = -(w.nominal_xy() - torch.tensor([c.stance_x_offset, 0.0], dtype=torch.float64))[0] / 3
    assert torch.allclose(sway[0], centroid, atol=1e-9)
    # the windows of the four feet sum to one: the sway stays on the triangle centroids' path
    shifts = w.sway_offset(foot_phases(phases(200), offsets))
    assert shifts.norm(dim=-1).max() <= centroid.norm() + 1e-9


def test_joint_targets_reach_the_foot_targets_without_feedforward(walk):
    w = walk.with_config(weight_feedforward=0.0, dynamics_feedforward=0.0)
    t = phases(64)
    command = forward_command(64, 0.4)
    q = w.joint_targets(t, command)
    targets, _ = w.foot_targets(t, command)
    assert (w.kin.foot_positions(q) - targets).abs().max() < 1e-9
    lower, upper = robot.joint_limits(torch.float64)
    assert torch.all((q >= lower) & (q <= upper))


def test_weight_feedforward_pushes_stance_legs_down(walk):
    base = walk.with_config(dynamics_feedforward=0.0, weight_feedforward=0.0)
    loaded = walk.with_config(dynamics_feedforward=0.0, weight_feedforward=1.0)
    t = phases(16)
    command = forward_command(16)
    q0, q1 = base.joint_targets(t, command), loaded.joint_targets(t, command)
    _, swing = base.foot_targets(t, command)
    # Jᵀ f / kp with f straight down: the feet of the feed-forward posture sit below the IK's
    drop = (walk.kin.foot_positions(q1) - walk.kin.foot_positions(q0))[..., 2]
    assert torch.all(drop[~swing] < -1e-3)
    assert torch.allclose(q1.reshape(16, 4, 3)[swing], q0.reshape(16, 4, 3)[swing])


def test_turning_command_mirrors_left_and_right(walk):
    w = plain(walk)
    t = phases(50)
    straight = torch.tensor([[0.2, 0.0, 0.0]], dtype=torch.float64).expand(50, 3)
    left = straight + torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)
    right = straight - torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)
    z, _ = w.foot_targets(t, straight)
    a, _ = w.foot_targets(t, left)
    b, _ = w.foot_targets(t, right)
    # a yaw command only moves the feet sideways, by opposite amounts for opposite rates,
    # and the front and rear feet in opposite directions (Raibert's ω·x_nom term)
    assert torch.allclose(a[..., 0], z[..., 0]) and torch.allclose(b[..., 0], z[..., 0])
    assert torch.allclose(a - z, -(b - z))
    assert (a - z).abs().amax() > 0.01
    # in stance a left turn (ω > 0) sweeps the front feet right and the rear feet left
    targets, swing = w.foot_targets(phases(400), left[:1].expand(400, 3))
    dy = targets[1:, :, 1] - targets[:-1, :, 1]
    stance = ~swing[1:] & ~swing[:-1]
    assert torch.all(dy[:, :2][stance[:, :2]] < 0) and torch.all(dy[:, 2:][stance[:, 2:]] > 0)


# ---------------------------------------------------------------------------- policy contract
def state(n: int, steps=None, command=None) -> TensorDict:
    td = TensorDict({keys.STEP_COUNT: torch.zeros(n, 1, dtype=torch.long) if steps is None else steps},
                    batch_size=[n])
    if command is not None:
        td[keys.COMMAND] = command
    return td


def test_policy_writes_a_float_action_per_env(walk):
    td = walk(state(5, torch.arange(5)[:, None] * 7))
    assert td["action"].shape == (5, 12) and td["action"].dtype == torch.float32
    target = robot.default_joint_pos() + robot.ACTION_SCALE * td["action"]
    assert torch.isfinite(target).all()


def test_policy_rows_are_independent_of_the_batch(walk):
    steps = torch.tensor([[0], [13], [40], [77]])
    command = torch.tensor([[0.4, 0, 0], [0.2, 0.1, 0.3], [0.0, 0, 0], [0.6, 0, -0.4]])
    batch = walk(state(4, steps, command))["action"]
    for i in range(4):
        alone = walk(state(1, steps[i:i + 1], command[i:i + 1]))["action"]
        assert torch.allclose(alone[0], batch[i], atol=1e-6)


def test_policy_prefers_the_gait_clock_and_defaults_the_command(walk):
    td = state(3)
    td[keys.GAIT_PHASE] = torch.tensor([[0.1], [0.5], [0.9]])
    from_clock = walk(td.clone())["action"]
    from_steps = walk(state(3))["action"]  # step_count 0 → phase 0 everywhere
    assert not torch.allclose(from_clock[1:], from_steps[1:])
    # the step-count phase matches the clock's where they agree
    steps = torch.tensor([[10]])
    clock = state(1)
    clock[keys.GAIT_PHASE] = torch.tensor([[10 * walk.config.frequency * robot.POLICY_DT % 1.0]])
    assert torch.allclose(walk(state(1, steps))["action"], walk(clock)["action"], atol=1e-5)
    explicit = walk(state(3, command=torch.tensor([[walk.config.forward_speed, 0.0, 0.0]] * 3)))
    assert torch.allclose(from_steps, explicit["action"])


def test_policy_bad_input(walk):
    with pytest.raises(KeyError, match="gait_phase"):
        walk(TensorDict({}, batch_size=[2]))
    with pytest.raises(ValueError, match="finite"):
        walk(state(2, command=torch.full((2, 3), float("nan"))))
    with pytest.raises(ValueError, match="frequency"):
        ScriptedWalkConfig(frequency=0.0)
    with pytest.raises(ValueError, match="duty"):
        ScriptedWalkConfig(duty=1.0)
    with pytest.raises(KeyError, match="foot_target_world"):
        ScriptedWalk(follow_planner=True, kinematics=walk.kin)(state(2))


# ---------------------------------------------------------------------------- on the real env
def walk_for(env, policy, seconds: float, command=None):
    td = env.reset()
    start = td[keys.BASE_POS][:, :2].clone()
    yaw0 = quat_to_rpy(td[keys.BASE_QUAT])[:, 2]
    yaw, turned = yaw0.clone(), torch.zeros_like(yaw0)
    fell = torch.zeros(env.batch_size, dtype=torch.bool)
    for _ in range(int(round(seconds / robot.POLICY_DT))):
        if command is not None:
            td[keys.COMMAND] = command
        td = env.step(policy(td))["next"]
        fell |= td["terminated"].reshape(-1)
        now = quat_to_rpy(td[keys.BASE_QUAT])[:, 2]
        turned += wrap_angle(now - yaw)
        yaw = now
    d = td[keys.BASE_POS][:, :2] - start
    forward = d[:, 0] * torch.cos(yaw0) + d[:, 1] * torch.sin(yaw0)
    return forward / seconds, turned / seconds, fell


def test_walks_forward_on_the_env_without_falling(walk):
    env = Go2Env(EnvConfig(num_envs=4, obstacle_mode="none", seed=0, nthread=2))
    speed, _, fell = walk_for(env, walk, 5.0, torch.tensor([[0.4, 0.0, 0.0]] * 4))
    env.close()
    assert not fell.any()
    assert speed.mean() > 0.15
    assert speed.mean() < 0.6


def test_turns_the_commanded_way_on_the_env(walk):
    env = Go2Env(EnvConfig(num_envs=2, obstacle_mode="none", seed=1, nthread=2))
    command = torch.tensor([[0.3, 0.0, 0.5], [0.3, 0.0, -0.5]])
    _, yaw_rate, fell = walk_for(env, walk, 3.0, command)
    env.close()
    assert not fell.any()
    assert yaw_rate[0] > 0.15 and yaw_rate[1] < -0.15


def test_follows_the_planner_among_virtual_obstacles():
    policy = ScriptedWalk(follow_planner=True)
    env = make_scripted_env(policy.config, EnvConfig(num_envs=3, obstacle_mode="virtual", density=15.0,
                                                     seed=2, nthread=2))
    td = env.reset()
    offsets, fell = [], torch.zeros(3, dtype=torch.bool)
    for _ in range(150):
        td = env.step(policy(td))["next"]
        fell |= td["terminated"].reshape(-1)
        offsets.append(policy._stand_offset.clone())
    env.close()
    offsets = torch.stack(offsets)
    assert not fell.any()
    # footholds moved off their Raibert points by the grid search, within its half-width
    moved = offsets.norm(dim=-1) > 0.015
    assert moved.any()
    planner = FootholdPlannerConfig()
    assert offsets.abs().max() < (planner.grid_size - 1) / 2 * planner.resolution + 0.03
    assert math.isfinite(float(offsets.sum()))


# ---------------------------------------------------------------------------- planned walk
def _touchdown_errors(policy, env_config, steps=300, skip=50):
    from semloco.benchmark.metrics import FootstepCounter

    env = make_scripted_env(policy.config, env_config)
    n = env_config.num_envs
    td = env.reset()
    counter, errors, fell, speed = FootstepCounter(n), [], torch.zeros(n, dtype=torch.bool), []
    for i in range(steps):
        td = env.step(policy(td))["next"]
        fell |= td["terminated"].reshape(-1)
        events = counter.update(td[keys.FOOT_CONTACT], td[keys.FOOT_OBSTACLE_CONTACT])
        if i >= skip:
            miss = (td[keys.FOOT_POS][..., :2] - td[keys.FOOT_TARGET_WORLD]).norm(dim=-1)
            errors.append(miss[events.touchdown])
            speed.append(td[keys.BASE_LIN_VEL][:, 0].mean())
    env.close()
    return torch.cat(errors), fell, float(torch.stack(speed).mean())


def test_planned_walk_lands_on_its_targets_on_flat_ground():
    from semloco.scripted import PlannedWalk

    errors, fell, speed = _touchdown_errors(PlannedWalk(), EnvConfig(num_envs=6, obstacle_mode="none", seed=1,
                                                                     nthread=2))
    assert not fell.any() and errors.numel() > 200
    assert float(errors.median()) <= 0.015                      # the open-loop walk misses by ~5 cm
    assert 0.3 < speed < 0.5                                     # at the 0.4 m/s command


def test_planned_walk_needs_the_planner_keys():
    from semloco.scripted import PlannedWalk

    with pytest.raises(KeyError, match="foot_target_world"):
        PlannedWalk()(state(2))
    with pytest.raises(ValueError, match="swing_feedback"):
        PlannedWalk(swing_feedback=-1.0)
    with pytest.raises(ValueError, match="detour_height"):
        PlannedWalk(detour_height=-0.01)


def test_planned_walk_signature_tells_its_options_apart():
    from semloco.scripted import PlannedWalk

    walk = PlannedWalk()
    assert walk.signature() == PlannedWalk().signature()
    assert walk.signature() != PlannedWalk(detour_height=None).signature()
    assert walk.with_config(frequency=2.0).options() == walk.options()
    assert walk.signature() != walk.with_config(frequency=2.0).signature()
    assert ScriptedWalk().signature() != ScriptedWalk(follow_planner=True).signature()


def test_planned_walk_detours_act_through_the_tall_boxes_only():
    from semloco.scripted import PlannedWalk

    detour, straight, unseeing = PlannedWalk(), PlannedWalk(detour_height=None), PlannedWalk()
    env = make_scripted_env(detour.config, EnvConfig(num_envs=4, density=25.0, obstacle_mode="virtual", seed=3,
                                                      nthread=1))
    td = env.reset()
    differ = 0
    for _ in range(80):
        a = detour(td.clone()).get("action")
        b = straight(td.clone()).get("action")
        # the same walk without the obstacle boxes in its input swings straight
        torch.testing.assert_close(unseeing(td.clone().exclude(keys.OBSTACLE_AABB)).get("action"), b)
        differ += int(not torch.equal(a, b))
        td = env.step(td.set("action", a))["next"]
    env.close()
    assert differ > 5                                 # among 25 boxes/m² swings go around some
