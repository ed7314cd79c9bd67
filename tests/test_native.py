"""The optional compiled kernels (semloco.native) give the PyTorch code's numbers bit for bit."""

import math
import os
import subprocess
import sys

import pytest
import torch

import semloco.native as native
from semloco.perception import DEFAULT_GRID, sample_map_layers
from semloco.planning import SwingCheck, search_footholds, search_footholds_on_map
from semloco.planning.footholds import _culled_box_collisions

needs_numba = pytest.mark.skipif(not native.available(), reason="numba is not installed (pip install '.[native]')")


def clutter(seed: int, n: int = 64, k: int = 30, dtype=torch.float32):
    """Random scenes with the cases where the two paths could part: yaw exactly 0 and π/2 (rows
    parallel to a box side), box edges on cell edges and cell centres, equal tops, equal costs,
    zero-height and negative-cost boxes, boxes outside the grid, invalid slots holding anything."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    yaw = (torch.rand(n, 1, generator=g) * 2 - 1) * math.pi
    yaw[: n // 4] = 0.0
    yaw[n // 4: n // 2] = math.pi / 2
    pose = torch.cat([xy, yaw], 1)
    pose[: n // 8, :2] = 0.0
    lo = torch.rand(n, k, 2, generator=g) * 4 - 2
    size = torch.rand(n, k, 2, generator=g) * 0.4
    boxes = torch.cat([lo, lo + size], -1)
    boxes[:, :4] = torch.round(boxes[:, :4] / 0.05) * 0.05          # on cell edges (0.05 m cells)
    boxes[:, 4:8] = torch.round(boxes[:, 4:8] / 0.05) * 0.05 + 0.025  # through cell centres
    height = torch.rand(n, k, generator=g) * 0.2
    height[:, ::4] = 0.1
    height[:, 1::9] = 0.0
    cost = torch.rand(n, k, generator=g)
    cost[:, ::3] = 0.5
    cost[:, 2::11] = -0.2
    valid = torch.rand(n, k, generator=g) < 0.75
    boxes[~valid] = torch.nan                                         # unused slots may hold anything
    label = torch.randint(0, 7, (n, k), generator=g)
    return pose.to(dtype), boxes.to(dtype), height.to(dtype), cost.to(dtype), valid, label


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
    for grid in (DEFAULT_GRID, DEFAULT_GRID.subdivided(2)):
        reference, compiled = both_paths(sample_map_layers, pose, boxes, height, cost, valid, label, grid)
        assert (reference.height > 0).sum() > 1000  # the scenes cover cells
        for name in ("height", "cost", "label"):
            a, b = getattr(reference, name), getattr(compiled, name)
            assert a.dtype == b.dtype and a.shape == b.shape
            assert torch.equal(a, b), name
        unlabelled = both_paths(sample_map_layers, pose, boxes, height, cost, valid, None, grid)
        assert unlabelled[0].label is None and unlabelled[1].label is None
        assert torch.equal(unlabelled[0].height, unlabelled[1].height)
        assert torch.equal(unlabelled[0].cost, unlabelled[1].cost)


@needs_numba
def test_map_layers_overlap_rules_by_hand():
    """Three boxes on one cell: the highest top wins; between equal tops the higher cost, then the
    higher label; a lower box with a higher cost loses (both paths, hand-checked values)."""
    pose = torch.tensor([[0.0, 0.0, 0.0]])
    box = [0.10, -0.05, 0.30, 0.05]
    boxes = torch.tensor([[box, box, box, box]])
    height = torch.tensor([[0.05, 0.08, 0.08, 0.08]])
    cost = torch.tensor([[0.9, 0.3, 0.6, 0.6]])
    label = torch.tensor([[1, 2, 5, 4]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    for flag in (False, True):
        with native.use(flag):
            layers = sample_map_layers(pose, boxes, height, cost, valid, label)
        lit = layers.height[0] > 0
        assert int(lit.sum()) == 4 * 2  # x 0.10–0.30 holds 4 cell centres, y ±0.05 two
        assert torch.allclose(layers.height[0][lit], torch.tensor(0.08))
        assert torch.allclose(layers.cost[0][lit], torch.tensor(0.6))
        assert bool((layers.label[0][lit] == 5).all())


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_culled_collisions_bit_identical(dtype):
    g = torch.Generator().manual_seed(3)
    b, k, m, resolution, dilation = 128, 24, 13, 0.02, 0.05
    centre = (torch.rand(b, 4, 2, generator=g) * 2 - 1).to(dtype)
    yaw = (torch.rand(b, 4, generator=g) * 2 - 1) * math.pi
    c, s = torch.cos(yaw).to(dtype), torch.sin(yaw).to(dtype)
    c[:32], s[:32] = 1.0, 0.0   # rows exactly parallel to the boxes' sides
    c[32:64], s[32:64] = 0.0, -1.0
    lo = torch.rand(b, k, 2, generator=g) * 2.2 - 1.1
    boxes = torch.cat([lo, lo + torch.rand(b, k, 2, generator=g) * 0.15], -1)
    boxes[:, :6] = torch.round(boxes[:, :6] / resolution) * resolution - dilation  # grown edges on rows
    boxes = boxes.to(dtype)
    valid = torch.rand(b, k, generator=g) < 0.8
    reference = _culled_box_collisions(centre, c, s, boxes, valid, dilation, m, resolution)
    with native.use(True):
        compiled = native.culled_collisions(centre, c, s, boxes, valid, dilation, m, resolution)
    assert compiled.dtype == torch.bool and compiled.shape == (b, 4, m * m)
    assert 2000 < int(reference.sum()) < reference.numel() // 2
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
def test_applies_only_to_cpu_tensors_without_gradients():
    with native.use(True):
        assert native.applies(torch.zeros(3), torch.ones(2, dtype=torch.bool))
        assert not native.applies(torch.zeros(3, requires_grad=True))
        assert not native.applies(torch.zeros(3, device="meta"))


def test_environment_variable_switches_off():
    code = "import semloco.native as n; print(n.enabled())"
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "SEMLOCO_NATIVE": "0"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@needs_numba
@pytest.mark.parametrize("flag", [False, True])
@pytest.mark.parametrize("bad, match", [
    ("nan_pose", "base_pose holds NaN"), ("nan_box", "valid obstacles need finite boxes"),
    ("inverted", "valid obstacles need finite boxes"), ("negative_height", "valid obstacles need finite boxes"),
])
def test_bad_values_raise_the_same_error(flag, bad, match):
    pose, boxes, height, cost, valid, label = clutter(5, n=8, k=6)
    valid[3, 2] = True
    if bad == "nan_pose":
        pose[5, 2] = torch.nan
    elif bad == "nan_box":
        boxes[3, 2, 1] = torch.nan
    elif bad == "inverted":
        boxes[3, 2] = torch.tensor([0.3, 0.0, 0.1, 0.2])
    else:
        boxes[3, 2], height[3, 2] = torch.tensor([0.1, 0.0, 0.3, 0.2]), -0.01
    with native.use(flag), pytest.raises(ValueError, match=match):
        sample_map_layers(pose, boxes, height, cost, valid, label)


@needs_numba
@pytest.mark.parametrize("flag", [False, True])
def test_box_beyond_the_dtypes_range_is_refused(flag):
    """A float64 box beyond float32's range is finite as given but infinite in the float32 pose's
    dtype, where the layers are computed: both paths refuse it."""
    pose, boxes, height, cost, valid, label = clutter(6, n=8, k=6)
    boxes, height = boxes.double(), height.double()
    valid[2, 1] = True
    boxes[2, 1] = torch.tensor([-1e300, -0.1, 1e300, 0.1], dtype=torch.float64)
    with native.use(flag), pytest.raises(ValueError, match="valid obstacles need finite boxes"):
        sample_map_layers(pose, boxes, height, cost, valid, label)
