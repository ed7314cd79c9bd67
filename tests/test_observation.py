"""The 1513-dim policy observation: parts at the documented offsets."""

from __future__ import annotations

import torch

from semloco.rl import observation as ob
from semloco.rl.networks import Actor, NetworkConfig


def test_layout_matches_the_documented_offsets():
    assert ob.OBS_DIM == 1513
    assert ob.OBS_SLICES["command"] == slice(0, 3)
    assert ob.OBS_SLICES["behaviour"] == slice(3, 16)
    assert ob.OBS_SLICES["proprioception"] == slice(16, 73)
    assert ob.PROPRIO_SLICES["lin_vel_estimate"] == slice(16, 19)
    assert ob.PROPRIO_SLICES["ang_vel"] == slice(19, 22)
    assert ob.PROPRIO_SLICES["projected_gravity"] == slice(22, 25)
    assert ob.PROPRIO_SLICES["joint_pos"] == slice(25, 37)
    assert ob.PROPRIO_SLICES["joint_vel"] == slice(37, 49)
    assert ob.PROPRIO_SLICES["last_action"] == slice(49, 61)
    assert ob.PROPRIO_SLICES["second_last_action"] == slice(61, 73)
    assert ob.MAP_SLICES["elevation"] == slice(73, 793)
    assert ob.MAP_SLICES["semantic"] == slice(793, 1513)


def test_assembled_parts_land_where_the_layout_says():
    n = 3
    command = torch.full((n, 3), 1.0)
    behaviour = torch.full((n, 13), 2.0)
    v_hat = torch.full((n, 3), 3.0)
    proprio = torch.arange(54.0).expand(n, 54)
    maps = torch.zeros(n, 2, 30, 24)
    maps[:, 0, 2, 5] = 7.0  # elevation cell (x=2, y=5)
    maps[:, 1, 29, 23] = 9.0  # last semantic cell
    o = ob.assemble_observation(command, behaviour, v_hat, proprio, maps)
    assert o.shape == (n, 1513)
    assert (o[:, ob.OBS_SLICES["command"]] == 1).all()
    assert (o[:, ob.OBS_SLICES["behaviour"]] == 2).all()
    assert (o[:, ob.PROPRIO_SLICES["lin_vel_estimate"]] == 3).all()
    assert torch.equal(o[:, ob.PROPRIO_SLICES["ang_vel"]], torch.arange(0.0, 3).expand(n, 3))
    assert torch.equal(o[:, ob.PROPRIO_SLICES["second_last_action"]], torch.arange(42.0, 54).expand(n, 12))
    assert (o[:, ob.MAP_SLICES["elevation"].start + 2 * 24 + 5] == 7).all()  # x-major flattening
    assert (o[:, ob.OBS_DIM - 1] == 9).all()
    assert o[:, ob.VECTOR_DIM:].sum() == n * 16


def test_actor_puts_its_velocity_estimate_into_the_observation():
    actor = Actor(NetworkConfig(actor_hidden=(16,), critic_hidden=(16,), estimator_hidden=(8,),
                                map_channels=(2, 2), map_features=4))
    parts = (torch.randn(5, 3), torch.randn(5, 13), torch.randn(5, 54), torch.randn(5, 2, 30, 24))
    o = actor.observation(*parts)
    assert torch.allclose(o[:, ob.PROPRIO_SLICES["lin_vel_estimate"]], actor.estimate_velocity(parts[2]))
    loc, v_hat = actor(*parts)
    assert loc.shape == (5, 12) and torch.allclose(v_hat, actor.estimate_velocity(parts[2]))
    assert torch.allclose(loc, actor.act(o))
