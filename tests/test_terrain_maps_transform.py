"""The TerrainMaps transform: alone, in a Compose, inside an env (check_env_specs), batched."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from semloco import keys
from semloco.envs.catalogue import SEMANTIC_CLASSES, semantic_class_costs
from semloco.perception import SensorConfig, TerrainMaps, random_obstacles, sample_maps

C = len(SEMANTIC_CLASSES)
OBSTACLE_KEYS = (keys.OBSTACLE_AABB, keys.OBSTACLE_HEIGHT, keys.OBSTACLE_COST, keys.OBSTACLE_LABEL,
                 keys.OBSTACLE_VALID)


class ClutterStandIn(EnvBase):
    """A robot base gliding over catalogue clutter: emits the raw-state keys of semloco.keys.

    Action (v_x, v_y, omega_z) in the heading frame, 50 Hz. Env ``i`` terminates after
    ``episode_length[i]`` steps; a reset puts its base back at the origin and lays new clutter
    (or ``fixed_obstacles``, obstacle tensors ``[1, K, ...]`` repeated in every env).
    """

    def __init__(self, num_envs=4, num_slots=16, episode_length=None, seed=0, fixed_obstacles=None):
        super().__init__(batch_size=torch.Size([num_envs]))
        n, k = num_envs, num_slots
        self.num_slots = k
        self.episode_length = torch.full((n,), 10**6) if episode_length is None else torch.as_tensor(episode_length)
        self.observation_spec = Composite(
            {
                keys.BASE_POSE: Unbounded(shape=(n, 3)),
                keys.OBSTACLE_AABB: Unbounded(shape=(n, k, 4)),
                keys.OBSTACLE_HEIGHT: Unbounded(shape=(n, k)),
                keys.OBSTACLE_COST: Unbounded(shape=(n, k)),
                keys.OBSTACLE_LABEL: Categorical(C, shape=(n, k), dtype=torch.long),
                keys.OBSTACLE_VALID: Categorical(2, shape=(n, k), dtype=torch.bool),
                keys.STEP_COUNT: Unbounded(shape=(n, 1), dtype=torch.long),
            },
            shape=(n,),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, 3))
        self.reward_spec = Unbounded(shape=(n, 1))
        done = Categorical(2, shape=(n, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=(n,))
        self._set_seed(seed)
        self.fixed_obstacles = fixed_obstacles
        self.pose = torch.zeros(n, 3)
        self.steps = torch.zeros(n, 1, dtype=torch.long)
        self.obstacles = random_obstacles(n, k, density=15.0, radius=1.0, generator=self.rng)
        if fixed_obstacles is not None:
            self.obstacles = {key: v.expand_as(self.obstacles[key]).clone() for key, v in fixed_obstacles.items()}

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed) if seed is not None else 0)

    def _state(self):
        return {keys.BASE_POSE: self.pose.clone(), keys.STEP_COUNT: self.steps.clone(),
                **{key: v.clone() for key, v in self.obstacles.items()}}

    def _reset(self, tensordict):
        n = self.batch_size[0]
        mask = torch.ones(n, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(n)
        fresh = random_obstacles(n, self.num_slots, density=15.0, radius=1.0, generator=self.rng)
        if self.fixed_obstacles is not None:
            fresh = {key: v.expand_as(fresh[key]).clone() for key, v in self.fixed_obstacles.items()}
        for key in OBSTACLE_KEYS:
            m = mask.view((n,) + (1,) * (fresh[key].ndim - 1))
            self.obstacles[key] = torch.where(m, fresh[key], self.obstacles[key])
        self.pose[mask] = 0.0
        self.steps[mask] = 0
        done = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict({**self._state(), "done": done, "terminated": done.clone(), "truncated": done.clone()},
                          batch_size=self.batch_size)

    def _step(self, tensordict):
        act = tensordict["action"]
        dt = 0.02
        yaw = self.pose[:, 2]
        c, s = torch.cos(yaw), torch.sin(yaw)
        self.pose = torch.stack([
            self.pose[:, 0] + dt * (c * act[:, 0] - s * act[:, 1]),
            self.pose[:, 1] + dt * (s * act[:, 0] + c * act[:, 1]),
            yaw + dt * act[:, 2],
        ], dim=-1)
        self.steps += 1
        terminated = self.steps >= self.episode_length[:, None]
        return TensorDict({**self._state(), "reward": torch.zeros(self.batch_size[0], 1),
                           "done": terminated.clone(), "terminated": terminated, "truncated": torch.zeros_like(terminated)},
                          batch_size=self.batch_size)


def truth(td):
    return sample_maps(td[keys.BASE_POSE], td[keys.OBSTACLE_AABB], td[keys.OBSTACLE_HEIGHT],
                       td[keys.OBSTACLE_COST], td[keys.OBSTACLE_VALID])


def forward_action(env, vx=0.4, wz=0.3):
    n = env.batch_size[0]
    return TensorDict({"action": torch.tensor([vx, 0.0, wz]).expand(n, 3).clone()}, batch_size=env.batch_size)


def run(env, steps, td=None):
    """Reset, then step with a constant command; returns the MAPS of every step (reset first)."""
    td = env.reset() if td is None else td
    out = [td[keys.MAPS].clone()]
    for _ in range(steps):
        td = env.step(td.update(forward_action(env)))["next"]
        out.append(td[keys.MAPS].clone())
    return out


NOISY = dict(elevation_noise_std=0.01, elevation_offset_std=0.005, edge_dropout_prob=0.3)


# --------------------------------------------------------------------------- alone
def test_alone_on_a_bare_tensordict_gives_ground_truth():
    g = torch.Generator().manual_seed(0)
    obs = random_obstacles(3, 20, generator=g)
    td = TensorDict({keys.BASE_POSE: torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.2, 1.0], [-0.3, 0.1, -2.0]]), **obs},
                    batch_size=[3])
    out = TerrainMaps()(td)
    assert out[keys.MAPS].shape == (3, 2, 30, 24)
    assert torch.equal(out[keys.MAPS], truth(td)) and torch.equal(out[keys.MAPS_TRUE], truth(td))
    no_sem = TerrainMaps(modality="elevation")(td.clone())
    assert torch.all(no_sem[keys.MAPS][:, 1] == 0) and torch.equal(no_sem[keys.MAPS][:, 0], truth(td)[:, 0])
    no_elev = TerrainMaps(modality="semantic")(td.clone())
    assert torch.all(no_elev[keys.MAPS][:, 0] == 0) and torch.equal(no_elev[keys.MAPS][:, 1], truth(td)[:, 1])
    assert torch.equal(no_elev[keys.MAPS_TRUE], truth(td))
    with pytest.raises(RuntimeError, match="stateful"):
        TerrainMaps(source="sensor")(td.clone())
    with pytest.raises(ValueError, match="modality"):
        TerrainMaps(modality="depth")
    with pytest.raises(ValueError, match="source"):
        TerrainMaps(source="lidar")


# --------------------------------------------------------------------------- inside an env
@pytest.mark.parametrize("source,sensor", [
    ("true", None),
    ("sensor", SensorConfig()),
    ("sensor", SensorConfig.realistic()),
    ("sensor", SensorConfig.realistic(points_per_cell=2, latency_steps=0)),
])
def test_check_env_specs(source, sensor):
    env = TransformedEnv(ClutterStandIn(num_envs=3), TerrainMaps(source=source, sensor=sensor))
    check_env_specs(env, seed=0)
    assert env.observation_spec[keys.MAPS].shape == (3, 2, 30, 24)
    assert env.observation_spec[keys.MAPS_TRUE].shape == (3, 2, 30, 24)


def test_in_a_compose_with_partial_resets_during_rollout():
    base = ClutterStandIn(num_envs=4, episode_length=[3, 5, 7, 100])
    env = TransformedEnv(base, Compose(StepCounter(), TerrainMaps(source="sensor",
                                                                   sensor=SensorConfig.realistic())))
    check_env_specs(env, seed=0)
    rollout = env.rollout(12, break_when_any_done=False)
    assert rollout[keys.MAPS].shape == (4, 12, 2, 30, 24)
    assert torch.isfinite(rollout[keys.MAPS]).all()
    # Ground truth follows the state at every step, resets included.
    for t in range(12):
        assert torch.equal(rollout["next", keys.MAPS_TRUE][:, t], truth(rollout["next"][:, t]))


def test_batched_ground_truth_source_matches_sample_maps_every_step():
    env = TransformedEnv(ClutterStandIn(num_envs=5), TerrainMaps(modality="both"))
    td = env.reset()
    assert torch.equal(td[keys.MAPS], truth(td))
    for _ in range(4):
        td = env.step(td.update(forward_action(env)))["next"]
        assert torch.equal(td[keys.MAPS], truth(td)) and torch.equal(td[keys.MAPS_TRUE], truth(td))
    assert (td[keys.MAPS][:, 0] > 0).any()


def test_sensor_defaults_reproduce_ground_truth():
    env = TransformedEnv(ClutterStandIn(num_envs=3), TerrainMaps(source="sensor"))
    td = env.reset()
    for _ in range(5):
        td = env.step(td.update(forward_action(env)))["next"]
        maps, true = td[keys.MAPS], td[keys.MAPS_TRUE]
        assert torch.equal(maps[:, 0], true[:, 0])
        # A perfect segmenter: exact up to the fusion's probability floor (1e-4 per class).
        assert torch.allclose(maps[:, 1], true[:, 1], atol=C * 1e-4)


def test_sub_cell_points_fuse_into_the_cell_that_holds_them():
    # 2 x 2 points per cell, a perfect segmenter, the robot at the origin facing +x. A tablet
    # (cost 1) spans x in [0.126, 0.326], y in [-0.0749, 0.0749]. Map cell (17, 12) has its
    # centre at (0.125, 0.025), outside the box (ground truth 0), and its points at x = 0.1125
    # (floor) and x = 0.1375 (tablet): two votes each, so the fused cell is 50 % tablet: cost 0.5.
    # Cell (18, 12), centre (0.175, 0.025), has all 4 points on the tablet: cost 1.
    tablet = {
        keys.OBSTACLE_AABB: torch.tensor([[[0.126, -0.0749, 0.326, 0.0749]]]),
        keys.OBSTACLE_HEIGHT: torch.tensor([[0.007]]), keys.OBSTACLE_COST: torch.tensor([[1.0]]),
        keys.OBSTACLE_LABEL: torch.tensor([[4]]), keys.OBSTACLE_VALID: torch.tensor([[True]]),
    }
    base = ClutterStandIn(num_envs=1, num_slots=1, fixed_obstacles=tablet)
    td = TransformedEnv(base, TerrainMaps("sensor", sensor=SensorConfig(points_per_cell=2))).reset()
    sem, true = td[keys.MAPS][0, 1], td[keys.MAPS_TRUE][0, 1]
    assert true[17, 12] == 0 and true[18, 12] == 1
    assert sem[17, 12].item() == pytest.approx(0.5, abs=2e-3)
    assert sem[18, 12].item() == pytest.approx(1.0, abs=2e-3)
    assert sem[15, 12].item() == pytest.approx(0.0, abs=2e-3)


def test_sensor_modalities_zero_the_other_channel():
    for modality, zero in (("elevation", 1), ("semantic", 0)):
        env = TransformedEnv(ClutterStandIn(num_envs=2), TerrainMaps("sensor", modality, SensorConfig.realistic()))
        for maps in run(env, 3):
            assert torch.all(maps[:, zero] == 0) and maps[:, 1 - zero].abs().sum() > 0


# --------------------------------------------------------------------------- timing
def test_frames_are_held_between_updates():
    cfg = SensorConfig(elevation_noise_std=0.01, update_period=5)
    env = TransformedEnv(ClutterStandIn(num_envs=2), TerrainMaps("sensor", sensor=cfg))
    maps = run(env, 11)
    for t in range(1, 12):
        changed = not torch.equal(maps[t], maps[t - 1])
        assert changed == (t % 5 == 0), t


def test_latency_delays_the_frames():
    cfg = dict(NOISY, segmenter_accuracy=0.8)
    prompt = run(TransformedEnv(ClutterStandIn(num_envs=2), TerrainMaps("sensor", sensor=SensorConfig(**cfg))), 8)
    late = run(TransformedEnv(ClutterStandIn(num_envs=2),
                              TerrainMaps("sensor", sensor=SensorConfig(**cfg, latency_steps=3))), 8)
    for t in range(9):
        assert torch.equal(late[t], prompt[max(t - 3, 0)]), t


def test_map_pose_key_names_the_pose_each_shown_frame_was_captured_at():
    cfg = SensorConfig(elevation_noise_std=0.01, update_period=2, latency_steps=1)
    env = TransformedEnv(ClutterStandIn(num_envs=2), TerrainMaps("sensor", sensor=cfg, map_pose_key="map_pose"))
    check_env_specs(env, seed=0)
    td = env.reset()
    poses, shown = [td[keys.BASE_POSE].clone()], [td["map_pose"].clone()]
    for _ in range(7):
        td = env.step(td.update(forward_action(env)))["next"]
        poses.append(td[keys.BASE_POSE].clone())
        shown.append(td["map_pose"].clone())
    # Frames are captured at steps 0, 2, 4, 6 and shown one step late: at step t the policy sees
    # the frame of the last capture at or before t - 1.
    for t in range(8):
        capture = 0 if t == 0 else 2 * ((t - 1) // 2)
        assert torch.equal(shown[t], poses[capture]), t
    assert not torch.equal(shown[7], poses[7])
    truth_env = TransformedEnv(ClutterStandIn(num_envs=2), TerrainMaps(map_pose_key="map_pose"))
    td = truth_env.rollout(3, lambda td: td.update(forward_action(truth_env)))
    assert torch.equal(td["next", "map_pose"], td["next", keys.BASE_POSE])


def test_partial_reset_restarts_the_reset_envs_pipeline_only():
    cfg = SensorConfig(elevation_noise_std=0.01, update_period=4, segmenter_accuracy=0.9)
    env = TransformedEnv(ClutterStandIn(num_envs=2, episode_length=[6, 100]), TerrainMaps("sensor", sensor=cfg))
    td = env.reset()
    seen = [td[keys.MAPS].clone()]
    for _ in range(12):
        _, td = env.step_and_maybe_reset(td.update(forward_action(env, wz=0.0)))
        seen.append(td[keys.MAPS].clone())
    changed = [[not torch.equal(seen[t][i], seen[t - 1][i]) for t in range(1, 13)] for i in range(2)]
    # Env 1 updates every 4 steps; env 0 at step 4, at its resets (after steps 6 and 12) and
    # 4 steps after a reset.
    assert changed[1] == [t % 4 == 0 for t in range(1, 13)]
    assert changed[0] == [t in (4, 6, 10, 12) for t in range(1, 13)]
    # Env 0 is back at the origin with new clutter. Its fusion grid was cleared, so each cell
    # holds one observation on a uniform prior: predicted class k gives the posterior 0.9 on k and
    # 0.1 / (C - 1) elsewhere, i.e. cost 0.9 phi(k) + 0.1 / (C - 1) (sum(phi) - phi(k)); beliefs
    # carried over from the old layout at the same world cells would give other values.
    phi = semantic_class_costs()
    single_frame = 0.9 * phi + 0.1 / (C - 1) * (phi.sum() - phi)
    semantic = td[keys.MAPS][0, 1].reshape(-1, 1)
    assert (semantic - single_frame).abs().min(-1).values.max() < 1e-4


def test_sensor_pipeline_is_reproducible_with_a_seed():
    make = lambda seed: TransformedEnv(ClutterStandIn(num_envs=3),
                                       TerrainMaps("sensor", sensor=SensorConfig.realistic(seed=seed)))
    a, b, c = run(make(5), 6), run(make(5), 6), run(make(6), 6)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not all(torch.equal(x, y) for x, y in zip(a, c))


def test_noisy_sensor_hides_flat_objects_in_elevation():
    env = TransformedEnv(ClutterStandIn(num_envs=8), TerrainMaps("sensor", sensor=SensorConfig(**NOISY)))
    td = env.reset()
    err = td[keys.MAPS][:, 0] - td[keys.MAPS_TRUE][:, 0]
    assert err.std().item() == pytest.approx(math.hypot(0.01, 0.005), rel=0.35)


def test_inside_go2env():
    go2 = pytest.importorskip("semloco.envs.go2_env")
    base = go2.Go2Env(go2.EnvConfig(num_envs=2, density=10.0, nthread=1, seed=0))
    env = TransformedEnv(base, Compose(StepCounter(), TerrainMaps("sensor", sensor=SensorConfig.realistic())))
    check_env_specs(env, seed=0)
    td = env.reset()
    assert torch.equal(td[keys.MAPS_TRUE], truth(td))
    assert (td[keys.MAPS_TRUE][:, 0] > 0).any() and (td[keys.MAPS_TRUE][:, 1] > 0).any()
    rollout = env.rollout(6, break_when_any_done=False)
    assert rollout[keys.MAPS].shape == (2, 6, 2, 30, 24) and torch.isfinite(rollout[keys.MAPS]).all()
    for t in range(6):
        assert torch.equal(rollout["next", keys.MAPS_TRUE][:, t], truth(rollout["next"][:, t]))
    env.close()
