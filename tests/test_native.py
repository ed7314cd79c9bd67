"""The optional compiled kernels (semloco.native) give the PyTorch code's numbers bit for bit."""

import math
import os
import subprocess
import sys
import threading

import pytest
import torch

import semloco.native as native
from semloco.perception import DEFAULT_GRID, MapGrid, sample_map_layers
from semloco.perception.maps import cell_world_xy
from semloco.planning import SwingCheck, search_footholds, search_footholds_on_map
from semloco.planning.footholds import _culled_box_collisions

needs_numba = pytest.mark.skipif(not native.available(), reason="numba is not installed (pip install '.[native]')")


def clutter(seed: int, n: int = 64, k: int = 30, dtype=torch.float32):
    """Random scenes with the cases where the two paths could part: yaw exactly 0 and π/2 (rows
    parallel to a box side), box edges on cell edges and cell centres, equal tops, equal costs,
    zero-height and negative-cost boxes, boxes outside the grid, invalid slots holding anything.
    Needs k >= 14 slots."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    yaw = (torch.rand(n, 1, generator=g) * 2 - 1) * math.pi
    yaw[: n // 4] = 0.0
    yaw[n // 4: n // 2] = math.pi / 2
    pose = torch.cat([xy, yaw], 1)
    pose[: n // 8, :2] = 0.0
    lo = torch.rand(n, k, 2, generator=g) * 4 - 2
    size = torch.rand(n, k, 2, generator=g) * 0.4
    boxes = torch.cat([lo, lo + size], -1).to(dtype)
    boxes[:, :4] = torch.round(boxes[:, :4] / 0.05) * 0.05             # on cell edges (0.05 m cells)
    # Slots 4-9 of the envs posed at the origin: edges exactly through cell centres of the
    # policy grid (4-7) and of the subdivided one (8-9).
    for grid, slots in ((DEFAULT_GRID, slice(4, 8)), (DEFAULT_GRID.subdivided(2), slice(8, 10))):
        xs, ys = grid.axes(dtype)
        count = slots.stop - slots.start
        i = torch.randint(0, xs.numel() - 4, (n // 8, count), generator=g)
        j = torch.randint(0, ys.numel() - 4, (n // 8, count), generator=g)
        boxes[: n // 8, slots] = torch.stack([xs[i], ys[j], xs[i + 3], ys[j + 2]], -1)
    height = torch.rand(n, k, generator=g) * 0.2
    height[:, ::4] = 0.1
    height[:, 1::9] = 0.0
    cost = torch.rand(n, k, generator=g)
    cost[:, ::3] = 0.5
    cost[:, 2::11] = -0.2
    label = torch.randint(-2, 7, (n, k), generator=g)
    # Slots 10-13: one box four times, with equal tops; three of equal cost, where only the label
    # decides (labels 3, 6, 5, or 3, 5, 6 in slot order: 6 must win), and one of lower cost and
    # the highest label, 9, which must never show.
    boxes[:, 10:14] = boxes[:, 10:11]
    height[:, 10:14], cost[:, 10:13], cost[:, 13] = 0.15, 0.4, 0.35
    label[:, 10:14] = torch.tensor([3, 6, 5, 9])
    label[: n // 2, 10:14] = torch.tensor([3, 5, 6, 9])
    valid = torch.rand(n, k, generator=g) < 0.75
    valid[:, 10:14] = True
    boxes[~valid] = torch.nan                                            # unused slots may hold anything
    return pose.to(dtype), boxes.to(dtype), height.to(dtype), cost.to(dtype), valid, label


def edge_pairs(pose, boxes, valid, grid) -> int:
    """(cell, valid box) pairs whose cell centre lies exactly on the box's boundary."""
    wx, wy = (w[..., None] for w in cell_world_xy(pose, grid))            # [N, X, Y, 1]
    b = boxes[:, None, None]                                              # [N, 1, 1, K, 4]
    inside = (wx >= b[..., 0]) & (wx <= b[..., 2]) & (wy >= b[..., 1]) & (wy <= b[..., 3])
    on_edge = (wx == b[..., 0]) | (wx == b[..., 2]) | (wy == b[..., 1]) | (wy == b[..., 3])
    return int((inside & on_edge & valid[:, None, None]).sum())


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal bit for bit (``torch.equal`` takes -0.0 for 0.0): floats compared as integers."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.is_floating_point():
        as_int = {torch.float32: torch.int32, torch.float64: torch.int64}[a.dtype]
        return torch.equal(a.view(as_int), b.view(as_int))
    return torch.equal(a, b)


