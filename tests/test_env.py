"""Behaviour of the batched Go2 environment, its model and its obstacle layouts."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from semloco import keys, robot
from semloco.envs import DomainRandomization, EnvConfig, Go2Env
from semloco.envs.catalogue import class_table
from semloco.envs.layout import (Obstacles, recycle_disk, sample_disk_layout, sample_track_layout,
                                 stream_slots)
from semloco.geometry import MAP_WINDOW_RADIUS

FIGURES = Path(__file__).resolve().parents[2] / "shared" / "go2" / "figures.md"


def make_env(**kw) -> Go2Env:
    kw.setdefault("num_envs", 4)
    kw.setdefault("nthread", 1)
    return Go2Env(EnvConfig(**kw))


def zero_policy(td):
    return td.set("action", torch.zeros(td.batch_size[0], 12))


# ------------------------------------------------------------------------------------ model
def test_joint_order_and_limits_match_published_figures_and_pinocchio():
    m = mujoco.MjModel.from_xml_path(str(robot.asset_path("go2.xml")))
    names = [m.joint(i).name for i in range(1, m.njnt)]
    assert tuple(names) == robot.JOINT_NAMES
    assert np.allclose(m.jnt_range[1:], np.array(robot.JOINT_RANGES), atol=1e-6)
    assert np.allclose(m.actuator_forcerange[:, 1], robot.TORQUE_LIMITS)
    assert np.allclose(m.actuator_gainprm[:, 0], robot.KP) and np.allclose(m.actuator_biasprm[:, 2], -robot.KD)

    # The figures file lists the limits in a table: parse it and compare.
    if FIGURES.exists():
        text = FIGURES.read_text()
        rows = dict(re.findall(r"\| (hip \(abduction\)|thigh, front legs|thigh, rear legs|calf \(knee\)) \| \[([^\]]+)\]", text))
        rng = lambda s: tuple(float(v) for v in s.split(","))
        for j, (lo, hi) in zip(robot.JOINT_NAMES, robot.JOINT_RANGES):
            part = "hip (abduction)" if "hip" in j else "calf (knee)" if "calf" in j else \
                ("thigh, front legs" if j[0] == "F" else "thigh, rear legs")
            assert rng(rows[part]) == pytest.approx((lo, hi), abs=1e-6)

    pm = pin.buildModelFromMJCF(str(robot.asset_path("go2.xml")))
    assert tuple(pm.names[2:]) == robot.JOINT_NAMES  # universe, root (free flyer), then the legs
    assert np.allclose(pm.lowerPositionLimit[7:], [r[0] for r in robot.JOINT_RANGES], atol=1e-6)
    assert np.allclose(pm.upperPositionLimit[7:], [r[1] for r in robot.JOINT_RANGES], atol=1e-6)
    assert sum(i.mass for i in pm.inertias) == pytest.approx(sum(m.body_mass), rel=1e-9)
    assert sum(m.body_mass) == pytest.approx(15.206, abs=0.01)  # Menagerie's total from figures.md


def test_home_keyframe_is_the_default_pose():
    m = mujoco.MjModel.from_xml_path(str(robot.asset_path("go2.xml")))
    key = m.key(robot.HOME_KEY)
    assert np.allclose(key.qpos[7:], robot.DEFAULT_JOINT_POS)
    assert np.allclose(key.ctrl, robot.DEFAULT_JOINT_POS)


def test_stands_for_five_seconds_with_zero_action():
    env = make_env(num_envs=2, obstacle_mode="none")
    td = env.rollout(int(5.0 / robot.POLICY_DT), zero_policy, break_when_any_done=False)
    nxt = td["next"]
    assert not nxt["done"].any()
    z = nxt[keys.BASE_POS][..., 2]
    assert (z[:, -50:] > 0.2).all() and (z[:, -50:] < 0.35).all()
    assert nxt[keys.PROJECTED_GRAVITY][:, -1, 2].max() < -0.99  # level
    assert nxt[keys.FOOT_CONTACT][:, -1].all()
    assert nxt[keys.BASE_LIN_VEL][:, -50:].abs().max() < 0.05  # at rest


# ------------------------------------------------------------------------------------ TorchRL contract
@pytest.mark.parametrize("mode,layout", [("none", "disk"), ("virtual", "disk"), ("rigid", "disk"),
                                         ("rigid", "track")])
def test_check_env_specs(mode, layout):
    env = make_env(obstacle_mode=mode, layout=layout, density=10.0)
    check_env_specs(env)


def test_same_seed_gives_identical_trajectories():
    def run(seed):
        env = make_env(obstacle_mode="rigid", density=15.0, seed=seed,
                       domain_randomization=DomainRandomization.training())
        env.set_seed(seed)
        g = torch.Generator().manual_seed(7)
        actions = torch.randn(60, 4, 12, generator=g) * 0.5
        td = env.reset()
        out = []
        for a in actions:
            td["action"] = a
            td = env.step(td)
            out.append(td["next"].clone())
            td = env.step_mdp(td)
        return torch.stack(out)

    a, b, c = run(3), run(3), run(4)
    for k in (keys.BASE_POS, keys.JOINT_POS, keys.FOOT_POS, keys.OBSTACLE_AABB):
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a[keys.OBSTACLE_AABB], c[keys.OBSTACLE_AABB])


def test_partial_reset_touches_only_masked_envs():
    env = make_env(obstacle_mode="rigid", density=10.0)
    td = env.reset()
    for _ in range(20):
        td["action"] = torch.randn(4, 12) * 0.3
        td = env.step_mdp(env.step(td))
    before_state = env.sim.state.copy()
    before = td.clone()
    mask = torch.tensor([True, False, True, False])
    reset_td = env.reset(td.clone().set("_reset", mask[:, None]))
    keep = ~mask
    assert np.array_equal(env.sim.state[keep.numpy()], before_state[keep.numpy()])
    for k in (keys.BASE_POS, keys.JOINT_POS, keys.OBSTACLE_AABB, keys.STEP_COUNT):
        assert torch.equal(reset_td[k][keep], before[k][keep]), k
    assert (reset_td[keys.STEP_COUNT][mask] == 0).all()
    assert (before[keys.STEP_COUNT][mask] == 20).all()
    assert not torch.equal(reset_td[keys.OBSTACLE_AABB][mask], before[keys.OBSTACLE_AABB][mask])


# ------------------------------------------------------------------------------------ obstacles
def _box_ahead_of_front_left_foot(env: Go2Env, td) -> Obstacles:
    foot = td[keys.FOOT_POS][:, 0, :2]  # FL foot, world
    yaw = td[keys.BASE_POSE][:, 2]
    ahead = foot + 0.07 * torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    o = Obstacles.empty(env.num_envs, env.num_obstacles)
    o.xy[:, 0] = ahead
    o.half[:, 0] = 0.03
    o.height[:, 0] = 0.08
    o.cost[:, 0] = 1.0
    o.label[:, 0] = 9
    o.valid[:, 0] = True
    return o


@pytest.mark.parametrize("mode", ["virtual", "rigid"])
def test_foot_driven_into_a_box_contacts_only_when_rigid(mode):
    env = make_env(num_envs=2, obstacle_mode=mode, density=2.0, init_yaw_range=0.0, init_joint_noise=0.0)
    td = env.reset()
    env.set_obstacles(torch.ones(2, dtype=torch.bool), _box_ahead_of_front_left_foot(env, td))
    action = torch.zeros(2, 12)
    action[:, 1] = -2.5  # FL thigh forward: the foot swings into the box
    action[:, 2] = 1.0
    mujoco_obstacle_contact, flagged = False, False
    s = env.sim.sensors
    for _ in range(40):
        td["action"] = action
        td = env.step_mdp(env.step(td))
        sens = env.sim._sensor_out
        mujoco_obstacle_contact |= bool(((sens[:, :, s.foot_any] - sens[:, :, s.foot_floor]) > 0.5).any())
        flagged |= bool(td[keys.FOOT_OBSTACLE_CONTACT][:, 0].all())
    if mode == "rigid":
        assert mujoco_obstacle_contact and flagged
    else:
        assert not mujoco_obstacle_contact  # the box is only in the state
        assert flagged  # ... but the foot sphere overlapping it is reported


def test_a_reset_leaves_the_contacts_of_the_step_before_as_they_were():
    """The collector stores a step after the resets it triggers: resetting must not clear the
    contact flags already handed out with that step."""
    from tensordict import TensorDict

    env = make_env(num_envs=2, obstacle_mode="rigid", density=2.0, init_yaw_range=0.0, init_joint_noise=0.0)
    td = env.reset()
    env.set_obstacles(torch.ones(2, dtype=torch.bool), _box_ahead_of_front_left_foot(env, td))
    action = torch.zeros(2, 12)
    action[:, 1], action[:, 2] = -2.5, 1.0  # FL thigh forward: the foot swings into the box
    for _ in range(40):
        td["action"] = action
        out = env.step(td)
        nxt = out["next"]
        if nxt[keys.FOOT_OBSTACLE_CONTACT][:, 0].all():
            break
        td = env.step_mdp(out)
    flags = nxt[keys.FOOT_OBSTACLE_CONTACT].clone()
    assert flags[:, 0].all()
    env.reset(TensorDict({"_reset": torch.ones(2, 1, dtype=torch.bool)}, batch_size=[2]))
    assert torch.equal(nxt[keys.FOOT_OBSTACLE_CONTACT], flags)


def test_rigid_obstacles_never_collide_with_floor_or_each_other():
    env = make_env(num_envs=1, obstacle_mode="rigid", density=25.0)
    env.reset()
    m = env.models[0]
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, env.sim.state[0], mujoco.mjtState.mjSTATE_FULLPHYSICS.value)
    d.qpos[2] = 3.0  # lift the robot clear of everything
    mujoco.mj_forward(m, d)
    assert int(env.obstacles.valid.sum()) > 100
    assert d.ncon == 0


def test_disk_layout_fills_density_and_keeps_the_start_footprint_clear():
    g = torch.Generator().manual_seed(0)
    table = class_table()
    start = torch.tensor([[0.0, 0.0, 0.0], [1.0, -2.0, 1.2]])
    o = sample_disk_layout(start, torch.tensor([10.0, 25.0]), 160, 1.35, table, g)
    expected = torch.round(torch.tensor([10.0, 25.0]) * math.pi * 1.35**2)
    assert torch.equal(o.valid.sum(1).float(), expected)
    assert ((o.xy - start[:, None, :2]).norm(dim=-1)[o.valid] <= 1.35 + 1e-6).all()
    # No box touches the robot's stand footprint (bounded by a 0.2 m circle around the base).
    for i in range(2):
        lo, hi = (o.xy - o.half)[i][o.valid[i]], (o.xy + o.half)[i][o.valid[i]]
        nearest = torch.maximum(torch.minimum(start[i, :2], hi), lo)
        assert ((nearest - start[i, :2]).norm(dim=-1) > 0.2).all()


def test_recycled_obstacles_never_appear_inside_the_map_window():
    g = torch.Generator().manual_seed(1)
    table = class_table()
    n, radius = 64, 1.35
    start = torch.zeros(n, 3)
    o = sample_disk_layout(start, torch.full((n,), 25.0), 144, radius, table, g)
    xy = torch.zeros(n, 2)
    heading = torch.rand(n, generator=g) * 2 * math.pi
    total = 0
    for step in range(300):
        heading = heading + 0.05 * torch.randn(n, generator=g)
        speed = 0.02 + 0.08 * torch.rand(n, 1, generator=g)  # 0.2–1.0 m/s at 0.1 s per pass
        moved = speed * torch.stack([torch.cos(heading), torch.sin(heading)], -1)
        xy = xy + moved
        o, recycled = recycle_disk(o, xy, moved, radius, table, g)
        total += int(recycled.sum())
        lo, hi = o.xy - o.half, o.xy + o.half
        nearest = torch.maximum(torch.minimum(xy[:, None, :], hi), lo)
        gap = (nearest - xy[:, None, :]).norm(dim=-1)
        assert (gap[recycled] > MAP_WINDOW_RADIUS).all()
    assert total > 1000
    # Density is kept: the count inside the disk stays the layout's count.
    inside = ((o.xy - xy[:, None, :]).norm(dim=-1) <= radius + 1e-5) & o.valid
    assert inside.sum(1).float().mean() == pytest.approx(float(round(25 * math.pi * radius**2)), rel=0.02)


def test_track_layout_is_a_pure_function_of_seed_density_and_index():
    table = class_table()
    kw = dict(length=10.0, width=2.0, layout_seed=0, start_clearance=0.45, table=table)
    a = sample_track_layout(25.0, 3, **kw)
    b = sample_track_layout(25.0, 3, **kw)
    c = sample_track_layout(25.0, 4, **kw)
    assert a.valid.shape == (1, 500)
    assert torch.equal(a.xy, b.xy) and not torch.equal(a.xy, c.xy)
    assert ((a.xy[..., 0] - a.half[..., 0]) >= 0.45 - 1e-6).all()
    assert (a.xy[..., 1].abs() <= 1.0).all()
    code = ("from semloco.envs.layout import sample_track_layout; from semloco.envs.catalogue import class_table;"
            "o = sample_track_layout(25.0, 3, length=10.0, width=2.0, layout_seed=0, start_clearance=0.45,"
            " table=class_table()); print(repr(o.xy.sum().item()), repr(o.height.sum().item()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert float(out[0]) == a.xy.sum().item() and float(out[1]) == a.height.sum().item()


def test_empty_layouts_are_valid():
    table = class_table()
    empty = sample_track_layout(0.0, 0, length=10.0, width=2.0, layout_seed=0, start_clearance=0.45, table=table)
    assert empty.valid.shape == (1, 0)
    env = make_env(num_envs=2, obstacle_mode="rigid", layout="track", density=0.0, max_obstacles=1)
    td = env.reset()
    assert not td[keys.OBSTACLE_VALID].any()


def test_stream_slots_keeps_visible_obstacles_in_place():
    xy = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [0.5, 0.0], [0.2, 0.1]]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    slots, over = stream_slots(torch.full((1, 3), -1), xy, valid, torch.tensor([[0.0, 0.0]]), 1.0)
    assert slots.tolist() == [[0, 2, 3]] and over.item() == 0
    slots, _ = stream_slots(slots, xy, valid, torch.tensor([[0.6, 0.0]]), 0.55)
    assert slots.tolist() == [[-1, 2, 3]]
    slots, _ = stream_slots(slots, xy, valid, torch.tensor([[4.6, 0.0]]), 1.0)
    assert slots.tolist() == [[1, -1, -1]]
    _, over = stream_slots(torch.full((1, 2), -1), xy, valid, torch.tensor([[0.0, 0.0]]), 1.0)
    assert over.item() == 1


def test_track_env_streams_the_layout_it_was_given():
    env = make_env(num_envs=2, obstacle_mode="rigid", layout="track", density=20.0)
    env.set_layout_index(torch.tensor([5, 5]))
    td = env.reset()
    assert torch.equal(td[keys.OBSTACLE_AABB][0], td[keys.OBSTACLE_AABB][1])
    lay = sample_track_layout(20.0, 5, length=10.0, width=2.0, layout_seed=0, start_clearance=0.45,
                              table=class_table())
    near = (lay.xy[0].norm(dim=-1) < env.config.layout_radius) & lay.valid[0]
    assert int(td[keys.OBSTACLE_VALID][0].sum()) == int(near.sum())
    assert (td[keys.BASE_POSE][:, 2] == 0).all()


# ------------------------------------------------------------------------------------ randomisation
def test_domain_randomisation_is_off_by_default_and_reproducible():
    env = make_env(num_envs=3, obstacle_mode="none")
    env.reset()
    nominal = env.mj_model
    assert all(np.array_equal(m.body_mass, nominal.body_mass) for m in env.models)
    dr = DomainRandomization.training()
    masses = []
    for _ in range(2):
        e = make_env(num_envs=3, obstacle_mode="none", domain_randomization=dr, seed=11)
        e.reset()
        masses.append(np.array([m.body_mass[e.sim.base_body] for m in e.models]))
        kp = np.array([m.actuator_gainprm[:, 0] for m in e.models])
        assert not np.allclose(kp, robot.KP) and np.all((kp >= 0.9 * robot.KP - 1e-9) & (kp <= 1.1 * robot.KP + 1e-9))
    assert np.array_equal(masses[0], masses[1])
    assert len(set(masses[0].round(6))) == 3


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("field,kw", [
    ("density", dict(density=-1.0)),
    ("max_obstacles", dict(density=25.0, max_obstacles=10, obstacle_mode="rigid")),
    ("obstacle_classes", dict(obstacle_classes=("cable", "vase"))),
    ("obstacle_mode", dict(obstacle_mode="soft")),
    ("num_envs", dict(num_envs=0)),
    ("layout_radius", dict(layout_radius=1.0)),
])
def test_bad_config_names_the_field(field, kw):
    with pytest.raises(ValueError, match=field):
        EnvConfig(**kw)


def test_bad_actions_are_rejected():
    env = make_env(num_envs=2, obstacle_mode="none")
    td = env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(td.set("action", torch.zeros(2, 11)))
    a = torch.zeros(2, 12)
    a[1, 3] = float("nan")
    with pytest.raises(ValueError, match="action.*envs \\[1\\]"):
        env.step(td.set("action", a))


def test_a_reset_reports_the_torque_of_the_pd_at_its_default_target():
    """At a reset the joints rest (q̇ = 0) near home, so each actuator pushes KP · (q₀ − q), whatever
    env the rollout's threads stepped last; the other envs keep their step."""
    env = make_env(num_envs=4, nthread=2, obstacle_mode="none", init_joint_noise=0.1)
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        td["action"] = torch.randn(4, 12, generator=g)
        td = env.step_mdp(env.step(td))
    td["_reset"] = torch.tensor([False, True, False, True])[:, None]
    out = env.reset(td)
    q0 = robot.default_joint_pos()
    expected = (robot.KP * (q0 - out[keys.JOINT_POS])).clamp(-torch.tensor(robot.TORQUE_LIMITS),
                                                             torch.tensor(robot.TORQUE_LIMITS))
    torch.testing.assert_close(out[keys.JOINT_TORQUE][[1, 3]], expected[[1, 3]], atol=1e-4, rtol=1e-4)
    assert torch.equal(out[keys.JOINT_TORQUE][[0, 2]], td[keys.JOINT_TORQUE][[0, 2]])
