"""Export a trained policy for deployment: ``python -m semloco.rl.export --checkpoint PATH --out DIR``.

Writes into ``DIR``:

* ``policy.pt``: TorchScript (``torch.jit.load``), and ``policy.onnx`` (opset 17, dynamic batch):
  the velocity estimator and the actor with the observation normaliser inside. Inputs are the
  env-side observation parts, each ``[B, ...]`` float32:

  ============== =============== ===========================================================
  input          shape           content (see ``policy.json`` for scales and order)
  ============== =============== ===========================================================
  obs_command    [B, 3]          (v_x, v_y, ω_z) heading frame × ``command_scale``
  obs_behaviour  [B, 13]         B_t (``behaviour.fields``)
  obs_proprio    [B, 54]         ω·s_ω, g, q − q₀, q̇·s_q̇, a_{t-1}, a_{t-2} (no v̂)
  obs_maps       [B, 2, 30, 24]  elevation (clipped, scaled), semantic cost; heading frame
  obs_footholds  [B, 12]         only for an actor trained with them: each foot's planned target
                                 minus the foot (heading frame) × ``foothold_scale``, safe flags
  ============== =============== ===========================================================

  Output ``action [B, 12]``: the mean action; PD target = default pose + action_scale · action.
* ``policy.json``: what a robot-side program needs to build the inputs and use the output: the
  observation layout (:func:`semloco.rl.observation.layout_description`), the observation scales,
  the map grid, the gait, joint order, default pose, action scale, PD gains and the policy dt.

Example::

    python -m semloco.rl.export --checkpoint runs/cpu/rigid.pt --out runs/cpu/export
"""

from __future__ import annotations

import argparse
import copy
import json
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import torch
from torch import nn

from semloco import robot
from semloco.benchmark.policies import load_actor
from semloco.cli import Parser, input_errors, writable_dir
from semloco.geometry import MAP_RESOLUTION, MAP_SHAPE, MAP_X_RANGE, MAP_Y_RANGE
from semloco.planning.gait import BEHAVIOUR_FIELDS
from semloco.rl import observation as ob
from semloco.rl.networks import _PROPRIO_IN_VECTOR, Actor, LinearMapEncoder

FORMAT_NAME = "semloco-policy"
FORMAT_VERSION = 1
INPUT_NAMES = ("obs_command", "obs_behaviour", "obs_proprio", "obs_maps")
"""The paper's inputs; :func:`input_names` gives an actor's."""
OUTPUT_NAMES = ("action",)
ONNX_OPSET = 17

PROPRIO_ENV_PARTS = (
    ("ang_vel", 3, "base angular velocity, body frame (rad/s) × ang_vel_scale"),
    ("projected_gravity", 3, "gravity direction in the body frame (unit vector)"),
    ("joint_pos", 12, "joint angles − default_joint_pos (rad)"),
    ("joint_vel", 12, "joint velocities (rad/s) × joint_vel_scale"),
    ("last_action", 12, "action a_{t-1} (the previous output)"),
    ("second_last_action", 12, "action a_{t-2}"),
)
"""``obs_proprio`` in order: O_t's proprioception without the estimated velocity v̂."""


def input_names(actor: Actor) -> tuple[str, ...]:
    """The exported inputs of ``actor``: :data:`INPUT_NAMES` (+ ``obs_footholds`` when it reads them)."""
    return INPUT_NAMES + ((ob.OBS_FOOTHOLDS,) if ob.OBS_FOOTHOLDS in actor.in_keys else ())


