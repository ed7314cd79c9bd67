"""The benchmark: metrics on hand-built trajectories, the protocol, HeadingHold, trials, CLI."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from semloco import keys
from semloco.benchmark import metrics as M
from semloco.benchmark.cli import main
from semloco.benchmark.policies import BUILTIN_POLICIES, StandPolicy, load_policy
from semloco.benchmark.protocol import HeadingHold, Protocol, density_key, make_eval_env
from semloco.benchmark.report import format_table, merge_results, parse_merge_spec
from semloco.benchmark.runner import evaluate, run_trials
from semloco.envs import EnvConfig, Go2Env
from semloco.rl.commands import CommandConfig, VelocityCommand
from semloco.versions import package_versions

SHORT = Protocol(densities=(10.0, 25.0), trials=3, time_limit_s=1.0)
"""A protocol that runs in seconds: 50 policy steps per trial."""


# ------------------------------------------------------------------------------ touched_cost
def _box_scene():
    aabb = torch.tensor([[[0.0, 0.0, 0.1, 0.2], [0.05, 0.0, 0.3, 0.1], [2.0, 2.0, 2.1, 2.1]]])
    height = torch.tensor([[0.05, 0.01, 0.05]])
    cost = torch.tensor([[0.7, 0.9, 1.0]])
    valid = torch.tensor([[True, True, False]])
    return aabb, height, cost, valid


def test_touched_cost_hand_computed():
    aabb, height, cost, valid = _box_scene()
    feet = torch.tensor([[
        [0.02, 0.15, 0.07],   # 2 cm above the first box's top: within radius 2.2 cm → 0.7
        [0.08, 0.05, 0.02],   # inside both boxes → max(0.7, 0.9)
        [0.13, 0.15, 0.02],   # 3 cm beside the first box: within radius + 1 cm margin → 0.7
        [2.05, 2.05, 0.02],   # inside the invalid box only → 0
    ]])
    got = M.touched_cost(feet, aabb, height, cost, valid)
    torch.testing.assert_close(got, torch.tensor([[0.7, 0.9, 0.7, 0.0]]))
    strict = M.touched_cost(feet, aabb, height, cost, valid, margin=0.0)
    torch.testing.assert_close(strict, torch.tensor([[0.7, 0.9, 0.0, 0.0]]))


def test_touched_cost_is_invariant_under_translation_and_quarter_turns():
    g = torch.Generator().manual_seed(3)
    lo = torch.rand(2, 6, 2, generator=g)
    aabb = torch.cat([lo, lo + 0.05 + 0.2 * torch.rand(2, 6, 2, generator=g)], -1)
    height = 0.02 + 0.1 * torch.rand(2, 6, generator=g)
    cost = torch.rand(2, 6, generator=g)
    valid = torch.rand(2, 6, generator=g) < 0.8
    centres = 0.5 * (aabb[:, :4, :2] + aabb[:, :4, 2:])
    offset = torch.tensor([0.0, 0.1, 0.3, 1.5])[None, :, None] * torch.tensor([1.0, 0.5])
    feet = torch.cat([centres + offset, 0.03 * torch.rand(2, 4, 1, generator=g)], -1)
    ref = M.touched_cost(feet, aabb, height, cost, valid)
    assert (ref > 0).any() and (ref == 0).any()
    shift = torch.tensor([3.0, -1.5])
    moved = M.touched_cost(feet + torch.cat([shift, torch.zeros(1)]), aabb + shift.repeat(2), height, cost, valid)
    torch.testing.assert_close(moved, ref)
    # Rotate the scene by +90° about z: (x, y) → (-y, x); an AABB stays an AABB.
    turned_feet = torch.stack([-feet[..., 1], feet[..., 0], feet[..., 2]], -1)
    turned_aabb = torch.stack([-aabb[..., 3], aabb[..., 0], -aabb[..., 1], aabb[..., 2]], -1)
    torch.testing.assert_close(M.touched_cost(turned_feet, turned_aabb, height, cost, valid), ref)


# ------------------------------------------------------------------------------ footsteps
def _foot0(floor, obstacle, cost=None, rigid=False, **kw) -> M.FootstepEvents:
    """Footsteps of a trajectory where foot 0 follows ``floor``/``obstacle`` and the other feet stand."""
    t = len(floor)
    fc = torch.ones(t, 1, 4, dtype=torch.bool)
    fc[:, 0, 0] = torch.tensor(floor, dtype=torch.bool)
    fo = torch.zeros(t, 1, 4, dtype=torch.bool)
    fo[:, 0, 0] = torch.tensor(obstacle, dtype=torch.bool)
    phi = None
    if cost is not None:
        phi = torch.zeros(t, 1, 4)
        phi[:, 0, 0] = torch.tensor(cost)
    return M.count_footsteps(M.support_contact(fc, fo, rigid), fo, phi, **kw)


def test_a_swing_grazing_a_virtual_box_is_one_colliding_footstep_of_two():
    #        t: 0  1  2  3  4  5  6  7  8  9 10 11   (t = 0: the drop from the start pose)
    floor = [0, 1, 1, 0, 0, 0, 1, 1, 0, 0, 1, 1]
    touch = [0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0]
    cost = [0, 0, 0, 0, .6, 0, 0, 0, 0, 0, 0, 0]
    ev = _foot0(floor, touch, cost)
    assert ev.touchdown[:, 0, 0].nonzero().flatten().tolist() == [6, 10]
    assert ev.colliding[:, 0, 0].nonzero().flatten().tolist() == [6]
    assert ev.touchdown[:, 0, 1:].sum() == 0  # the feet that stood still took no step
    torch.testing.assert_close(ev.harm.sum(), torch.tensor(0.6))
    steps, hits, harm = ev.touchdown.sum(), ev.colliding.sum(), ev.harm.sum()
    assert 100 * hits / steps == 50.0 and abs(100 * harm / steps - 30.0) < 1e-5


def test_contact_chatter_is_not_a_footstep():
    ev = _foot0([1, 1, 0, 1, 1, 1], [0] * 6)
    assert ev.touchdown.sum() == 0


def test_rigid_brush_right_after_lift_off_keeps_the_swing_open_and_collides():
    # Rigid: the brush at t = 3 is support (a contact) but only 1 step after lift-off.
    ev = _foot0([1, 1, 0, 0, 0, 0, 1, 1], [0, 0, 0, 1, 0, 0, 0, 0], rigid=True)
    assert ev.touchdown[:, 0, 0].nonzero().flatten().tolist() == [6]
    assert ev.colliding[:, 0, 0].nonzero().flatten().tolist() == [6]


def test_rigid_brush_mid_swing_ends_a_colliding_footstep():
    ev = _foot0([1, 0, 0, 0, 0, 0, 1], [0, 0, 0, 1, 0, 0, 0], rigid=True)
    assert ev.touchdown[:, 0, 0].nonzero().flatten().tolist() == [3, 6]
    assert ev.colliding[:, 0, 0].nonzero().flatten().tolist() == [3]


def test_a_foot_leaving_the_box_it_stood_in_is_not_counted_twice():
    #        t: 0  1  2  3  4  5  6  7  8  9 10
    floor = [1, 1, 0, 0, 1, 1, 1, 0, 0, 0, 1]
    touch = [0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 0]   # lands into a (virtual) box, lifts out of it
    ev = _foot0(floor, touch)
    assert ev.touchdown[:, 0, 0].nonzero().flatten().tolist() == [4, 10]
    assert ev.colliding[:, 0, 0].nonzero().flatten().tolist() == [4]


def test_a_swing_that_never_leaves_a_virtual_box_lands_in_it_again_and_collides():
    #        t: 0  1  2  3  4  5  6  7  8  9 10
    floor = [1, 1, 0, 0, 1, 1, 1, 0, 0, 0, 1]
    touch = [0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1]   # lands in a tall box, swings inside it, lands in it
    ev = _foot0(floor, touch, [0, 0, 0, 0, .3, .3, .3, .3, .3, .3, .3])
    assert ev.touchdown[:, 0, 0].nonzero().flatten().tolist() == [4, 10]
    assert ev.colliding[:, 0, 0].nonzero().flatten().tolist() == [4, 10]
    torch.testing.assert_close(ev.harm[:, 0, 0].sum(), torch.tensor(0.6))


def test_a_touch_in_a_lift_off_too_short_to_be_a_footstep_is_a_stance_contact():
    #        t: 0  1  2  3  4  5  6
    floor = [1, 1, 0, 0, 0, 0, 0]
    touch = [0, 0, 0, 1, 1, 1, 1]          # rigid: lifts for one step onto a box and stands on it
    ev = _foot0(floor, touch, rigid=True)
    assert ev.touchdown.sum() == 0 and ev.colliding.sum() == 0
    assert ev.stance_contact[:, 0, 0].nonzero().flatten().tolist() == [4]
    # Virtual: touches the box in the air, lands on the floor for one step, then stands in it.
    ev = _foot0([1, 1, 0, 1, 1, 1], [0, 0, 1, 1, 1, 1])
    assert ev.touchdown.sum() == 0 and ev.stance_contact[:, 0, 0].nonzero().flatten().tolist() == [4]
    # A contact that begins while standing is one stance contact, however long it lasts.
    ev = _foot0([1, 1, 1, 1, 1], [0, 0, 1, 1, 1], rigid=True)
    assert ev.stance_contact[:, 0, 0].nonzero().flatten().tolist() == [2]


def test_stance_contacts_and_the_first_landing_do_not_count():
    # Standing on a box from the first landing: no footstep, no collision.
    ev = _foot0([0, 0, 0, 1, 1, 1], [0, 0, 0, 1, 1, 1], rigid=True)
    assert ev.touchdown.sum() == 0 and ev.colliding.sum() == 0


def test_episode_start_makes_the_next_support_a_landing():
    floor, touch = [1, 0, 0, 1], [0, 0, 0, 0]
    assert _foot0(floor, touch).touchdown.sum() == 1
    start = torch.zeros(4, 1, dtype=torch.bool)
    start[3] = True
    assert _foot0(floor, touch, episode_start=start).touchdown.sum() == 0


def test_streaming_counter_matches_the_whole_trajectory_function():
    g = torch.Generator().manual_seed(0)
    support = torch.rand(40, 3, 4, generator=g) < 0.7
    obstacle = torch.rand(40, 3, 4, generator=g) < 0.2
    cost = torch.rand(40, 3, 4, generator=g)
    ref = M.count_footsteps(support, obstacle, cost)
    counter = M.FootstepCounter(3)
    for t in range(40):
        ev = counter.update(support[t], obstacle[t], cost[t])
        assert torch.equal(ev.touchdown, ref.touchdown[t]) and torch.equal(ev.colliding, ref.colliding[t])
    assert ref.touchdown.sum() > 10 and ref.colliding.sum() > 0
    assert (ref.colliding <= ref.touchdown).all() and (ref.harm <= ref.colliding.float()).all()


def test_footstep_inputs_are_checked():
    with pytest.raises(ValueError, match="min_air_steps"):
        M.FootstepCounter(2, min_air_steps=0)
    with pytest.raises(ValueError, match="support and obstacle"):
        M.FootstepCounter(2).update(torch.zeros(3, 4, dtype=torch.bool), torch.zeros(3, 4, dtype=torch.bool))


# ------------------------------------------------------------------------------ D, S, outcomes
def test_distance_of_a_robot_that_falls_at_3_m_and_one_that_finishes():
    x = torch.zeros(51, 2)
    x[:41, 0] = torch.linspace(0, 3.0, 41)                         # falls at step 40, x = 3 m
    x[41:, 0] = 3.4                                                # slides on after the fall
    x[:, 1] = torch.linspace(0, 10.4, 51)                          # walks past the end
    mask = torch.ones(51, 2, dtype=torch.bool)
    mask[41:, 0] = False
    d = M.track_distance(x, 10.0, mask=mask)
    torch.testing.assert_close(d, torch.tensor([3.0, 10.0]))
    # Reaching the end counts the full length even if x is read just before the line.
    torch.testing.assert_close(M.track_distance(torch.tensor([[9.99]]), 10.0, success=torch.tensor([True])),
                               torch.tensor([10.0]))
    torch.testing.assert_close(M.track_distance(torch.tensor([[-0.3]]), 10.0), torch.tensor([0.0]))


def test_outcome_precedence():
    b = lambda *v: torch.tensor(v, dtype=torch.bool)  # noqa: E731
    out = M.classify_outcome(reached_end=b(1, 0, 0, 0, 0, 0), terminated=b(1, 1, 1, 0, 0, 0),
                             trunk_contact=b(0, 1, 0, 0, 0, 0), off_track=b(0, 0, 1, 1, 0, 0),
                             truncated=b(0, 0, 0, 1, 1, 0))
    assert out.tolist() == [M.SUCCESS, M.TRUNK_CONTACT, M.FALL, M.OFF_TRACK, M.TIMEOUT, -1]


def _records() -> M.TrialRecords:
    r = M.TrialRecords.empty(4)
    r.distance = torch.tensor([3.0, 10.0, 5.0, 10.0])
    r.outcome = torch.tensor([M.FALL, M.SUCCESS, M.TIMEOUT, M.SUCCESS])
    r.footsteps = torch.tensor([10, 40, 20, 40])
    r.colliding_footsteps = torch.tensor([5, 4, 2, 0])
    r.harm = torch.tensor([2.5, 1.0, 0.5, 0.0])
    r.leg_contact_steps = torch.tensor([1, 0, 0, 0])
    r.policy_steps = torch.tensor([100, 1250, 2500, 1250])
    r.duration_s = r.policy_steps * 0.02
    return r


def test_summary_hand_computed():
    s = M.summarize(_records(), 10.0)
    assert s["D"] == pytest.approx(7.0)
    half = 1.959964 * math.sqrt(38 / 3) / 2                       # sd of (3, 10, 5, 10) over √4
    assert s["D_ci"] == pytest.approx([7.0 - half, 7.0 + half], abs=1e-4)
    assert s["S"] == pytest.approx(50.0)
    assert s["S_ci"] == pytest.approx([15.00, 85.00], abs=0.01)    # Wilson, 2 of 4
    assert s["C"] == pytest.approx(100 * 11 / 110)
    # Delta method: residuals (4, 0, 0, -4), Σ r² = 32, mean footsteps 27.5.
    c_half = 100 * 1.959964 * math.sqrt(32 / (4 * 3 * 27.5**2))
    assert s["C_ci"] == pytest.approx([0.0, 10.0 + c_half], abs=1e-3)  # clipped at 0
    assert s["C_weighted"] == pytest.approx(100 * 4 / 110)
    assert s["leg_contact"] == pytest.approx(100 / 5100)
    assert s["trunk_contact"] == 0.0
    assert s["outcomes"] == pytest.approx({"success": 50.0, "fall": 25.0, "trunk_contact": 0.0, "off_track": 0.0,
                                           "timeout": 25.0})
    assert s["footsteps"] == 110 and s["trials"] == 4


def test_statistics_edge_cases():
    assert M.wilson_ci(0, 10)[1] == 0.0 and M.wilson_ci(10, 10)[2] == 1.0
    assert all(math.isnan(v) for v in M.ratio_ci(torch.zeros(3), torch.zeros(3)))
    assert M.mean_ci(torch.tensor([2.0])) == (2.0, 2.0, 2.0)
    with pytest.raises(ValueError, match="successes"):
        M.wilson_ci(5, 3)
    r = _records()
    r.outcome[0] = -1
    with pytest.raises(ValueError, match="no outcome"):
        M.summarize(r, 10.0)


# ------------------------------------------------------------------------------ protocol
def test_protocol_defaults_are_the_papers_and_bad_values_are_named():
    p = Protocol()
    assert p.densities == (10.0, 15.0, 20.0, 25.0) and p.forward_speed == 0.4 and p.obstacle_mode == "movable"
    assert (p.track_length, p.track_width, p.time_limit_s) == (10.0, 2.0, 50.0)
    cfg = p.env_config(25.0, 4, nthread=1)
    assert cfg.layout == "track" and cfg.obstacle_mode == "movable" and cfg.init_joint_noise == 0.0
    assert cfg.separate and cfg.num_dynamic == 16
    static = Protocol(obstacle_mode="rigid").env_config(25.0, 4, nthread=1)
    assert static.obstacle_mode == "rigid" and not static.separate and static.num_dynamic == 0
    assert cfg.episode_steps == 2500 and not cfg.domain_randomization.changes_model
    for bad, field in (({"densities": ()}, "densities"), ({"densities": (10.0, 10.0)}, "densities"),
                       ({"trials": 0}, "trials"), ({"time_limit_s": 0.0}, "time_limit_s"),
                       ({"obstacle_mode": "none"}, "obstacle_mode")):
        with pytest.raises(ValueError, match=field):
            Protocol(**bad)
    assert density_key(10.0) == "10" and density_key(12.5) == "12.5"


def test_protocol_task_keeps_the_policys_settings_and_removes_randomness():
    from dataclasses import replace

    from semloco.rl.task import TaskConfig, ablate
    from semloco.rl.transforms import ObservationConfig

    trained = ablate(TaskConfig(observation=ObservationConfig(noise=True)), "no-semantic")
    task = Protocol().task(trained, 15.0, 8, nthread=1)
    assert task.map_modality == "elevation" and task.planner.source == "elevation_map"
    assert task.observation.noise is False and task.command.fixed == (0.4, 0.0, 0.0)
    assert task.density.enabled is False and task.slim_output is False and task.gait.ranges is None
    assert task.env.density == 15.0 and task.env.num_envs == 8
    assert replace(trained, observation=task.observation).observation.blind is False


# ------------------------------------------------------------------------------ HeadingHold
def _heading_td(yaw):
    n = len(yaw)
    return TensorDict({keys.COMMAND: torch.tensor([[0.4, 0.1, 0.7]]).expand(n, 3).clone(),
                       keys.BASE_POSE: torch.stack([torch.zeros(n), torch.zeros(n), torch.tensor(yaw)], -1)},
                      batch_size=[n])


def test_heading_hold_alone_hand_computed_and_rotation_invariant():
    out = HeadingHold(gain=0.5, max_rate=0.5)(_heading_td([0.2, -3.0, 0.0]))
    torch.testing.assert_close(out[keys.COMMAND][:, 2], torch.tensor([-0.1, 0.5, 0.0]))
    torch.testing.assert_close(out[keys.COMMAND][:, :2], torch.tensor([[0.4, 0.1]] * 3))
    # Turning the heading and the robot by the same angle changes nothing (across ±π too).
    a = HeadingHold(heading=0.0)(_heading_td([0.2, -0.3]))[keys.COMMAND]
    b = HeadingHold(heading=3.0)(_heading_td([3.2 - 2 * math.pi, 2.7]))[keys.COMMAND]
    torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="gain"):
        HeadingHold(gain=-1.0)


def test_lateral_hold_steers_back_to_the_centre_line():
    pose = torch.tensor([[2.0, 0.3, 0.0], [2.0, -1.0, 0.0], [5.0, 0.3, 0.5]])
    td = TensorDict({keys.COMMAND: torch.tensor([[0.4, 0.0, 0.0]]).expand(3, 3).clone(), keys.BASE_POSE: pose}, [3])
    out = HeadingHold(gain=0.0, lateral_gain=0.5, max_lateral=0.2)(td)[keys.COMMAND]
    # 0.3 m left: −0.15 m/s; 1 m right: clipped to +0.2; yawed 0.5 rad: −0.15·cos 0.5
    torch.testing.assert_close(out[:, 1], torch.tensor([-0.15, 0.2, -0.15 * math.cos(0.5)]))
    torch.testing.assert_close(out[:, 0], torch.full((3,), 0.4))
    # Turning the track and the robot together changes nothing.
    turn = 0.7
    c, s = math.cos(turn), math.sin(turn)
    rotated = torch.stack([c * pose[:, 0] - s * pose[:, 1], s * pose[:, 0] + c * pose[:, 1], pose[:, 2] + turn], -1)
    td2 = TensorDict({keys.COMMAND: torch.tensor([[0.4, 0.0, 0.0]]).expand(3, 3).clone(), keys.BASE_POSE: rotated}, [3])
    out2 = HeadingHold(gain=0.0, heading=turn, lateral_gain=0.5, max_lateral=0.2)(td2)[keys.COMMAND]
    torch.testing.assert_close(out2, out)


def test_heading_hold_in_compose_inside_the_env_batched():
    base = Go2Env(EnvConfig(num_envs=3, obstacle_mode="none", nthread=1, seed=4))
    env = TransformedEnv(base, Compose(VelocityCommand(CommandConfig(fixed=(0.4, 0.0, 0.0))), HeadingHold(1.0, 0.3)))
    check_env_specs(env)
    td = env.reset()
    yaw = td[keys.BASE_POSE][:, 2]
    assert yaw.abs().max() > 0.1  # the disk layout starts at random yaws
    expected = (-yaw).remainder(2 * math.pi)
    expected = torch.where(expected > math.pi, expected - 2 * math.pi, expected).clamp(-0.3, 0.3)
    torch.testing.assert_close(td[keys.COMMAND][:, 2], expected)
    td = env.step(td.set("action", torch.zeros(3, 12)))
    assert td["next", keys.COMMAND].shape == (3, 3)
    assert (td["next", keys.COMMAND][:, 0] == 0.4).all()
    env.close()


def test_eval_env_has_the_heading_hold_after_the_command():
    env = make_eval_env(load_policy("stand"), SHORT, 10.0, 2, nthread=1)
    names = [type(t).__name__ for t in env.transform]
    assert names[:3] == ["VelocityCommand", "HeadingHold", "GaitClock"]
    env.close()
    env = make_eval_env(load_policy("stand"), Protocol(heading_gain=0.0, lateral_gain=0.0), 10.0, 2, nthread=1)
    assert "HeadingHold" not in [type(t).__name__ for t in env.transform]
    env.close()


# ------------------------------------------------------------------------------ layouts
_LAYOUT_SCRIPT = """
import hashlib, torch
from semloco.benchmark.protocol import Protocol
from semloco.envs import Go2Env
env = Go2Env(Protocol(layout_seed=7).env_config(20.0, {n}, nthread=1))
env.set_layout_index(torch.tensor({idx}))
td = env.reset()
v = td["obstacle_valid"][{row}]
data = torch.cat([td["obstacle_aabb"][{row}][v].flatten(), td["obstacle_height"][{row}][v], td["obstacle_cost"][{row}][v]])
print(int(v.sum()), hashlib.sha256(data.numpy().tobytes()).hexdigest())
"""


def _layout_fingerprint(n, idx, row, subprocess_run):
    code = _LAYOUT_SCRIPT.format(n=n, idx=idx, row=row)
    if subprocess_run:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        return out.stdout.split()
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(code, {})
    return buf.getvalue().split()


def test_the_same_layout_index_gives_the_same_obstacles_in_two_processes():
    here = _layout_fingerprint(1, [5], 0, subprocess_run=False)
    there = _layout_fingerprint(3, [2, 9, 5], 2, subprocess_run=True)  # another process, another env slot
    assert here == there and int(here[0]) > 5
    other = _layout_fingerprint(1, [6], 0, subprocess_run=False)
    assert other[1] != here[1]


# ------------------------------------------------------------------------------ trials
def test_stand_never_walks():
    ev = evaluate([load_policy("stand")], SHORT, num_envs=2, nthread=1, progress=False)
    for key in ("10", "25"):
        s = ev.summaries["stand"][key]
        assert s["D"] == 0.0 and s["S"] == 0.0 and s["footsteps"] == 0 and math.isnan(s["C"])
        assert s["outcomes"]["timeout"] == 100.0 and s["mean_duration_s"] == pytest.approx(1.0)
        assert ev.records["stand"][key].layout_index.tolist() == [0, 1, 2]


def test_two_evaluations_give_identical_tables_and_batching_does_not_change_a_trial():
    policies = [load_policy(name) for name in BUILTIN_POLICIES]
    a = evaluate(policies, SHORT, num_envs=2, nthread=1, progress=False)     # two waves per density
    b = evaluate(policies, SHORT, num_envs=2, nthread=1, progress=False)
    c = evaluate(policies, SHORT, num_envs=3, nthread=2, progress=False)     # one wave
    assert json.dumps(a.summaries) == json.dumps(b.summaries)
    walk = a.summaries["blind-walk"]["10"]
    assert walk["footsteps"] >= 3 * 4 and walk["D"] > 0.1   # 1 s of a 2.3 Hz walk: ~2 steps per foot
    assert format_table(a.summaries, SHORT.densities) == format_table(b.summaries, SHORT.densities)
    for name in a.records:
        for key in a.records[name]:
            ra, rc = a.records[name][key].as_dict(), c.records[name][key].as_dict()
            assert ra == rc, (name, key)


def test_refilled_envs_start_their_next_trial_afresh():
    protocol = Protocol(densities=(10.0,), trials=5, time_limit_s=0.4)
    env = make_eval_env(load_policy("stand"), protocol, 10.0, 2, nthread=1)
    starts = []

    def on_step(td):
        starts.append(td[keys.STEP_COUNT][:, 0].clone())

    rec = run_trials(env, StandPolicy(), protocol, torch.tensor([4, 3, 2, 1, 0]), on_step=on_step)
    env.close()
    assert rec.layout_index.tolist() == [4, 3, 2, 1, 0]
    assert rec.policy_steps.tolist() == [20] * 5  # every trial ran the full 0.4 s, none inherited steps
    steps = torch.stack(starts)
    assert int(steps.max()) == 20 and len(starts) == 1 + 3 * 20


def test_trajectory_logs(tmp_path):
    from semloco.trajlog import load_trajectory

    protocol = Protocol(densities=(10.0,), trials=3, time_limit_s=0.3)
    evaluate([load_policy("stand")], protocol, num_envs=2, nthread=1, progress=False, trajectory_dir=tmp_path)
    log = load_trajectory(tmp_path / "stand_rho10.npz")
    assert log.metadata["policy"] == "stand" and log.metadata["density"] == 10.0
    assert log["done"].sum() == 3                                  # one end per trial
    trial = log["eval_trial"]
    assert set(trial[trial >= 0].unique().tolist()) == {0, 1, 2}
    assert log["foot_target_world"].shape[1:] == (2, 4, 2)


def test_policy_specs():
    assert load_policy("stand").name == "stand"
    with pytest.raises(ValueError, match="neither a built-in"):
        load_policy("no-such-policy")


# ------------------------------------------------------------------------------ CLI
def test_cli_writes_json_csv_png_and_prints_the_table(tmp_path, capsys):
    out = tmp_path / "eval"
    main(["--policy", "stand", "--densities", "10", "25", "--trials", "2", "--time-limit", "0.3", "--out", str(out),
          "--num-envs", "2", "--nthread", "1", "--no-progress"])
    printed = capsys.readouterr().out
    assert "stand" in printed and "10 obstacles/m²" in printed and "D (m)" in printed
    results = json.loads((out / "results.json").read_text())
    assert list(results) == ["stand"] and list(results["stand"]) == ["10", "25"]
    assert {"D", "S", "C", "C_weighted", "leg_contact", "D_ci"} <= set(results["stand"]["10"])
    assert results["stand"]["10"]["C"] is None  # no footstep: undefined, JSON null
    for name in ("results.csv", "results.png", "trials.csv", "protocol.json"):
        assert (out / name).stat().st_size > 0
    versions = json.loads((out / "protocol.json").read_text())["versions"]
    assert versions == package_versions() and {"torch", "torchrl", "mujoco", "pinocchio", "numpy"} <= set(versions)
    assert len((out / "trials.csv").read_text().strip().splitlines()) == 1 + 4


def test_cli_rejects_bad_arguments(tmp_path):
    with pytest.raises(SystemExit):
        main(["--densities", "10", "--out", str(tmp_path)])           # no policy
    with pytest.raises(SystemExit):
        main(["--policy", "stand", "--trials", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(["--policy", "stand", "--policy", "stand", "--out", str(tmp_path)])


def test_merged_evaluations_equal_one_joint_evaluation(tmp_path, capsys):
    common = ["--densities", "10", "--trials", "2", "--time-limit", "0.4", "--num-envs", "2", "--nthread", "1",
              "--no-progress"]
    main(["--policy", "stand", "--out", str(tmp_path / "a")] + common)
    main(["--policy", "blind-walk", "--out", str(tmp_path / "b")] + common)
    main(["--policy", "stand", "--policy", "blind-walk", "--out", str(tmp_path / "joint")] + common)
    capsys.readouterr()
    main(["--merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "merged")])
    assert "blind-walk" in capsys.readouterr().out
    merged, joint = tmp_path / "merged", tmp_path / "joint"
    for name in ("results.json", "protocol.json", "results.csv", "trials.csv"):
        assert (merged / name).read_text() == (joint / name).read_text(), name
    assert (merged / "results.png").stat().st_size > 0
    # a baseline evaluated twice is kept once; a rename keeps two evaluations of one name apart
    main(["--merge", str(tmp_path / "joint"), f"{tmp_path / 'a'}:stand=stand-again", str(tmp_path / "b"),
          "--out", str(tmp_path / "renamed")])
    renamed = json.loads((tmp_path / "renamed" / "results.json").read_text())
    assert list(renamed) == ["stand", "blind-walk", "stand-again"]
    assert renamed["stand-again"] == renamed["stand"]
    rows = (tmp_path / "renamed" / "trials.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3 * 2 and sum(r.startswith("stand-again,") for r in rows) == 2


def test_merge_refuses_other_protocols_and_repeated_policies(tmp_path):
    common = ["--trials", "1", "--time-limit", "0.2", "--num-envs", "1", "--nthread", "1", "--no-progress"]
    main(["--policy", "stand", "--densities", "10", "--out", str(tmp_path / "a")] + common)
    main(["--policy", "blind-walk", "--densities", "25", "--out", str(tmp_path / "b")] + common)
    with pytest.raises(ValueError, match="densities"):
        merge_results([tmp_path / "a", tmp_path / "b"], tmp_path / "m")
    shutil.copytree(tmp_path / "a", tmp_path / "c")                     # "stand" again, other results
    results = json.loads((tmp_path / "c" / "results.json").read_text())
    results["stand"]["10"]["D"] = 1.0
    (tmp_path / "c" / "results.json").write_text(json.dumps(results))
    with pytest.raises(ValueError, match="different results"):
        merge_results([tmp_path / "a", tmp_path / "c"], tmp_path / "m")
    with pytest.raises(ValueError, match="no policy 'ours'"):
        merge_results([tmp_path / "a", tmp_path / "c"], tmp_path / "m", [{}, {"ours": "x"}])
    with pytest.raises(ValueError, match="OLD=NEW"):
        parse_merge_spec("runs/x:ours")
    with pytest.raises(ValueError, match="no results.json"):
        merge_results([tmp_path / "a", tmp_path], tmp_path / "m")
    with pytest.raises(SystemExit):
        main(["--merge", str(tmp_path / "a"), "--policy", "stand", "--out", str(tmp_path / "m")])


def test_benchmark_cli_runs_as_a_module_and_under_its_old_name():
    import subprocess
    import sys

    for module in ("semloco.benchmark", "semloco.rl.evaluate"):
        done = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert "Table I" in done.stdout and "--merge" in done.stdout, module
