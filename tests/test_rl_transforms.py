"""The RL transforms alone, in a Compose, inside the env under check_env_specs, and batched."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from semloco import keys, robot
from semloco.envs import EnvConfig, Go2Env
from semloco.envs.go2_env import _foot_overlaps
from semloco.perception.transform import TerrainMaps
from semloco.planning.gait import BehaviourParams
from semloco.planning.transforms import FootholdPlanner
from semloco.rl import observation as ob
from semloco.rl import rewards as R
from semloco.rl.commands import CommandConfig, DensityConfig, DensityCurriculum, GridCurriculum, VelocityCommand
from semloco.rl.task import TaskConfig, ablate, make_env
from semloco.rl.transforms import MultiplicativeReward, ObservationConfig, PolicyObservation


def _state(n: int, g: torch.Generator) -> TensorDict:
    """A hand-made post-step TensorDict with every key the reward reads."""
    beh = BehaviourParams().to_vector().expand(n, 13).clone()
    return TensorDict({
        keys.BASE_QUAT: torch.tensor([1.0, 0, 0, 0]).expand(n, 4).clone(),
        keys.BASE_LIN_VEL: torch.rand(n, 3, generator=g),
        keys.BASE_ANG_VEL: torch.rand(n, 3, generator=g),
        keys.BASE_POS: torch.rand(n, 3, generator=g),
        keys.COMMAND: torch.rand(n, 3, generator=g),
        keys.FOOT_POS: torch.rand(n, 4, 3, generator=g) * 0.1,
        keys.FOOT_VEL: torch.rand(n, 4, 3, generator=g),
        keys.FOOT_TARGET_WORLD: torch.rand(n, 4, 2, generator=g) * 0.1,
        keys.FOOT_SWING: torch.rand(n, 4, generator=g) < 0.3,
        keys.SWING_PROGRESS: torch.rand(n, 4, generator=g),
        keys.BEHAVIOUR: beh,
        keys.JOINT_TORQUE: torch.randn(n, 12, generator=g),
        keys.JOINT_VEL: torch.randn(n, 12, generator=g),
        keys.JOINT_POS: robot.default_joint_pos().expand(n, 12).clone(),
        keys.BODY_CONTACT: torch.rand(n, 13, generator=g) < 0.1,
        keys.FOOT_CONTACT: torch.rand(n, 4, generator=g) < 0.7,
        keys.FOOT_OBSTACLE_CONTACT: torch.zeros(n, 4, dtype=torch.bool),
        keys.PROJECTED_GRAVITY: torch.tensor([0.0, 0.0, -1.0]).expand(n, 3).clone(),
    }, batch_size=[n])


def test_multiplicative_reward_alone_hand_computed():
    cfg = R.RewardConfig(
        primary=(R.RewardTerm(R.velocity_tracking_exp, 2.0, ("lin_vel_xy", "command_xy", "ang_vel_z", "command_z"),
                              {"sigma_lin": 0.25, "sigma_ang": 0.25}),),
        penalties=(R.RewardTerm(R.joint_torque_l2, 0.1, ("torque",)),),
        penalty_scale=0.5,
    )
    tr = MultiplicativeReward(cfg)
    nxt = _state(1, torch.Generator().manual_seed(0))
    nxt[keys.BASE_LIN_VEL] = torch.tensor([[0.3, 0.0, 0.0]])
    nxt[keys.BASE_ANG_VEL] = torch.tensor([[0.0, 0.0, 0.1]])
    nxt[keys.COMMAND] = torch.tensor([[0.4, 0.0, 0.0]])
    nxt[keys.JOINT_TORQUE] = torch.tensor([[1.0, 2.0] + [0.0] * 10])
    out = tr._step(TensorDict({"action": torch.zeros(1, 12)}, [1]), nxt)
    r_vel = math.exp(-0.01 / 0.25) + math.exp(-0.01 / 0.25)
    expected = 2.0 * r_vel * math.exp(-0.5 * 0.1 * 5.0)
    assert out["reward"].item() == pytest.approx(expected, rel=1e-5)
    assert out["reward_terms", "joint_torque_l2"].item() == pytest.approx(0.5, rel=1e-6)
    assert out["reward_terms", "primary"].item() == pytest.approx(2.0 * r_vel, rel=1e-6)


def test_multiplicative_reward_guards_nan_and_checks_shapes():
    bad = R.RewardConfig(primary=(R.RewardTerm(R.joint_torque_l2, 1.0, ("torque",)),), penalties=())
    tr = MultiplicativeReward(bad)
    nxt = _state(2, torch.Generator().manual_seed(1))
    nxt[keys.JOINT_TORQUE][1, 0] = float("nan")
    out = tr._step(TensorDict({"action": torch.zeros(2, 12)}, [2]), nxt)
    assert torch.isfinite(out["reward"]).all() and out["reward"][1].item() == 0.0
    assert tr.nan_counts["joint_torque_l2"] == 1

    def wrong_shape(torque):
        return torque  # [N, 12] instead of [N]

    tr = MultiplicativeReward(R.RewardConfig(primary=(R.RewardTerm(wrong_shape, 1.0, ("torque",)),), penalties=()))
    with pytest.raises(ValueError, match="wrong_shape returned shape"):
        tr._step(TensorDict({"action": torch.zeros(2, 12)}, [2]), _state(2, torch.Generator().manual_seed(1)))


def test_the_nan_guard_counts_each_term_and_leaves_the_others_as_they_are():
    """One non-finite check per group of terms; where it trips, every term is cleaned and counted
    on its own, and the finite ones keep their values."""
    terms = (R.RewardTerm(R.joint_torque_l2, 1.0, ("torque",)), R.RewardTerm(R.joint_vel_l2, 1.0, ("joint_vel",)),
             R.RewardTerm(R.action_rate_l2, 1.0, ("action", "previous_action")))
    tr = MultiplicativeReward(R.RewardConfig(primary=(), penalties=terms))
    nxt = _state(3, torch.Generator().manual_seed(2))
    nxt[keys.JOINT_TORQUE][0, 0] = float("inf")
    nxt[keys.JOINT_VEL][1, 3] = float("nan")
    nxt[keys.JOINT_VEL][2, 3] = float("nan")
    vel = nxt[keys.JOINT_VEL].clone()
    out = tr._step(TensorDict({"action": torch.ones(3, 12)}, [3]), nxt)
    assert tr.nan_counts == {"joint_torque_l2": 1, "joint_vel_l2": 2, "action_rate_l2": 0}
    torque = out["reward_terms", "joint_torque_l2"][:, 0]
    assert torque[0].item() == 0.0 and torque[1].item() == pytest.approx(float(nxt[keys.JOINT_TORQUE][1].square().sum()))
    joint = out["reward_terms", "joint_vel_l2"][:, 0]
    assert joint[1].item() == 0.0 and joint[2].item() == 0.0
    assert joint[0].item() == pytest.approx(float(vel[0].square().sum()))
    assert torch.equal(out["reward_terms", "action_rate_l2"][:, 0], torch.full((3,), 12.0))


def test_heading_velocity_rotates_by_yaw_only_and_reads_the_envs_yaw():
    """Base tilted by pitch under a yaw of 0.6 rad: the body-frame velocity goes to world by the
    whole rotation and back by the yaw alone; the yaw of ``keys.BASE_POSE`` gives the same numbers."""
    from semloco.geometry import quat_rotate, quat_to_rpy
    from semloco.rl.commands import heading_velocity

    yaw, pitch = 0.6, 0.3
    q_yaw = torch.tensor([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    q_pitch = torch.tensor([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    w1, v1, w2, v2 = q_yaw[0], q_yaw[1:], q_pitch[0], q_pitch[1:]
    quat = torch.cat([(w1 * w2 - v1 @ v2)[None], w1 * v2 + w2 * v1 + torch.linalg.cross(v1, v2)])[None]
    body = torch.tensor([[0.5, 0.0, 0.0]])
    td = TensorDict({keys.BASE_QUAT: quat, keys.BASE_LIN_VEL: body, keys.BASE_ANG_VEL: torch.tensor([[0.0, 0.0, 0.2]])}, [1])
    lin, ang = heading_velocity(td)
    # body x under pitch θ points (cos θ, 0, -sin θ) in the yawed frame: heading-frame xy (0.5 cos θ, 0)
    assert lin[0].tolist() == pytest.approx([0.5 * math.cos(pitch), 0.0], abs=1e-6)
    assert ang[0].item() == pytest.approx(0.2 * math.cos(pitch), abs=1e-6)
    td[keys.BASE_POSE] = torch.cat([torch.zeros(1, 2), quat_to_rpy(quat)[:, 2:]], -1)
    lin_pose, ang_pose = heading_velocity(td)
    assert torch.equal(lin_pose, lin) and torch.equal(ang_pose, ang)
    # the pose's yaw is the one used: a pose turned by a further 90° turns the heading frame with it
    td[keys.BASE_POSE][:, 2] += math.pi / 2
    lin_turned, _ = heading_velocity(td)
    assert lin_turned[0].tolist() == pytest.approx([0.0, -0.5 * math.cos(pitch)], abs=1e-6)
    assert quat_rotate(quat, body)[0, 2].item() == pytest.approx(-0.5 * math.sin(pitch), abs=1e-6)


def test_reward_is_batched_consistently():
    g = torch.Generator().manual_seed(3)
    nxt = _state(6, g)
    action = torch.randn(6, 12, generator=g)
    full = MultiplicativeReward()._step(TensorDict({"action": action}, [6]), nxt.clone())["reward"]
    for i in range(6):
        one = MultiplicativeReward()._step(TensorDict({"action": action[i:i + 1]}, [1]), nxt[i:i + 1].clone())["reward"]
        assert torch.allclose(one, full[i:i + 1], rtol=1e-6)


def test_policy_observation_alone_shifts_the_action_history():
    tr = PolicyObservation(ObservationConfig(noise=False))
    n = 2
    td = _state(n, torch.Generator().manual_seed(4))
    td[keys.MAPS] = torch.zeros(n, 2, 30, 24)
    td[keys.MAPS][:, 0, 0, 0] = 1.0  # 1 m tall: clipped to 0.3 m, × 5
    td[keys.MAPS][:, 1, 0, 0] = 0.7
    reset = tr._reset(None, td.clone())
    assert (reset[ob.OBS_PROPRIO][:, -24:] == 0).all()
    a1, a2 = torch.ones(n, 12), 2 * torch.ones(n, 12)
    s1 = tr._step(TensorDict({"action": a1}, [n]), td.clone())
    s2 = tr._step(TensorDict({"action": a2}, [n]), td.clone())
    assert torch.equal(s1[ob.OBS_PROPRIO][:, -24:-12], a1) and (s1[ob.OBS_PROPRIO][:, -12:] == 0).all()
    assert torch.equal(s2[ob.OBS_PROPRIO][:, -24:-12], a2) and torch.equal(s2[ob.OBS_PROPRIO][:, -12:], a1)
    assert torch.allclose(s2[ob.OBS_PROPRIO][:, :3], td[keys.BASE_ANG_VEL] * 0.25)
    assert s2[ob.OBS_MAPS][0, 0, 0, 0].item() == pytest.approx(1.5)
    assert s2[ob.OBS_MAPS][0, 1, 0, 0].item() == pytest.approx(0.7)
    assert torch.allclose(s2[ob.OBS_COMMAND], td[keys.COMMAND] * torch.tensor([2.0, 2.0, 0.25]))


def test_grid_curriculum_grows_around_well_tracked_cells():
    cfg = CommandConfig(ranges=((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)), initial=((0.0, 0.25), (0.0, 0.25), (0.0, 0.25)),
                        bins=(8, 8, 8))
    cur = GridCurriculum(cfg)
    assert int((cur.weights > 0).sum()) == 1  # exactly the cell [0, 0.25)^3
    cmd, cell = cur.sample(100, torch.Generator().manual_seed(0))
    assert ((cmd >= 0) & (cmd <= 0.25)).all()
    cur.update(cell[:1], torch.tensor([0.9]), torch.tensor([0.9]))
    assert int((cur.weights > 0).sum()) == 27 and cur.weights.max() == 1.0
    assert torch.isclose(cur.weights[cur.weights > 0].min(), torch.tensor(0.2))
    before = cur.weights.clone()
    cur.update(cell[:1], torch.tensor([0.5]), torch.tensor([0.9]))  # below the threshold: nothing
    assert torch.equal(before, cur.weights)


def test_density_curriculum_moves_levels_by_tracking():
    d = DensityCurriculum(DensityConfig(start=2.0, maximum=10.0, levels=5), num_envs=3)
    assert d.density.tolist() == [2.0, 2.0, 2.0]
    d.update(torch.tensor([True, True, False]), torch.tensor([0.9, 0.1, 0.9]))
    assert d.density.tolist() == [4.0, 2.0, 2.0]


def _small_task(**kw) -> TaskConfig:
    env = EnvConfig(num_envs=3, nthread=1, obstacle_mode="virtual", density=8.0)
    return replace(TaskConfig(env=env), **kw)


@pytest.mark.parametrize("slim", [True, False])
def test_full_chain_passes_check_env_specs(slim):
    check_env_specs(make_env(_small_task(slim_output=slim)))


@pytest.mark.parametrize("ablation", ["blind", "strict-clearance", "no-semantic"])
def test_ablation_chains_pass_check_env_specs(ablation):
    env = make_env(ablate(_small_task(), ablation))
    check_env_specs(env)
    td = env.rollout(3)
    if ablation == "blind":
        assert (td[ob.OBS_MAPS] == 0).all() and (td["next", "reward_terms", "foothold_tracking_exp"] == 0).all()
    if ablation == "no-semantic":
        assert (td[ob.OBS_MAPS][:, :, 1] == 0).all()


def test_grid_curriculum_samples_zero_commands_without_touching_the_generator():
    g = torch.Generator().manual_seed(0)
    cmd, cell = GridCurriculum(CommandConfig()).sample(0, g)
    assert cmd.shape == (0, 3) and cell.shape == (0,)
    assert torch.equal(g.get_state(), torch.Generator().manual_seed(0).get_state())


def test_velocity_command_in_a_compose_on_the_real_env():
    base = Go2Env(EnvConfig(num_envs=4, nthread=1, obstacle_mode="none"))
    env = TransformedEnv(base, Compose(VelocityCommand(CommandConfig(fixed=(0.4, 0.0, 0.1)))))
    check_env_specs(env)
    td = env.rollout(5)
    assert torch.allclose(td["next", keys.COMMAND], torch.tensor([0.4, 0.0, 0.1]))


def test_density_curriculum_transform_sets_the_env_density():
    task = _small_task(density=DensityConfig(start=1.0, maximum=9.0, levels=3))
    env = make_env(task)
    env.reset()
    assert torch.allclose(env.base_env.density, torch.tensor(1.0))
    check_env_specs(env)


def test_foothold_observation_is_each_target_relative_to_its_foot_in_the_heading_frame():
    tr = PolicyObservation(ObservationConfig(noise=False, footholds=True))
    n = 2
    td = _state(n, torch.Generator().manual_seed(5))
    td[keys.MAPS] = torch.zeros(n, 2, 30, 24)
    td[keys.BASE_POSE] = torch.tensor([[1.0, 2.0, 0.0], [1.0, 2.0, math.pi / 2]])
    td[keys.FOOT_POS] = torch.tensor([1.2, 2.1, 0.02]).expand(n, 4, 3).clone()
    td[keys.FOOT_TARGET_WORLD] = torch.tensor([1.3, 2.1]).expand(n, 4, 2).clone()   # 10 cm along world x
    td[keys.FOOT_TARGET_SAFE] = torch.tensor([True, False, True, True]).expand(n, 4).clone()
    out = tr._reset(None, td.clone())[ob.OBS_FOOTHOLDS]
    assert out.shape == (n, ob.FOOTHOLD_DIM)
    # yaw 0: +x of the heading frame; yaw 90°: world +x is the heading frame's −y; × 5
    torch.testing.assert_close(out[0, :8].view(4, 2), torch.tensor([[0.5, 0.0]] * 4))
    torch.testing.assert_close(out[1, :8].view(4, 2), torch.tensor([[0.0, -0.5]] * 4), atol=1e-6, rtol=0)
    assert out[:, 8:].tolist() == [[1.0, 0.0, 1.0, 1.0]] * 2


def test_an_actor_with_foothold_inputs_reads_them_and_the_chain_writes_them():
    from semloco.rl.networks import Actor, NetworkConfig

    task = _small_task(observation=ObservationConfig(footholds=True))
    env = make_env(task)
    check_env_specs(env)
    td = env.reset()
    actor = Actor(NetworkConfig(actor_hidden=(16,), estimator_hidden=(8,), map_channels=(2, 2), map_features=4,
                                foothold_inputs=True))
    assert actor.in_keys[-1] == ob.OBS_FOOTHOLDS
    loc, _ = actor(*[td[k] for k in actor.in_keys])
    assert loc.shape == (3, 12)
    with pytest.raises(ValueError, match="footholds"):
        actor(*[td[k] for k in actor.in_keys[:-1]])


@pytest.mark.parametrize("map_source", ["true", "sensor"])
def test_a_partial_reset_plans_and_maps_the_reset_envs_as_the_whole_batch_would(map_source):
    """The maps and the planner compute a partial reset for the reset envs only; their rows must
    equal a computation over the whole batch, the other envs must keep their last step, and the
    planner's cache must stay that of the whole batch."""
    task = _small_task(slim_output=False, map_source=map_source,
                       env=EnvConfig(num_envs=6, nthread=1, obstacle_mode="virtual", density=12.0))
    env = make_env(task)
    planner = next(t for t in env.transform if isinstance(t, FootholdPlanner))
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        td["action"] = 0.3 * torch.randn(6, robot.NUM_JOINTS, generator=g)
        td = env.step_mdp(env.step(td))
    before = td.clone()
    mask = torch.tensor([False, True, False, False, True, False])
    td["_reset"] = mask[:, None]
    out = env.reset(td)

    assert not torch.equal(out[keys.BASE_POSE][mask], before[keys.BASE_POSE][mask])  # new episodes
    for key in (keys.MAPS_TRUE, keys.MAPS, keys.FOOT_TARGET_WORLD, keys.FOOT_TARGET_SAFE, keys.BASE_POSE,
                keys.FOOT_OBSTACLE_CONTACT):
        assert torch.equal(out[key][~mask], before[key][~mask]), key
    whole = TerrainMaps("true").forward(out.clone())[keys.MAPS_TRUE]
    assert torch.equal(out[keys.MAPS_TRUE][mask], whole[mask])
    if map_source == "true":
        assert torch.equal(out[keys.MAPS], out[keys.MAPS_TRUE])
    else:  # each reset env sees a noisy frame of its own scene, not of the other reset env's
        truth = out[keys.MAPS_TRUE][mask, 0]
        seen = out[keys.MAPS][mask, 0]
        own = (seen - truth).abs().mean((-1, -2))
        swapped = (seen - truth.flip(0)).abs().mean((-1, -2))
        assert (own < swapped).all() and (own < 0.03).all()
    # (a spawn is clear of every box, so these rows hold no overlap: the check guards the shape and rows)
    assert torch.equal(out[keys.FOOT_OBSTACLE_CONTACT][mask],
                       _foot_overlaps(out[keys.FOOT_POS], env.base_env.obstacles)[mask])
    world, safe, _ = FootholdPlanner(task.planner).plan(out)
    assert torch.equal(out[keys.FOOT_TARGET_WORLD][mask], world[mask])
    assert torch.equal(out[keys.FOOT_TARGET_SAFE][mask], safe[mask])

    # One step on: the other envs' held targets are the ones they had before the reset ...
    out["action"] = torch.zeros(6, robot.NUM_JOINTS)
    nxt = env.step(out)["next"]
    late = nxt[keys.SWING_PROGRESS] >= task.planner.freeze_progress
    held = (~nxt[keys.FOOT_SWING] | late) & ~mask[:, None]
    assert held.any()
    assert torch.equal(nxt[keys.FOOT_TARGET_WORLD][held], before[keys.FOOT_TARGET_WORLD][held])
    # ... and the planner's cached vetoes are those a planner without a cache computes.
    fresh = FootholdPlanner(task.planner)
    for got, want in zip(planner.plan(nxt), fresh.plan(nxt)):
        assert torch.equal(got, want)
    assert torch.equal(planner._veto, fresh._veto) and torch.equal(planner._veto_key, fresh._veto_key)
