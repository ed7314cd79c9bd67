"""Videos: marker helpers, and a few rendered frames written to a tiny mp4 (skipped without GL)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from semloco.benchmark.video import (
    SAFE_RGBA,
    UNSAFE_RGBA,
    contact_markers,
    foothold_markers,
    layout_markers,
    rendering_unavailable,
    track_markers,
)


def test_foothold_markers_are_coloured_by_safety():
    targets = torch.tensor([[0.3, 0.1], [0.3, -0.1], [-0.2, 0.1], [-0.2, -0.1]])
    m = foothold_markers(targets, torch.tensor([True, False, True, True]))
    assert [mk.rgba for mk in m] == [SAFE_RGBA, UNSAFE_RGBA, SAFE_RGBA, SAFE_RGBA]
    positions = np.array([mk.pos[:2] for mk in m], dtype=float)
    np.testing.assert_allclose(positions, targets.numpy(), atol=1e-6)
    assert all(mk.type == mujoco.mjtGeom.mjGEOM_CYLINDER for mk in m)


def test_contact_track_and_layout_markers():
    feet = torch.tensor([[0.1, 0.0, 0.02], [0.2, 0.0, 0.02], [0.3, 0.0, 0.02], [0.4, 0.0, 0.02]])
    halos = contact_markers(feet, torch.tensor([False, True, False, True]))
    assert [h.pos[0] for h in halos] == pytest.approx([0.2, 0.4])
    edges = track_markers(10.0, 2.0)
    assert sorted(round(e.pos[1], 6) for e in edges) == [-1.0, 0.0, 1.0]
    assert max(e.pos[0] for e in edges) == 10.0                     # the finish line
    boxes = layout_markers(np.array([[1.0, 0.2]]), np.array([[0.05, 0.02]]), np.array([0.04]), np.array([1.0]))
    assert boxes[0].pos == pytest.approx((1.0, 0.2, 0.02)) and boxes[0].size == pytest.approx((0.05, 0.02, 0.02))
    assert boxes[0].rgba[0] > 0.8 and boxes[0].rgba[1] < 0.2     # fragility 1 is red


@pytest.fixture(scope="module")
def gl():
    reason = rendering_unavailable()
    if reason is not None:
        pytest.skip(f"no offscreen OpenGL here: {reason}")
    pytest.importorskip("imageio")
    pytest.importorskip("imageio_ffmpeg")


def test_render_a_few_frames_to_a_tiny_mp4(gl, tmp_path):
    import imageio.v2 as imageio

    from semloco.benchmark.policies import load_policy
    from semloco.benchmark.protocol import Protocol
    from semloco.benchmark.video import render_video

    path = tmp_path / "trial.mp4"
    protocol = Protocol(densities=(25.0,), trials=1, time_limit_s=0.2)   # 10 policy steps
    rec = render_video(load_policy("stand"), protocol, 25.0, 0, path, nthread=1, width=96, height=64)
    assert rec.outcome.tolist() == [4]                                    # timeout
    reader = imageio.get_reader(path)
    frames = [f for f in reader]
    assert reader.get_meta_data()["fps"] == pytest.approx(25.0)
    assert len(frames) == 6 and frames[0].shape == (64, 96, 3)            # the reset, then every 2nd step
    assert frames[-1].std() > 5                                           # not a blank image


def test_renderer_draws_markers(gl):
    from semloco.benchmark.protocol import Protocol
    from semloco.benchmark.video import Marker, OffscreenRenderer
    from semloco.envs import Go2Env

    env = Go2Env(Protocol().env_config(10.0, 1, nthread=1))
    env.reset()
    r = OffscreenRenderer(env.models[0], 64, 48)
    try:
        state = env.sim.state[0]
        plain = r.render(env.models[0], state, (0.0, 0.0, 0.1))
        marked = r.render(env.models[0], state, (0.0, 0.0, 0.1),
                          [Marker(mujoco.mjtGeom.mjGEOM_SPHERE, (0.0, 0.0, 0.1), (0.3, 0.3, 0.3), (1.0, 0, 0, 1))])
    finally:
        r.close()
        env.close()
    changed = (marked != plain).any(-1)
    red = (marked[..., 0].astype(int) - marked[..., 1]) > 60
    assert changed.mean() > 0.03 and red[changed].mean() > 0.5   # the sphere shows, in red
    with pytest.raises(ValueError, match="even"):
        OffscreenRenderer(env.models[0], 63, 48)
