"""The collision anatomy (analysis/collisions.py) and the obstacles the trajectory logs carry."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from _analysis import load_script
from semloco import keys
from semloco.trajlog import NEAR_AABB, NEAR_COST, NEAR_VALID, TrajectoryRecorder, load_trajectory, save_trajectory


collisions = load_script("collisions")

# Foot 0's story, one env, one row per policy step: (on the floor, touching an obstacle).
# The other feet stand still on the floor all along.
STORY = [
    (1, 0), (1, 0),                     # standing from the start (its first landing: no footstep)
    (0, 0), (0, 1), (0, 0), (0, 0),     # swing 1 brushes an obstacle on the way ...
    (1, 0),                             # ... and lands clear: a swing collision
    (1, 0), (1, 0),
    (0, 0), (0, 0), (0, 0),             # swing 2 is clear ...
    (1, 1),                             # ... and lands on an obstacle: a touchdown collision
    (1, 1), (1, 0), (1, 1), (1, 1),     # standing: the contact it landed with ends, a new one begins
    (0, 0), (0, 0), (0, 0),             # swing 3 is clear ...
    (1, 0),                             # ... and so is its landing
    (1, 0),
]
TOUCHDOWNS = (6, 12, 20)                # the steps the three footsteps end on


def _log(tmp_path, mode="virtual"):
    t = len(STORY)
    contact = torch.ones(t, 1, 4, dtype=torch.bool)
    obstacle = torch.zeros(t, 1, 4, dtype=torch.bool)
    contact[:, 0, 0] = torch.tensor([bool(c) for c, _ in STORY])
    obstacle[:, 0, 0] = torch.tensor([bool(o) for _, o in STORY])
    foot = torch.zeros(t, 1, 4, 3)
    target = torch.zeros(t, 1, 4, 2)
    raibert = torch.zeros(t, 1, 4, 2)
    # footstep 2 was an avoidance step: its target is 5 cm behind its Raibert point, and the foot
    # landed 1 cm beside the target; the others landed 3 cm from theirs
    raibert[:, 0, 0] = torch.tensor([0.05, 0.0])
    foot[:, 0, 0, :2] = torch.tensor([0.03, 0.0])
    foot[TOUCHDOWNS[1], 0, 0, :2] = torch.tensor([0.0, 0.01])
    raibert[TOUCHDOWNS[0], 0, 0] = target[TOUCHDOWNS[0], 0, 0]   # footsteps 1 and 3: not moved
    raibert[TOUCHDOWNS[2], 0, 0] = target[TOUCHDOWNS[2], 0, 0]
    boxes = torch.tensor([[0.10, -0.05, 0.20, 0.05], [0.0, 0.0, 0.0, 0.0]]).expand(t, 1, 2, 4).clone()
    valid = torch.tensor([True, False]).expand(t, 1, 2).clone()
    arrays = {
        "time": torch.arange(t, dtype=torch.float64)[:, None] * 0.02,
        keys.BASE_POS: torch.zeros(t, 1, 3), keys.BASE_QUAT: torch.tensor([1.0, 0, 0, 0]).expand(t, 1, 4),
        keys.BASE_LIN_VEL: torch.zeros(t, 1, 3), keys.BASE_ANG_VEL: torch.zeros(t, 1, 3),
        keys.JOINT_POS: torch.zeros(t, 1, 12), keys.JOINT_VEL: torch.zeros(t, 1, 12),
        keys.FOOT_POS: foot, keys.FOOT_CONTACT: contact, keys.FOOT_OBSTACLE_CONTACT: obstacle,
        keys.FOOT_TARGET_WORLD: target, keys.FOOT_RAIBERT_WORLD: raibert,
        NEAR_AABB: boxes, NEAR_VALID: valid, "near_obstacle_height": torch.full((t, 1, 2), 0.01),
        NEAR_COST: torch.ones(t, 1, 2),
    }
    return load_trajectory(save_trajectory(tmp_path / "log.npz", arrays, policy="story", density=10.0,
                                           protocol={"obstacle_mode": mode}))


def test_the_anatomy_splits_a_hand_built_trajectory(tmp_path):
    steps = collisions.footsteps(_log(tmp_path))
    row = collisions.summarize(steps)
    assert row["footsteps"] == 3
    assert steps.swing_only.tolist() == [True, False, False]
    assert steps.landed_on.tolist() == [False, True, False]
    assert row["C"] == pytest.approx(200 / 3) and row["C_touchdown"] == pytest.approx(100 / 3)
    assert row["C_swing"] == pytest.approx(100 / 3)
    assert steps.stance_contacts == 1                                  # the contact begun while standing
    assert row["stance_contacts_per_100_footsteps"] == pytest.approx(100 / 3)
    assert steps.avoidance.tolist() == [False, True, False]
    torch.testing.assert_close(steps.error, torch.tensor([0.03, 0.01, 0.03]))
    assert row["error_median_avoidance"] == pytest.approx(0.01) and row["error_median_rest"] == pytest.approx(0.03)
    torch.testing.assert_close(steps.target_clearance, torch.full((3,), 0.10))  # target at 0, box from x = 0.1
    torch.testing.assert_close(steps.foot_clearance, torch.tensor([0.07, 0.10, 0.07]))


@pytest.mark.parametrize("box_height, label", [(0.12, "8cm_up"), (0.03, "2_5cm"), (None, "unlocated")])
def test_swing_collisions_are_split_by_the_height_of_the_box_touched(tmp_path, box_height, label):
    log = _log(tmp_path)
    if box_height is not None:
        # swing 1 brushes box 0 (x 0.10 to 0.20) with the foot centre 5 cm above the floor: inside a
        # 12 cm box, 2 cm above a 3 cm one (within touching distance, 2.2 + 1 cm)
        foot = log[keys.FOOT_POS].clone()
        foot[3, 0, 0] = torch.tensor([0.15, 0.0, 0.05])
        log.data.set(keys.FOOT_POS, foot)
        log.data.set("near_obstacle_height", torch.full_like(log["near_obstacle_height"], box_height))
    row = collisions.summarize(collisions.footsteps(log))
    names = [f"C_swing_{x}" for x in (*collisions.HEIGHT_LABELS, "unlocated")]
    assert {n: row[n] for n in names} == {n: pytest.approx(100 / 3 if n == f"C_swing_{label}" else 0.0)
                                          for n in names}
    assert sum(row[n] for n in names) == pytest.approx(row["C_swing"])


def test_rigid_obstacles_carry_the_foot_so_landing_on_one_is_a_touchdown(tmp_path):
    log = _log(tmp_path, mode="rigid")
    floor = log[keys.FOOT_CONTACT].clone()
    floor[TOUCHDOWNS[1], 0, 0] = False                  # on the box, not on the floor
    log.data.set(keys.FOOT_CONTACT, floor)
    steps = collisions.footsteps(log)
    assert steps.landed_on.tolist() == [False, True, False]   # still a landing, on the obstacle


def test_the_cli_writes_table_files_and_refuses_bad_input(tmp_path, capsys):
    log = _log(tmp_path)
    rows = collisions.main([str(tmp_path / "log.npz"), "--out", str(tmp_path / "out")])
    assert rows["story"]["10"]["footsteps"] == 3 and log.num_steps == len(STORY)
    for name in ("collisions.json", "collisions.csv", "collisions.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    assert "story" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        collisions.main([str(tmp_path / "missing.npz"), "--out", str(tmp_path / "out")])
    assert "missing.npz" in capsys.readouterr().err


def test_the_recorder_logs_the_obstacles_nearest_the_base():
    n, k = 2, 5
    state = TensorDict({
        keys.BASE_POS: torch.tensor([[0.0, 0.0, 0.3], [5.0, 0.0, 0.3]]),
        keys.BASE_QUAT: torch.tensor([1.0, 0, 0, 0]).expand(n, 4), keys.BASE_LIN_VEL: torch.zeros(n, 3),
        keys.BASE_ANG_VEL: torch.zeros(n, 3), keys.JOINT_POS: torch.zeros(n, 12), keys.JOINT_VEL: torch.zeros(n, 12),
        keys.FOOT_POS: torch.zeros(n, 4, 3), keys.FOOT_CONTACT: torch.ones(n, 4, dtype=torch.bool),
        # boxes 0.5, 0.1, 2.0, 0.3 m ahead of the origin; the last slot empty
        keys.OBSTACLE_AABB: torch.tensor([[x, -0.01, x + 0.02, 0.01] for x in (0.5, 0.1, 2.0, 0.3, 0.2)]).expand(n, k, 4),
        keys.OBSTACLE_HEIGHT: torch.arange(k, dtype=torch.float32).expand(n, k),
        keys.OBSTACLE_COST: torch.full((n, k), 0.5),
        keys.OBSTACLE_VALID: torch.tensor([True, True, True, True, False]).expand(n, k),
    }, batch_size=[n])
    recorder = TrajectoryRecorder(near_obstacles=3)
    recorder.append(state)
    arrays = recorder.arrays()
    assert arrays[NEAR_AABB].shape == (1, n, 3, 4)
    assert arrays["near_obstacle_height"][0, 0].tolist() == [1.0, 3.0, 0.0]   # 0.1, 0.3, 0.5 m ahead
    assert arrays["near_obstacle_height"][0, 1].tolist() == [2.0, 0.0, 3.0]   # nearest to x = 5
    assert arrays[NEAR_VALID].all()
    assert TrajectoryRecorder(near_obstacles=8).append(state) is None          # fewer boxes than asked: padded
    padded = TrajectoryRecorder(near_obstacles=8)
    padded.append(state)
    assert padded.arrays()[NEAR_VALID][0].sum(-1).tolist() == [4, 4]