class DeployablePolicy(nn.Module):
    """Observation parts → mean action, the actor's normaliser baked in as constants.

    ``forward(obs_command [B,3], obs_behaviour [B,13], obs_proprio [B,54], obs_maps [B,2,30,24])
    -> action [B,12]``; the same numbers as :class:`semloco.rl.networks.Actor`'s mean.
    """

    def __init__(self, actor: Actor):
        super().__init__()
        norm = actor.normalizer
        mean = norm.mean.detach().clone().float()
        denom = (norm.var.detach().sqrt() + norm.eps).float()
        self.register_buffer("vector_mean", mean)
        self.register_buffer("vector_denominator", denom)
        self.register_buffer("proprio_mean", mean[_PROPRIO_IN_VECTOR].clone())
        self.register_buffer("proprio_denominator", denom[_PROPRIO_IN_VECTOR].clone())
        self.clip = float(norm.clip)
        self.estimator = copy.deepcopy(actor.estimator)
        # a LinearMapEncoder has no convolutions: its head reads the flattened maps
        linear = isinstance(actor.encoder, LinearMapEncoder)
        self.conv = nn.Flatten() if linear else copy.deepcopy(actor.encoder.conv)
        self.head = copy.deepcopy(actor.encoder.head)
        self.mlp = copy.deepcopy(actor.mlp)
        self.eval()

    def forward(self, obs_command: torch.Tensor, obs_behaviour: torch.Tensor, obs_proprio: torch.Tensor,
                obs_maps: torch.Tensor, obs_footholds: Optional[torch.Tensor] = None) -> torch.Tensor:
        proprio = ((obs_proprio - self.proprio_mean) / self.proprio_denominator).clamp(-self.clip, self.clip)
        v_hat = self.estimator(proprio)
        vector = torch.cat([obs_command, obs_behaviour, v_hat, obs_proprio], -1)
        if obs_footholds is not None:
            vector = torch.cat([vector, obs_footholds], -1)
        vector = ((vector - self.vector_mean) / self.vector_denominator).clamp(-self.clip, self.clip)
        features = self.head(self.conv(obs_maps))
        return self.mlp(torch.cat([vector, features], -1))


def example_inputs(batch: int = 1, generator: torch.Generator | None = None,
                   footholds: bool = False) -> tuple[torch.Tensor, ...]:
    """Random observation parts of the exported policy's input shapes (with ``obs_footholds``)."""
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    parts = (torch.randn(batch, 3, generator=g), torch.randn(batch, 13, generator=g),
             torch.randn(batch, ob.PROPRIO_ENV_DIM, generator=g), torch.rand(batch, 2, *MAP_SHAPE, generator=g))
    return parts + ((torch.randn(batch, ob.FOOTHOLD_DIM, generator=g),) if footholds else ())


