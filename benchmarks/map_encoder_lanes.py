"""The map encoder with the batch as the vector dimension: numba kernels against oneDNN's.

    python benchmarks/map_encoder_lanes.py                   # cpu preset's (4, 8) encoder, minibatch 1 536
    python benchmarks/map_encoder_lanes.py --networks paper  # the paper's (8, 16)

Needs numba (the ``native`` extra). A measurement, not part of semloco: oneDNN computes a
convolution in blocks of 16 channels, and the encoder's 2 → 4 → 8 channels fill a quarter of them
or less (``map_encoder_layers.py``: the first layer runs at 2–3.3 G multiply-adds/s). Here a batch of
B maps is held as ``[K, R, LANES]`` instead: K = ⌈B / LANES⌉ chunks of ``LANES`` samples, row ``r``
one (channel, row, column) cell of a zero-padded grid, its samples contiguous. A stride-2 3×3
convolution of padding 1 then reads nine whole input rows and writes one output row per cell,
vectorised over the samples, with no bounds to test: a layer's ``H × W`` input is held in
``(2·Ho + 1) × (2·Wo + 1)`` rows per channel (``Ho = ⌈H / 2⌉``), the cells at ``1 … H``, ``1 … W``.
The convolution kernels (forward, weight and bias gradient, input gradient) go into a
``torch.autograd.Function``; the maps' change of layout is a kernel before it (the maps get no
gradient), and the ELUs and the linear head stay PyTorch's, on the same layout.

Prints the largest difference from :class:`semloco.rl.networks.MapEncoder` in float64 and in
float32 (forward and every parameter's gradient), then thread CPU ms per call on one torch thread,
median of ``--reps`` calls interleaved round by round: the whole encoder each way, forward alone
and forward + backward, and the first layer's kernels beside the oneDNN calls they replace. Those
kernel rows write into buffers allocated once (inside the encoder each layer allocates and zeroes
its output on every call, and the oneDNN rows allocate theirs), so they time the arithmetic alone.
"""

from __future__ import annotations

import copy
import math

import numba
import torch
from torch.autograd.function import once_differentiable
from torch.nn import functional as F

from _common import interleaved_thread_ms, load_average, machine, network_minibatch_arguments
from semloco.geometry import MAP_SHAPE
from semloco.rl.networks import MapEncoder

# Samples per chunk: eight 8-float vectors (the width numba's compiler gives these loops here).
LANES = 64

# contract: fused multiply-adds. Deterministic for a given machine code, not the float order of
# F.conv2d (which is not fixed either: oneDNN picks its kernel by the CPU).
_jit = numba.njit(cache=False, nogil=True, error_model="numpy", boundscheck=False, fastmath={"contract"})


