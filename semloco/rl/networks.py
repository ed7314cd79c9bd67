"""Actor, critic, map encoder, velocity estimator and observation normalisation.

Actor (the paper's architecture): a velocity estimator MLP [256, 128] (ELU) turns
proprioception into v̂; O_t is assembled (:mod:`semloco.rl.observation`); a strided CNN encodes the
two maps; its features and the normalised 73 vector entries of O_t feed an MLP [512, 256, 128]
(ELU) that outputs the mean action. The policy is Gaussian with a learned, state-independent
std (:func:`make_actor`). The critic sees the same parts plus the privileged state and the
noiseless maps through its own CNN.

The estimator is trained by regression on the true velocity (``lin_vel_target``); the policy
gradient does not flow into it (v̂ is detached), as on the robot it is just another sensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor

from semloco.geometry import MAP_SHAPE
from semloco.rl import observation as ob


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the networks (the paper's by default)."""

    actor_hidden: tuple[int, ...] = (512, 256, 128)
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    estimator_hidden: tuple[int, ...] = (256, 128)
    map_channels: tuple[int, int] = (8, 16)
    """Channels of the two strided 3×3 convolutions of the map encoder."""
    map_features: int = 64
    init_log_std: float = 0.0
    """log σ of the Gaussian at initialisation."""
    foothold_inputs: bool = False
    """The actor also reads ``obs_footholds`` (each foot's target relative to it, the safe flags),
    appended to O_t's vector part; the task's ``ObservationConfig(footholds=True)`` writes it."""

    def __post_init__(self):
        for name in ("actor_hidden", "critic_hidden", "estimator_hidden", "map_channels"):
            if any(int(h) < 1 for h in getattr(self, name)):
                raise ValueError(f"{name}: sizes must be >= 1")


def mlp(sizes: tuple[int, ...], out: int, last_gain: float = 1.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ELU()]
    layers.append(nn.Linear(sizes[-1], out))
    for m in layers:
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight, gain=2**0.5)
            nn.init.zeros_(m.bias)
    nn.init.orthogonal_(layers[-1].weight, gain=last_gain)
    return nn.Sequential(*layers)


class MapEncoder(nn.Module):
    """Strided CNN: ``[N, 2, 30, 24]`` → ``[N, features]``.

    Two stride-2 3×3 convolutions (30×24 → 15×12 → 8×6) keep single 5 cm cells visible to the
    first layer; no pooling (pooling layers made a probe encoder 6× slower on a CPU).
    """

    def __init__(self, channels: tuple[int, int] = (8, 16), features: int = 64):
        super().__init__()
        c1, c2 = channels
        self.conv = nn.Sequential(
            nn.Conv2d(2, c1, 3, stride=2, padding=1), nn.ELU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1), nn.ELU(),
        )
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, 2, *MAP_SHAPE)).numel()
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(flat, features), nn.ELU())

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        batch = maps.shape[:-3]
        return self.head(self.conv(maps.reshape(-1, 2, *MAP_SHAPE))).reshape(*batch, -1)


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

    ``forward(command [N,3], behaviour [N,13], proprio [N,54], maps [N,2,30,24]) -> (loc [N,12], v̂ [N,3])``.
    """

    def __init__(self, config: NetworkConfig = NetworkConfig(), num_actions: int = 12):
        super().__init__()
        self.vector_dim = ob.VECTOR_DIM + (ob.FOOTHOLD_DIM if config.foothold_inputs else 0)
        self.in_keys = actor_in_keys(config)
        self.normalizer = EmpiricalNormalizer(self.vector_dim)
        self.estimator = mlp((ob.PROPRIO_ENV_DIM,) + tuple(config.estimator_hidden), 3)
        self.encoder = MapEncoder(config.map_channels, config.map_features)
        self.mlp = mlp((self.vector_dim + config.map_features,) + tuple(config.actor_hidden), num_actions,
                       last_gain=0.01)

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

    def forward(self, command, behaviour, proprio, maps, footholds=None):
        if (footholds is not None) != (self.vector_dim > ob.VECTOR_DIM):
            raise ValueError(f"this actor reads {self.in_keys}; footholds "
                             f"{'missing' if footholds is None else 'given but not used'}")
        obs = self.observation(command, behaviour, proprio, maps)
        return self.act(obs, footholds), obs[..., ob.PROPRIO_SLICES["lin_vel_estimate"]]


class Critic(nn.Module):
    """State value from the policy's parts plus the privileged state and noiseless maps."""

    def __init__(self, config: NetworkConfig = NetworkConfig()):
        super().__init__()
        size = 3 + 13 + ob.PROPRIO_ENV_DIM + ob.CRITIC_STATE_DIM
        self.normalizer = EmpiricalNormalizer(size)
        self.encoder = MapEncoder(config.map_channels, config.map_features)
        self.mlp = mlp((size + config.map_features,) + tuple(config.critic_hidden), 1)

    def vector(self, command, behaviour, proprio, critic_state) -> torch.Tensor:
        return torch.cat([command, behaviour, proprio, critic_state], -1)

    def forward(self, command, behaviour, proprio, critic_state, critic_maps):
        x = self.normalizer(self.vector(command, behaviour, proprio, critic_state))
        return self.mlp(torch.cat([x, self.encoder(critic_maps)], -1))


ACTOR_IN_KEYS = [ob.OBS_COMMAND, ob.OBS_BEHAVIOUR, ob.OBS_PROPRIO, ob.OBS_MAPS]
"""The paper's actor inputs; :func:`actor_in_keys` gives a config's."""


def actor_in_keys(config: NetworkConfig) -> list[str]:
    """What an actor of ``config`` reads: :data:`ACTOR_IN_KEYS`, plus ``obs_footholds`` when used."""
    return ACTOR_IN_KEYS + ([ob.OBS_FOOTHOLDS] if config.foothold_inputs else [])


CRITIC_IN_KEYS = [ob.OBS_COMMAND, ob.OBS_BEHAVIOUR, ob.OBS_PROPRIO, ob.CRITIC_STATE, ob.CRITIC_MAPS]
LIN_VEL_ESTIMATE = "lin_vel_estimate"


def make_actor(actor: Actor, num_actions: int = 12, init_log_std: float = 0.0) -> ProbabilisticActor:
    """The TorchRL policy: Gaussian over actions with a learned state-independent std.

    Reads :data:`ACTOR_IN_KEYS`; writes ``loc``, ``scale``, ``action``, the log-probability and
    ``lin_vel_estimate``.
    """
    core = TensorDictModule(actor, in_keys=actor.in_keys, out_keys=["loc_raw", LIN_VEL_ESTIMATE])
    scale = TensorDictModule(AddStateIndependentNormalScale(num_actions, scale_mapping="exp",
                                                            init_value=init_log_std),
                             in_keys=["loc_raw"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        TensorDictSequential(core, scale), in_keys=["loc", "scale"], out_keys=["action"],
        distribution_class=IndependentNormal, return_log_prob=True,
    )


def make_critic(critic: Critic) -> TensorDictModule:
    """The TorchRL value module: reads :data:`CRITIC_IN_KEYS`, writes ``state_value [.., 1]``."""
    return TensorDictModule(critic, in_keys=CRITIC_IN_KEYS, out_keys=["state_value"])