def both_paths(fn, *args, **kwargs):
    with native.use(False):
        reference = fn(*args, **kwargs)
    with native.use(True):
        compiled = fn(*args, **kwargs)
    return reference, compiled


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_map_layers_bit_identical(seed, dtype):
    pose, boxes, height, cost, valid, label = clutter(seed, dtype=dtype)
    for grid in (DEFAULT_GRID, DEFAULT_GRID.subdivided(2), MapGrid((17, 9), 0.1 / 3, -0.31, -0.2)):
        reference, compiled = both_paths(sample_map_layers, pose, boxes, height, cost, valid, label, grid)
        assert (reference.height > 0).sum() > 200  # the scenes cover cells
        if grid in (DEFAULT_GRID, DEFAULT_GRID.subdivided(2)):
            assert edge_pairs(pose, boxes, valid, grid) >= 20  # cell centres on box edges
        # the cells of the four copies of one box: the label decided among equal tops and costs
        assert bool(((reference.label == 6) & (reference.height == height[0, 10])).any())
        assert not bool((reference.label == 9).any()) and not bool((reference.label < 0).any())
        for name in ("height", "cost", "label"):
            assert same_bits(getattr(reference, name), getattr(compiled, name)), name
        unlabelled = both_paths(sample_map_layers, pose, boxes, height, cost, valid, None, grid)
        assert unlabelled[0].label is None and unlabelled[1].label is None
        assert same_bits(unlabelled[0].height, unlabelled[1].height)
        assert same_bits(unlabelled[0].cost, unlabelled[1].cost)


@needs_numba
@pytest.mark.parametrize("order", [[0, 1, 2, 3], [3, 2, 1, 0], [1, 3, 0, 2]])
def test_map_layers_overlap_rules_by_hand(order):
    """Four boxes on one patch, in any slot order: the highest top wins; between equal tops the
    higher cost, then the higher label; a lower box of higher cost loses (both paths)."""
    pose = torch.tensor([[0.0, 0.0, 0.0]])
    box = [0.10, -0.05, 0.30, 0.05]
    boxes = torch.tensor([[box, box, box, box]])
    height = torch.tensor([[0.05, 0.08, 0.08, 0.08]])[:, order]
    cost = torch.tensor([[0.9, 0.3, 0.6, 0.6]])[:, order]
    label = torch.tensor([[1, 2, 5, 4]])[:, order]
    valid = torch.ones(1, 4, dtype=torch.bool)
    for flag in (False, True):
        with native.use(flag):
            layers = sample_map_layers(pose, boxes, height, cost, valid, label)
        lit = layers.height[0] > 0
        assert int(lit.sum()) == 4 * 2  # x 0.10–0.30 holds 4 cell centres, y ±0.05 two
        assert bool((layers.height[0][lit] == height.max()).all())
        assert bool((layers.cost[0][lit] == cost[0, order.index(2)]).all())
        assert bool((layers.label[0][lit] == 5).all())


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("m, resolution, dilation", [(13, 0.02, 0.05), (1, 0.02, 0.0), (3, 1 / 30, 0.031),
                                                     (21, 0.013, 0.0)])
