"""Map modality comparison: what a noisy elevation map and a fused semantic map show of clutter.

    python analysis/maps.py --seed 0 --out out/maps          # writes maps.png and maps.json

One seeded scene (catalogue clutter at ~15 obstacles/m² around the robot) is drawn side by side
as a top view of the obstacles, the true elevation map, the noisy (ToF-like) elevation map and the
fused semantic cost map, all in the heading frame. The robot creeps forward at 0.4 m/s while
``--frames`` perception frames at 10 Hz are fused (segmenter accuracy ``--accuracy``).

Then, over ``--scenes`` scenes of the same kind, every map cell covered by an object is counted
as *standing out* of a channel when its value exceeds the bare-floor cells' mean + 3 sd in that
channel (the noise the channel shows on empty floor). Printed per object class: the fraction of its
cells that stand out in the elevation map and in the semantic map, and how often fusion names the
class right.
"""

from __future__ import annotations

import argparse
import json
import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from semloco import keys  # noqa: E402
from semloco.cli import Parser, check_float, check_int, input_errors, writable_dir  # noqa: E402
from semloco.envs.catalogue import CATALOGUE, SEMANTIC_CLASSES, semantic_class_costs  # noqa: E402
from semloco.geometry import MAP_X_RANGE, MAP_Y_RANGE, heading_to_world, world_to_heading  # noqa: E402
from semloco.perception import (  # noqa: E402
    DEFAULT_GRID,
    SemanticFusion,
    SensorConfig,
    SimulatedSegmenter,
    noisy_elevation,
    random_obstacles,
    sample_map_layers,
)

POLICY_DT = 0.02


def simulate(args) -> dict:
    """Run the perception pipeline on ``args.scenes`` seeded scenes; scene 0 is the figure's."""
    g = torch.Generator().manual_seed(args.seed)
    n = args.scenes
    slots = math.ceil(args.density * math.pi * args.radius**2)
    obs = random_obstacles(n, slots, density=args.density, radius=args.radius, generator=g)
    yaw = (2 * torch.rand(n, generator=g) - 1) * math.pi
    pose = torch.stack([torch.zeros(n), torch.zeros(n), yaw], -1)
    cfg = SensorConfig(elevation_noise_std=args.noise, elevation_offset_std=args.offset,
                       edge_dropout_prob=args.edge_dropout, update_period=5)
    seg = SimulatedSegmenter.with_accuracy(args.accuracy, len(SEMANTIC_CLASSES))
    fusion = SemanticFusion(n, semantic_class_costs())
    centres = DEFAULT_GRID.cell_centres().reshape(1, -1, 2).expand(n, -1, -1)
    step = torch.stack([args.speed * cfg.update_period * POLICY_DT * torch.cos(yaw),
                        args.speed * cfg.update_period * POLICY_DT * torch.sin(yaw), torch.zeros(n)], -1)
    # Start behind the final pose so that the last frame is taken at the scene's centre.
    pose = pose - (args.frames - 1) * step
    for _ in range(args.frames):
        layers = sample_map_layers(pose, obs[keys.OBSTACLE_AABB], obs[keys.OBSTACLE_HEIGHT],
                                   obs[keys.OBSTACLE_COST], obs[keys.OBSTACLE_VALID], obs[keys.OBSTACLE_LABEL])
        elevation, missing = noisy_elevation(layers.height, cfg, g)
        _, likelihood = seg(layers.label.reshape(n, -1), g)
        probs = fusion.update(heading_to_world(centres, pose), likelihood)
        last_pose = pose
        pose = pose + step
    return {
        "obstacles": obs, "pose": last_pose, "layers": layers, "elevation": elevation, "missing": missing,
        "semantic": fusion.cost_map(last_pose), "fused_label": probs.argmax(-1).view(n, *DEFAULT_GRID.shape),
    }


def stand_out_table(sim) -> tuple[list[dict], dict]:
    label = sim["layers"].label
    floor = label == 0
    rows, thresholds = [], {}
    for name, channel in (("elevation", sim["elevation"]), ("semantic", sim["semantic"])):
        values = channel[floor]
        thresholds[name] = (values.mean() + 3 * values.std()).item()
    for k, cls in enumerate(CATALOGUE, start=1):
        cells = label == k
        count = int(cells.sum())
        if count == 0:
            continue
        rows.append({
            "class": cls.name,
            "height_m": sum(cls.height) / 2,
            "fragility": cls.fragility,
            "cells": count,
            "elevation_stands_out": (sim["elevation"][cells] > thresholds["elevation"]).float().mean().item(),
            "semantic_stands_out": (sim["semantic"][cells] > thresholds["semantic"]).float().mean().item(),
            "fused_class_correct": (sim["fused_label"][cells] == k).float().mean().item(),
        })
    return rows, thresholds


