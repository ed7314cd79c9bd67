"""GaitClock and FootholdPlanner transforms: alone, composed, under check_env_specs, batched,
with partial resets, against a stand-in env and against the real Go2Env."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, Transform
from torchrl.envs.utils import check_env_specs

from semloco import keys
from semloco.geometry import MAP_SHAPE, map_cell_centres, world_to_heading
from semloco.planning import (
    BehaviourParams,
    foot_phases,
    map_collisions,
    nominal_footholds,
    predict_base_pose,
    raibert_footholds,
    time_to_touchdown,
)
from semloco.planning.transforms import (
    BehaviourRanges,
    FootholdPlanner,
    FootholdPlannerConfig,
    GaitClock,
    GaitClockConfig,
)
from semloco.robot import POLICY_DT

COMMAND = (0.4, 0.0, 0.3)


class StandInEnv(EnvBase):
    """A base that moves exactly at a fixed heading-frame twist, with a fixed obstacle list."""

    def __init__(self, num_envs: int = 3, num_boxes: int = 2, twist=COMMAND, boxes=None,
                 maps=None):
        super().__init__(batch_size=torch.Size([num_envs]))
        n = num_envs
        self.twist = torch.tensor(twist).expand(n, 3)
        self.boxes = (boxes if boxes is not None
                      else torch.tensor([[5.0, 5.0, 5.1, 5.1]]).expand(n, num_boxes, 4)).clone()
        self.box_valid = torch.ones(self.boxes.shape[:2], dtype=torch.bool)
        self.maps = maps if maps is not None else torch.zeros(n, 2, *MAP_SHAPE)
        self.start_pose = torch.stack([torch.arange(n, dtype=torch.float32),
                                       -torch.arange(n, dtype=torch.float32),
                                       0.4 * torch.arange(n, dtype=torch.float32) - 0.3], -1)
        self.pose = self.start_pose.clone()
        k = self.boxes.shape[1]
        self.observation_spec = Composite(
            {keys.BASE_POSE: Unbounded(shape=(n, 3)),
             keys.OBSTACLE_AABB: Unbounded(shape=(n, k, 4)),
             keys.OBSTACLE_VALID: Categorical(2, shape=(n, k), dtype=torch.bool),
             keys.MAPS: Unbounded(shape=(n, 2, *MAP_SHAPE))}, shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, 12))
        self.reward_spec = Unbounded(shape=(n, 1))
        self.done_spec = Composite(
            {name: Categorical(2, shape=(n, 1), dtype=torch.bool)
             for name in ("done", "terminated", "truncated")}, shape=(n,))

    def _observe(self) -> TensorDict:
        return TensorDict({keys.BASE_POSE: self.pose.clone(), keys.OBSTACLE_AABB: self.boxes.clone(),
                           keys.OBSTACLE_VALID: self.box_valid.clone(), keys.MAPS: self.maps.clone()},
                          batch_size=self.batch_size)

    def _reset(self, tensordict=None, **kwargs):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(self.batch_size, dtype=torch.bool) if reset is None else reset.view(-1)
        self.pose = torch.where(mask[:, None], self.start_pose, self.pose)
        out = self._observe()
        for name in ("done", "terminated", "truncated"):
            out.set(name, torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return out

    def _step(self, tensordict):
        self.pose = predict_base_pose(self.pose, self.twist, POLICY_DT)
        out = self._observe()
        out.set("reward", torch.zeros(*self.batch_size, 1))
        for name in ("done", "terminated", "truncated"):
            out.set(name, torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return out

    def _set_seed(self, seed):
        return seed


class ConstantCommand(Transform):
    """Writes the same ``keys.COMMAND`` for every env (stands in for VelocityCommand)."""

    def __init__(self, command=COMMAND):
        super().__init__(in_keys=[], out_keys=[keys.COMMAND])
        self.command = torch.tensor(command)

    def _call(self, td):
        return td.set(keys.COMMAND, self.command.expand(*td.batch_size, 3).clone())

    def _reset(self, td, td_reset):
        return self._call(td_reset)

    def transform_observation_spec(self, spec):
        spec[keys.COMMAND] = Unbounded(shape=(*spec.shape, 3))
        return spec


def make_env(num_envs=3, gait=GaitClockConfig(), planner=FootholdPlannerConfig(), **kw):
    return TransformedEnv(StandInEnv(num_envs, **kw),
                          Compose(ConstantCommand(), GaitClock(gait), FootholdPlanner(planner)))


def zero_action(td):
    return td.set("action", torch.zeros(*td.batch_size, 12))


# ------------------------------------------------------------------------------------ GaitClock
def test_gait_clock_alone_passes_check_env_specs_and_advances_at_f_dt():
    env = TransformedEnv(StandInEnv(2), GaitClock())
    check_env_specs(env)
    td = env.reset()
    assert torch.equal(td[keys.GAIT_PHASE], torch.zeros(2, 1))
    rollout = env.rollout(7, zero_action, auto_reset=False, tensordict=td)
    steps = torch.arange(1, 8, dtype=torch.float32)
    expected = torch.remainder(steps * 2.0 * POLICY_DT, 1.0)       # f = 2 Hz → 0.04 per step
    torch.testing.assert_close(rollout["next", keys.GAIT_PHASE][0, :, 0], expected)
    offsets = torch.tensor(BehaviourParams().phase_offsets)
    torch.testing.assert_close(rollout["next", keys.FOOT_PHASE][0],
                               foot_phases(expected, offsets))
    behaviour = rollout["next", keys.BEHAVIOUR][0, -1]
    assert behaviour.shape == (13,)
    torch.testing.assert_close(behaviour, BehaviourParams().to_vector(expected[-1].item()))
    swing = rollout["next", keys.FOOT_SWING]
    assert swing.dtype == torch.bool and (swing.sum(-1) == 1).all()  # duty 0.75: one foot up


def test_gait_clock_samples_behaviour_per_env_within_ranges_and_keeps_it():
    ranges = BehaviourRanges(frequency=(1.5, 3.0), swing_height=(0.05, 0.12))
    clock = GaitClock(GaitClockConfig(ranges=ranges), generator=torch.Generator().manual_seed(3))
    env = TransformedEnv(StandInEnv(64), clock)
    check_env_specs(env)
    td = env.reset()
    f = td[keys.BEHAVIOUR][:, 9]
    assert ((f >= 1.5) & (f <= 3.0)).all() and f.std() > 0.2
    s = td[keys.BEHAVIOUR][:, 1]
    assert ((s >= 0.05) & (s <= 0.12)).all()
    torch.testing.assert_close(td[keys.BEHAVIOUR][:, 10], torch.full((64,), 0.75))  # not sampled
    rollout = env.rollout(3, zero_action, auto_reset=False, tensordict=td)
    torch.testing.assert_close(rollout["next", keys.GAIT_PHASE][:, -1, 0],
                               torch.remainder(3 * f * POLICY_DT, 1.0))
    assert torch.equal(rollout["next", keys.BEHAVIOUR][:, -1, 9], f)


def test_gait_clock_partial_reset_restarts_only_the_masked_envs():
    env = TransformedEnv(StandInEnv(3), GaitClock())
    td = env.reset()
    for _ in range(5):
        td = env.step(zero_action(td))["next"]
    assert torch.allclose(td[keys.GAIT_PHASE], torch.full((3, 1), 0.2))
    td.set("_reset", torch.tensor([[False], [True], [False]]))
    td = env.reset(td)
    torch.testing.assert_close(td[keys.GAIT_PHASE][:, 0], torch.tensor([0.2, 0.0, 0.2]))
    td = env.step(zero_action(td))["next"]
    torch.testing.assert_close(td[keys.GAIT_PHASE][:, 0], torch.tensor([0.24, 0.04, 0.24]))


def test_gait_clock_random_initial_phase_is_seeded_and_uniform():
    def phases(seed):
        clock = GaitClock(GaitClockConfig(random_initial_phase=True),
                          generator=torch.Generator().manual_seed(seed))
        return TransformedEnv(StandInEnv(200), clock).reset()[keys.GAIT_PHASE]

    a, b = phases(1), phases(1)
    assert torch.equal(a, b) and 0.4 < a.mean() < 0.6 and ((a >= 0) & (a < 1)).all()


def test_gait_clock_must_be_reset_before_stepping():
    clock = GaitClock()
    with pytest.raises(RuntimeError, match="reset"):
        clock._step(TensorDict({}, [2]), TensorDict({}, [2]))


def test_behaviour_ranges_reject_bad_bounds():
    with pytest.raises(ValueError, match="duty"):
        BehaviourRanges(duty=(0.5, 1.2))
    with pytest.raises(ValueError, match="frequency"):
        BehaviourRanges(frequency=(3.0, 2.0))


# ------------------------------------------------------------------------------------ FootholdPlanner
def test_planner_in_compose_passes_check_env_specs_for_every_source():
    for source in ("boxes", "semantic_map", "elevation_map"):
        env = make_env(planner=FootholdPlannerConfig(source=source))
        check_env_specs(env)
        td = env.rollout(4, zero_action)
        assert td["next", keys.FOOT_TARGET].shape == (3, 4, 4, 2)
        assert td["next", keys.FOOT_TARGET_WORLD].shape == (3, 4, 4, 2)
        assert td["next", keys.FOOT_TARGET_SAFE].dtype == torch.bool
        assert td["next", keys.FOOT_TARGET_SAFE].all()


def test_planner_targets_are_raibert_points_at_the_predicted_touchdown_pose():
    env = make_env(num_envs=2)
    td = env.reset()
    behaviour = td[keys.BEHAVIOUR]
    command = torch.tensor(COMMAND).expand(2, 3)
    raibert = raibert_footholds(nominal_footholds(behaviour[:, 11], behaviour[:, 12]), command,
                                behaviour[:, 9], behaviour[:, 10])
    tau = time_to_touchdown(td[keys.FOOT_PHASE], behaviour[:, 9])
    touchdown = predict_base_pose(td[keys.BASE_POSE][:, None], command[:, None], tau)
    expected = touchdown[..., :2] + torch.stack(
        [torch.cos(touchdown[..., 2]) * raibert[..., 0] - torch.sin(touchdown[..., 2]) * raibert[..., 1],
         torch.sin(touchdown[..., 2]) * raibert[..., 0] + torch.cos(touchdown[..., 2]) * raibert[..., 1]], -1)
    torch.testing.assert_close(td[keys.FOOT_TARGET_WORLD], expected)
    torch.testing.assert_close(td[keys.FOOT_TARGET],
                               world_to_heading(td[keys.FOOT_TARGET_WORLD], td[keys.BASE_POSE]))


def test_planner_world_target_of_a_swing_foot_does_not_drift_when_the_base_follows_the_command():
    # Touchdown prediction: the base moves exactly as commanded, so re-planning a swing foot
    # every step lands on the same world point; planning at the current pose drifts forward.
    def swing_drift(predict):
        env = make_env(num_envs=1, planner=FootholdPlannerConfig(predict_touchdown=predict,
                                                                 freeze_progress=1.0))
        rollout = env.rollout(50, zero_action)["next"][0]
        swing = rollout[keys.FOOT_SWING]
        world = rollout[keys.FOOT_TARGET_WORLD]
        both = swing[1:] & swing[:-1]                      # consecutive swing steps, same swing
        return (world[1:] - world[:-1]).norm(dim=-1)[both].max()

    assert swing_drift(True) < 1e-5
    assert swing_drift(False) > 0.006                      # about 0.4 m/s × 0.02 s = 8 mm per step


def test_planner_holds_world_targets_in_stance_and_late_swing():
    env = make_env(num_envs=1, planner=FootholdPlannerConfig(freeze_progress=0.5, predict_touchdown=False))
    rollout = env.rollout(50, zero_action)["next"][0]
    held = ~rollout[keys.FOOT_SWING] | (rollout[keys.SWING_PROGRESS] >= 0.5)
    world = rollout[keys.FOOT_TARGET_WORLD]
    moved = (world[1:] - world[:-1]).norm(dim=-1) > 1e-6
    assert not moved[held[1:]].any()                      # held steps never move
    assert moved[~held[1:]].any()                          # re-planned early swing moves
    # In stance the heading-frame target slides backwards as the base walks over it.
    stance = ~rollout[keys.FOOT_SWING]
    dx = rollout[keys.FOOT_TARGET][1:, :, 0] - rollout[keys.FOOT_TARGET][:-1, :, 0]
    assert (dx[stance[1:] & stance[:-1]] < 0).all()


def test_planner_moves_a_target_off_a_box_and_reports_safety():
    # Find where FL would land with no obstacle, then put a box on it.
    free = make_env(num_envs=1).reset()
    target = free[keys.FOOT_TARGET_WORLD][0, 0]
    box = torch.cat([target - 0.01, target + 0.01])
    wall = torch.tensor([-50.0, -50.0, 50.0, 50.0])        # covers everything
    env = make_env(num_envs=2, boxes=torch.stack([torch.stack([box, box + 100.0]),
                                                  torch.stack([box + 100.0, wall])]))
    env.base_env.start_pose[1] = env.base_env.start_pose[0]
    td = env.reset()
    moved = td[keys.FOOT_TARGET_WORLD][0, 0]
    assert (moved - target).norm() > 0.03                  # off the dilated box
    assert td[keys.FOOT_TARGET_SAFE][0].all()
    assert not td[keys.FOOT_TARGET_SAFE][1].any()          # nowhere to step


def test_planner_semantic_map_source_reads_channel_one_and_ignores_elevation():
    clean = make_env(num_envs=1, planner=FootholdPlannerConfig(source="semantic_map")).reset()
    target = clean[keys.FOOT_TARGET][0, 0]                 # current heading frame = map frame
    cell = ((map_cell_centres() - target).norm(dim=-1)).argmin()
    maps = torch.zeros(1, 2, *MAP_SHAPE)
    maps[0, 1].view(-1)[cell] = 1.0                        # a fragile object under FL's target
    maps[0, 0] += 0.3                                      # any elevation datum
    td = make_env(num_envs=1, maps=maps, planner=FootholdPlannerConfig(source="semantic_map")).reset()
    assert (td[keys.FOOT_TARGET][0, 0] - target).norm() > 0.03
    elevation_only = make_env(num_envs=1, maps=maps,
                              planner=FootholdPlannerConfig(source="elevation_map")).reset()
    torch.testing.assert_close(elevation_only[keys.FOOT_TARGET][0, 0], target)


def test_planner_elevation_source_sees_tall_objects_above_the_median_ground():
    clean = make_env(num_envs=1, planner=FootholdPlannerConfig(source="elevation_map")).reset()
    target = clean[keys.FOOT_TARGET][0, 1]
    cell = ((map_cell_centres() - target).norm(dim=-1)).argmin()
    maps = torch.zeros(1, 2, *MAP_SHAPE)
    maps[0, 0] -= 0.31                                     # a base-relative datum
    maps[0, 0].view(-1)[cell] += 0.05                      # a 5 cm object
    td = make_env(num_envs=1, maps=maps, planner=FootholdPlannerConfig(source="elevation_map")).reset()
    assert (td[keys.FOOT_TARGET][0, 1] - target).norm() > 0.03
    maps[0, 0].view(-1)[cell] -= 0.04                      # a 1 cm object: under the threshold
    td = make_env(num_envs=1, maps=maps, planner=FootholdPlannerConfig(source="elevation_map")).reset()
    torch.testing.assert_close(td[keys.FOOT_TARGET][0, 1], target)


def test_planner_partial_reset_replans_only_the_masked_envs():
    env = make_env(num_envs=3)
    td = env.reset()
    for _ in range(6):
        td = env.step(zero_action(td))["next"]
    before = td[keys.FOOT_TARGET_WORLD].clone()
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    td = env.reset(td)
    assert torch.equal(td[keys.FOOT_TARGET_WORLD][1:], before[1:])
    fresh = make_env(num_envs=3).reset()
    torch.testing.assert_close(td[keys.FOOT_TARGET_WORLD][0], fresh[keys.FOOT_TARGET_WORLD][0])
    td = env.step(zero_action(td))["next"]                 # the state is consistent afterwards
    assert torch.isfinite(td[keys.FOOT_TARGET_WORLD]).all()


def test_planner_forward_plans_statelessly_on_stored_data():
    env = make_env(num_envs=2)
    rollout = env.rollout(5, zero_action)
    planner = FootholdPlanner()
    out = planner(rollout["next"][:, 0].clone())
    fresh = FootholdPlanner().plan(rollout["next"][:, 0])
    torch.testing.assert_close(out[keys.FOOT_TARGET_WORLD], fresh[0])


def test_planner_names_the_missing_key():
    planner = FootholdPlanner()
    td = TensorDict({keys.BASE_POSE: torch.zeros(2, 3)}, [2])
    with pytest.raises(KeyError, match=keys.COMMAND):
        planner(td)


def test_planner_config_rejects_bad_values():
    with pytest.raises(ValueError, match="grid_size"):
        FootholdPlannerConfig(grid_size=8)
    with pytest.raises(ValueError, match="resolution"):
        FootholdPlannerConfig(resolution=-0.01)
    with pytest.raises(ValueError, match="source"):
        FootholdPlannerConfig(source="lidar")
    with pytest.raises(ValueError, match="freeze_progress"):
        FootholdPlannerConfig(freeze_progress=0.0)


def test_transforms_on_the_real_go2_env():
    from semloco.envs import EnvConfig, Go2Env

    base = Go2Env(EnvConfig(num_envs=2, nthread=1, density=15.0, seed=1))
    env = TransformedEnv(base, Compose(ConstantCommand(), GaitClock(), FootholdPlanner()))
    check_env_specs(env)
    td = env.rollout(5, zero_action)
    world = td["next", keys.FOOT_TARGET_WORLD]
    torch.testing.assert_close(td["next", keys.FOOT_TARGET],
                               world_to_heading(world.flatten(0, 1),
                                                td["next", keys.BASE_POSE].flatten(0, 1)).view_as(world))
    # The targets sit around the feet: within the Raibert reach of the base.
    reach = (world - td["next", keys.BASE_POSE][..., None, :2]).norm(dim=-1)
    assert (reach < 0.5).all() and (reach > 0.1).all()
    assert math.isfinite(td["next", keys.FOOT_TARGET].abs().max().item())


def test_planner_reads_maps_captured_at_an_earlier_pose_from_map_pose():
    env = make_env(num_envs=1, planner=FootholdPlannerConfig(source="semantic_map"))
    td = env.reset()
    target = td[keys.FOOT_TARGET][0, 0]
    i, j = int((target[0] + 0.75) // 0.05), int((target[1] + 0.6) // 0.05)
    current = torch.zeros(1, 2, *MAP_SHAPE)
    current[0, 1, i, j] = 1.0                              # obstacle cell in the current frame
    td.set(keys.MAPS, current)
    planner = FootholdPlanner(FootholdPlannerConfig(source="semantic_map"))
    expected = planner.plan(td)[0]                          # no keys.MAP_POSE: current frame
    # The same world obstacle in a map captured 0.05 m behind along the heading (one cell).
    pose = td[keys.BASE_POSE]
    earlier = pose - 0.05 * torch.stack([torch.cos(pose[:, 2]), torch.sin(pose[:, 2]),
                                         torch.zeros(1)], -1)
    stale = torch.zeros(1, 2, *MAP_SHAPE)
    stale[0, 1, i + 1, j] = 1.0
    td.set(keys.MAPS, stale)
    td.set(keys.MAP_POSE, earlier)
    torch.testing.assert_close(planner.plan(td)[0], expected, atol=1e-5, rtol=0)
    ignoring = FootholdPlanner(FootholdPlannerConfig(source="semantic_map", map_pose_key=None))
    assert (ignoring.plan(td)[0] - expected).abs().max() > 1e-3  # the stale frame matters
    assert (expected[0, 0] - td[keys.FOOT_TARGET_WORLD][0, 0]).norm() > 0.03   # the obstacle mattered


def test_planner_after_the_real_terrain_maps_transform():
    from semloco.envs import EnvConfig, Go2Env
    from semloco.perception.transform import TerrainMaps

    base = Go2Env(EnvConfig(num_envs=2, nthread=1, density=25.0, seed=2, obstacle_mode="rigid"))
    planner = FootholdPlanner(FootholdPlannerConfig(source="semantic_map"))
    env = TransformedEnv(base, Compose(ConstantCommand(), GaitClock(), TerrainMaps(), planner))
    check_env_specs(env)
    td = env.rollout(3, zero_action)["next"]
    assert td[keys.FOOT_TARGET].shape == (2, 3, 4, 2)
    # At reset every foot is planned afresh on the current map: a safe target is free on it.
    td = env.reset()
    hits = map_collisions(td[keys.FOOT_TARGET], td[keys.MAPS][:, 1], threshold=0.1,
                          foot_radius=0.022)
    assert not (hits & td[keys.FOOT_TARGET_SAFE]).any()


def test_the_cached_reach_veto_equals_a_fresh_one_when_commands_change():
    from semloco.planning import nominal_footholds, raibert_footholds, reach_vetoes
    from semloco.planning.gait import split_behaviour

    planner = FootholdPlanner(FootholdPlannerConfig())
    n = 5
    behaviour = BehaviourParams().to_vector().expand(n, 13).clone()
    b = split_behaviour(behaviour)
    for step, vx in enumerate((0.4, 0.4, 0.9)):
        command = torch.tensor([[vx, 0.0, 0.0]] * n)
        command[0, 2] = 0.3 * step                                   # one env's command changes each call
        raibert = raibert_footholds(nominal_footholds(b.stance_width, b.stance_length), command, b.frequency, b.duty)
        got = planner._reach_vetoes(raibert, command, behaviour, b)
        fresh = reach_vetoes(raibert, planner.config.reach_check(b.base_height, command, b.duty / b.frequency))
        assert torch.equal(got, fresh), step
    assert got.any()                                                 # 0.9 m/s: some candidates out of reach