def test_culled_collisions_bit_identical(dtype, m, resolution, dilation):
    g = torch.Generator().manual_seed(3)
    b, k = 128, 24
    centre = (torch.rand(b, 4, 2, generator=g) * 2 - 1).to(dtype)
    yaw = (torch.rand(b, 4, generator=g) * 2 - 1) * math.pi
    c, s = torch.cos(yaw).to(dtype), torch.sin(yaw).to(dtype)
    c[:32], s[:32] = 1.0, 0.0   # rows exactly parallel to the boxes' sides
    c[32:64], s[32:64] = 0.0, -1.0
    c[64:72], s[64:72] = 1.0, 1e-39  # all but parallel: 1 / (r·sin) overflows (subnormal in float32)
    lo = torch.rand(b, k, 2, generator=g) * 2.2 - 1.1
    boxes = torch.cat([lo, lo + torch.rand(b, k, 2, generator=g) * 0.15], -1).to(dtype)
    # grown box edges exactly on candidate rows of the axis-aligned legs
    along = torch.arange(m, dtype=dtype) * resolution - (m - 1) // 2 * resolution
    boxes[:72, :6, 0] = centre[:72, 0, 0, None] + along[torch.randint(0, m, (72, 6), generator=g)] - dilation
    valid = torch.rand(b, k, generator=g) < 0.8
    reference = _culled_box_collisions(centre, c, s, boxes, valid, dilation, m, resolution)
    with native.use(True):
        compiled = native.culled_collisions(centre, c, s, boxes, valid, dilation, m, resolution)
    assert compiled.dtype == torch.bool and compiled.shape == (b, 4, m * m)
    assert 0 < int(reference.sum()) < reference.numel() // 2
    assert torch.equal(reference, compiled)


@needs_numba
@pytest.mark.parametrize("method", ["culled", "dense"])
def test_search_footholds_same_targets(method):
    """Whole searches (the collision test and the ranking), plain, with a reachability veto and
    with a swing veto: the same targets, costs and safe flags."""
    n = 96
    pose, boxes, height, _, valid, _ = clutter(4, n=n, k=40)
    boxes = boxes * 0.5  # nearer the feet: many candidates collide
    raibert = torch.tensor([[0.25, 0.15], [0.25, -0.15], [-0.2, 0.15], [-0.2, -0.15]]).expand(n, 4, 2)
    g = torch.Generator().manual_seed(7)
    vetoed = torch.rand(n, 4, 13 * 13, generator=g) < 0.97  # leaves some legs no free reachable candidate
    start = pose[:, None, :2] + torch.rand(n, 4, 2, generator=g) * 0.2 - 0.1
    swing = SwingCheck(start, height, step_height=0.05)
    unsafe = 0
    for extra in ({}, {"vetoed": vetoed}, {"swing": swing}, {"vetoed": vetoed, "swing": swing}):
        reference, compiled = both_paths(search_footholds, raibert, pose, boxes, valid, method=method, **extra)
        assert int((reference.target != raibert).any(-1).sum()) > 20  # the search moved feet
        unsafe += int((~reference.safe).sum())
        for a, b in zip(reference, compiled):
            assert torch.equal(a, b)
    assert unsafe > 10  # the tiers after the free one were chosen too


@needs_numba
def test_search_on_map_same_targets():
    pose, boxes, height, cost, valid, _ = clutter(8, n=48, k=40)
    cost_map = sample_map_layers(pose, boxes, height, cost, valid).cost
    raibert = torch.tensor([[0.25, 0.15], [0.25, -0.15], [-0.2, 0.15], [-0.2, -0.15]]).expand(48, 4, 2)
    reference, compiled = both_paths(search_footholds_on_map, raibert, cost_map, threshold=0.3)
    assert 0 < int(reference.safe.sum()) < reference.safe.numel()
    for a, b in zip(reference, compiled):
        assert torch.equal(a, b)


def test_switch_and_fallbacks(monkeypatch):
    with native.use(False):
        assert not native.enabled() and not native.applies(torch.zeros(2))
    monkeypatch.setattr(native, "available", lambda: False)
    assert not native.enabled()
    with pytest.raises(RuntimeError, match="numba"):
        with native.use(True):
            pass


