"""Bad input never costs a run (issue 16): every numbered case, through the public entry points.

CLIs are called as ``main([...])``: an input error exits with code 2 and one line on stderr that
names the flag or field; the work must not have started. APIs raise ``ValueError`` naming the
argument. Then the two long jobs keep what they computed: an evaluation continues cell by cell,
and training saves on SIGINT and resumes without duplicate rows.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import shutil
import signal
from pathlib import Path

import pytest
import torch

from _analysis import load_script
from semloco.benchmark import cli as bench_cli
from semloco.benchmark import runner
from semloco.benchmark.protocol import HeadingHold, Protocol
from semloco.envs import EnvConfig
from semloco.planning import box_collisions, predict_base_pose, raibert_footholds, search_footholds
from semloco.planning.footholds import search_footholds_on_map
from semloco.rl import curves, export
from semloco.rl import train as train_mod
from semloco.rl.config import apply_overrides, preset
from semloco.rl.ppo import PPOTrainer
from semloco.rl.train import Interrupted, build_config, load_checkpoint, train

ROOT = Path(__file__).resolve().parents[1]
TINY = ["num_envs=8", "nthread=1", "ppo.steps_per_env=4", "ppo.epochs=1", "ppo.minibatches=2", "checkpoint_every=2",
        "stages.0.max_env_steps=128", "stages.1.max_env_steps=64", "probe_seconds=0"]
"""Stage 0: 4 iterations of 32 steps, stage 1: 2; no end-of-stage probe."""
EVAL = ["--trials", "2", "--time-limit", "0.3", "--num-envs", "2", "--nthread", "1", "--no-progress"]


def _fails(main, argv, capsys, *needles) -> str:
    """Run ``main(argv)``; assert exit code 2 and one stderr line containing every needle."""
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2, err
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, f"{needle!r} not in {err!r}"
    return err


def _forbid(monkeypatch, module, name):
    """Make ``module.name`` fail the test if the work starts."""
    def started(*args, **kwargs):
        raise AssertionError(f"{name} started despite bad input")
    monkeypatch.setattr(module, name, started)


def _rows(path: Path) -> list[tuple[str, int]]:
    return [(r["stage"], int(r["iteration"])) for r in csv.DictReader(open(path, newline=""))]


@pytest.fixture(scope="module")
def run1(tmp_path_factory) -> Path:
    """A real checkpoint after one training iteration (``latest.pt``) and its run folder."""
    out = tmp_path_factory.mktemp("run1")
    train(build_config("smoke", TINY, None, 0), out, overrides=TINY, progress=False, max_iterations=1,
          loggers=())
    return out / "latest.pt"


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory, run1) -> dict[str, Path]:
    """Files that are not checkpoints, or not the right kind."""
    d = tmp_path_factory.mktemp("bad_files")
    files = {"text": d / "notes.pt", "truncated": d / "truncated.pt", "foreign": d / "foreign.pt",
             "tensor": d / "tensor.pt", "slim": d / "slim.pt"}
    files["text"].write_text("not a checkpoint\n")
    data = run1.read_bytes()
    files["truncated"].write_bytes(data[: len(data) // 2])
    torch.save({"weights": torch.zeros(3)}, files["foreign"])
    torch.save(torch.zeros(3), files["tensor"])
    train_mod.slim_checkpoint(run1, files["slim"])
    return files


# ------------------------------------------------------------------------------ 1. bad --out
@pytest.mark.parametrize("kind", ["file", "under-a-file"])
def test_1_evaluation_with_an_unwritable_out_stops_before_the_first_trial(tmp_path, monkeypatch, capsys, kind):
    (tmp_path / "taken").write_text("x")
    out = tmp_path / "taken" if kind == "file" else tmp_path / "taken" / "eval"
    _forbid(monkeypatch, runner, "run_trials")
    _forbid(monkeypatch, bench_cli, "evaluate")
    _fails(bench_cli.main, ["--policy", "stand", "--densities", "10", "--out", str(out)] + EVAL, capsys, "--out")


def test_1_reachability_with_an_unwritable_out_stops_before_the_work(tmp_path, monkeypatch, capsys):
    reachability = load_script("reachability")
    (tmp_path / "taken").write_text("x")
    _forbid(monkeypatch, reachability, "sample_states")
    _fails(reachability.main, ["--out", str(tmp_path / "taken"), "--states", "4"], capsys, "--out")
    _fails(reachability.main, ["--densities", "nan", "--out", str(tmp_path)], capsys, "--densities")
    _fails(reachability.main, ["--grid-threshold", "2", "--out", str(tmp_path)], capsys, "--grid-threshold")


def test_1_train_and_export_with_a_bad_out(tmp_path, monkeypatch, capsys, run1):
    (tmp_path / "taken").write_text("x")
    _forbid(monkeypatch, train_mod, "train")
    _fails(train_mod.main, ["--preset", "smoke", "--out", str(tmp_path / "taken")], capsys, "--out", "not a folder")
    _fails(train_mod.main, ["--preset", "smoke", "--out", str(tmp_path / "taken" / "run")], capsys, "--out")
    _fails(train_mod.main, ["--out", str(run1.parent)], capsys, "--out", "already holds a run", "--resume")
    _forbid(monkeypatch, export, "export_policy")
    _fails(export.main, ["--checkpoint", str(run1), "--out", str(tmp_path / "taken")], capsys, "--out")


def test_1_curves_and_analysis_scripts_check_their_paths(tmp_path, capsys):
    _fails(curves.main, [str(tmp_path / "missing")], capsys, "run", "does not exist")
    (tmp_path / "notes.txt").write_text("hello\n")
    _fails(curves.main, [str(tmp_path / "notes.txt")], capsys, "run", "metrics.csv")
    old = ROOT / "docs" / "figures" / "cpu_metrics.csv"
    _fails(curves.main, [str(old), "--out", str(tmp_path / "curves.txt")], capsys, "--out", ".png")
    assert curves.read_metrics(old)["stage"][0] == "virtual"  # files of earlier runs stay readable
    yaw_drift, swing = load_script("yaw_drift"), load_script("swing_tracking")
    _fails(yaw_drift.main, ["--log", str(tmp_path / "notes.txt"), "--out", str(tmp_path)], capsys, "--log")
    _fails(swing.main, ["--log", str(tmp_path / "missing.npz"), "--out", str(tmp_path)], capsys, "--log")
    _fails(swing.main, ["--cycles", "0", "--out", str(tmp_path)], capsys, "--cycles")
    _fails(load_script("maps").main, ["--scenes", "0", "--out", str(tmp_path)], capsys, "--scenes")


# ------------------------------------------------------------------------------ 2. strict overrides
def test_2_a_malformed_override_is_refused_before_training(monkeypatch, capsys, tmp_path):
    _forbid(monkeypatch, train_mod, "train")
    _fails(train_mod.main, ["--preset", "cpu", "--set", "stages.1.command_ranges=((-0.2,0.8", "--out", str(tmp_path)],
           capsys, "stages.1.command_ranges", "tuple[tuple[float, float], ...]")
    for bad, field in [("stages.1.command_ranges=((1,2,3),)", "stages.1.command_ranges"),
                       ("stages.1.command_initial=oops", "stages.1.command_initial"),
                       ("stages.5.max_minutes=1", "stages.5.max_minutes"),
                       ("ppo.learning_rate=fast", "ppo.learning_rate"),
                       ("ppo.learning_rate=nan", "ppo.learning_rate"),
                       ("num_envs=1.5", "num_envs"),
                       ("stages.0.obstacle_classes=phone", "stages.0.obstacle_classes"),
                       ("task.env.episode_length_s=inf", "task.env.episode_length_s"),
                       ("task.planner.source=lidar", "task.planner.source"),
                       ("ppo.learnin_rate=1", "learnin_rate"),
                       ("ppo.critic_coeff=0", "critic_coeff"),
                       ("ppo=3", "ppo")]:
        _fails(train_mod.main, ["--set", bad, "--out", str(tmp_path)], capsys, field)


def test_2_overrides_parse_for_their_fields_type():
    cfg = apply_overrides(preset("cpu"), ["stages.1.command_ranges=((-0.2,0.8),(-0.2,0.2),(-0.5,0.5))",
                                          "stages.1.density.sigma=0.1", "stages.0.max_env_steps=1e6",
                                          "ppo.clip_value=None", "stages.0.obstacle_classes=('cable',)"])
    assert cfg.stages[1].command_ranges == ((-0.2, 0.8), (-0.2, 0.2), (-0.5, 0.5))
    assert cfg.stages[1].density.sigma == 0.1 and cfg.stages[0].max_env_steps == 1_000_000
    assert cfg.ppo.clip_value is None and cfg.stages[0].obstacle_classes == ("cable",)
    with pytest.raises(ValueError, match="'stages.1.command_ranges'"):
        apply_overrides(preset("cpu"), ["stages.1.command_ranges=((-0.2,0.8"])
    with pytest.raises(ValueError, match="'stages.1.command_ranges'.*'a' is not a number"):
        apply_overrides(preset("cpu"), ["stages.1.command_ranges=(('a', 1),)"])
    with pytest.raises(ValueError, match="--ablation"):
        build_config("smoke", [], "deaf", None)


# ------------------------------------------------------------------------------ 3. NaN in the planner
@pytest.mark.parametrize("method", ["dense", "culled", "auto"])
@pytest.mark.parametrize("argument", ["raibert_xy", "base_pose", "boxes"])
def test_3_search_footholds_rejects_nan_inputs(method, argument):
    args = {"raibert_xy": torch.zeros(2, 4, 2), "base_pose": torch.zeros(2, 3),
            "boxes": torch.tensor([[[0.0, 0.0, 0.1, 0.1]]]).repeat(2, 1, 1), "box_valid": torch.ones(2, 1, dtype=torch.bool)}
    args[argument] = args[argument].clone()
    args[argument].view(-1)[1] = math.nan
    with pytest.raises(ValueError, match=argument):
        search_footholds(args["raibert_xy"], args["base_pose"], args["boxes"], args["box_valid"], method=method)


def test_3_the_other_planner_functions_reject_non_finite_inputs():
    nan = math.nan
    valid = torch.ones(1, 1, dtype=torch.bool)
    # an unused (invalid) box slot may hold anything, as in sample_maps
    parked = torch.full((1, 1, 4), nan)
    assert search_footholds(torch.zeros(1, 4, 2), torch.zeros(1, 3), parked, ~valid).safe.all()
    with pytest.raises(ValueError, match="raibert_xy"):
        search_footholds_on_map(torch.full((1, 4, 2), nan), torch.zeros(1, 30, 24), threshold=0.5)
    with pytest.raises(ValueError, match="grid_map"):
        search_footholds_on_map(torch.zeros(1, 4, 2), torch.full((1, 30, 24), nan), threshold=0.5)
    with pytest.raises(ValueError, match="frame_pose"):
        search_footholds_on_map(torch.zeros(1, 4, 2), torch.zeros(1, 30, 24), threshold=0.5,
                                frame_pose=torch.tensor([[nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="frequency"):
        raibert_footholds(torch.zeros(1, 4, 2), torch.zeros(1, 3), nan, 0.75)
    with pytest.raises(ValueError, match="command"):
        raibert_footholds(torch.zeros(1, 4, 2), torch.tensor([[0.4, math.inf, 0.0]]), 2.0, 0.75)
    with pytest.raises(ValueError, match="base_pose"):
        predict_base_pose(torch.tensor([[0.0, 0.0, nan]]), torch.zeros(1, 3), 0.2)
    with pytest.raises(ValueError, match="duration"):
        predict_base_pose(torch.zeros(1, 3), torch.zeros(1, 3), nan)
    with pytest.raises(ValueError, match="points_xy"):
        box_collisions(torch.full((1, 2, 2), nan), torch.zeros(1, 1, 4), valid)
    with pytest.raises(ValueError, match="boxes"):
        box_collisions(torch.zeros(1, 2, 2), torch.full((1, 1, 4), nan), valid)


# ------------------------------------------------------------------------------ 4. --resume and flags
def test_4_resume_refuses_flags_that_change_the_run(tmp_path, monkeypatch, capsys, run1):
    _forbid(monkeypatch, train_mod, "train")
    resume = ["--resume", str(run1)]
    _fails(train_mod.main, resume + ["--set", "ppo.learning_rate=3e-4"], capsys, "ppo.learning_rate", "cannot apply")
    _fails(train_mod.main, resume + ["--set", "stages.0.density.maximum=20"], capsys, "stages.0.density.maximum")
    _fails(train_mod.main, resume + ["--seed", "5"], capsys, "--seed")
    _fails(train_mod.main, resume + ["--preset", "cpu"], capsys, "--preset")
    _fails(train_mod.main, resume + ["--ablation", "blind"], capsys, "--ablation")
    _fails(train_mod.main, resume + ["--workers", "2"], capsys, "workers")
    _fails(train_mod.main, resume + ["--set", "stages.0.max_minutes=soon"], capsys, "stages.0.max_minutes")


def test_4_resume_may_switch_the_critic_thread_but_no_other_ppo_field():
    from dataclasses import replace

    from semloco.rl.config import preset, resume_conflicts

    cfg = preset("cpu")
    assert resume_conflicts(cfg, replace(cfg, ppo=replace(cfg.ppo, critic_beside_actor=False)), 0) == []
    assert resume_conflicts(cfg, replace(cfg, ppo=replace(cfg.ppo, epochs=3)), 0) == ["ppo.epochs"]


def test_4_resume_applies_compatible_flags_and_records_them(tmp_path, run1):
    run = tmp_path / "run"
    shutil.copytree(run1.parent, run)
    train_mod.main(["--resume", str(run / "latest.pt"), "--set", "stages.0.max_env_steps=64",
                    "--set", "stages.1.max_env_steps=32", "--set", "checkpoint_every=5", "--no-progress",
                    "--logger", "none"])
    final = load_checkpoint(run / "rigid.pt")
    assert final["overrides"] == TINY + ["stages.0.max_env_steps=64", "stages.1.max_env_steps=32", "checkpoint_every=5"]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stages"]["virtual"]["env_steps"] == 64 and summary["stages"]["rigid"]["env_steps"] == 32
    assert _rows(run / "metrics.csv") == [("virtual", 1), ("virtual", 2), ("rigid", 1)]


# ------------------------------------------------------------------------------ 5. NaN protocol gains
@pytest.mark.parametrize("flag", ["--lateral-gain", "--heading-gain"])
def test_5_nan_gains_are_refused(flag, tmp_path, monkeypatch, capsys):
    _forbid(monkeypatch, bench_cli, "evaluate")
    _fails(bench_cli.main, ["--policy", "blind-walk", flag, "nan", "--out", str(tmp_path)] + EVAL, capsys, flag, "finite")
    field = flag[2:].replace("-", "_")
    with pytest.raises(ValueError, match=field):
        Protocol(**{field: math.nan})
    with pytest.raises(ValueError, match="gain"):
        HeadingHold(gain=math.nan)


# ------------------------------------------------------------------------------ 6. messages, not tracebacks
@pytest.mark.parametrize("argv, flag", [(["--num-envs", "0"], "--num-envs"), (["--nthread", "0"], "--nthread"),
                                        (["--nthread", "-1"], "--nthread"), (["--trials", "0"], "--trials"),
                                        (["--densities", "-5"], "--densities"), (["--time-limit", "inf"], "--time-limit"),
                                        (["--video", "walk.gif"], "--video"), (["--trials", "many"], "--trials")])
def test_6_benchmark_flags(argv, flag, tmp_path, monkeypatch, capsys):
    _forbid(monkeypatch, bench_cli, "evaluate")
    _fails(bench_cli.main, ["--policy", "stand", "--out", str(tmp_path)] + EVAL + argv, capsys, flag)


@pytest.mark.parametrize("kind, words", [("text", "text file"), ("truncated", "truncated"),
                                         ("foreign", "not a semloco"), ("tensor", "not a semloco"),
                                         ("missing", "does not exist")])
def test_6_files_that_are_not_checkpoints_are_named_by_every_command(kind, words, bad_files, tmp_path, monkeypatch,
                                                                     capsys):
    path = str(bad_files.get(kind, tmp_path / "missing.pt"))
    _forbid(monkeypatch, train_mod, "train")
    _forbid(monkeypatch, bench_cli, "evaluate")
    _forbid(monkeypatch, export, "export_policy")
    _fails(train_mod.main, ["--resume", path], capsys, "--resume", words)
    _fails(train_mod.main, ["--slim", path, str(tmp_path / "slim.pt")], capsys, "--slim", words)
    _fails(bench_cli.main, ["--policy", f"ours={path}", "--out", str(tmp_path)] + EVAL, capsys, "--policy", words)
    _fails(export.main, ["--checkpoint", path, "--out", str(tmp_path / "export")], capsys, "--checkpoint", words)


def test_6_a_slim_copy_cannot_resume(bad_files, capsys):
    _fails(train_mod.main, ["--resume", str(bad_files["slim"])], capsys, "--resume", "slim")


def test_6_training_flag_errors(tmp_path, monkeypatch, capsys):
    _forbid(monkeypatch, train_mod, "train")
    _fails(train_mod.main, ["--ablation", "deaf", "--out", str(tmp_path)], capsys, "--ablation", "blind")
    _fails(train_mod.main, ["--workers", "0", "--out", str(tmp_path)], capsys, "--workers")
    _fails(train_mod.main, ["--workers", "3", "--out", str(tmp_path)], capsys, "workers")  # 64 envs do not split
    _fails(train_mod.main, ["--logger", "csv,neptune", "--out", str(tmp_path)], capsys, "--logger", "neptune")
    _fails(train_mod.main, ["--logger", "csv,csv", "--out", str(tmp_path)], capsys, "--logger")
    if importlib.util.find_spec("wandb") is None:
        _fails(train_mod.main, ["--logger", "wandb", "--out", str(tmp_path)], capsys, "--logger", "semloco[wandb]")


# ------------------------------------------------------------------------------ 7 and 8. resume, signals
def test_7_metrics_have_no_duplicate_iterations_after_a_resume_and_every_logger_gets_them(tmp_path):
    cfg = build_config("smoke", TINY, None, 0)
    run = tmp_path / "run"
    train(cfg, run, overrides=TINY, progress=False, max_iterations=2)
    shutil.copy(run / "latest.pt", tmp_path / "at2.pt")
    train(cfg, run, resume=load_checkpoint(run / "latest.pt"), overrides=TINY, progress=False, max_iterations=3)
    assert len(_rows(run / "metrics.csv")) == 3      # iteration 3 logged past the checkpoint we resume from
    train_mod.main(["--resume", str(tmp_path / "at2.pt"), "--out", str(run), "--no-progress"])
    rows = list(csv.DictReader(open(run / "metrics.csv", newline="")))
    assert _rows(run / "metrics.csv") == [("virtual", i) for i in (1, 2, 3, 4)] + [("rigid", 1), ("rigid", 2)]
    # the same metrics reach TorchRL's CSV logger (once per step) and TensorBoard
    steps = [int(r["env_steps_total"]) for r in rows]
    logged = [ln.split(",") for ln in (run / "csv" / "scalars" / "reward.csv").read_text().split()]
    assert [int(s) for s, _ in logged] == steps
    assert [float(v) for _, v in logged] == pytest.approx([float(r["reward"]) for r in rows], rel=1e-5)
    assert list((run / "tb").glob("events.out.tfevents.*"))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tb")).Reload()
    scalars = {e.step: e.value for e in events.Scalars("reward")}
    assert set(scalars) == set(steps)
    assert [scalars[s] for s in steps] == pytest.approx([float(r["reward"]) for r in rows], rel=1e-5)


def test_8_sigint_saves_the_last_finished_iteration_and_the_run_continues(tmp_path, monkeypatch, capsys):
    run, handler = tmp_path / "run", signal.getsignal(signal.SIGINT)
    original, calls = PPOTrainer.iteration, []

    def iteration(self):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)  # arrives while iteration 3 runs
        return original(self)

    monkeypatch.setattr(PPOTrainer, "iteration", iteration)
    args = ["--preset", "smoke", "--out", str(run), "--no-progress", "--logger", "csv"]
    for item in TINY:
        args += ["--set", item]
    with pytest.raises(SystemExit) as exit_:
        train_mod.main(args)
    assert exit_.value.code == 128 + signal.SIGINT
    assert "--resume" in capsys.readouterr().err
    ck = load_checkpoint(run / "latest.pt")
    assert ck["total_iterations"] == 3 and ck["trainer"]["iterations"] == 3
    assert not list(run.glob("*.tmp")) and _rows(run / "metrics.csv") == [("virtual", i) for i in (1, 2, 3)]
    assert signal.getsignal(signal.SIGINT) == handler  # the handlers are restored
    monkeypatch.undo()
    train_mod.main(["--resume", str(run / "latest.pt"), "--no-progress", "--logger", "csv"])
    assert _rows(run / "metrics.csv") == [("virtual", i) for i in (1, 2, 3, 4)] + [("rigid", 1), ("rigid", 2)]


def test_8_sigterm_asks_the_loop_to_stop_and_a_second_signal_stops_at_once():
    handler = signal.getsignal(signal.SIGTERM)
    with train_mod._StopRequest() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signum == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) == handler
    assert str(Interrupted(signal.SIGTERM, None, 0)).startswith("interrupted by SIGTERM")


# ------------------------------------------------------------------------------ 9. config checks
def test_9_env_config_names_a_string_of_classes_and_an_infinite_episode():
    with pytest.raises(ValueError, match="obstacle_classes: expected a tuple of class names.*'phone'"):
        EnvConfig(obstacle_classes="phone")
    with pytest.raises(ValueError, match="episode_length_s"):
        EnvConfig(episode_length_s=math.inf)


# ------------------------------------------------------------------------------ evaluations keep their cells
def test_an_evaluation_continues_from_its_finished_cells(tmp_path, monkeypatch, capsys):
    out, joint = tmp_path / "eval", tmp_path / "joint"
    common = ["--policy", "stand", "--policy", "blind-walk"] + EVAL
    bench_cli.main(common + ["--densities", "10", "--out", str(out)])          # "killed" after density 10
    assert sorted(p.name for p in (out / "cells").iterdir()) == ["blind-walk_rho10.json", "stand_rho10.json"]
    ran = []
    original = runner.run_trials

    def counted(env, *args, **kwargs):
        ran.append(env.base_env.config.density)
        return original(env, *args, **kwargs)

    monkeypatch.setattr(runner, "run_trials", counted)
    bench_cli.main(common + ["--densities", "10", "25", "--out", str(out)])
    assert ran == [25.0, 25.0]                                                   # only the missing cells
    assert "2 finished cell(s) found" in capsys.readouterr().err
    bench_cli.main(common + ["--densities", "10", "25", "--out", str(joint)])
    for name in ("results.json", "results.csv", "trials.csv"):
        assert (out / name).read_text() == (joint / name).read_text(), name
    # another protocol in the same folder is refused before any trial
    _forbid(monkeypatch, runner, "run_trials")
    _fails(bench_cli.main, common[:4] + ["--trials", "3", "--time-limit", "0.3", "--num-envs", "2", "--nthread", "1",
                                         "--no-progress", "--densities", "10", "--out", str(out)], capsys, "--out", "trials")


def test_the_cells_of_a_builtin_walk_that_changed_run_again(tmp_path, monkeypatch, capsys):
    from semloco.scripted import PlannedWalk

    out = tmp_path / "eval"
    common = ["--policy", "planned-walk", "--densities", "10", "--out", str(out)] + EVAL
    bench_cli.main(common)
    ran = []
    original = runner.run_trials
    monkeypatch.setattr(runner, "run_trials", lambda *a, **k: ran.append(1) or original(*a, **k))
    bench_cli.main(common)
    assert ran == []                                             # the same walk: its cell is reused
    # a new version of the code whose planned walk no longer detours around tall boxes
    init = PlannedWalk.__init__
    monkeypatch.setattr(PlannedWalk, "__init__", lambda self, *a, **k: init(self, *a, **{**k, "detour_height": None}))
    bench_cli.main(common)
    assert ran == [1]                                            # run again, not read from the old cell


def test_results_are_written_after_each_cell_and_merge_refuses_unfinished_folders(tmp_path, monkeypatch, capsys):
    out = tmp_path / "eval"
    original, ran = runner.run_trials, []

    def killed_in_the_second_cell(*args, **kwargs):
        ran.append(1)
        if len(ran) == 2:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(runner, "run_trials", killed_in_the_second_cell)
    with pytest.raises(KeyboardInterrupt):
        bench_cli.main(["--policy", "stand", "--densities", "10", "25", "--out", str(out)] + EVAL)
    assert list(json.loads((out / "results.json").read_text())["stand"]) == ["10"]
    assert [p.name for p in (out / "cells").iterdir()] == ["stand_rho10.json"]
    _fails(bench_cli.main, ["--merge", str(out), str(out), "--out", str(tmp_path / "m")], capsys, "unfinished", "25")


# ------------------------------------------------------------------------------ optional loggers
def test_wandb_and_mlflow_get_the_same_metrics_offline_and_a_resume_continues_them(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    mlflow = pytest.importorskip("mlflow")
    pytest.importorskip("sqlalchemy")
    from semloco.rl.loggers import RunLog

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    rows = [{"stage": "virtual", "iteration": i, "env_steps": 32 * i, "env_steps_total": 32 * i, "reward": 0.1 * i,
             "reward/primary": 0.2 * i, "fall_rate": math.nan} for i in (1, 2, 3)]
    log = RunLog(tmp_path, ("wandb", "mlflow"))
    for row in rows:
        log.write(row)
    state = log.state()
    log.close()
    resumed = RunLog(tmp_path, ("wandb", "mlflow"), keep_rows=2, state=state)   # checkpoint after row 2
    assert resumed.state() == state                                             # the same W&B run
    resumed.write(rows[2])
    resumed.close()
    assert _rows(tmp_path / "metrics.csv") == [("virtual", 1), ("virtual", 2), ("virtual", 3)]
    assert len(list((tmp_path / "wandb").glob("offline-run-*"))) == 2
    client = mlflow.tracking.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.get_experiment_by_name(tmp_path.resolve().name)           # named after the run folder
    history = sorted((m.step, m.value) for run in client.search_runs([experiment.experiment_id])
                     for m in client.get_metric_history(run.info.run_id, "reward/primary"))
    assert [step for step, _ in history] == [32, 64, 96, 96]                    # the old run, then the resumed one
    assert [value for _, value in history] == pytest.approx([0.2, 0.4, 0.6, 0.6])


def test_the_readmes_training_commands_still_parse(tmp_path, monkeypatch):
    import shlex

    text = (ROOT / "README.md").read_text().replace("\\\n", " ")
    commands = [line.strip() for line in text.splitlines() if line.strip().startswith("python -m semloco.rl.train ")]
    commands = [c.split("#")[0] for c in commands if "--resume" not in c]
    assert len(commands) >= 3 and any("command_ranges" in c for c in commands)
    started = []
    monkeypatch.setattr(train_mod, "train", lambda cfg, out, **kw: started.append(cfg) or {"stages": {}})
    monkeypatch.setattr(train_mod, "print_summary", lambda summary: None)
    for i, command in enumerate(commands):
        argv = shlex.split(command)[3:]
        if "--out" in argv:
            argv[argv.index("--out") + 1] = str(tmp_path / f"run{i}")
        train_mod.main(argv)
    assert len(started) == len(commands)
    assert any(cfg.stages[1].command_ranges == ((-0.2, 0.8), (-0.2, 0.2), (-0.5, 0.5)) for cfg in started)


def test_a_stage_can_narrow_its_command_ranges_and_initial_box_together():
    box = "((0.3,0.5),(-0.1,0.1),(-0.3,0.3))"
    cfg = apply_overrides(preset("cpu"), [f"stages.0.command_ranges={box}", f"stages.0.command_initial={box}"])
    command = cfg.stage_task(0).command
    assert command.ranges == command.initial == ((0.3, 0.5), (-0.1, 0.1), (-0.3, 0.3))
    assert cfg.stage_task(1).command == cfg.task.command
