"""Networks: the map CNN's sub-pixel input gradient equals PyTorch's, the actor's single estimator
pass gives the same action and v̂ gradient as the two passes it replaced."""

from __future__ import annotations

import contextlib
import dataclasses

import pytest
import torch
from torch.nn import functional as F

from semloco.geometry import MAP_SHAPE
from semloco.rl.networks import Actor, MapEncoder, NetworkConfig, _StridedConv

NET = NetworkConfig(actor_hidden=(16,), critic_hidden=(16,), estimator_hidden=(8,), map_channels=(3, 5), map_features=4)


@pytest.mark.parametrize("shape", [(3, 4, 15, 12), (2, 2, 30, 24), (2, 3, 7, 5), (1, 1, 1, 1), (2, 2, 2, 3)])
def test_strided_conv_gradients_equal_pytorch(shape):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(6, shape[1], 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(6, generator=g, dtype=torch.float64, requires_grad=True)
    y_ref = F.conv2d(x, w, b, stride=2, padding=1)
    y = _StridedConv.apply(x, w, b)
    assert torch.equal(y, y_ref)
    grad = torch.randn(y.shape, generator=g, dtype=torch.float64)
    ref = torch.autograd.grad(y_ref, (x, w, b), grad)
    got = torch.autograd.grad(y, (x, w, b), grad)
    for r, o in zip(ref, got):
        assert torch.allclose(r, o, atol=1e-12), (r - o).abs().max()


@pytest.mark.parametrize("channels", [(3,), (3, 5), (2, 3, 4)])
def test_map_encoder_training_path_equals_the_plain_modules(channels):
    enc = MapEncoder(channels, 4)
    maps = torch.rand(6, 2, 30, 24)
    plain = enc.head(enc.conv(maps))
    plain.square().sum().backward()
    ref = [p.grad.clone() for p in enc.parameters()]
    enc.zero_grad()
    out = enc(maps)  # grad enabled on a CPU: the sub-pixel backward
    assert torch.allclose(out, plain)
    out.square().sum().backward()
    for r, p in zip(ref, enc.parameters()):
        assert torch.allclose(r, p.grad, rtol=1e-5, atol=1e-7)
    with torch.no_grad():
        assert torch.allclose(enc(maps), plain)


@pytest.mark.parametrize("channels, grid", [((3,), (15, 12)), ((3, 5), (8, 6)), ((2, 3, 4), (4, 3))])
def test_each_map_encoder_layer_halves_the_grid(channels, grid):
    enc = MapEncoder(channels, 7)
    convs = [m for m in enc.conv if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == list(channels)
    assert enc.head[1].in_features == channels[-1] * grid[0] * grid[1]
    assert enc(torch.rand(2, 5, 2, 30, 24)).shape == (2, 5, 7)
    with pytest.raises(ValueError, match="map_channels"):
        NetworkConfig(map_channels=())


def test_one_estimator_pass_serves_the_policy_and_the_regression_loss():
    torch.manual_seed(0)
    actor = Actor(NET)
    parts = (torch.randn(5, 3), torch.randn(5, 13), torch.randn(5, 54), torch.rand(5, 2, 30, 24))
    actor.normalizer.update(torch.randn(100, 73) * 2 + 1)
    loc, v_hat = actor(*parts)
    assert torch.allclose(loc, actor.act(actor.observation(*parts)), atol=1e-6)
    assert v_hat.requires_grad
    # the policy's output does not reach the estimator: v̂ enters the MLP detached
    loc.sum().backward()
    assert all(p.grad is None for p in actor.estimator.parameters())
    target = torch.randn(5, 3)
    (v_hat - target).square().sum().backward()
    got = [p.grad.clone() for p in actor.estimator.parameters()]
    actor.zero_grad()
    (actor.estimate_velocity(parts[2]) - target).square().sum().backward()
    for g, p in zip(got, actor.estimator.parameters()):
        assert torch.allclose(g, p.grad)


def test_the_linear_map_encoder_weighs_every_cell_of_both_maps():
    from semloco.rl.networks import Critic, LinearMapEncoder, make_map_encoder

    cfg = NetworkConfig(map_features=4, map_encoder="linear")
    enc = make_map_encoder(cfg)
    assert isinstance(enc, LinearMapEncoder) and isinstance(make_map_encoder(NET), MapEncoder)
    maps = torch.zeros(2, 3, 2, 30, 24)  # a batch of [2, 3] envs
    maps[1, 2, 1, 29, 23] = 1.0           # the last cell of the second map of one env
    layer = enc.head[0]
    expected = F.elu(layer.bias + layer.weight[:, -1])
    out = enc(maps)
    assert out.shape == (2, 3, 4)
    torch.testing.assert_close(out[1, 2], expected)
    torch.testing.assert_close(out[0, 0], F.elu(layer.bias))
    assert isinstance(Critic(cfg).encoder, LinearMapEncoder)
    with pytest.raises(ValueError, match="map_encoder"):
        NetworkConfig(map_encoder="mlp")
    critic = Critic(NetworkConfig(map_features=4, critic_map_encoder="linear"))
    assert isinstance(critic.encoder, LinearMapEncoder) and isinstance(Actor(NetworkConfig(map_features=4)).encoder, MapEncoder)
    with pytest.raises(ValueError, match="critic_map_encoder"):
        NetworkConfig(critic_map_encoder="linear", critic_map_features="actor")


@pytest.mark.parametrize("name, module", [("relu", torch.nn.ReLU), ("silu", torch.nn.SiLU)])
@pytest.mark.parametrize("encoder", ["cnn", "linear"])
def test_the_activation_option_reaches_every_hidden_layer(name, module, encoder):
    from semloco.rl.networks import Critic

    cfg = NetworkConfig(actor_hidden=(8, 8), critic_hidden=(8,), estimator_hidden=(8,), map_channels=(2, 2),
                        map_features=4, map_encoder=encoder, activation=name)
    actor, critic = Actor(cfg), Critic(cfg)
    for net in (actor, critic):
        kinds = [type(m) for m in net.modules() if not list(m.children())]
        assert torch.nn.ELU not in kinds
        linear_or_conv = sum(k in (torch.nn.Linear, torch.nn.Conv2d) for k in kinds)
        # every layer but each MLP's output layer is followed by the activation
        outputs = 2 if net is actor else 1
        assert kinds.count(module) == linear_or_conv - outputs
    # the same parameters as the default config's networks: a checkpoint loads into either
    default = Actor(dataclasses.replace(cfg, activation="elu"))
    assert actor.state_dict().keys() == default.state_dict().keys()
    actor.load_state_dict(default.state_dict())
    # the encoder computed by hand with the loaded weights and the activation's function
    act = {"relu": F.relu, "silu": F.silu}[name]
    maps = torch.randn(3, 2, *MAP_SHAPE)
    x = maps
    if encoder == "cnn":
        for conv in (m for m in default.encoder.conv if isinstance(m, torch.nn.Conv2d)):
            x = act(F.conv2d(x, conv.weight, conv.bias, stride=2, padding=1))
    head = [m for m in default.encoder.head if isinstance(m, torch.nn.Linear)][0]
    expected = act(F.linear(x.flatten(1), head.weight, head.bias))
    with torch.no_grad():
        torch.testing.assert_close(actor.encoder(maps), expected)
    with pytest.raises(ValueError, match="activation"):
        NetworkConfig(activation="tanh")


def test_the_policy_writes_its_outputs_without_tensordict_conversion(monkeypatch):
    """The policy's modules set their tensors directly (``TensorOutputModule``): the same keys,
    numbers and state-dict names as TensorDictModule's path, and no ``TensorDict.from_any`` call."""
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from semloco.rl import observation as ob
    from semloco.rl.networks import TensorOutputModule, make_actor

    torch.manual_seed(0)
    actor = Actor(NET)
    policy = make_actor(actor)
    n = 5
    td = TensorDict({ob.OBS_COMMAND: torch.randn(n, 3), ob.OBS_BEHAVIOUR: torch.randn(n, 13),
                     ob.OBS_PROPRIO: torch.randn(n, ob.PROPRIO_ENV_DIM), ob.OBS_MAPS: torch.randn(n, 2, *MAP_SHAPE)}, [n])
    reference = TensorDictModule(actor, in_keys=actor.in_keys, out_keys=["loc_raw", "lin_vel_estimate", "map_features"],
                                 method="forward_with_features")
    expected = reference(td.clone())

    def refuse(*args, **kwargs):
        raise AssertionError("TensorDict.from_any was called")

    monkeypatch.setattr(TensorDict, "from_any", refuse)
    out = policy(td.clone())
    for key in ("loc_raw", "lin_vel_estimate", "map_features"):
        assert torch.equal(out[key], expected[key])
    assert {"loc", "scale", "action", "action_log_prob"} <= set(out.keys())
    assert isinstance(policy.module[0].module[0], TensorOutputModule)
    # the names the checkpoints store the policy under (written before TensorOutputModule existed)
    assert {"module.0.module.0.module.normalizer.mean", "module.0.module.0.module.estimator.0.weight",
            "module.0.module.1.module.state_independent_scale"} <= set(policy.state_dict())


def test_a_tensor_output_module_hands_other_outputs_to_tensordict():
    """Outputs that are not plain tensors (here a dict) take TensorDictModule's conversion."""
    from tensordict import TensorDict

    from semloco.rl.networks import TensorOutputModule

    module = TensorOutputModule(lambda x: {"double": 2 * x}, in_keys=["x"], out_keys=["nested"])
    out = module(TensorDict({"x": torch.ones(3, 2)}, [3]))
    assert torch.equal(out["nested", "double"], torch.full((3, 2), 2.0))


def _policy_inputs(n: int = 5):
    from tensordict import TensorDict

    from semloco.rl import observation as ob

    return TensorDict({ob.OBS_COMMAND: torch.randn(n, 3), ob.OBS_BEHAVIOUR: torch.randn(n, 13),
                       ob.OBS_PROPRIO: torch.randn(n, ob.PROPRIO_ENV_DIM),
                       ob.OBS_MAPS: torch.randn(n, 2, *MAP_SHAPE)}, [n])


@pytest.mark.parametrize("features", [False, True])
def test_the_sampling_policy_gives_the_policys_numbers_to_the_bit(features):
    """``SamplingPolicy``: the same sample, mean, std and log-probability as the TorchRL policy
    from the same generator state, batched ([5] and [2, 3]), exploring, deterministic, mean, mode and
    with no exploration type set, and only its keys."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from semloco.rl.networks import MAP_FEATURES, SamplingPolicy, make_actor

    torch.manual_seed(0)
    policy = make_actor(Actor(NET), init_log_std=-0.5)
    sampler = SamplingPolicy(policy, write_features=features)
    modes = (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC, ExplorationType.MEAN, ExplorationType.MODE, None)
    for td in (_policy_inputs(5), _policy_inputs(6).reshape(2, 3)):
        for mode in modes:
            with torch.no_grad(), (set_exploration_type(mode) if mode is not None else contextlib.nullcontext()):
                torch.manual_seed(3)
                expected = policy(td.clone())
                torch.manual_seed(3)
                out = sampler(td.clone())
            for key in sampler.out_keys:
                assert torch.equal(out[key], expected[key]), (mode, key)
            assert set(out.keys()) == set(td.keys()) | set(sampler.out_keys)
            assert (MAP_FEATURES in out.keys()) == features
            if mode == ExplorationType.RANDOM:
                assert not torch.equal(out["action"], out["loc"])
            else:
                assert torch.equal(out["action"], out["loc"])
    assert set(sampler.parameters()) == set(policy.parameters())


def test_the_sampling_policy_refuses_an_exploration_type_it_does_not_know():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from semloco.rl.networks import SamplingPolicy, make_actor

    sampler = SamplingPolicy(make_actor(Actor(NET)))
    with torch.no_grad(), set_exploration_type(ExplorationType.MEDIAN), pytest.raises(RuntimeError,
                                                                                        match="exploration type"):
        sampler(_policy_inputs())
