"""Trajectory logs and the analysis scripts (reachability, yaw drift, swing tracking)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from _analysis import load_script
from semloco import keys, robot
from semloco.geometry import yaw_to_quat
from semloco.planning import BehaviourParams, nominal_footholds, raibert_footholds
from semloco.trajlog import (REQUIRED_KEYS, TrajectoryRecorder, load_trajectory, save_trajectory)


yaw_drift = load_script("yaw_drift")
swing_tracking = load_script("swing_tracking")
reachability = load_script("reachability")


def synthetic_state_arrays(t: int, n: int, yaw_rate: float = 0.0, dt: float = robot.POLICY_DT):
    """Raw-state arrays ``[T, N, ...]`` of robots standing at the default pose, turning in place."""
    time = torch.arange(t, dtype=torch.float64)[:, None].expand(t, n) * dt
    yaw = time * yaw_rate
    return {
        "time": time,
        keys.BASE_POS: torch.tensor([0.0, 0.0, 0.3]).expand(t, n, 3).clone(),
        keys.BASE_QUAT: yaw_to_quat(yaw).float(),
        keys.BASE_LIN_VEL: torch.zeros(t, n, 3),
        keys.BASE_ANG_VEL: torch.tensor([0.0, 0.0, yaw_rate]).expand(t, n, 3).clone(),
        keys.JOINT_POS: robot.default_joint_pos().expand(t, n, 12).clone(),
        keys.JOINT_VEL: torch.zeros(t, n, 12),
        keys.FOOT_POS: torch.zeros(t, n, 4, 3),
        keys.FOOT_CONTACT: torch.ones(t, n, 4, dtype=torch.bool),
    }


# ---------------------------------------------------------------------------- trajectory logs
def test_log_round_trip_keeps_values_dtypes_and_metadata(tmp_path):
    arrays = synthetic_state_arrays(7, 3, yaw_rate=0.2)
    arrays[keys.FOOT_SWING] = torch.rand(7, 3, 4) > 0.5
    arrays["my_extra"] = torch.arange(21).reshape(7, 3)
    path = save_trajectory(tmp_path / "run.npz", arrays, policy="test", density=15.0)
    log = load_trajectory(path)
    assert log.num_steps == 7 and log.num_envs == 3 and log.dt == robot.POLICY_DT
    assert log.metadata["policy"] == "test" and log.metadata["density"] == 15.0
    assert log[keys.FOOT_SWING].dtype == torch.bool
    assert torch.equal(log[keys.FOOT_SWING], arrays[keys.FOOT_SWING])
    assert log["my_extra"].dtype == torch.int64
    assert torch.allclose(log[keys.BASE_QUAT], arrays[keys.BASE_QUAT])
    assert log.metadata["keys"][keys.BASE_POS].startswith("base position")


def test_log_rejects_missing_keys_bad_shapes_and_suffix(tmp_path):
    arrays = synthetic_state_arrays(4, 2)
    with pytest.raises(ValueError, match="needs"):
        save_trajectory(tmp_path / "a.npz", {k: v for k, v in arrays.items() if k != keys.JOINT_POS})
    bad = dict(arrays)
    bad[keys.FOOT_POS] = torch.zeros(4, 2, 3)
    with pytest.raises(ValueError, match="foot_pos must have shape"):
        save_trajectory(tmp_path / "b.npz", bad)
    bad = dict(arrays)
    bad[keys.JOINT_VEL] = torch.zeros(5, 2, 12)
    with pytest.raises(ValueError, match=r"\[T, N\]"):
        save_trajectory(tmp_path / "c.npz", bad)
    with pytest.raises(ValueError, match=".npz"):
        save_trajectory(tmp_path / "d.pt", arrays)
    log = load_trajectory(save_trajectory(tmp_path / "e.npz", arrays))
    with pytest.raises(KeyError, match="command"):
        log.require(keys.COMMAND, why="needs the planner")


def test_recorder_builds_time_from_step_count_and_marks_episodes():
    n = 2
    recorder = TrajectoryRecorder()
    base = {k: v[0] for k, v in synthetic_state_arrays(1, n).items() if k != "time"}
    step_counts = [[0, 0], [1, 1], [2, 0], [3, 1]]
    dones = [[False, False], [False, True], [False, False], [False, False]]
    for count, done in zip(step_counts, dones):
        td = TensorDict({**base, keys.STEP_COUNT: torch.tensor(count)[:, None],
                         "done": torch.tensor(done)[:, None]}, batch_size=[n])
        recorder.append(td)
    log = recorder.to_trajectory(policy="x")
    assert log.num_steps == 4
    assert torch.allclose(log["time"][:, 1], torch.tensor([0, 1, 0, 1], dtype=torch.float64) * robot.POLICY_DT)
    mask = log.episode_mask()
    assert mask[:, 0].all() and mask[:, 1].tolist() == [True, True, False, False]
    with pytest.raises(KeyError, match="lacks"):
        recorder.append(TensorDict({k: v for k, v in base.items() if k != keys.JOINT_VEL}, batch_size=[n]))
    with pytest.raises(KeyError, match="raw state"):
        TrajectoryRecorder().append(TensorDict({keys.BASE_POS: torch.zeros(n, 3)}, batch_size=[n]))


@pytest.fixture(scope="module")
def walk_log(tmp_path_factory):
    """A short scripted walk landing on the planner's footholds among clutter, saved to disk."""
    from semloco.scripted import record_scripted_walk

    log = record_scripted_walk(3, 2.5, density=20.0, follow_planner=True, seed=4, nthread=2)
    return log.save(tmp_path_factory.mktemp("logs") / "walk.npz")