def draw(sim, path: str, args) -> None:
    colours = plt.get_cmap("tab10")
    extent = [MAP_X_RANGE[0], MAP_X_RANGE[1], MAP_Y_RANGE[0], MAP_Y_RANGE[1]]
    fig, axes = plt.subplots(1, 4, figsize=(17, 5.0), constrained_layout=True)
    pose = sim["pose"][:1]
    obs = {k: v[0] for k, v in sim["obstacles"].items()}

    ax = axes[0]
    seen = set()
    for box, valid, lab in zip(obs[keys.OBSTACLE_AABB], obs[keys.OBSTACLE_VALID], obs[keys.OBSTACLE_LABEL]):
        if not valid:
            continue
        x0, y0, x1, y1 = box.tolist()
        corners = torch.tensor([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        local = world_to_heading(corners[None], pose)[0]
        name = SEMANTIC_CLASSES[int(lab)]
        ax.add_patch(Polygon(local.numpy(), closed=True, color=colours(int(lab) - 1), alpha=0.85,
                             label=None if name in seen else name))
        seen.add(name)
    ax.add_patch(Rectangle((extent[0], extent[2]), extent[1] - extent[0], extent[3] - extent[2],
                           fill=False, ls="--", color="k", lw=1))
    ax.plot([0], [0], marker=(3, 0, -90), ms=12, color="k")
    ax.set_xlim(-1.1, 1.1)
    ax.set_ylim(-1.0, 1.0)
    ax.set_aspect("equal")
    ax.set_title("obstacles (heading frame), map window dashed")
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, frameon=False)

    h_max = max(0.05, float(sim["layers"].height[0].max()))
    panels = [
        (sim["layers"].height[0], "true elevation (m)", "viridis", -0.03, h_max),
        (sim["elevation"][0], f"noisy elevation (m), σ = {args.noise * 100:.0f} cm", "viridis", -0.03, h_max),
        (sim["semantic"][0], f"fused semantic cost, {args.frames} frames, {args.accuracy:.0%} segmenter",
         "magma", 0.0, 1.0),
    ]
    for ax, (img, title, cmap, lo, hi) in zip(axes[1:], panels):
        im = ax.imshow(img.T.numpy(), origin="lower", extent=extent, cmap=cmap, vmin=lo, vmax=hi,
                       interpolation="nearest")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x forward (m)")
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=str, default="out/maps", help="output directory")
    p.add_argument("--density", type=float, default=15.0, help="obstacles per m²")
    p.add_argument("--radius", type=float, default=1.3, help="clutter disk radius around the robot (m)")
    p.add_argument("--scenes", type=int, default=64, help="scenes for the per-class statistics")
    p.add_argument("--frames", type=int, default=10, help="fused perception frames (10 Hz)")
    p.add_argument("--accuracy", type=float, default=0.8, help="segmenter accuracy")
    p.add_argument("--noise", type=float, default=0.01, help="elevation noise per cell (m)")
    p.add_argument("--offset", type=float, default=0.005, help="elevation offset per frame (m)")
    p.add_argument("--edge-dropout", type=float, default=0.3, help="probability of losing an edge cell")
    p.add_argument("--speed", type=float, default=0.4, help="forward speed while fusing (m/s)")
    args = p.parse_args(argv)
    with input_errors(p):
        check_float("--density", args.density, minimum=0.0)
        check_float("--radius", args.radius, positive=True)
        check_int("--scenes", args.scenes, 1)
        check_int("--frames", args.frames, 1)
        check_float("--accuracy", args.accuracy, 0.0, 1.0)
        check_float("--noise", args.noise, minimum=0.0)
        check_float("--offset", args.offset, minimum=0.0)
        check_float("--edge-dropout", args.edge_dropout, 0.0, 1.0)
        check_float("--speed", args.speed)
        writable_dir(args.out, "--out")

    sim = simulate(args)
    rows, thresholds = stand_out_table(sim)
    png = os.path.join(args.out, "maps.png")
    draw(sim, png, args)

    print(f"{args.scenes} scenes, seed {args.seed}, {args.density:g} obstacles/m², noise {args.noise} m, "
          f"offset {args.offset} m, edge dropout {args.edge_dropout}, {args.frames} frames at "
          f"{args.accuracy:.0%} accuracy")
    print(f"stand-out thresholds (floor mean + 3 sd): elevation {thresholds['elevation']:.4f} m, "
          f"semantic {thresholds['semantic']:.4f}")
    print(f"{'class':12} {'height m':>9} {'fragility':>9} {'cells':>6} {'elev out':>9} {'sem out':>8} {'fused ok':>9}")
    for r in rows:
        print(f"{r['class']:12} {r['height_m']:9.3f} {r['fragility']:9.2f} {r['cells']:6d} "
              f"{r['elevation_stands_out']:9.1%} {r['semantic_stands_out']:8.1%} {r['fused_class_correct']:9.1%}")
    with open(os.path.join(args.out, "maps.json"), "w") as f:
        json.dump({"args": vars(args), "thresholds": thresholds, "classes": rows}, f, indent=1)
    print(f"wrote {png} and maps.json")


if __name__ == "__main__":
    main()
