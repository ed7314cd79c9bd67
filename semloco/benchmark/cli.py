"""The paper's benchmark (Table I): ``python -m semloco.benchmark``.

Protocol (:class:`Protocol`; ``docs/evaluation.md`` gives the reasons):

* a straight track 10 m long (world x from the start at 0) and 2 m wide (``|y| ≤ 1``), obstacles
  of the whole catalogue, **movable** rigid bodies (``--obstacle-mode rigid``: immovable static
  boxes, as in the first tables), at 10, 15, 20 and 25 obstacles per m²;
* trial ``i`` of density ρ runs layout ``i`` of ρ (:func:`semloco.envs.layout.sample_track_layout`,
  a function of ``(layout_seed, ρ, i)`` only), from the home pose at the origin with yaw 0 and no
  joint noise, so every policy meets the same scenes and a trial is repeatable on its own;
* the command: 0.4 m/s forward, no lateral velocity, and a yaw rate that holds the track's
  heading, ``ω_z = clip(0.5 · wrap(0 − yaw), ±0.5 rad/s)`` (:class:`HeadingHold`), as an operator
  steering a robot down a corridor would, and a lateral command that holds the centre line,
  ``v_y = clip(−0.5 · y, ±0.2 m/s)``; ``heading_gain = lateral_gain = 0`` gives the pure (0.4, 0, 0);
* a trial ends with **success** when the base reaches x = 10 m, or fails: a fall (roll or pitch
  beyond 1 rad, base below 0.12 m), a trunk contact, the base leaving the track (``|y| > 1 m``),
  or the time limit of 50 s (twice the 25 s the command needs);
* no observation noise and no domain randomisation; the policy's own observation, map and
  planner settings (those of its training stage).

Metrics: :mod:`semloco.benchmark.metrics` (D, S, C, fragility-weighted C, leg and trunk contacts, 95 %
intervals). Trials run batched: ``--num-envs`` envs each run one trial, and an env whose trial
ends takes the next one at once.

Examples::

    python -m semloco.benchmark --policy stand --policy blind-walk --densities 10 25 --trials 20 --out runs/eval
    python -m semloco.benchmark --checkpoint runs/cpu/rigid.pt --trials 500 --out runs/eval_cpu
    python -m semloco.benchmark --policy ours=runs/cpu/rigid.pt --video runs/ours.mp4 --out runs/eval
    python -m semloco.benchmark --merge runs/eval_a runs/eval_b:ours=ours-v2 --out runs/eval_ab   # one table

Writes into ``--out``: ``results.json`` (``{policy: {"10": {"D": m, "S": %, "C": %, ...}}}``),
``results.csv``, ``results.png``, ``trials.csv`` (one row per trial), ``protocol.json``, and with
``--log-trajectories`` one trajectory log per policy and density under ``trajectories/``
(:mod:`semloco.trajlog`). Each finished (policy, density) cell is written to ``cells/`` as it
completes (and the results files refreshed); the same command run again with the same ``--out``
runs only the cells still missing, and refuses a folder evaluated under another protocol.

Every input (flags, protocol, checkpoints, ``--out``, ``--video``) is checked before the first
trial; an input error is one line naming the flag, exit code 2.
"""


from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

from semloco.benchmark.cells import check_cells
from semloco.benchmark.policies import load_policy, unique_names
from semloco.benchmark.protocol import EVAL_MODES, PAPER_DENSITIES, Protocol, density_key
from semloco.benchmark.report import (
    format_table,
    merge_results,
    parse_merge_spec,
    write_results,
)
from semloco.benchmark.runner import Evaluation, evaluate, slug
from semloco.benchmark.video import render_video
from semloco.cli import Parser, check_int, input_errors, writable_dir, writable_file

PROTOCOL_FLAGS = {"densities": "--densities", "trials": "--trials", "forward_speed": "--speed",
                  "time_limit_s": "--time-limit", "heading_gain": "--heading-gain",
                  "lateral_gain": "--lateral-gain", "obstacle_mode": "--obstacle-mode", "layout_seed": "--seed"}
"""Protocol field → the flag that sets it (errors name the flag)."""