def deployment_metadata(task, checkpoint: dict, source: str) -> dict:
    """The JSON beside the exported files (see the module docstring)."""
    obs = task.observation
    scales = {k: v for k, v in asdict(obs).items() if not k.endswith("_noise") and k != "noise"}
    return {
        "format": FORMAT_NAME, "version": FORMAT_VERSION,
        "checkpoint": source, "preset": checkpoint.get("preset"), "ablation": checkpoint.get("ablation"),
        "stage": int(checkpoint.get("stage", 0)), "seed": checkpoint.get("seed"),
        "files": {"torchscript": "policy.pt", "onnx": "policy.onnx"},
        "inputs": [
            {"name": "obs_command", "shape": [-1, 3],
             "content": "velocity command (v_x m/s, v_y m/s, omega_z rad/s), heading frame, times command_scale"},
            {"name": "obs_behaviour", "shape": [-1, len(BEHAVIOUR_FIELDS)], "fields": list(BEHAVIOUR_FIELDS),
             "content": "behaviour vector B_t (foot clocks sin(2 pi psi): positive in stance)"},
            {"name": "obs_proprio", "shape": [-1, ob.PROPRIO_ENV_DIM],
             "parts": [{"name": n, "size": s, "content": c} for n, s, c in PROPRIO_ENV_PARTS]},
            {"name": "obs_maps", "shape": [-1, 2, *MAP_SHAPE],
             "content": "channel 0: elevation above the floor (m) clipped to [0, elevation_clip] times "
                        "elevation_scale; channel 1: semantic cost in [0, 1]; zeros when blind"},
        ] + ([{"name": ob.OBS_FOOTHOLDS, "shape": [-1, ob.FOOTHOLD_DIM],
               "parts": [{"name": n, "size": s} for n, s in ob.FOOTHOLD_PARTS],
               "content": "per foot (FL, FR, RL, RR): planned target minus foot position, heading frame "
                          "(x, y) times foothold_scale; then the four safe flags (0/1)"}]
             if obs.footholds else []),
        "outputs": [{"name": "action", "shape": [-1, robot.NUM_JOINTS],
                     "content": "mean action; joint target = default_joint_pos + action_scale * action, "
                                "after clipping the action to [-clip_actions, clip_actions]"}],
        "observation": {"layout": ob.layout_description(), "scales": scales,
                        "velocity_estimate": "computed inside the exported policy from obs_proprio"},
        "maps": {"shape": list(MAP_SHAPE), "resolution": MAP_RESOLUTION, "x_range": list(MAP_X_RANGE),
                 "y_range": list(MAP_Y_RANGE), "frame": "heading (base yaw only), origin at the base",
                 "cell_centre": "x = x_min + resolution (i + 0.5), y = y_min + resolution (j + 0.5)",
                 "source": task.map_source, "modality": task.map_modality},
        "gait": asdict(task.gait.behaviour),
        "robot": {
            "joint_names": list(robot.JOINT_NAMES), "foot_order": list(robot.LEGS),
            "default_joint_pos": list(robot.DEFAULT_JOINT_POS), "action_scale": robot.ACTION_SCALE,
            "clip_actions": task.env.clip_actions, "kp": robot.KP, "kd": robot.KD,
            "policy_dt": robot.POLICY_DT, "physics_dt": robot.PHYSICS_DT, "decimation": robot.DECIMATION,
            "joint_ranges": [list(r) for r in robot.JOINT_RANGES], "torque_limits": list(robot.TORQUE_LIMITS),
        },
    }


def export_policy(checkpoint: str | Path, out: str | Path) -> dict[str, Path]:
    """Write ``policy.pt``, ``policy.onnx`` and ``policy.json`` for ``checkpoint`` into ``out``.

    Raises ``ValueError`` naming ``--checkpoint`` or ``--out`` before writing anything when the
    checkpoint is not one of ours or ``out`` cannot be written."""
    actor, task, ck = load_actor(checkpoint, "--checkpoint")
    out = writable_dir(out, "--out")
    model = DeployablePolicy(actor)
    names = input_names(actor)
    paths = {"torchscript": out / "policy.pt", "onnx": out / "policy.onnx", "json": out / "policy.json"}
    batch_axis = {name: {0: "batch"} for name in names + OUTPUT_NAMES}
    with warnings.catch_warnings():
        # TorchScript and the TorchScript-based ONNX exporter are deprecated in favour of
        # torch.export, but they are what robot-side runtimes load, and the latter needs no onnxscript.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(model).save(str(paths["torchscript"]))
        torch.onnx.export(model, example_inputs(2, footholds=len(names) > len(INPUT_NAMES)), str(paths["onnx"]),
                          input_names=list(names),
                          output_names=list(OUTPUT_NAMES), dynamic_axes=batch_axis, opset_version=ONNX_OPSET,
                          dynamo=False)
    paths["json"].write_text(json.dumps(deployment_metadata(task, ck, str(checkpoint)), indent=1))
    return paths


def main(argv=None) -> dict[str, Path]:
    p = Parser(prog="python -m semloco.rl.export", description=__doc__,
               formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="training checkpoint (*.pt)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    a = p.parse_args(argv)
    with input_errors(p):
        load_actor(a.checkpoint, "--checkpoint")
        writable_dir(a.out, "--out")
    paths = export_policy(a.checkpoint, a.out)
    for kind, path in paths.items():
        print(f"{kind:>11}: {path}")
    return paths


if __name__ == "__main__":
    main()
