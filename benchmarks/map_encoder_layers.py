"""Where the map encoder's forward and backward time goes, layer by layer, on one minibatch.

    python benchmarks/map_encoder_layers.py                     # cpu preset's (4, 8) encoder, minibatch 1 536
    python benchmarks/map_encoder_layers.py --networks paper    # the paper's (8, 16)

The map CNN is most of the PPO update on a CPU (``train_throughput.py --profile``: forward +
backward of the two encoders is ~100 of the ~150 ms of a minibatch step). This script splits one
encoder's pass into its ATen calls, as autograd runs them: each convolution's forward, ELU and its
backward, the weight gradients, and the input gradient of every convolution after the first (the
first one's input is the data). The input gradient goes the sub-pixel route that
:class:`semloco.rl.networks.MapEncoder` takes on a CPU; the other ways to compute the same numbers
are timed beside it in the same run and printed as a ratio to it: oneDNN's strided backward-data,
``conv_transpose2d``, and a matrix product followed by ``fold`` (col2im). Then the whole encoder,
forward alone (as the policy collects) and forward + backward (as the update trains), and a plain
copy of a tensor as large as the first convolution's output, so that each row can be read against
what moving its data costs on this machine.

Timing: thread CPU ms per call on one torch thread (the cpu presets' setting; all of a call's work
is then in the calling thread), median of ``--reps`` calls after warm-up, the parts interleaved
round by round so that a drift in the machine's speed hits them alike. The parts run without
autograd, the kernels alone, but for the head's backward and the whole forward + backward; the
whole pass less the sum of the parts is autograd's own cost, where the noise lets it show. Inputs are random: these kernels'
cost does not depend on the values. ``--set`` overrides the preset (e.g. its encoder's channels).
"""

from __future__ import annotations

import argparse

import torch
from torch.nn import functional as F

from _common import interleaved_thread_ms, load_average, machine
from semloco.geometry import MAP_SHAPE
from semloco.rl.config import apply_overrides, preset
from semloco.rl.networks import MapEncoder, NetworkConfig, _subpixel_kernel

convolution_backward = torch.ops.aten.convolution_backward


def _conv_backward(grad, x, conv, outputs):
    """ATen's backward of a stride-2, padding-1 convolution; ``outputs``: (input, weight, bias) grads."""
    return convolution_backward(grad, x, conv.weight, [conv.out_channels], [2, 2], [1, 1], [1, 1], False,
                                [0, 0], 1, list(outputs))


def weight_grad(grad, x, conv):
    return _conv_backward(grad, x, conv, (False, True, True))


def input_grad_onednn(grad, x, conv):
    return _conv_backward(grad, x, conv, (True, False, False))[0]


def input_grad_subpixel(grad, x, kernel):
    out = F.conv2d(F.pad(grad, (0, 1, 0, 1)), kernel)
    return F.pixel_shuffle(out, 2)[..., :x.shape[-2], :x.shape[-1]]


def input_grad_transpose(grad, x, conv):
    h, w = x.shape[-2:]
    extra = (h + 1) % 2, (w + 1) % 2  # output_padding: the rows / columns stride 2 drops
    return F.conv_transpose2d(grad, conv.weight, stride=2, padding=1, output_padding=extra)


def input_grad_fold(grad, x, conv):
    b, o, oh, ow = grad.shape
    cols = grad.permute(0, 2, 3, 1).reshape(-1, o) @ conv.weight.reshape(o, -1)
    return F.fold(cols.view(b, oh * ow, -1).transpose(1, 2), x.shape[-2:], 3, padding=1, stride=2)


def layer_rows(encoder: MapEncoder, maps: torch.Tensor):
    """``[(name, fn, baseline name or None, grad)]``: each ATen call of one forward + backward pass
    (``grad``: the call needs autograd; the others are timed under ``no_grad``, kernels alone)."""
    rows = []
    convs = [m for m in encoder.conv if isinstance(m, torch.nn.Conv2d)]
    x = maps
    with torch.no_grad():
        for k, conv in enumerate(convs, 1):
            y = conv(x)
            h = F.elu(y)
            g = torch.randn_like(y)
            rows.append((f"conv {k} forward {tuple(x.shape[1:])} -> {tuple(y.shape[1:])}",
                         (lambda c=conv, x=x: c(x)), None, False))
            rows.append((f"ELU {k} forward", (lambda y=y: F.elu(y)), None, False))
            rows.append((f"ELU {k} backward", (lambda g=g, h=h: torch.ops.aten.elu_backward(g, 1.0, 1.0, 1.0, True, h)),
                         None, False))
            rows.append((f"conv {k} weight + bias gradient", (lambda g=g, x=x, c=conv: weight_grad(g, x, c)),
                         None, False))
            if k > 1:
                # the kept route builds its kernel from the weights on every call, as the encoder does
                base = f"conv {k} input gradient, sub-pixel (kept)"
                rows.append((base, (lambda g=g, x=x, c=conv: input_grad_subpixel(g, x, _subpixel_kernel(c.weight))),
                             None, False))
                rows.append((f"  conv {k}: oneDNN strided backward-data",
                             (lambda g=g, x=x, c=conv: input_grad_onednn(g, x, c)), base, False))
                rows.append((f"  conv {k}: conv_transpose2d", (lambda g=g, x=x, c=conv: input_grad_transpose(g, x, c)),
                             base, False))
                rows.append((f"  conv {k}: matmul + fold (col2im)", (lambda g=g, x=x, c=conv: input_grad_fold(g, x, c)),
                             base, False))
            x = h
        rows.append(("head forward (flatten, linear, ELU)", (lambda x=x: encoder.head(x)), None, False))
    head_in = x.detach().requires_grad_()
    head_out = encoder.head(head_in)
    head_grad = torch.randn_like(head_out)
    head_inputs = [head_in] + list(encoder.head.parameters())
    rows.append(("head backward", lambda: torch.autograd.grad(head_out, head_inputs, head_grad, retain_graph=True),
                 None, True))
    return rows


