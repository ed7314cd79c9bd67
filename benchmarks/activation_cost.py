"""What the networks' ELUs cost in the update: actor and critic with other activations.

    python benchmarks/activation_cost.py                     # cpu preset's networks, minibatch 1 536
    python benchmarks/activation_cost.py --networks paper

The ELU and its gradient are about 15 % of the update's CPU time (``update_ops.py``), and oneDNN
could fuse ReLU, SiLU or GELU into a convolution but not the ELU (for inference only: PyTorch
2.13's ``mkldnn._convolution_pointwise`` has no autograd formula). This times one forward +
backward of the actor (estimator, map CNN, MLP; the loss's pass) and of the critic on a minibatch
of random inputs for each activation :class:`~semloco.rl.networks.NetworkConfig` offers
(``networks.activation``), thread CPU ms on one torch thread, median of ``--reps`` calls
interleaved round by round. A price only: what an activation does to learning is
``learning_speed.py --set networks.activation=…``'s to measure.
"""

from __future__ import annotations

from dataclasses import replace

from _common import (interleaved_thread_ms, load_average, machine, network_minibatch_arguments,
                     random_network_inputs)
from semloco.rl.networks import ACTIVATIONS, Actor, Critic


def main():
    a, config = network_minibatch_arguments(__doc__)
    n = a.batch
    command, behaviour, proprio, critic_state, maps = random_network_inputs(n)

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
    for name in ACTIVATIONS:
        networks = replace(config, activation=name)
        rows[("actor", name)] = actor_pass(Actor(networks))
        rows[("critic", name)] = critic_pass(Critic(networks))
    for call in rows.values():
        call()
    ms = interleaved_thread_ms(rows, a.reps)
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"networks: {a.networks}; minibatch {n}; forward + backward, thread CPU ms (÷ the ELU's)")
    print(f"{'activation':<12} {'actor':>8} {'':>6} {'critic':>8} {'':>6}")
    for name in ACTIVATIONS:
        actor_ms, critic_ms = ms[("actor", name)], ms[("critic", name)]
        label = name + (" (kept)" if name == "elu" else "")
        print(f"{label:<12} {actor_ms:>8.2f} {actor_ms / ms[('actor', 'elu')]:>6.2f} "
              f"{critic_ms:>8.2f} {critic_ms / ms[('critic', 'elu')]:>6.2f}")


if __name__ == "__main__":
    main()