@needs_numba
def test_applies_only_where_the_kernels_give_the_same_result():
    with native.use(True):
        assert native.applies(torch.zeros(3), torch.zeros(3, dtype=torch.float64), torch.ones(2, dtype=torch.bool))
        assert not native.applies(torch.zeros(3, device="meta"))
        assert not native.applies(torch.zeros(3, dtype=torch.float16))
        assert not native.applies(torch.zeros(3, dtype=torch.bfloat16))
        # no gradient through the kernels: refused only where the result is differentiable
        grad = torch.zeros(3, requires_grad=True)
        assert native.applies(grad) and not native.applies(grad, differentiable=True)


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_takes_the_pytorch_path(dtype):
    pose, boxes, height, cost, valid, label = clutter(9, n=8, k=16)
    raibert = torch.tensor([[0.25, 0.15], [0.25, -0.15], [-0.2, 0.15], [-0.2, -0.15]]).expand(8, 4, 2)
    for fn, args in ((sample_map_layers, (pose.to(dtype), boxes, height, cost, valid, label)),
                     (search_footholds, (raibert.to(dtype), pose, boxes * 0.5, valid))):
        reference, compiled = both_paths(fn, *args)
        for a, b in zip(reference, compiled):
            assert torch.equal(a, b)


@needs_numba
def test_switch_is_per_thread():
    """use() in one thread neither shows in another nor, exiting out of order, leaves the
    process switched."""
    inside_a, inside_b, a_done = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def a():
        with native.use(False):
            inside_a.set()
            inside_b.wait(5)
            seen["a"] = native.enabled()
        a_done.set()

    def b():
        inside_a.wait(5)
        seen["b before"] = native.enabled()
        with native.use(True):
            inside_b.set()
            a_done.wait(5)
            seen["b"] = native.enabled()

    threads = [threading.Thread(target=a), threading.Thread(target=b)]
    with native.use(True):
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert native.enabled()
    assert seen == {"a": False, "b before": native.enabled(), "b": True}


def run_python(code: str, **env) -> str:
    return subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True,
                          text=True, check=True).stdout.strip()


def test_environment_variable():
    """SEMLOCO_NATIVE is read at import: off for 0/off, on for 1, on with a warning otherwise
    (one fresh process, the module reloaded for each value)."""
    code = (
        "import importlib, os, warnings\n"
        "import semloco.native as n\n"
        "for value in ('0', 'off', '1', 'maybe'):\n"
        "    os.environ['SEMLOCO_NATIVE'] = value\n"
        "    with warnings.catch_warnings(record=True) as caught:\n"
        "        warnings.simplefilter('always')\n"
        "        importlib.reload(n)\n"
        "    print(value, n.enabled(), any('SEMLOCO_NATIVE' in str(w.message) for w in caught))"
    )
    lines = run_python(code).splitlines()
    on = str(native.available())
    assert lines == ["0 False False", "off False False", f"1 {on} False", f"maybe {on} True"]


@needs_numba
def test_a_new_process_loads_the_kernels_from_the_disk_cache():
    """Once compiled (by this process), a new process finds every kernel in numba's cache."""
    pose, boxes, height, cost, valid, label = clutter(1, n=8, k=16)
    raibert = torch.tensor([[0.25, 0.15], [0.25, -0.15], [-0.2, 0.15], [-0.2, -0.15]]).expand(8, 4, 2)
    with native.use(True):
        sample_map_layers(pose, boxes, height, cost, valid, label)
        search_footholds(raibert, pose, boxes * 0.5, valid, method="culled")
    code = (
        "import sys, torch; sys.path.insert(0, 'tests')\n"
        "from test_native import clutter\n"
        "from semloco import _native_kernels as k\n"
        "from semloco.perception import sample_map_layers\n"
        "from semloco.planning import search_footholds\n"
        "pose, boxes, height, cost, valid, label = clutter(1, n=8, k=16)\n"
        "raibert = torch.tensor([[0.25, 0.15], [0.25, -0.15], [-0.2, 0.15], [-0.2, -0.15]]).expand(8, 4, 2)\n"
        "sample_map_layers(pose, boxes, height, cost, valid, label)\n"
        "search_footholds(raibert, pose, boxes * 0.5, valid, method='culled')\n"
        "print([(sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values())) for f in (k.raster, k.culled, k.least)])"
    )
    hits_misses = eval(run_python(code, SEMLOCO_NATIVE="1"))
    assert all(hits >= 1 and misses == 0 for hits, misses in hits_misses), hits_misses


