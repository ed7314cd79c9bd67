"""Offscreen videos of evaluation trials: MuJoCo's OpenGL renderer, frames written with imageio.

A frame shows the env's own model (obstacle geoms coloured green → red by fragility, as
:func:`semloco.envs.sim.fragility_rgba` paints them), the rest of the track's layout beyond the
streamed obstacle slots drawn in the same colours, the track edges and finish line, the planned
footholds (blue discs where a collision-free candidate existed, magenta where none did) and a red
halo on every foot touching an obstacle.

OpenGL context: the backend named by ``MUJOCO_GL`` (``egl``, ``osmesa`` or ``glfw``) when set,
otherwise EGL if its library is present, otherwise OSMesa. The context is created here (not by
``mujoco.Renderer``, which fixes its backend when ``mujoco`` is first imported), so rendering
works headless whatever was imported before. :func:`rendering_unavailable` says why it cannot.

Example::

    env = make_eval_env(policy, Protocol(), density=25.0, num_envs=1)
    video = TrialVideo(env, "trial.mp4", title="blind-walk")
    run_trials(env, policy.module, Protocol(), [0], on_step=video)
    video.close()
"""

from __future__ import annotations

import copy
import ctypes.util
import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from semloco import keys, robot
from semloco.benchmark.metrics import TrialRecords
from semloco.benchmark.policies import EvalPolicy
from semloco.benchmark.protocol import Protocol, density_key, make_eval_env
from semloco.benchmark.runner import run_trials
from semloco.envs.catalogue import class_table
from semloco.envs.layout import sample_track_layout
from semloco.envs.sim import STATE_SPEC, fragility_rgba

SAFE_RGBA = (0.15, 0.45, 1.0, 0.9)
UNSAFE_RGBA = (0.9, 0.1, 0.9, 0.9)
TOUCH_RGBA = (1.0, 0.0, 0.0, 0.45)
EDGE_RGBA = (0.2, 0.2, 0.2, 1.0)


class RenderingUnavailable(RuntimeError):
    """No OpenGL backend could create an offscreen context."""


def _backends() -> list[str]:
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested in ("egl", "osmesa", "glfw"):
        return [requested]
    found = [name for name, lib in (("egl", "EGL"), ("osmesa", "OSMesa")) if ctypes.util.find_library(lib)]
    return found


def _gl_context(width: int, height: int):
    """A current offscreen GL context of at least ``width × height``."""
    errors = []
    for name in _backends():
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            elif name == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                from mujoco.glfw import GLContext
            ctx = GLContext(width, height)
            ctx.make_current()
            return ctx
        except Exception as e:  # the next backend may work; all reasons are reported together
            errors.append(f"{name}: {type(e).__name__}: {e}")
    raise RenderingUnavailable(
        "no OpenGL backend for offscreen rendering ("
        + ("; ".join(errors) if errors else "neither libEGL nor libOSMesa found")
        + "); install EGL (libegl1) or OSMesa (libosmesa6), or set MUJOCO_GL")


def rendering_unavailable() -> str | None:
    """Why offscreen rendering cannot work here, or None when it can (creates a 16×16 context)."""
    try:
        _gl_context(16, 16).free()
    except RenderingUnavailable as e:
        return str(e)
    return None


@dataclass(frozen=True)
class Marker:
    """A visual-only geom added to the scene (world frame, MuJoCo geom sizes)."""

    type: int
    pos: tuple[float, float, float]
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]


def foothold_markers(target_world: torch.Tensor, safe: torch.Tensor, radius: float = 0.025) -> list[Marker]:
    """Discs at planned footholds ``[4, 2]`` (world, m), coloured by ``safe [4]``."""
    out = []
    for xy, ok in zip(target_world.tolist(), safe.tolist()):
        out.append(Marker(mujoco.mjtGeom.mjGEOM_CYLINDER, (xy[0], xy[1], 0.002), (radius, 0.002, 0.0),
                          SAFE_RGBA if ok else UNSAFE_RGBA))
    return out


def contact_markers(foot_pos: torch.Tensor, touching: torch.Tensor) -> list[Marker]:
    """Red halos around the feet ``[4, 3]`` flagged in ``touching [4]``."""
    return [Marker(mujoco.mjtGeom.mjGEOM_SPHERE, tuple(p), (2 * robot.FOOT_RADIUS,) * 3, TOUCH_RGBA)
            for p, t in zip(foot_pos.tolist(), touching.tolist()) if t]


