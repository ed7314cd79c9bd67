"""What the networks' ELUs cost in the update: actor and critic with other activations.

    python benchmarks/activation_cost.py                     # cpu preset's networks, minibatch 1 536
    python benchmarks/activation_cost.py --networks paper

The ELU and its gradient are about 15 % of the update's CPU time (``update_ops.py``), and oneDNN
could fuse ReLU, SiLU or GELU into a convolution but not the ELU (in inference only: PyTorch 2.13's
``mkldnn._convolution_pointwise`` has no backward). This times one forward + backward of the
actor (estimator, map CNN, MLP; the loss's pass) and of the critic on a minibatch of random inputs,
with every ``nn.ELU`` of a copy of the same networks replaced, thread CPU ms on one torch thread,
median of ``--reps`` calls interleaved round by round. A price, not a result: another activation
changes what the networks learn, which this does not measure.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from _common import interleaved_thread_ms, load_average, machine, network_minibatch_arguments
from semloco.geometry import MAP_SHAPE
from semloco.rl import observation as ob
from semloco.rl.networks import Actor, Critic

ACTIVATIONS = {"ELU (kept)": nn.ELU, "ReLU": nn.ReLU, "LeakyReLU": nn.LeakyReLU, "SiLU": nn.SiLU}


def with_activation(module: nn.Module, activation: type[nn.Module]) -> nn.Module:
    """A copy of ``module`` with every ``nn.ELU`` replaced by ``activation()``."""
    module = copy.deepcopy(module)
    for parent in module.modules():
        for name, child in parent.named_children():
            if isinstance(child, nn.ELU):
                setattr(parent, name, activation())
    return module


def main():
    a, config = network_minibatch_arguments(__doc__)
    actor, critic = Actor(config), Critic(config)
    n = a.batch
    command, behaviour = torch.randn(n, 3), torch.randn(n, 13)
    proprio, critic_state = torch.randn(n, ob.PROPRIO_ENV_DIM), torch.randn(n, ob.CRITIC_STATE_DIM)
    maps = torch.randn(n, 2, *MAP_SHAPE)

    def actor_pass(net):
        def call():
            net.zero_grad(set_to_none=True)
            loc, v_hat, _ = net.forward_with_features(command, behaviour, proprio, maps)
            (loc.square().sum() + v_hat.square().sum()).backward()
        return call

    def critic_pass(net):
        def call():
            net.zero_grad(set_to_none=True)
            net(command, behaviour, proprio, critic_state, maps).sum().backward()
        return call

    rows = {}
    for name, activation in ACTIVATIONS.items():
        rows[("actor", name)] = actor_pass(with_activation(actor, activation))
        rows[("critic", name)] = critic_pass(with_activation(critic, activation))
    for call in rows.values():
        call()
    ms = interleaved_thread_ms(rows, a.reps)
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"networks: {a.networks}; minibatch {n}; forward + backward, thread CPU ms (÷ the ELU's)")
    print(f"{'activation':<12} {'actor':>8} {'':>6} {'critic':>8} {'':>6}")
    for name in ACTIVATIONS:
        actor_ms, critic_ms = ms[("actor", name)], ms[("critic", name)]
        print(f"{name:<12} {actor_ms:>8.2f} {actor_ms / ms[('actor', 'ELU (kept)')]:>6.2f} "
              f"{critic_ms:>8.2f} {critic_ms / ms[('critic', 'ELU (kept)')]:>6.2f}")


if __name__ == "__main__":
    main()