def test_recorded_walk_holds_every_documented_key(walk_log):
    log = load_trajectory(walk_log)
    expected = set(REQUIRED_KEYS) | {keys.COMMAND, keys.FOOT_SWING, keys.SWING_PROGRESS, keys.BEHAVIOUR,
                                     keys.FOOT_TARGET_WORLD, keys.FOOT_TARGET, "done"}
    assert expected <= set(log.keys())
    assert log.num_envs == 3 and log.num_steps == int(round(2.5 / robot.POLICY_DT)) + 1
    assert log[keys.FOOT_TARGET_WORLD].shape == (log.num_steps, 3, 4, 2)
    assert torch.allclose(log[keys.COMMAND][..., 0], torch.full((log.num_steps, 3), 0.4))
    assert log.metadata["policy"] == "scripted-walk+planner"


# ---------------------------------------------------------------------------- yaw drift
def test_unwrapped_yaw_crosses_pi_continuously():
    yaw = torch.linspace(0, 3 * math.pi, 300, dtype=torch.float64)[:, None]
    assert torch.allclose(yaw_drift.unwrapped_yaw(yaw_to_quat(yaw)), yaw, atol=1e-9)


def test_yaw_drift_is_zero_when_turning_as_commanded_and_omega_t_otherwise():
    dt, rate = 0.02, 0.5
    yaw = (torch.arange(100, dtype=torch.float64) * dt * rate)[:, None]
    quat = yaw_to_quat(yaw)
    command = torch.tensor([0.0, 0.0, rate], dtype=torch.float64).expand(100, 1, 3)
    assert yaw_drift.yaw_drift(quat, command, dt).abs().max() < 1e-9
    still = torch.zeros(100, 1, 3, dtype=torch.float64)
    assert torch.allclose(yaw_drift.yaw_drift(quat, still, dt), yaw, atol=1e-9)


def test_implied_yaw_rates_of_hand_built_offsets():
    b = BehaviourParams()
    behaviour = b.to_vector(dtype=torch.float64).expand(1, 5, 13)
    touchdown = torch.ones(1, 5, 4, dtype=torch.bool)
    # right feet land 2 cm further forward than the left: a left turn of f·0.02/w
    offset = torch.zeros(1, 5, 4, 2, dtype=torch.float64)
    offset[..., 1, 0] = 0.02
    offset[..., 3, 0] = 0.02
    rates = yaw_drift.implied_yaw_rates(offset, touchdown, behaviour)
    assert torch.allclose(rates["stride"], torch.tensor([b.frequency * 0.02 / b.stance_width], dtype=torch.float64))
    assert rates["lateral"].abs().max() < 1e-12
    # Raibert's own yaw pattern for ω: Δy = (T/2)·ω·x_nom → the lateral estimate returns ω
    omega = 0.3
    x_nom = nominal_footholds(b.stance_width, b.stance_length)[:, 0].double()
    offset = torch.zeros(1, 5, 4, 2, dtype=torch.float64)
    offset[..., 1] = 0.5 * (b.duty / b.frequency) * omega * x_nom
    rates = yaw_drift.implied_yaw_rates(offset, touchdown, behaviour)
    assert torch.allclose(rates["lateral"], torch.tensor([omega], dtype=torch.float64))
    assert torch.allclose(rates["left_dy"], rates["right_dy"])
    # no touchdown of a group of feet → NaN, not a made-up number
    none = yaw_drift.implied_yaw_rates(offset, torch.zeros_like(touchdown), behaviour)
    assert torch.isnan(none["total"]).all()


def test_touchdown_offsets_vanish_on_the_raibert_points():
    t, n = 6, 2
    arrays = synthetic_state_arrays(t, n)
    b = BehaviourParams()
    behaviour = b.to_vector().expand(t, n, 13).clone()
    command = torch.tensor([0.4, 0.0, 0.0]).expand(t, n, 3).clone()
    raibert = raibert_footholds(nominal_footholds(b.stance_width, b.stance_length), command, b.frequency, b.duty)
    swing = torch.zeros(t, n, 4, dtype=torch.bool)
    swing[1:3, :, 0] = True  # FL lands at step 3
    arrays.update({keys.BEHAVIOUR: behaviour, keys.COMMAND: command, keys.FOOT_SWING: swing,
                   keys.FOOT_TARGET_WORLD: raibert.clone()})
    from semloco.trajlog import Trajectory

    log = Trajectory(TensorDict(arrays, batch_size=[t, n]), {"dt": robot.POLICY_DT})
    offset, touchdown = yaw_drift.touchdown_offsets(log)
    assert touchdown.sum() == n and touchdown[3, :, 0].all()
    assert offset.abs().max() < 1e-6