def check_input_grads(encoder: MapEncoder, maps: torch.Tensor) -> float:
    """Largest difference between the input-gradient routes (they must agree before they are timed)."""
    convs = [m for m in encoder.conv if isinstance(m, torch.nn.Conv2d)]
    worst = 0.0
    with torch.no_grad():
        x = F.elu(convs[0](maps))
        for conv in convs[1:]:
            g = torch.randn_like(conv(x))
            ref = input_grad_subpixel(g, x, _subpixel_kernel(conv.weight))
            for fn in (input_grad_onednn, input_grad_transpose, input_grad_fold):
                other = fn(g, x, conv)
                if other.shape != ref.shape:
                    raise AssertionError(f"{fn.__name__}: shape {tuple(other.shape)} != {tuple(ref.shape)}")
                worst = max(worst, float((other - ref).abs().max()))
            x = F.elu(conv(x))
    return worst


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--networks", choices=("preset", "paper"), default="preset")
    p.add_argument("--batch", type=int, default=0, help="minibatch size (0: the preset's N × T / minibatches)")
    p.add_argument("--reps", type=int, default=15)
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="preset overrides, e.g. networks.map_channels=(4,)")
    a = p.parse_args()
    if a.reps < 1 or a.batch < 0:
        p.error("--reps must be >= 1 and --batch >= 0")
    # One torch thread, as the cpu presets train: thread CPU time then holds all of a call's work.
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = apply_overrides(preset(a.preset), a.overrides)
    networks = cfg.networks if a.networks == "preset" else NetworkConfig()
    if networks.map_encoder != "cnn":
        p.error(f"preset {a.preset!r} has a {networks.map_encoder!r} map encoder, not the CNN this script splits")
    batch = a.batch or cfg.num_envs * cfg.ppo.steps_per_env // cfg.ppo.minibatches
    encoder = MapEncoder(networks.map_channels, networks.map_features)
    maps = torch.randn(batch, 2, *MAP_SHAPE)
    print(f"machine: {machine()}; load average {load_average()}")
    print(f"map encoder: channels {networks.map_channels}, {networks.map_features} features; minibatch {batch}")
    print(f"input-gradient routes agree to {check_input_grads(encoder, maps):.1e}")

    def whole_forward():
        with torch.no_grad():
            encoder(maps)

    def whole_forward_backward():
        encoder.zero_grad(set_to_none=True)
        encoder(maps).sum().backward()

    conv1_out = torch.empty(batch, encoder.conv[0].out_channels, *encoder.conv[0](maps[:1]).shape[-2:])
    parts = layer_rows(encoder, maps)
    whole = [("whole encoder, forward (no autograd)", whole_forward, None, False),
             ("whole encoder, forward + backward", whole_forward_backward, None, True),
             (f"copy of {conv1_out.numel() / 1e6:.2f} M floats (conv 1's output)", conv1_out.clone, None, False)]
    rows = parts + whole

    def with_grad_mode(fn, grad):
        def call():
            with torch.set_grad_enabled(grad):
                fn()
        return call

    calls = {name: with_grad_mode(fn, grad) for name, fn, _, grad in rows}
    for call in calls.values():
        call()  # warm-up: oneDNN builds its kernels on the first call
    ms = interleaved_thread_ms(calls, a.reps)
    width = max(len(name) for name in ms) + 2
    print(f"{'part':<{width}} {'ms':>7} {'÷ kept':>7}")
    for name, _, base, _ in rows:
        ratio = f"{ms[name] / ms[base]:>7.2f}" if base else ""
        print(f"{name:<{width}} {ms[name]:>7.2f} {ratio}")
    kept = sum(ms[name] for name, _, base, _ in parts if base is None)
    print(f"{'sum of the kept parts (one forward + backward)':<{width}} {kept:>7.2f}")
    copy_s = ms[whole[-1][0]] * 1e-3
    print(f"copy bandwidth: {2 * 4 * conv1_out.numel() / copy_s / 1e9:.1f} GB/s (read + write)")


if __name__ == "__main__":
    main()