# ------------------------------------------------------------------------------ CLI
def main(argv=None) -> Evaluation | None:
    p = Parser(prog="python -m semloco.benchmark", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", "--checkpoint", dest="policies", action="append", default=[], metavar="SPEC",
                   help="stand, blind-walk, planned-walk, a checkpoint path or NAME=PATH (repeat for several)")
    p.add_argument("--densities", type=float, nargs="+", default=list(PAPER_DENSITIES), metavar="RHO")
    p.add_argument("--trials", type=int, default=500, help="trials per density (default 500)")
    p.add_argument("--out", type=Path, default=Path("runs/eval"),
                   help="output folder; rerun with the same one to finish an interrupted evaluation")
    p.add_argument("--num-envs", type=int, default=250, help="envs run at once (default 250)")
    p.add_argument("--nthread", type=int, default=None, help="MuJoCo rollout threads, >= 1 (default: all cores)")
    p.add_argument("--seed", type=int, default=0, help="layout family and env seed (default 0)")
    p.add_argument("--time-limit", type=float, default=Protocol.time_limit_s, help="seconds per trial")
    p.add_argument("--speed", type=float, default=Protocol.forward_speed, help="forward command (m/s)")
    p.add_argument("--heading-gain", type=float, default=Protocol.heading_gain,
                   help="heading-hold gain (1/s); 0 commands no yaw rate")
    p.add_argument("--lateral-gain", type=float, default=Protocol.lateral_gain,
                   help="centre-line hold gain (1/s); 0 commands no lateral velocity")
    p.add_argument("--obstacle-mode", choices=EVAL_MODES, default=Protocol.obstacle_mode,
                   help="movable (default: rigid bodies the robot can push), rigid (static) or virtual")
    p.add_argument("--separate-obstacles", action="store_true", default=None,
                   help="move overlapping boxes apart (the default with movable obstacles; with rigid: "
                        "static boxes on the movable layouts)")
    p.add_argument("--video", type=Path, default=None, metavar="FILE.mp4",
                   help="render one trial per policy (FILE_<policy>.mp4 when several policies)")
    p.add_argument("--video-density", type=float, default=None, help="density of the video (default: the first)")
    p.add_argument("--video-trial", type=int, default=0, help="layout index of the video trial")
    p.add_argument("--log-trajectories", action="store_true", help="write trajectory logs into OUT/trajectories/")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--merge", nargs="+", default=None, metavar="DIR[:OLD=NEW]",
                   help="combine earlier evaluations' folders (same protocol) into --out, renaming "
                        "policies where given; runs nothing")
    a = p.parse_args(argv)
    if a.merge is not None:
        with input_errors(p):
            if a.policies:
                raise ValueError("--merge: combines finished evaluations; give no --policy with it")
            specs = [parse_merge_spec(spec) for spec in a.merge]
            writable_dir(a.out, "--out")
            summaries = merge_results([d for d, _ in specs], a.out, [r for _, r in specs])
        densities = tuple(json.loads((a.out / "protocol.json").read_text())["densities"])
        print(format_table(summaries, densities))
        print(f"\nmerged into {a.out}/")
        return None
    with input_errors(p):
        protocol, policies, done = _check_inputs(a)
    if done:
        print(f"{a.out}: {len(done)} finished cell(s) found, running the rest", file=sys.stderr)
    result = evaluate(policies, protocol, num_envs=a.num_envs, nthread=a.nthread, seed=a.seed,
                      progress=not a.no_progress,
                      trajectory_dir=a.out / "trajectories" if a.log_trajectories else None,
                      out=a.out, on_cell=lambda partial: write_results(partial, a.out, plot=False))
    paths = write_results(result, a.out)
    print()
    print(format_table(result.summaries, protocol.densities))
    print(f"\nresults in {a.out}/ ({', '.join(sorted(p_.name for p_ in paths.values()))})")
    if a.video is not None:
        density = protocol.densities[0] if a.video_density is None else a.video_density
        for policy in policies:
            path = a.video if len(policies) == 1 else a.video.with_name(f"{a.video.stem}_{slug(policy.name)}.mp4")
            render_video(policy, protocol, density, a.video_trial, path, nthread=a.nthread, seed=a.seed)
            print(f"video: {path}")
    return result


def _check_inputs(a):
    """``(protocol, policies, finished cells)``, every flag checked before any trial runs."""
    if not a.policies:
        raise ValueError("--policy: give at least one (stand, blind-walk, or a checkpoint path)")
    check_int("--num-envs", a.num_envs, 1)
    if a.nthread is not None:
        check_int("--nthread", a.nthread, 1)
    try:
        protocol = Protocol(densities=tuple(a.densities), trials=a.trials, forward_speed=a.speed,
                            time_limit_s=a.time_limit, obstacle_mode=a.obstacle_mode, layout_seed=a.seed,
                            heading_gain=a.heading_gain, lateral_gain=a.lateral_gain,
                            separate_obstacles=a.separate_obstacles)
    except ValueError as e:
        field, _, rest = str(e).partition(":")
        raise ValueError(f"{PROTOCOL_FLAGS.get(field, field)}:{rest}") from None
    if a.video is not None:
        writable_file(a.video, "--video", (".mp4",))
        if importlib.util.find_spec("imageio") is None:
            raise ValueError("--video: needs imageio and imageio-ffmpeg; pip install 'semloco[video]'")
        if a.video_density is not None and density_key(a.video_density) not in {density_key(d) for d in protocol.densities}:
            raise ValueError(f"--video-density: {a.video_density:g} is not one of --densities")
        check_int("--video-trial", a.video_trial, 0)
    writable_dir(a.out, "--out")
    if a.log_trajectories:
        writable_dir(a.out / "trajectories", "--log-trajectories")
    policies = [load_policy(s) for s in a.policies]
    unique_names(policies)
    return protocol, policies, check_cells(a.out, protocol, policies, a.seed)


if __name__ == "__main__":
    main(sys.argv[1:])