def test_correlation_recovers_a_linear_relation():
    x = torch.linspace(-1, 1, 50, dtype=torch.float64)
    c = yaw_drift.correlation(x, -2 * x + 0.1)
    assert c["r"] == pytest.approx(-1.0) and c["slope"] == pytest.approx(-2.0) and c["p_value"] < 0.01
    assert yaw_drift.correlation(x[:2], x[:2])["r"] is None


def test_yaw_drift_script_on_a_log(walk_log, tmp_path):
    assert yaw_drift.main(["--log", str(walk_log), "--window", "1.0", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "yaw_drift.json").read_text())
    run = summary["runs"][0]
    assert run["policy"] == "scripted-walk+planner" and run["windows"] >= 3
    assert run["corr_drift_vs_angular"]["r"] > 0.5  # yaw rate and L_z move together
    assert (tmp_path / "yaw_drift.png").stat().st_size > 10_000


# ---------------------------------------------------------------------------- swing tracking
def test_swing_stats_of_feet_exactly_on_and_below_the_reference():
    t = torch.arange(10, dtype=torch.float64)
    swing = torch.zeros(10, 4, dtype=torch.bool)
    swing[2:6] = True
    reference = torch.where(swing, torch.full((10, 4), 0.1, dtype=torch.float64), torch.zeros(10, 4, dtype=torch.float64))
    height = reference.clone()
    height[:, 1] = 0.0  # FR never lifts
    series = {"time": t, "height": height, "swing": swing, "reference": reference, "strict": reference - 0.02}
    stats = swing_tracking.tracking_stats(series)
    assert stats["FL"]["mean_shortfall_m"] == 0.0 and stats["FL"]["fraction_below_reference"] == 0.0
    assert stats["FL"]["rms_to_strict_m"] == pytest.approx(0.02) and stats["FL"]["mean_apex_m"] == pytest.approx(0.1)
    assert stats["FR"]["mean_shortfall_m"] == pytest.approx(0.1) and stats["FR"]["fraction_below_reference"] == 1.0


def test_swing_tracking_script_on_a_log(walk_log, tmp_path):
    assert swing_tracking.main(["--log", str(walk_log), "--env", "1", "--start", "0.5", "--cycles", "2",
                                "--out", str(tmp_path)]) == 0
    stats = json.loads((tmp_path / "swing_tracking.json").read_text())
    for leg in robot.LEGS:
        assert stats["legs"][leg]["swing_samples"] > 0
        assert 0.01 < stats["legs"][leg]["mean_apex_m"] < 0.2  # the feet do lift
    with pytest.raises(SystemExit) as exit_:
        swing_tracking.main(["--log", str(walk_log), "--env", "9", "--out", str(tmp_path)])
    assert exit_.value.code == 2


# ---------------------------------------------------------------------------- reachability
def test_liftoff_targets_move_back_by_the_stance_stride():
    target = torch.tensor([[[0.3, 0.15]] * 4], dtype=torch.float64)
    command = torch.tensor([[0.4, 0.0, 0.0]], dtype=torch.float64)
    lift = reachability.liftoff_targets(target, command, torch.tensor([2.0]), torch.tensor([0.75]))
    assert torch.allclose(lift[..., 0], target[..., 0] - 0.4 * 0.75 / 2.0)
    assert torch.allclose(lift[..., 1], target[..., 1])


def test_reachability_script_end_to_end(tmp_path):
    common = ["--states", "60", "--grid-states", "20", "--densities", "10", "25", "--rollout-envs", "2",
              "--rollout-seconds", "1.0", "--out", str(tmp_path)]
    assert reachability.main(common + ["--fail-below", "0.5"]) == 0
    result = json.loads((tmp_path / "reachability.json").read_text())
    assert set(result["sampled"]) == {"10", "25"}
    for d in result["sampled"].values():
        assert 0.5 < d["reachable_fraction"] <= 1.0 and set(d["per_leg"]) == set(robot.LEGS)
    assert result["rollout"]["10"]["touchdowns"] > 0
    nominal = result["grid"]["nominal"]["table"]
    assert {(r["grid_size"], r["resolution"]) for r in nominal} >= {(9, 0.02), (3, 0.01)}
    # a grid that never leaves the Raibert point is reachable wherever the Raibert point is
    smallest = next(r for r in nominal if r["grid_size"] == 3 and r["resolution"] == 0.01)
    assert smallest["reachable_fraction"] == 1.0
    assert (tmp_path / "reachability.png").stat().st_size > 10_000
    assert reachability.main(common + ["--rollout-envs", "0", "--fail-below", "1.01"]) == 1


def test_sampled_states_follow_the_ranges():
    g = torch.Generator().manual_seed(0)
    states = reachability.sample_states(200, 15.0, g)
    lo, hi = reachability.BEHAVIOUR_RANGES["base_height"]
    assert states["base_height"].min() >= lo and states["base_height"].max() <= hi
    count = states["valid"].sum(-1).float()
    assert np.isclose(count.mean().item(), round(15.0 * math.pi * reachability.OBSTACLE_RADIUS**2), atol=1)
