"""Actor, critic, map encoder, velocity estimator and observation normalisation.

Actor (the paper's architecture): a velocity estimator MLP [256, 128] (ELU) turns
proprioception into v̂; O_t is assembled (:mod:`semloco.rl.observation`); a strided CNN encodes the
two maps; its features and the normalised 73 vector entries of O_t (and, with
``NetworkConfig.foothold_inputs``, the 12 of ``obs_footholds`` after them) feed an MLP
[512, 256, 128] (ELU) that outputs the mean action. The policy is Gaussian with a learned, state-independent
std (:func:`make_actor`). The critic sees the same parts plus the privileged state and the
noiseless maps through a CNN of its own, or, optionally, the actor's map features (one CNN, as in
the paper's network).

The estimator is trained by regression on the true velocity (``lin_vel_target``); the policy
gradient does not flow into it (v̂ is detached), as on the robot it is just another sensor.
``NetworkConfig.activation`` puts ReLU or SiLU in place of every ELU (same parameters).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import (AddStateIndependentNormalScale, TensorDictModule, TensorDictModuleBase,
                             TensorDictSequential)
from torch import nn
from torch.autograd.function import once_differentiable
from torch.nn import functional as F
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor

from semloco.geometry import MAP_SHAPE
from semloco.rl import observation as ob


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the networks (the paper's by default)."""

    actor_hidden: tuple[int, ...] = (512, 256, 128)
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    estimator_hidden: tuple[int, ...] = (256, 128)
    map_channels: tuple[int, ...] = (8, 16)
    """Channels of the map encoder's stride-2 3×3 convolutions, one entry per layer: ``(8, 16)``
    gives two layers (30×24 → 15×12 → 8×6), ``(4,)`` one (30×24 → 15×12, then the linear head)."""
    map_features: int = 64
    map_encoder: str = "cnn"
    """``"cnn"``: :class:`MapEncoder` (the paper's kind); ``"linear"``: :class:`LinearMapEncoder`,
    one linear layer over the flattened maps, 6× cheaper forward + backward on a CPU."""
    critic_map_encoder: str | None = None
    """The critic's own map encoder (``critic_map_features="own"``): ``"cnn"`` or ``"linear"``;
    ``None``: the same kind as the actor's (``map_encoder``)."""
    init_log_std: float = 0.0
    """log σ of the Gaussian at initialisation."""
    critic_map_features: str = "own"
    """The critic's map features: ``"own"``, a CNN of its own over the noiseless maps, or those of
    the actor's CNN (one encoder, as the paper's network), ``"shared"`` (the value loss trains the
    encoder too) or ``"actor"`` (detached: only the policy loss trains it). One CNN makes the
    update 1.6× faster, but stage 1 walked after 0.8 M env steps instead of 0.4 M (README)."""
    foothold_inputs: bool = False
    """The actor also reads ``obs_footholds`` (each foot's target relative to it, the safe flags),
    appended to O_t's vector part; the task's ``ObservationConfig(footholds=True)`` writes it."""
    activation: str = "elu"
    """Every hidden layer's activation: ``"elu"`` (the paper's), ``"relu"`` or ``"silu"``. On a
    CPU ReLU makes the actor's and critic's forward + backward 8 % cheaper for the cpu networks
    (``benchmarks/activation_cost.py``), but with it stage 1 of the cpu preset walked on none of
    three seeds within 0.6 M env steps (SiLU: on one), against 0.30–0.41 M with the ELU on all
    three (README, learning-speed table)."""

    def __post_init__(self):
        for name in ("actor_hidden", "critic_hidden", "estimator_hidden", "map_channels"):
            if len(getattr(self, name)) == 0 or any(int(h) < 1 for h in getattr(self, name)):
                raise ValueError(f"{name}: needs at least one size, each >= 1")
        if self.critic_map_features not in ("shared", "actor", "own"):
            raise ValueError(f"critic_map_features: {self.critic_map_features!r} is not 'shared', 'actor' or 'own'")
        if self.critic_map_encoder is not None and self.critic_map_features != "own":
            raise ValueError(f"critic_map_encoder: the critic reads the actor's map features "
                             f"(critic_map_features={self.critic_map_features!r}); it has no encoder of its own")
        if self.map_encoder not in ("cnn", "linear"):
            raise ValueError(f"map_encoder: {self.map_encoder!r} is not 'cnn' or 'linear'")
        if self.critic_map_encoder not in (None, "cnn", "linear"):
            raise ValueError(f"critic_map_encoder: {self.critic_map_encoder!r} is not None, 'cnn' or 'linear'")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation: {self.activation!r} is not one of {', '.join(map(repr, ACTIVATIONS))}")


