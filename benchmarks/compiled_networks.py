"""The actor's and critic's forward + backward passes, eager against ``torch.compile``.

    python benchmarks/compiled_networks.py                  # cpu preset's networks, minibatch 1 536
    python benchmarks/compiled_networks.py --networks paper

The update's time is mostly the networks' kernels (``update_ops.py``): oneDNN's convolutions and
matrix products, and between them element-wise work (the ELUs, the bias adds, the sub-pixel
gradient's rearrangement) that eager PyTorch runs as one kernel each. Inductor fuses the
element-wise work into loops of its own and leaves the convolutions and products to oneDNN. This
compiles each network's whole forward (backward by AOTAutograd) and times one forward + backward
on a minibatch of random inputs against the eager network with the same weights: thread CPU ms on
one torch thread, the median of ``--reps`` calls interleaved round by round. It also prints the
compile time (inductor caches its code on disk, so a second run compiles faster) and the largest
difference between the two gradients, relative to the largest gradient entry: compiled kernels do
not give eager's floats, so a seed would not give the same run.
"""

from __future__ import annotations

import time

import torch

from _common import (interleaved_thread_ms, load_average, machine, network_minibatch_arguments,
                     random_network_inputs)
from semloco.rl.networks import Actor, Critic


def main():
    a, networks = network_minibatch_arguments(__doc__)
    n = a.batch
    command, behaviour, proprio, critic_state, maps = random_network_inputs(n)

    def actor_loss(forward):
        loc, v_hat, _ = forward(command, behaviour, proprio, maps)
        return loc.square().sum() + v_hat.square().sum()

    def critic_loss(forward):
        return forward(command, behaviour, proprio, critic_state, maps).square().sum()

    nets = {"actor": (Actor(networks), actor_loss, "forward_with_features"),
            "critic": (Critic(networks), critic_loss, "forward")}
    rows, grads, compile_s = {}, {}, {}
    for name, (eager, loss, method) in nets.items():
        compiled_net = type(eager)(networks)
        compiled_net.load_state_dict(eager.state_dict())
        for kind, net, forward in (("eager", eager, getattr(eager, method)),
                                   ("compiled", compiled_net, torch.compile(getattr(compiled_net, method)))):
            def call(net=net, forward=forward, loss=loss):
                net.zero_grad(set_to_none=True)
                loss(forward).backward()
            t = time.perf_counter()
            call()
            call()
            compile_s[(name, kind)] = time.perf_counter() - t
            grads[(name, kind)] = [p.grad.clone() for p in net.parameters()]
            rows[(name, kind)] = call
    ms = interleaved_thread_ms(rows, a.reps)
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"networks: {a.networks}; minibatch {n}; forward + backward, thread CPU ms, median of {a.reps}")
    print(f"{'network':<8} {'eager':>8} {'compiled':>9} {'÷ eager':>8} {'compile s':>10} {'grad diff':>10}")
    for name in nets:
        eager_ms, compiled_ms = ms[(name, "eager")], ms[(name, "compiled")]
        pairs = list(zip(grads[(name, "eager")], grads[(name, "compiled")]))
        scale = max(float(g.abs().max()) for g, _ in pairs)
        diff = max(float((g - h).abs().max()) for g, h in pairs) / scale
        print(f"{name:<8} {eager_ms:>8.2f} {compiled_ms:>9.2f} {compiled_ms / eager_ms:>8.2f} "
              f"{compile_s[(name, 'compiled')]:>10.1f} {diff:>10.1e}")


if __name__ == "__main__":
    main()