@needs_numba
@pytest.mark.parametrize("flag", [False, True])
@pytest.mark.parametrize("bad, match", [
    ("nan_pose", "base_pose holds NaN"), ("inf_pose", "base_pose holds NaN"), ("far_pose", "base_pose x, y"),
    ("nan_box", "valid obstacles need finite boxes"), ("inverted", "valid obstacles need finite boxes"),
    ("inverted_y", "valid obstacles need finite boxes"), ("negative_height", "valid obstacles need finite boxes"),
    ("nan_height", "valid obstacles need finite boxes"), ("inf_cost", "valid obstacles need finite boxes"),
    ("overflowing_width", "valid obstacles need finite boxes"),
])
def test_bad_values_raise_the_same_error(flag, bad, match):
    pose, boxes, height, cost, valid, label = clutter(5, n=8, k=16)
    valid[3, 2] = True
    boxes[3, 2] = torch.tensor([0.1, 0.0, 0.3, 0.2])
    if bad == "nan_pose":
        pose[5, 2] = torch.nan
    elif bad == "inf_pose":
        pose[5, 0] = torch.inf
    elif bad == "far_pose":
        pose[5, 1] = 2e18
    elif bad == "nan_box":
        boxes[3, 2, 1] = torch.nan
    elif bad == "inverted":
        boxes[3, 2] = torch.tensor([0.3, 0.0, 0.1, 0.2])
    elif bad == "inverted_y":
        boxes[3, 2] = torch.tensor([0.1, 0.2, 0.3, 0.0])
    elif bad == "negative_height":
        height[3, 2] = -0.01
    elif bad == "nan_height":
        height[3, 2] = torch.nan
    elif bad == "inf_cost":
        cost[3, 2] = torch.inf
    else:  # finite in float32, but its width overflows
        boxes[3, 2] = torch.tensor([-3e38, -0.1, 3e38, 0.1])
    with native.use(flag), pytest.raises(ValueError, match=match):
        sample_map_layers(pose, boxes, height, cost, valid, label)


@needs_numba
@pytest.mark.parametrize("flag", [False, True])
def test_box_beyond_the_dtypes_range_is_refused(flag):
    """A float64 box beyond float32's range is finite as given but infinite in the float32 pose's
    dtype, where the layers are computed: both paths refuse it."""
    pose, boxes, height, cost, valid, label = clutter(6, n=8, k=16)
    boxes, height = boxes.double(), height.double()
    valid[2, 1] = True
    boxes[2, 1] = torch.tensor([-1e300, -0.1, 1e300, 0.1], dtype=torch.float64)
    with native.use(flag), pytest.raises(ValueError, match="valid obstacles need finite boxes"):
        sample_map_layers(pose, boxes, height, cost, valid, label)


@needs_numba
def test_rows_all_but_parallel_to_a_box_side():
    """A yaw so small that 1 / (r·sin) overflows: the row counts as parallel on both paths (it
    once gave NaN intervals), and a candidate on the box's edge collides, as in the dense test."""
    m, resolution = 13, 0.02
    along = torch.arange(m, dtype=torch.float32) * resolution - (m - 1) // 2 * resolution
    pose = torch.tensor([[0.0, 0.0, 2e-38]])
    raibert = torch.zeros(1, 4, 2)
    boxes = torch.tensor([[[float(along[3]), -0.3, float(along[3]) + 0.1, 0.3]]])
    valid = torch.ones(1, 1, dtype=torch.bool)
    kw = dict(foot_radius=0.0, margin=0.0)
    dense = search_footholds(raibert, pose, boxes, valid, method="dense", **kw)
    for flag in (False, True):
        with native.use(flag):
            culled = search_footholds(raibert, pose, boxes, valid, method="culled", **kw)
        for a, b in zip(culled, dense):
            assert torch.equal(a, b)
    assert float(dense.target[0, 0, 0]) < float(boxes[0, 0, 0])  # stepped back off the box's edge