ACTIVATIONS: dict[str, type[nn.Module]] = {"elu": nn.ELU, "relu": nn.ReLU, "silu": nn.SiLU}
"""The hidden layers' activations :class:`NetworkConfig` offers, by name."""


def mlp(sizes: tuple[int, ...], out: int, last_gain: float = 1.0, activation: str = "elu") -> nn.Sequential:
    """Linear layers ``sizes[0] → … → out`` with ``activation`` between them (orthogonal init)."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
    layers.append(nn.Linear(sizes[-1], out))
    for m in layers:
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight, gain=2**0.5)
            nn.init.zeros_(m.bias)
    nn.init.orthogonal_(layers[-1].weight, gain=last_gain)
    return nn.Sequential(*layers)


class MapEncoder(nn.Module):
    """Strided CNN: ``[N, 2, 30, 24]`` → ``[N, features]``.

    One stride-2 3×3 convolution (ELU) per entry of ``channels`` (30×24 → 15×12 → 8×6 …), then a
    linear layer (ELU) over the flattened output. Stride 2 with a 3×3 kernel keeps single 5 cm
    cells visible to the first layer; no pooling (pooling layers made a probe encoder 6× slower on
    a CPU). On a CPU the input gradient of the second and later convolutions takes the sub-pixel
    route (:class:`_StridedConv`); the first needs none (its input is the data), so with one layer
    the backward pass is only weight gradients: forward + backward of ``channels=(4,)`` took
    11.0 ms per minibatch of 1 536 against 22.9 ms for ``(4, 8)`` (thread CPU time, one torch thread).
    """

    def __init__(self, channels: tuple[int, ...] = (8, 16), features: int = 64, activation: str = "elu"):
        super().__init__()
        act = ACTIVATIONS[activation]
        layers: list[nn.Module] = []
        for c_in, c_out in zip((2,) + tuple(channels[:-1]), channels):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), act()]
        self.conv = nn.Sequential(*layers)
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, 2, *MAP_SHAPE)).numel()
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(flat, features), act())

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        batch = maps.shape[:-3]
        x = maps.reshape(-1, 2, *MAP_SHAPE)
        if x.device.type == "cpu" and torch.is_grad_enabled():
            for layer in self.conv:
                x = _StridedConv.apply(x, layer.weight, layer.bias) if isinstance(layer, nn.Conv2d) else layer(x)
        else:
            x = self.conv(x)
        return self.head(x).reshape(*batch, -1)


class LinearMapEncoder(nn.Module):
    """One linear layer over the flattened maps: ``[N, 2, 30, 24]`` → ``[N, features]`` (ELU).

    Like the height scan that rough-terrain MLP policies read, without the convolutions' weight
    sharing; on a CPU its forward + backward over a minibatch of 1 536 took 4.7 ms against the
    (4, 8)-channel :class:`MapEncoder`'s 27 ms (thread CPU time, one torch thread).
    """

    def __init__(self, features: int = 64, activation: str = "elu"):
        super().__init__()
        self.head = nn.Sequential(nn.Linear(2 * MAP_SHAPE[0] * MAP_SHAPE[1], features), ACTIVATIONS[activation]())

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        return self.head(maps.flatten(-3))


def make_map_encoder(config: NetworkConfig, kind: str | None = None) -> nn.Module:
    """The map encoder ``kind`` names (default: ``config.map_encoder``)."""
    if (kind or config.map_encoder) == "linear":
        return LinearMapEncoder(config.map_features, config.activation)
    return MapEncoder(config.map_channels, config.map_features, config.activation)


class _StridedConv(torch.autograd.Function):
    """A 3×3, stride-2, padding-1 convolution whose input gradient is computed as a stride-1 2×2
    convolution with 4× the channels followed by a pixel shuffle (the sub-pixel form of the
    transposed convolution). Same numbers as ``F.conv2d``'s gradient, but oneDNN's strided
    backward-data kernel took 2× as long on these few-channel maps (benchmarks/train_throughput.py)."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        return F.conv2d(x, weight, bias, stride=2, padding=1)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad_x = None
        if ctx.needs_input_grad[0]:
            out = F.conv2d(F.pad(grad, (0, 1, 0, 1)), _subpixel_kernel(weight))
            grad_x = F.pixel_shuffle(out, 2)[..., :x.shape[-2], :x.shape[-1]]
        _, grad_w, grad_b = torch.ops.aten.convolution_backward(
            grad, x, weight, [weight.shape[0]], [2, 2], [1, 1], [1, 1], False, [0, 0], 1,
            [False, ctx.needs_input_grad[1], ctx.needs_input_grad[2]])
        return grad_x, grad_w, grad_b