@_jit
def to_lanes(x, out, hp, wp):
    """``x [B, C, H, W]`` → ``out [K, C·hp·wp, LANES]`` (zeros on entry), cell ``(c, r, s)`` at
    row ``(c·hp + r + 1)·wp + s + 1``, sample ``b`` at chunk ``b // LANES``, lane ``b % LANES``."""
    n, channels, height, width = x.shape
    for k in range((n + LANES - 1) // LANES):
        b0 = k * LANES
        lanes = min(LANES, n - b0)
        for c in range(channels):
            for r in range(height):
                row = (c * hp + r + 1) * wp + 1
                for s in range(width):
                    for lane in range(lanes):
                        out[k, row + s, lane] = x[b0 + lane, c, r, s]


@_jit
def conv_forward(x, hp, wp, weight, bias, out, hq, wq, pad):
    """Stride-2 3×3 convolution: ``x [K, C·hp·wp, LANES]`` (padded grid of ``Ho = (hp-1)/2`` by
    ``Wo = (wp-1)/2`` outputs) → ``out [K, O·hq·wq, LANES]``, output cell ``(o, i, j)`` at row
    ``(o·hq + i + pad)·wq + j + pad`` (``pad`` 1: the next layer's padded grid, rows around left
    as they are; 0: dense). ``weight [O, C, 3, 3]``, ``bias [O]``."""
    chunks = x.shape[0]
    n_out, n_in = weight.shape[0], weight.shape[1]
    ho, wo = (hp - 1) // 2, (wp - 1) // 2
    for k in range(chunks):
        xk = x[k]
        yk = out[k]
        # Output channels innermost: the 9·C input rows of a cell are read from L1 by all of them.
        for i in range(ho):
            for j in range(wo):
                for o in range(n_out):
                    q = (o * hq + i + pad) * wq + j + pad
                    bo = bias[o]
                    for lane in range(LANES):
                        yk[q, lane] = bo
                    for c in range(n_in):
                        t = (c * hp + 2 * i) * wp + 2 * j
                        w00, w01, w02 = weight[o, c, 0, 0], weight[o, c, 0, 1], weight[o, c, 0, 2]
                        w10, w11, w12 = weight[o, c, 1, 0], weight[o, c, 1, 1], weight[o, c, 1, 2]
                        w20, w21, w22 = weight[o, c, 2, 0], weight[o, c, 2, 1], weight[o, c, 2, 2]
                        t1, t2 = t + wp, t + 2 * wp
                        for lane in range(LANES):
                            yk[q, lane] += ((w00 * xk[t, lane] + w01 * xk[t + 1, lane] + w02 * xk[t + 2, lane])
                                            + (w10 * xk[t1, lane] + w11 * xk[t1 + 1, lane] + w12 * xk[t1 + 2, lane])
                                            + (w20 * xk[t2, lane] + w21 * xk[t2 + 1, lane] + w22 * xk[t2 + 2, lane]))


@_jit
def conv_weight_grad(x, hp, wp, grad, hq, wq, pad, grad_w, grad_b):
    """The gradients of :func:`conv_forward`'s weight and bias, per lane: ``grad_w [O, C·9,
    LANES]`` and ``grad_b [O, LANES]`` (zeros on entry) accumulate ``grad`` (laid out as ``out``)
    times the input taps over chunks and output cells; the caller sums the lanes. (One
    accumulator row per loop over the lanes: with more, the compiler's overlap checks between
    the rows exceed its limit and the loop stays scalar, 5× slower.)"""
    chunks = x.shape[0]
    n_out = grad_w.shape[0]
    n_in = grad_w.shape[1] // 9
    ho, wo = (hp - 1) // 2, (wp - 1) // 2
    for k in range(chunks):
        xk = x[k]
        gk = grad[k]
        for i in range(ho):
            for j in range(wo):
                for o in range(n_out):
                    q = (o * hq + i + pad) * wq + j + pad
                    for lane in range(LANES):
                        grad_b[o, lane] += gk[q, lane]
                    for c in range(n_in):
                        t = (c * hp + 2 * i) * wp + 2 * j
                        for tap in range(9):
                            a = 9 * c + tap
                            u = t + (tap // 3) * wp + tap % 3
                            for lane in range(LANES):
                                grad_w[o, a, lane] += gk[q, lane] * xk[u, lane]


@_jit
def conv_input_grad(grad, hq, wq, pad, weight, grad_x, hp, wp):
    """The gradient of :func:`conv_forward`'s input: ``grad_x`` (laid out as ``x``, zeros on entry;
    its first padding row and column stay zero, the last ones, where the grid has them, get the
    gradient of a padding cell, which the caller ignores) gathers, for each input cell, ``grad`` of the output cells whose
    taps read it: rows ``r = 2i + ky``, columns ``s = 2j + kx``."""
    chunks = grad.shape[0]
    n_out, n_in = weight.shape[0], weight.shape[1]
    ho, wo = (hp - 1) // 2, (wp - 1) // 2
    for k in range(chunks):
        gk = grad[k]
        xk = grad_x[k]
        for c in range(n_in):
            for r in range(1, hp):
                for s in range(1, wp):
                    u = (c * hp + r) * wp + s
                    for ky in range(r % 2, 3, 2):
                        i = (r - ky) // 2
                        if i >= ho:
                            continue
                        for kx in range(s % 2, 3, 2):
                            j = (s - kx) // 2
                            if j >= wo:
                                continue
                            for o in range(n_out):
                                q = (o * hq + i + pad) * wq + j + pad
                                w = weight[o, c, ky, kx]
                                for lane in range(LANES):
                                    xk[u, lane] += w * gk[q, lane]


class LaneConv(torch.autograd.Function):
    """:func:`conv_forward` with its gradients, on ``[K, R, LANES]`` tensors."""

    @staticmethod
    def forward(ctx, x, weight, bias, grids):
        hp, wp, hq, wq, pad = grids
        out = x.new_zeros(x.shape[0], weight.shape[0] * hq * wq, LANES)
        conv_forward(x.numpy(), hp, wp, weight.detach().numpy(), bias.detach().numpy(), out.numpy(), hq, wq, pad)
        ctx.save_for_backward(x, weight)
        ctx.grids = grids
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        hp, wp, hq, wq, pad = ctx.grids
        grad = grad.contiguous()
        n_out, n_in = weight.shape[:2]
        grad_w, grad_b = x.new_zeros(n_out, 9 * n_in, LANES), x.new_zeros(n_out, LANES)
        conv_weight_grad(x.numpy(), hp, wp, grad.numpy(), hq, wq, pad, grad_w.numpy(), grad_b.numpy())
        grad_x = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.zeros_like(x)
            conv_input_grad(grad.numpy(), hq, wq, pad, weight.detach().numpy(), grad_x.numpy(), hp, wp)
        return grad_x, grad_w.sum(-1).reshape_as(weight), grad_b.sum(-1), None


def padded(n: int) -> int:
    """Rows (or columns) of the padded grid of an ``n``-cell input to a stride-2 layer."""
    return 2 * math.ceil(n / 2) + 1


def lanes_encoder(encoder: MapEncoder, maps: torch.Tensor) -> torch.Tensor:
    """``encoder(maps)`` (``[B, 2, H, W]`` → ``[B, features]``) computed on the lane layout (the
    maps get no gradient). ``encoder``: a :class:`MapEncoder`, stride-2 3×3 convolutions of
    padding 1 with ELUs, then ``Flatten``, ``Linear``, ELU."""
    convs = [m for m in encoder.conv if isinstance(m, torch.nn.Conv2d)]
    if not all(c.kernel_size == (3, 3) and c.stride == (2, 2) and c.padding == (1, 1) for c in convs):
        raise ValueError("the kernels compute stride-2 3×3 convolutions of padding 1 only")
    n, h, w = maps.shape[0], *maps.shape[-2:]
    hp, wp = padded(h), padded(w)
    x = maps.new_zeros(math.ceil(n / LANES), maps.shape[1] * hp * wp, LANES)
    to_lanes(maps.detach().contiguous().numpy(), x.numpy(), hp, wp)
    for k, conv in enumerate(convs):
        ho, wo = math.ceil(h / 2), math.ceil(w / 2)
        last = k == len(convs) - 1
        hq, wq, pad = (ho, wo, 0) if last else (padded(ho), padded(wo), 1)
        x = F.elu(LaneConv.apply(x, conv.weight, conv.bias, (hp, wp, hq, wq, pad)))
        h, w, hp, wp = ho, wo, hq, wq
    linear = encoder.head[1]
    y = torch.matmul(linear.weight, x) + linear.bias[:, None]  # [K, features, LANES]
    return F.elu(y.transpose(1, 2).reshape(-1, y.shape[1])[:n])


def check(encoder: MapEncoder, maps: torch.Tensor, dtype: torch.dtype) -> tuple[float, float]:
    """Largest difference from ``encoder`` in ``dtype``: of the output, and of any gradient
    relative to its largest entry."""
    net, maps = copy.deepcopy(encoder).to(dtype), maps.to(dtype)
    ref, got = net(maps), lanes_encoder(net, maps)
    params = list(net.parameters())
    g_ref = torch.autograd.grad(ref.square().sum(), params)
    g_got = torch.autograd.grad(got.square().sum(), params)
    grads = max(float((a - b).abs().max() / a.abs().max()) for a, b in zip(g_ref, g_got))
    return float((ref - got).detach().abs().max()), grads


def main():
    a, networks = network_minibatch_arguments(__doc__)
    encoder = MapEncoder(networks.map_channels, networks.map_features)
    maps = torch.randn(a.batch, 2, *MAP_SHAPE)
    print(f"machine: {machine()}; numba {numba.__version__}; load average {load_average()}")
    print(f"map encoder: channels {networks.map_channels}, {networks.map_features} features; minibatch {a.batch}; "
          f"{LANES} lanes")
    for dtype in (torch.float64, torch.float32):  # 300 samples: a partial last chunk
        out_diff, grad_diff = check(encoder, maps[:300], dtype)
        print(f"{str(dtype)[6:]}, lanes against MapEncoder: output within {out_diff:.1e}, gradients within "
              f"{grad_diff:.1e} (relative to each gradient's largest entry)")

    def forward(fn):
        def call():
            with torch.no_grad():
                fn(maps)
        return call

    def forward_backward(fn):
        def call():
            encoder.zero_grad(set_to_none=True)
            fn(maps).sum().backward()
        return call

    def lanes(m):
        return lanes_encoder(encoder, m)

    rows = {"MapEncoder, forward": forward(encoder), "lanes, forward": forward(lanes),
            "MapEncoder, forward + backward": forward_backward(encoder),
            "lanes, forward + backward": forward_backward(lanes)}
    conv1 = encoder.conv[0]
    hp, wp = padded(MAP_SHAPE[0]), padded(MAP_SHAPE[1])
    ho, wo = math.ceil(MAP_SHAPE[0] / 2), math.ceil(MAP_SHAPE[1] / 2)
    x = maps.new_zeros(math.ceil(a.batch / LANES), 2 * hp * wp, LANES)
    y = x.new_zeros(x.shape[0], conv1.out_channels * padded(ho) * padded(wo), LANES)
    w1, b1 = conv1.weight.detach(), conv1.bias.detach()
    g_nchw = torch.randn(a.batch, conv1.out_channels, ho, wo)
    grad_w = x.new_zeros(conv1.out_channels, 18, LANES)
    grad_b = x.new_zeros(conv1.out_channels, LANES)
    backward = torch.ops.aten.convolution_backward
    rows.update({
        "  layout change of the maps (to_lanes)": lambda: to_lanes(maps.numpy(), x.numpy(), hp, wp),
        "  zeros of that size": lambda: torch.zeros_like(x),
        "  conv 1 forward, lanes": lambda: conv_forward(x.numpy(), hp, wp, w1.numpy(), b1.numpy(), y.numpy(),
                                                       padded(ho), padded(wo), 1),
        "  conv 1 forward, oneDNN": lambda: F.conv2d(maps, w1, b1, stride=2, padding=1),
        "  conv 1 weight gradient, lanes": lambda: conv_weight_grad(x.numpy(), hp, wp, y.numpy(), padded(ho),
                                                                  padded(wo), 1, grad_w.numpy(), grad_b.numpy()),
        "  conv 1 weight gradient, oneDNN": lambda: backward(g_nchw, maps, w1, [conv1.out_channels], [2, 2], [1, 1],
                                                            [1, 1], False, [0, 0], 1, [False, True, True]),
        "  ELU of conv 1's output, lanes": lambda: F.elu(y),
        "  ELU of conv 1's output, NCHW": lambda: F.elu(g_nchw),
    })
    for call in rows.values():
        call()
    ms = interleaved_thread_ms(rows, a.reps)
    width = max(len(name) for name in ms) + 2
    print(f"{'call':<{width}} {'ms':>7}")
    for name, value in ms.items():
        print(f"{name:<{width}} {value:>7.2f}")
    for what in ("forward", "forward + backward"):
        print(f"lanes ÷ MapEncoder, {what}: {ms[f'lanes, {what}'] / ms[f'MapEncoder, {what}']:.2f}")


if __name__ == "__main__":
    main()