def track_markers(length: float, width: float) -> list[Marker]:
    """The two track edges and the finish line, as thin boxes on the floor."""
    box = mujoco.mjtGeom.mjGEOM_BOX
    edges = [Marker(box, (0.5 * length, s * 0.5 * width, 0.001), (0.5 * length, 0.006, 0.001), EDGE_RGBA)
             for s in (-1.0, 1.0)]
    return edges + [Marker(box, (length, 0.0, 0.001), (0.012, 0.5 * width, 0.001), EDGE_RGBA)]


def layout_markers(xy: np.ndarray, half: np.ndarray, height: np.ndarray, cost: np.ndarray) -> list[Marker]:
    """Boxes of a layout (``[L, 2]``, ``[L, 2]``, ``[L]``, ``[L]``) in their fragility colours."""
    rgba = fragility_rgba(cost)
    return [Marker(mujoco.mjtGeom.mjGEOM_BOX, (x, y, 0.5 * h), (hx, hy, 0.5 * h), tuple(c))
            for (x, y), (hx, hy), h, c in zip(xy.tolist(), half.tolist(), height.tolist(), rgba.tolist())]


class OffscreenRenderer:
    """Renders an ``MjModel`` state to ``[height, width, 3]`` uint8 frames, extra markers and text."""

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 360, max_markers: int = 1024):
        if width < 16 or height < 16 or width % 2 or height % 2:
            raise ValueError(f"width and height must be even and >= 16, got {width} x {height}")
        self.width, self.height = int(width), int(height)
        self._gl = _gl_context(self.width, self.height)
        sized = copy.deepcopy(model)  # the offscreen buffer size lives in the model's visual options
        sized.vis.global_.offwidth = max(self.width, sized.vis.global_.offwidth)
        sized.vis.global_.offheight = max(self.height, sized.vis.global_.offheight)
        self._context = mujoco.MjrContext(sized, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self.scene = mujoco.MjvScene(model, maxgeom=model.ngeom + max_markers)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0       # 8x cheaper in software GL
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.option = mujoco.MjvOption()
        self.option.geomgroup[3] = 1                                # the Go2's geoms are collision geoms
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance, self.camera.azimuth, self.camera.elevation = 2.4, 35.0, -28.0
        self._perturb = mujoco.MjvPerturb()
        self._data = mujoco.MjData(model)
        self._viewport = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.zeros((self.height, self.width, 3), dtype=np.uint8)

    def render(self, model: mujoco.MjModel, state: np.ndarray, lookat, markers=(), text: tuple[str, str] = ("", "")):
        """Frame of ``state`` (full-physics state vector) seen from the free camera aimed at
        ``lookat`` (world, m), with ``markers`` (:class:`Marker`) and two columns of ``text``."""
        d = self._data
        mujoco.mj_setState(model, d, np.asarray(state, dtype=np.float64), STATE_SPEC)
        mujoco.mj_forward(model, d)
        self.camera.lookat[:] = lookat
        mujoco.mjv_updateScene(model, d, self.option, self._perturb, self.camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self.scene)
        eye = np.eye(3).ravel()
        for mk in markers:
            if self.scene.ngeom >= self.scene.maxgeom:
                break
            mujoco.mjv_initGeom(self.scene.geoms[self.scene.ngeom], mk.type, np.asarray(mk.size, np.float64),
                                np.asarray(mk.pos, np.float64), eye, np.asarray(mk.rgba, np.float32))
            self.scene.ngeom += 1
        self._gl.make_current()
        mujoco.mjr_render(self._viewport, self.scene, self._context)
        if any(text):
            mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT, self._viewport,
                               text[0], text[1], self._context)
        mujoco.mjr_readPixels(self._rgb, None, self._viewport, self._context)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        if self._context is not None:
            self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None