# Output row 2k + r of the transposed convolution gathers input rows k + d through kernel row a.
_SUBPIXEL_TAPS = {(0, 0): 1, (1, 1): 0, (1, 0): 2}  # (r, d) -> a


def _subpixel_kernel(weight: torch.Tensor) -> torch.Tensor:
    """``[O, C, 3, 3]`` stride-2 kernel → ``[4C, O, 2, 2]`` stride-1 kernel of its transpose
    (output channel ``4c + 2 r_y + r_x``, the order ``pixel_shuffle`` expects)."""
    out_ch, in_ch = weight.shape[:2]
    k = weight.new_zeros(in_ch, 2, 2, out_ch, 2, 2)
    for (ry, dy), a in _SUBPIXEL_TAPS.items():
        for (rx, dx), b in _SUBPIXEL_TAPS.items():
            k[:, ry, rx, :, dy, dx] = weight[:, :, a, b].T
    return k.reshape(4 * in_ch, out_ch, 2, 2)


class EmpiricalNormalizer(nn.Module):
    """Running mean/variance normaliser, ``(x - μ) / (σ + ε)``, updated explicitly by :meth:`update`."""

    def __init__(self, size: int, eps: float = 1e-2, clip: float = 10.0):
        super().__init__()
        self.eps, self.clip = eps, clip
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.ones(size))
        self.register_buffer("count", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, x.shape[-1]).to(self.mean)
        n = x.shape[0]
        if n == 0:
            return
        m, v = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = m - self.mean
        # In place: TorchRL's loss modules hold references to these buffers.
        self.var.copy_((self.var * self.count + v * n + delta.square() * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor, part: slice = slice(None)) -> torch.Tensor:
        """Normalise ``x``, whose last dim holds entries ``part`` of the statistics."""
        mean, std = self.mean[part], self.var[part].sqrt()
        return ((x - mean) / (std + self.eps)).clamp(-self.clip, self.clip)


_PROPRIO_IN_VECTOR = slice(ob.PROPRIO_SLICES["ang_vel"].start, ob.VECTOR_DIM)  # O_t[19:73]


class Actor(nn.Module):
    """Mean action from the observation parts; see the module docstring.

    ``forward(command [N,3], behaviour [N,13], proprio [N,54], maps [N,2,30,24][, footholds [N,12]])
    -> (loc [N,12], v̂ [N,3])``; ``footholds`` exactly when ``config.foothold_inputs``.
    """

    def __init__(self, config: NetworkConfig = NetworkConfig(), num_actions: int = 12):
        super().__init__()
        self.vector_dim = ob.VECTOR_DIM + (ob.FOOTHOLD_DIM if config.foothold_inputs else 0)
        self.in_keys = actor_in_keys(config)
        self.normalizer = EmpiricalNormalizer(self.vector_dim)
        self.estimator = mlp((ob.PROPRIO_ENV_DIM,) + tuple(config.estimator_hidden), 3,
                             activation=config.activation)
        self.encoder = make_map_encoder(config)
        self.mlp = mlp((self.vector_dim + config.map_features,) + tuple(config.actor_hidden), num_actions,
                       last_gain=0.01, activation=config.activation)

    def estimate_velocity(self, proprio: torch.Tensor) -> torch.Tensor:
        """v̂ ``[N, 3]`` (m/s, body frame) from proprioception without v̂ ``[N, 54]``."""
        return self.estimator(self.normalizer(proprio, _PROPRIO_IN_VECTOR))

    def act(self, observation: torch.Tensor, footholds: torch.Tensor | None = None) -> torch.Tensor:
        """Mean action ``[N, 12]`` from the flat O_t ``[N, 1513]`` (and ``obs_footholds [N, 12]``
        when the actor reads them)."""
        vector = observation[..., : ob.VECTOR_DIM]
        if footholds is not None:
            vector = torch.cat([vector, footholds], -1)
        maps = observation[..., ob.VECTOR_DIM:].reshape(*observation.shape[:-1], 2, *MAP_SHAPE)
        return self.mlp(torch.cat([self.normalizer(vector), self.encoder(maps)], -1))

    def observation(self, command, behaviour, proprio, maps) -> torch.Tensor:
        """O_t ``[N, 1513]`` with v̂ from the estimator (detached)."""
        v_hat = self.estimate_velocity(proprio).detach()
        return ob.assemble_observation(command, behaviour, v_hat, proprio, maps)

    def vector(self, command, behaviour, v_hat, proprio, footholds=None) -> torch.Tensor:
        """What the normaliser sees ``[N, vector_dim]``: O_t's first 73 entries, v̂ detached, and
        ``obs_footholds [N, 12]`` after them when the actor reads them."""
        extra = [] if footholds is None else [footholds]
        return torch.cat([command, behaviour, v_hat.detach(), proprio] + extra, -1)

    def forward(self, command, behaviour, proprio, maps, footholds=None):
        """``(loc [N, 12], v̂ [N, 3])``: the same numbers as ``act(observation(...), footholds)``,
        without assembling O_t; v̂ keeps its graph so that one estimator pass also serves its
        regression loss."""
        return self.forward_with_features(command, behaviour, proprio, maps, footholds)[:2]

    def forward_with_features(self, command, behaviour, proprio, maps, footholds=None):
        """``(loc, v̂, map features [N, F])``: :meth:`forward` and the CNN's features (for the critic)."""
        if (footholds is not None) != (self.vector_dim > ob.VECTOR_DIM):
            raise ValueError(f"this actor reads {self.in_keys}; footholds "
                             f"{'missing' if footholds is None else 'given but not used'}")
        v_hat = self.estimate_velocity(proprio)
        vector = self.normalizer(self.vector(command, behaviour, v_hat, proprio, footholds))
        features = self.encoder(maps)
        return self.mlp(torch.cat([vector, features], -1)), v_hat, features


class Critic(nn.Module):
    """State value from the policy's parts, the privileged state and map features: the actor's
    (``critic_map_features="actor"``, passed in) or its own CNN's over the noiseless maps."""

    def __init__(self, config: NetworkConfig = NetworkConfig()):
        super().__init__()
        size = 3 + 13 + ob.PROPRIO_ENV_DIM + ob.CRITIC_STATE_DIM
        self.normalizer = EmpiricalNormalizer(size)
        self.own_encoder = config.critic_map_features == "own"
        self.detach_features = config.critic_map_features == "actor"
        if self.own_encoder:
            self.encoder = make_map_encoder(config, config.critic_map_encoder)
        self.mlp = mlp((size + config.map_features,) + tuple(config.critic_hidden), 1, activation=config.activation)

    def vector(self, command, behaviour, proprio, critic_state) -> torch.Tensor:
        return torch.cat([command, behaviour, proprio, critic_state], -1)

    def forward(self, command, behaviour, proprio, critic_state, maps_or_features):
        """``maps_or_features``: the noiseless maps ``[N, 2, 30, 24]`` (own CNN) or the actor's map
        features ``[N, F]``."""
        x = self.normalizer(self.vector(command, behaviour, proprio, critic_state))
        if self.own_encoder:
            features = self.encoder(maps_or_features)
        else:
            features = maps_or_features.detach() if self.detach_features else maps_or_features
        return self.mlp(torch.cat([x, features], -1))


ACTOR_IN_KEYS = [ob.OBS_COMMAND, ob.OBS_BEHAVIOUR, ob.OBS_PROPRIO, ob.OBS_MAPS]
"""The paper's actor inputs; :func:`actor_in_keys` gives a config's."""


def actor_in_keys(config: NetworkConfig) -> list[str]:
    """What an actor of ``config`` reads: :data:`ACTOR_IN_KEYS`, plus ``obs_footholds`` when used."""
    return ACTOR_IN_KEYS + ([ob.OBS_FOOTHOLDS] if config.foothold_inputs else [])


CRITIC_IN_KEYS = [ob.OBS_COMMAND, ob.OBS_BEHAVIOUR, ob.OBS_PROPRIO, ob.CRITIC_STATE, ob.CRITIC_MAPS]
LIN_VEL_ESTIMATE = "lin_vel_estimate"
MAP_FEATURES = "map_features"
"""The actor's CNN features ``[N, F]``, written by the policy for a critic that reads them."""


class TensorOutputModule(TensorDictModule):
    """A :class:`~tensordict.nn.TensorDictModule` whose module returns plain tensors, written into
    the input tensordict as they are.

    TensorDictModule passes every output through ``TensorDict.from_any``, which, for a tensor, ends by
    asking ``importlib`` whether pandas is installed when it is not (a search of ``sys.path``): about
    0.1 ms per output, 0.6 ms of a policy call of 4.6 ms over 256 envs, on every step it collects
    and every minibatch the loss runs. Outputs other than tensors, or a module that writes into a
    new tensordict, go through TensorDictModule's own path. Same parameters and state-dict keys.
    """

    def _write_to_tensordict(self, tensordict, tensors, tensordict_out=None, out_keys=None):
        out_keys = self.out_keys_source if out_keys is None else out_keys
        if (tensordict_out is not None or self.inplace is not True or len(tensors) != len(out_keys)
                or not all(type(t) is torch.Tensor or isinstance(t, nn.Parameter) for t in tensors)):
            return super()._write_to_tensordict(tensordict, tensors, tensordict_out, out_keys)
        for key, tensor in zip(out_keys, tensors):
            if key != "_":
                tensordict.set(key, tensor)
        return tensordict


def make_actor(actor: Actor, num_actions: int = 12, init_log_std: float = 0.0) -> ProbabilisticActor:
    """The TorchRL policy: Gaussian over actions with a learned state-independent std.

    Reads ``actor.in_keys`` (:func:`actor_in_keys`); writes ``loc``, ``scale``, ``action``, the log-probability,
    ``lin_vel_estimate`` and :data:`MAP_FEATURES`.
    """
    core = TensorOutputModule(actor, in_keys=actor.in_keys, out_keys=["loc_raw", LIN_VEL_ESTIMATE, MAP_FEATURES],
                            method="forward_with_features")
    scale = TensorOutputModule(AddStateIndependentNormalScale(num_actions, scale_mapping="exp",
                                                            init_value=init_log_std),
                             in_keys=["loc_raw"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        TensorDictSequential(core, scale), in_keys=["loc", "scale"], out_keys=["action"],
        distribution_class=IndependentNormal, return_log_prob=True,
    )


class SamplingPolicy(TensorDictModuleBase):
    """The policy of :func:`make_actor` as a collector runs it: the same numbers, written without
    TorchRL's per-call wrapping.

    Reads the actor's ``in_keys``; writes ``loc``, ``scale``, ``action`` (a sample, under
    ``ExplorationType.RANDOM``, the mean under ``DETERMINISTIC``/``MEAN``/``MODE`` or none set) and its
    log-probability, and :data:`MAP_FEATURES` when ``write_features``; not v̂ nor the mean before
    the scale module (``loc_raw``), which a learner does not store. The modules and their parameters
    are ``policy``'s own. Over 256 envs on one thread it took 7.65 ms per call against the
    ``ProbabilisticActor``'s 8.36 ms, the actor network alone 6.64 ms
    (``benchmarks/batch_costs.py``, ``docs/figures/issue13/sixteenth_pass/batch_costs_2.txt``).

    Example:
        >>> sampler = SamplingPolicy(make_actor(Actor()))
        >>> # td: obs_command [N, 3], obs_behaviour [N, 13], obs_proprio [N, 54], obs_maps [N, 2, 30, 24]
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     out = sampler(td)
        >>> out["action"].shape, out["action_log_prob"].shape
        (torch.Size([N, 12]), torch.Size([N]))
    """

    def __init__(self, policy: ProbabilisticActor, write_features: bool = False):
        super().__init__()
        core, scale = policy.module[0].module
        self.actor, self.scale = core.module, scale.module
        self.log_prob_key = policy.module[-1].log_prob_key
        self.in_keys = list(core.in_keys)
        self.out_keys = ["loc", "scale", "action", self.log_prob_key] + ([MAP_FEATURES] if write_features else [])
        self.write_features = write_features

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc_raw, _, features = self.actor.forward_with_features(*(tensordict.get(k) for k in self.in_keys))
        loc, scale = self.scale(loc_raw)
        dist = IndependentNormal(loc, scale)
        mode = exploration_type()
        if mode == ExplorationType.RANDOM:
            action = dist.rsample()
        elif mode in (None, ExplorationType.DETERMINISTIC, ExplorationType.MEAN, ExplorationType.MODE):
            action = loc  # None: the policy's default, deterministic
        else:
            raise RuntimeError(f"SamplingPolicy: exploration type {mode!r} is not RANDOM, DETERMINISTIC, MEAN or "
                               f"MODE")
        tensordict.set("loc", loc)
        tensordict.set("scale", scale)
        tensordict.set("action", action)
        tensordict.set(self.log_prob_key, dist.log_prob(action))
        if self.write_features:
            tensordict.set(MAP_FEATURES, features)
        return tensordict


class CriticModule(TensorDictModuleBase):
    """The TorchRL value module: reads :data:`CRITIC_IN_KEYS`, writes ``state_value [.., 1]``.

    A critic on the actor's map features takes them from the tensordict when the actor has just
    written them there (in the loss, the actor's pass comes first: the CNN runs once), and
    otherwise runs the actor's encoder on the policy's maps itself, without gradient.
    """

    def __init__(self, critic: Critic, actor: Actor | None = None):
        super().__init__()
        if not critic.own_encoder and actor is None:
            raise ValueError("a critic on the actor's map features needs the actor")
        self.critic = critic
        self._actor = [actor]  # a reference, not a submodule: the encoder's weights are the actor's
        self.in_keys = list(CRITIC_IN_KEYS) if critic.own_encoder else list(CRITIC_IN_KEYS[:-1]) + [ob.OBS_MAPS]
        self.optional_keys = [] if critic.own_encoder else [MAP_FEATURES]
        """Keys read when present (a caller selecting inputs should keep them)."""
        self.out_keys = ["state_value"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        c = self.critic
        parts = [tensordict.get(k) for k in (ob.OBS_COMMAND, ob.OBS_BEHAVIOUR, ob.OBS_PROPRIO, ob.CRITIC_STATE)]
        if c.own_encoder:
            maps = tensordict.get(ob.CRITIC_MAPS)
        else:
            maps = tensordict.get(MAP_FEATURES, None)
            if maps is None:
                with torch.no_grad():
                    maps = self._actor[0].encoder(tensordict.get(ob.OBS_MAPS))
        tensordict.set("state_value", c(*parts, maps))
        return tensordict


def make_critic(critic: Critic, actor: Actor | None = None) -> CriticModule:
    """The TorchRL value module of ``critic`` (``actor``: the one whose map features it reads)."""
    return CriticModule(critic, actor)
