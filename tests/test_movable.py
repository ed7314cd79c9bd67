"""Movable obstacles: free bodies for the obstacles within reach, static geoms elsewhere."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from semloco import keys
from semloco.envs import EnvConfig, Go2Env
from semloco.envs.catalogue import class_index, class_table
from semloco.envs.config import dynamic_slots_for
from semloco.envs.layout import Obstacles, recycle_disk, sample_disk_layout, sample_track_layout
from semloco.envs.movable import (SEPARATION_GAP, box_aabb, leg_box_distance, plan_swaps, separate_boxes,
                                  tipped, up_z)
from semloco.scripted import ScriptedWalk

PHONE = (0.075, 0.0365, 0.008)  # half length, half width, height (m)


def make_env(**kw) -> Go2Env:
    kw.setdefault("num_envs", 2)
    kw.setdefault("nthread", 1)
    kw.setdefault("obstacle_mode", "movable")
    return Go2Env(EnvConfig(**kw))


def one_box(env: Go2Env, xy: torch.Tensor, size=PHONE, label="smartphone") -> Obstacles:
    """Every env gets one box centred at ``xy [N, 2]`` and nothing else."""
    o = Obstacles.empty(env.num_envs, env.num_obstacles)
    o.xy[:, 0] = xy
    o.half[:, 0] = torch.tensor(size[:2])
    o.height[:, 0] = size[2]
    o.label[:, 0] = class_index(label)
    o.cost[:, 0] = 1.0
    o.valid[:, 0] = True
    return o


def walk(env: Go2Env, steps: int, td=None, start: int = 0):
    """The scripted blind walk (open loop in the step count), ``steps`` policy steps."""
    w = ScriptedWalk()
    td = env.reset() if td is None else td
    out = []
    for k in range(start, start + steps):
        a = w(TensorDict({keys.STEP_COUNT: torch.full((1, 1), k)}, [1]))["action"][0]
        td["action"] = a.float().expand(env.num_envs, -1).clone()
        td = env.step(td)
        out.append(td["next"].clone())
        td = env.step_mdp(td)
    return td, torch.stack(out, 1)


# ------------------------------------------------------------------------------ pure functions
def test_aabb_of_a_tipped_and_a_turned_box():
    size = torch.tensor([0.10, 0.05, 0.02])
    pos = torch.tensor([1.0, 2.0, 0.05])
    c = math.cos(math.pi / 4)
    on_side = torch.tensor([c, c, 0.0, 0.0])       # 90° about x: lies on its long side
    turned = torch.tensor([math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8)])  # 45° about z
    xy, half, height = box_aabb(pos, on_side, size)
    assert torch.allclose(half, torch.tensor([0.10, 0.02]), atol=1e-6)
    assert height.item() == pytest.approx(0.05 + 0.05, abs=1e-6) and xy.tolist() == pytest.approx([1.0, 2.0])
    _, half, height = box_aabb(pos, turned, size)
    assert torch.allclose(half, torch.full((2,), (0.10 + 0.05) * c), atol=1e-6)
    assert height.item() == pytest.approx(0.07, abs=1e-6)
    assert tipped(on_side) and not tipped(turned) and up_z(turned).item() == pytest.approx(1.0)


def test_leg_box_distance_measures_the_foot_and_the_calf_below_the_box_top():
    box = torch.tensor([[[0.10, -0.05, 0.20, 0.05]]])            # x in [0.1, 0.2], y in [-0.05, 0.05]
    valid = torch.ones(1, 1, dtype=torch.bool)
    foot = torch.tensor([[[0.0, 0.0, 0.02]]])
    straight_up = torch.tensor([[[0.0, 0.0, 0.25]]])
    leaning = torch.tensor([[[0.16, 0.0, 0.22]]])                # knee above the box, ahead of the foot
    flat = lambda knee, h: leg_box_distance(foot, knee, box, torch.zeros(1, 1), torch.full((1, 1), h), valid)  # noqa
    assert flat(straight_up, 0.01).item() == pytest.approx(math.hypot(0.10, 0.01), abs=1e-6)  # foot above a flat box
    assert flat(straight_up, 0.15).item() == pytest.approx(0.10, abs=1e-6)   # the foot beside a tall box
    # The calf reaches x = 0.16 at z = 0.22, so at the box top (0.15) it is at 0.16 * 0.13 / 0.2 = 0.104.
    assert flat(leaning, 0.15).item() == pytest.approx(0.0, abs=1e-6)
    assert flat(leaning, 0.05).item() == pytest.approx(0.10 - 0.16 * 0.03 / 0.2, abs=1e-6)
    margin = torch.full((1, 1), 0.03)
    d = leg_box_distance(foot, straight_up, box, torch.zeros(1, 1), torch.full((1, 1), 0.15), valid, leg_margin=margin)
    assert d.item() == pytest.approx(0.07, abs=1e-6)
    assert torch.isinf(leg_box_distance(foot, straight_up, box, torch.zeros(1, 1), torch.ones(1, 1),
                                        torch.zeros(1, 1, dtype=torch.bool))).all()


def test_plan_swaps_serves_the_nearest_and_never_freezes_a_moving_box():
    held = torch.tensor([[2, -1, 4]])
    dist = torch.tensor([[0.01, 0.2, 0.08, 0.03, 0.5, 0.02]])
    # Box 4 is far and at rest: released. Box 2 is at rest beyond reach: it yields its slot to the
    # third obstacle within reach. Nearest first: 0 (1 cm), 5 (2 cm), 3 (3 cm).
    new, released, overflow = plan_swaps(held, dist, torch.ones(1, 3, dtype=torch.bool), 0.05, 0.1)
    assert new.tolist() == [[3, 0, 5]] and released.tolist() == [[True, False, True]] and overflow.item() == 0
    # Both held boxes still moving: they keep their slots; the free slot takes the nearest.
    new, released, overflow = plan_swaps(held, dist, torch.tensor([[False, True, False]]), 0.05, 0.1)
    assert new.tolist() == [[2, 0, 4]] and not released.any() and overflow.item() == 2
    with pytest.raises(ValueError, match="release"):
        plan_swaps(held, dist, torch.ones(1, 3, dtype=torch.bool), 0.05, 0.01)


def test_separated_layouts_overlap_nowhere_and_keep_the_boxes_that_were_clear():
    table = class_table()
    kw = dict(length=10.0, width=2.0, layout_seed=0, start_clearance=0.45, table=table)
    over = sample_track_layout(25.0, 3, **kw)
    sep = sample_track_layout(25.0, 3, **kw, separate=True)
    assert torch.equal(sep.xy, sample_track_layout(25.0, 3, **kw, separate=True).xy)  # deterministic

    def overlapping(o, gap=0.0):
        v = o.valid[0]
        d = (o.xy[0, :, None] - o.xy[0, None, :]).abs()
        touch = (d < o.half[0, :, None] + o.half[0, None, :] + gap).all(-1) & v[:, None] & v[None, :]
        return touch & ~torch.eye(len(v), dtype=torch.bool)

    assert overlapping(over).any() and not overlapping(sep).any()
    assert sep.valid.float().mean() > 0.95  # a few boxes find no room at 25 /m²
    # A box that came no closer than the gap to a lower-index box keeps its place.
    clear = ~torch.triu(overlapping(over, SEPARATION_GAP), 1).any(0)
    assert torch.equal(sep.xy[0, clear], over.xy[0, clear])
    assert ((sep.xy[0, :, 0] - sep.half[0, :, 0])[sep.valid[0]] >= 0.45 - 1e-6).all()

    # The disk layout and its recycling keep the boxes apart too.
    g = torch.Generator().manual_seed(0)
    o = sample_disk_layout(torch.zeros(4, 3), torch.full((4,), 25.0), 144, 1.35, table, g, separate=True)
    xy = torch.zeros(4, 2)
    for _ in range(40):
        moved = torch.tensor([[0.05, 0.0]]).expand(4, 2)
        xy = xy + moved
        o, _ = recycle_disk(o, xy, moved, 1.35, table, g, separate=True)
    for i in range(4):
        assert not overlapping(o.index_envs(torch.arange(4) == i)).any()
    inside = ((o.xy - xy[:, None]).norm(dim=-1) <= 1.35) & o.valid
    assert inside.sum(1).float().mean() > 0.9 * round(25 * math.pi * 1.35**2)

    # separate_boxes on a hand-made row: the second box overlaps the first and is the one that moves.
    xy2 = torch.tensor([[[0.0, 0.0], [0.05, 0.0], [1.0, 0.0]]])
    half2 = torch.full((1, 3, 2), 0.04)
    valid2 = torch.ones(1, 3, dtype=torch.bool)
    propose = lambda i, m: (torch.tensor([[0.5, 0.0]]).expand(1, m, 2), torch.ones(1, m, dtype=torch.bool))  # noqa
    out, failed = separate_boxes(xy2, half2, valid2, valid2, propose)
    assert out.tolist() == [[[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]]] and not failed.any()


# ------------------------------------------------------------------------------ the env
@pytest.mark.parametrize("layout", ["disk", "track"])
def test_check_env_specs_movable(layout):
    env = make_env(layout=layout, density=15.0)
    assert env.num_dynamic == dynamic_slots_for(15.0) and env.mj_model.nbody == 14 + env.num_dynamic
    check_env_specs(env)


def test_a_foot_driven_into_a_phone_moves_it_and_it_stays_on_the_floor():
    env = make_env(density=2.0, init_yaw_range=0.0, init_joint_noise=0.0)
    td = env.reset()
    foot = td[keys.FOOT_POS][:, 0, :2]
    env.set_obstacles(torch.ones(2, dtype=torch.bool), one_box(env, foot + torch.tensor([0.05 + PHONE[0], 0.0])))
    start = env.obstacles.xy[:, 0].clone()
    assert not env.free_bodies()[:, 0].any()  # 5 cm ahead of a standing foot: out of reach
    action = torch.zeros(2, 12)
    action[:, 1], action[:, 2] = -2.5, 1.0   # FL thigh forward: the foot sweeps into the phone
    touched, was_free, lowest, highest = False, False, math.inf, -math.inf
    for t in range(60):
        td["action"] = action if t < 25 else torch.zeros(2, 12)
        td = env.step_mdp(env.step(td))
        touched |= bool(td[keys.FOOT_OBSTACLE_CONTACT][:, 0].all())
        was_free |= bool(env.free_bodies()[:, 0].all())
        top = td[keys.OBSTACLE_HEIGHT][:, 0]
        lowest, highest = min(lowest, float(top.min())), max(highest, float(top.max()))
    assert touched and was_free
    moved = (env.obstacles.xy[:, 0] - start).norm(dim=-1)
    assert (moved > 0.02).all()                              # pushed, not a wall
    assert lowest > 0.006 and highest < 0.03                 # its top stayed within millimetres of 8 mm
    assert not env.free_bodies()[:, 0].any()                 # at rest, out of reach: static again
    # ... lying flat on the floor where it stopped (within 1 mm), as the static geom of its slot.
    top = env.obstacles.height[:, 0]
    assert torch.allclose(top, torch.full_like(top, PHONE[2]), atol=1e-3)
    harm = env.scene_harm()
    assert harm["displaced"].tolist() == [1, 1] and torch.allclose(harm["displacement"], moved)
    assert harm["displaced_fragility"].tolist() == [1.0, 1.0] and harm["tipped"].tolist() == [0, 0]
    g = env.sim.first_obstacle_geom
    for i in range(2):
        m = env.models[i]
        assert m.geom_pos[g, :2] == pytest.approx(env.obstacles.xy[i, 0].double().numpy(), abs=1e-6)
    assert int(env.static_contact_steps.sum()) == 0          # the foot never met a static obstacle


def test_static_dynamic_static_keeps_the_pose_to_a_millimetre():
    env = make_env(num_envs=1, density=2.0, init_yaw_range=0.0, init_joint_noise=0.0)
    td = env.reset()
    foot = td[keys.FOOT_POS][:, 0, :2]
    box = (0.06, 0.035, 0.02)  # a power bank 2 cm ahead of the standing foot's sphere: within reach
    env.set_obstacles(torch.ones(1, dtype=torch.bool), one_box(env, foot + torch.tensor([0.042 + box[0], 0.0]),
                                                               box, "power_bank"))
    placed = torch.cat([env.obstacles.aabb[0, 0], env.obstacles.height[0, :1]])
    assert env.free_bodies()[0, 0]
    sim = env.sim
    p = int((env._dyn_slot[0] == 0).nonzero()[0])
    qpos = sim.state[0, sim.dyn_qpos_cols[p]]
    assert qpos[:3] == pytest.approx([*env.obstacles.xy[0, 0].tolist(), box[2] / 2], abs=1e-7)
    for _ in range(10):                                     # stand still: the box rests where it is
        td["action"] = torch.zeros(1, 12)
        td = env.step_mdp(env.step(td))
    # Carry the robot 1 m sideways: the box is out of reach, at rest, and goes back to a static geom.
    qs = sim.qpos_slice.start
    sim.state[0, qs + 1] += 1.0
    td["action"] = torch.zeros(1, 12)
    td = env.step_mdp(env.step(td))
    assert not env.free_bodies()[0, 0]
    now = torch.cat([env.obstacles.aabb[0, 0], env.obstacles.height[0, :1]])
    assert torch.allclose(now, placed, atol=1e-3)
    g = sim.first_obstacle_geom
    assert env.models[0].geom_pos[g] == pytest.approx(env._rec["pos"][0, 0].double().numpy(), abs=1e-6)
    assert env.models[0].geom_rgba[g, 3] == 1.0
    # Carry it back: the same box becomes a free body again, at the static pose.
    sim.state[0, qs + 1] -= 1.0
    before = env._rec["pos"][0, 0].clone()
    td = env.step_mdp(env.step(td))
    assert env.free_bodies()[0, 0]
    assert env._rec["pos"][0, 0].tolist() == pytest.approx(before.tolist(), abs=1e-3)
    assert env.scene_harm()["displaced"].item() == 0


def test_same_seed_gives_identical_movable_trajectories_and_a_resume_continues_them():
    def run(seed, steps=80):
        env = make_env(density=25.0, seed=seed)
        env.set_seed(seed)
        return env, *walk(env, steps)

    env_a, td_a, a = run(3)
    _, _, b = run(3)
    _, _, c = run(4)
    for k in (keys.BASE_POS, keys.JOINT_POS, keys.OBSTACLE_AABB, keys.OBSTACLE_HEIGHT):
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a[keys.OBSTACLE_AABB], c[keys.OBSTACLE_AABB])
    assert env_a.free_bodies().any() and a[keys.FOOT_OBSTACLE_CONTACT].any()
    # A full-state checkpoint mid-walk, restored into a fresh env, continues bit for bit.
    state = env_a.state_dict_full()
    _, cont_a = walk(env_a, 20, td_a, start=80)
    env_b = make_env(density=25.0, seed=99)
    env_b.reset()
    env_b.load_state_dict_full(state)
    _, cont_b = walk(env_b, 20, td_a.clone(), start=80)
    for k in (keys.BASE_POS, keys.JOINT_POS, keys.OBSTACLE_AABB, keys.FOOT_OBSTACLE_CONTACT):
        assert torch.equal(cont_a[k], cont_b[k]), k


def test_walking_through_dense_movable_clutter_is_physical():
    env = make_env(num_envs=4, density=25.0, seed=1)
    td, parts, lowest = None, [], math.inf
    for chunk in range(15):
        td, part = walk(env, 10, td, start=10 * chunk)
        parts.append(part)
        bottom = env._slot_bottom[env.obstacles.valid]      # the true AABB bottom of every box now
        lowest = min(lowest, float(bottom.min()))
    traj = torch.cat(parts, 1)
    assert env.scene_harm()["displaced"].sum() > 0           # the blind walk pushes things about
    top, aabb, valid = traj[keys.OBSTACLE_HEIGHT], traj[keys.OBSTACLE_AABB], traj[keys.OBSTACLE_VALID]
    assert torch.isfinite(aabb).all() and (top[valid] >= 0).all() and (top[valid] < 0.4).all()
    assert lowest > -0.01  # a box pressed under a foot dips into the soft floor contact, never through
    qpos, qvel = env.sim.dynamic_pose()
    held = (env._dyn_slot >= 0).numpy()
    assert np.linalg.norm(qvel[..., :3], axis=-1)[held].max(initial=0.0) < 5.0  # nothing explodes
    # Static boxes lie on the floor or on another box, never in it.
    static = env.obstacles.valid & ~env.free_bodies()
    assert (env._slot_bottom[static] > -1e-3).all()
    # No box sits inside another: MuJoCo finds no deep contact among the free bodies and the rest.
    for i in range(4):
        m, d = env.models[i], mujoco.MjData(env.models[i])
        mujoco.mj_setState(m, d, env.sim.state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS.value)
        mujoco.mj_forward(m, d)
        dyn = set(env.sim.dyn_geom.tolist())
        depth = [-c.dist for c in d.contact[:d.ncon] if c.geom1 in dyn or c.geom2 in dyn]
        assert max(depth, default=0.0) < 0.005
    assert int(env.dynamic_overflow.sum()) >= 0 and env.num_dynamic == 16


def test_partial_reset_restores_the_layout_of_the_reset_env_only():
    env = make_env(layout="track", density=20.0, init_joint_noise=0.0)
    env.set_layout_index(torch.tensor([3, 3]))
    first = env.reset()
    td, _ = walk(env, 120, first.clone())
    harm = env.scene_harm()
    assert (harm["displaced"] > 0).all()
    before_state = env.sim.state[1].copy()
    before = td.clone()
    mask = torch.tensor([True, False])
    after = env.reset(td.clone().set("_reset", mask[:, None]))
    assert torch.equal(after[keys.OBSTACLE_AABB][0], first[keys.OBSTACLE_AABB][0])
    assert torch.equal(after[keys.OBSTACLE_AABB][1], before[keys.OBSTACLE_AABB][1])
    assert np.array_equal(env.sim.state[1], before_state)
    now = env.scene_harm()
    assert now["displaced"][0] == 0 and now["displaced"][1] == harm["displaced"][1]
    # The reset env's static geoms are back where the layout put them.
    g = env.sim.first_obstacle_geom
    lay = sample_track_layout(20.0, 3, length=10.0, width=2.0, layout_seed=0, start_clearance=0.45,
                              table=class_table(), separate=True)
    slots = env._slot_index[0]
    shown = (slots >= 0) & ~env.free_bodies()[0]
    k = int(shown.nonzero()[0])
    assert env.models[0].geom_pos[g + k, :2] == pytest.approx(lay.xy[0, slots[k]].double().numpy(), abs=1e-6)


@pytest.mark.parametrize("field,kw", [
    ("dynamic_slots", dict(obstacle_mode="movable", density=25.0, dynamic_slots=8)),
    ("dynamic_slots", dict(obstacle_mode="rigid", density=25.0, dynamic_slots=4)),
    ("dynamic_slots", dict(obstacle_mode="movable", density=10.0, dynamic_slots=-1)),
    ("max_obstacles", dict(obstacle_mode="movable", density=25.0, max_obstacles=10)),
    ("obstacle_mode", dict(obstacle_mode="pushable")),
    ("reach_margin", dict(obstacle_mode="movable", reach_margin=-0.01)),
])
def test_bad_movable_config_names_the_field(field, kw):
    with pytest.raises(ValueError, match=field):
        EnvConfig(**kw)


def test_a_larger_pool_than_needed_is_fine_and_rigid_mode_has_none():
    assert EnvConfig(obstacle_mode="movable", density=10.0, dynamic_slots=30).num_dynamic == 30
    rigid = EnvConfig(obstacle_mode="rigid", density=25.0)
    assert rigid.num_dynamic == 0 and not rigid.separate and rigid.physical_obstacles
    assert dynamic_slots_for(10.0) == 9 and dynamic_slots_for(25.0) == 16
    env = make_env(obstacle_mode="rigid", density=10.0)
    assert env.mj_model.nbody == 14 and not env.free_bodies().any()
    assert env.scene_harm()["displaced"].tolist() == [0, 0]