class TrialVideo:
    """Callback for :func:`semloco.benchmark.runner.run_trials` that films env 0 of ``env``.

    Called with each env output (the reset, then every step); renders every
    ``round(50 / fps)``-th policy step and streams it to ``path`` (H.264 mp4 through
    imageio-ffmpeg). :meth:`close` finishes the file.
    """

    def __init__(self, env, path: str | Path, *, fps: int = 25, width: int = 640, height: int = 360,
                 title: str = "", track_length: float | None = None, track_width: float | None = None):
        try:
            import imageio.v2 as imageio
        except ImportError as e:
            raise RuntimeError("video needs imageio and imageio-ffmpeg (pip install 'semloco[video]')") from e
        base = env.base_env
        cfg = base.config
        self.base = base
        self.every = max(1, int(round(1.0 / (robot.POLICY_DT * fps))))
        self.title = title
        self.renderer = OffscreenRenderer(base.models[0], width, height)
        length = cfg.track.length if track_length is None else track_length
        width_m = cfg.track.width if track_width is None else track_width
        self._static = track_markers(length, width_m)
        self._layout = None
        self._layout_key = None
        self._stream_radius = cfg.layout_radius
        self._frames = 0
        self._steps = 0
        self._lookat = None
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = imageio.get_writer(self.path, fps=1.0 / (robot.POLICY_DT * self.every), codec="libx264",
                                          quality=7, macro_block_size=2, ffmpeg_log_level="error")

    def _far_layout(self, robot_xy: np.ndarray) -> list[Marker]:
        """Boxes of env 0's track layout beyond (or near) its streamed slots."""
        cfg = self.base.config
        if cfg.layout != "track" or cfg.obstacle_mode == "none":
            return []
        key = (float(self.base.density[0]), int(self.base.layout_index[0]))
        if key != self._layout_key:
            tc = cfg.track
            lay = sample_track_layout(key[0], key[1], length=tc.length, width=tc.width, layout_seed=tc.layout_seed,
                                      start_clearance=tc.start_clearance, table=class_table(cfg.obstacle_classes),
                                      separate=cfg.separate)
            v = lay.valid[0]
            self._layout = tuple(t[0][v].numpy() for t in (lay.xy, lay.half, lay.height, lay.cost))
            self._layout_key = key
        xy, half, height, cost = self._layout
        far = np.linalg.norm(xy - robot_xy[None], axis=-1) > self._stream_radius - 0.2
        return layout_markers(xy[far], half[far], height[far], cost[far])

    def __call__(self, td: TensorDictBase) -> None:
        step = self._steps
        self._steps += 1
        if step % self.every:
            return
        base_pos = td.get(keys.BASE_POS)[0].numpy().astype(np.float64)
        target = np.array([base_pos[0] + 0.25, 0.5 * base_pos[1], 0.12])
        self._lookat = target if self._lookat is None else 0.8 * self._lookat + 0.2 * target
        markers = list(self._static)
        markers += self._far_layout(base_pos[:2])
        if keys.FOOT_TARGET_WORLD in td.keys():
            safe = td.get(keys.FOOT_TARGET_SAFE)[0] if keys.FOOT_TARGET_SAFE in td.keys() else torch.ones(4, dtype=torch.bool)
            markers += foothold_markers(td.get(keys.FOOT_TARGET_WORLD)[0], safe)
        markers += contact_markers(td.get(keys.FOOT_POS)[0], td.get(keys.FOOT_OBSTACLE_CONTACT)[0])
        t = float(td.get(keys.STEP_COUNT)[0, 0]) * robot.POLICY_DT
        text = (f"{self.title}\ntime\nx", f"\n{t:5.2f} s\n{base_pos[0]:5.2f} m")
        frame = self.renderer.render(self.base.models[0], self.base.sim.state[0], self._lookat, markers, text)
        self._writer.append_data(frame)
        self._frames += 1

    @property
    def frames(self) -> int:
        """Frames written so far."""
        return self._frames

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        self.renderer.close()


# ------------------------------------------------------------------------------ one trial, filmed
def render_video(policy: EvalPolicy, protocol: Protocol, density: float, layout_index: int, path: Path, *,
                 nthread: int | None = None, seed: int = 0, fps: int = 25, width: int = 640,
                 height: int = 360) -> TrialRecords:
    """Render trial ``layout_index`` of ``density`` to ``path`` (mp4); returns its record.

    The trial is run again alone; it is the same trial as in the batched evaluation (a trial
    depends only on its layout and the policy)."""
    env = make_eval_env(policy, protocol, density, 1, nthread, seed)
    try:
        video = TrialVideo(env, path, fps=fps, width=width, height=height,
                           title=f"{policy.name}  rho {density_key(density)}/m^2  layout {layout_index}",
                           track_length=protocol.track_length, track_width=protocol.track_width)
        try:
            rec = run_trials(env, policy.module, protocol, [layout_index], on_step=video)
        finally:
            video.close()
    finally:
        env.close()
    return rec


