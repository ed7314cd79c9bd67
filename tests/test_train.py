"""The training entry point: a smoke run learns, checkpoints load weights-only, resume is exact."""

from __future__ import annotations

import csv
from dataclasses import replace
import json
import math
import subprocess
import sys

import pytest
import torch

from semloco.rl.train import build_config, load_checkpoint, train
from semloco.versions import package_versions

TINY = ["num_envs=8", "ppo.steps_per_env=4", "ppo.epochs=1", "ppo.minibatches=2", "checkpoint_every=2",
        "stages.0.max_env_steps=128", "stages.1.max_env_steps=64", "probe_seconds=1.5", "torch_threads=1"]
# one torch thread: tiny networks gain nothing from two, and lose much when other jobs share the cores


def _params(path):
    state = load_checkpoint(path)["trainer"]
    return {**{f"actor.{k}": v for k, v in state["actor"].items()},
            **{f"critic.{k}": v for k, v in state["critic"].items()}}


@pytest.mark.parametrize("critic_process", [False, True])
def test_killed_and_resumed_run_matches_an_uninterrupted_one(tmp_path, critic_process):
    """Stopped mid stage 1 and resumed: the uninterrupted run's parameters, with the critic in the
    learner or in its own process (``ppo.critic_process``, the cpu presets')."""
    over = TINY + [f"ppo.critic_process={str(critic_process).lower()}"]
    cfg = build_config("smoke", over, None, 3)
    train(cfg, tmp_path / "a", overrides=over, progress=False)
    train(cfg, tmp_path / "b", overrides=over, progress=False, max_iterations=3)  # "killed" mid stage 1
    ckpt = load_checkpoint(tmp_path / "b" / "latest.pt")
    assert ckpt["total_iterations"] == 3
    resumed_cfg = build_config(ckpt["preset"], ckpt["overrides"], ckpt["ablation"], ckpt["seed"])
    train(resumed_cfg, tmp_path / "b", resume=ckpt, overrides=ckpt["overrides"], progress=False)
    a, b = _params(tmp_path / "a" / "rigid.pt"), _params(tmp_path / "b" / "rigid.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    rows = list(csv.DictReader(open(tmp_path / "b" / "metrics.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4, 1, 2]
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["versions"] == package_versions()          # the stack the run was made with
    assert summary["versions"]["torch"].startswith(torch.__version__.split("+")[0])


def test_resume_from_a_stage_end_goes_on_with_the_next_stage(tmp_path):
    """Killed after a stage's end checkpoint, before the next stage wrote one: the resume neither
    retrains nor re-probes the finished stage, and ends as the uninterrupted run did."""
    import shutil

    over = TINY + ["probe_seconds=0.2"]
    cfg = build_config("smoke", over, None, 3)
    summary_a = train(cfg, tmp_path / "a", overrides=over, progress=False)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    ckpt = load_checkpoint(tmp_path / "b" / "virtual.pt")  # what latest.pt held at stage 1's end
    assert ckpt["stage_done"] and "virtual" in ckpt["summary"]["stages"]
    summary_b = train(cfg, tmp_path / "b", resume=ckpt, overrides=over, progress=False)
    assert summary_b["stages"]["virtual"] == summary_a["stages"]["virtual"]  # kept, not re-probed
    a, b = _params(tmp_path / "a" / "rigid.pt"), _params(tmp_path / "b" / "rigid.pt")
    for k in a:
        assert torch.equal(a[k], b[k]), k
    rows = list(csv.DictReader(open(tmp_path / "b" / "metrics.csv")))
    assert [(r["stage"], int(r["iteration"])) for r in rows] == \
        [("virtual", i) for i in (1, 2, 3, 4)] + [("rigid", 1), ("rigid", 2)]
    # a larger step limit on resume trains the finished stage on
    longer = over + ["stages.0.max_env_steps=160"]
    shutil.copytree(tmp_path / "a", tmp_path / "c")
    summary_c = train(build_config("smoke", longer, None, 3), tmp_path / "c", resume=ckpt, overrides=longer,
                      progress=False)
    assert summary_c["stages"]["virtual"]["env_steps"] == 160


def test_convergence_count_survives_a_resume(tmp_path):
    """A stage that ends once its test held for 10 iterations in a row ends at the same iteration
    when the run is stopped and resumed in between."""
    over = TINY + ["stages.0.max_env_steps=100000", "stages.0.stop_when_converged=true",
                   "stages.0.converged_velocity_ratio=-1e9", "stages.0.converged_fall_rate=1.0",
                   "stages.0.density.enabled=false", "stages.1.max_env_steps=32", "probe_seconds=0"]
    cfg = build_config("smoke", over, None, 3)
    full = train(cfg, tmp_path / "a", overrides=over, progress=False)
    train(cfg, tmp_path / "b", overrides=over, progress=False, max_iterations=6)
    ckpt = load_checkpoint(tmp_path / "b" / "latest.pt")
    assert ckpt["converged_iterations"] == 6
    resumed = train(cfg, tmp_path / "b", resume=ckpt, overrides=over, progress=False)
    assert full["stages"]["virtual"]["iterations"] == resumed["stages"]["virtual"]["iterations"] == 10


def test_checkpoints_load_weights_only_and_hold_no_code(tmp_path):
    cfg = build_config("smoke", TINY, None, 0)
    train(cfg, tmp_path, overrides=TINY, progress=False, max_iterations=2)
    ckpt = torch.load(tmp_path / "latest.pt", weights_only=True)  # raises if anything but data is inside
    assert ckpt["preset"] == "smoke" and "optimizer" in ckpt["trainer"]
    assert not list(tmp_path.glob("*.tmp"))  # written atomically


def test_slim_copy_serves_evaluation_but_not_resume(tmp_path, capsys):
    from semloco.benchmark.policies import load_policy
    from semloco.rl.train import main, slim_checkpoint

    cfg = build_config("smoke", TINY, None, 0)
    train(cfg, tmp_path, overrides=TINY, progress=False, max_iterations=1)
    slim = slim_checkpoint(tmp_path / "latest.pt", tmp_path / "slim.pt")
    assert slim.stat().st_size < (tmp_path / "latest.pt").stat().st_size / 3
    full, small = load_checkpoint(tmp_path / "latest.pt"), load_checkpoint(slim)
    for k, v in full["trainer"]["actor"].items():
        assert torch.equal(v, small["trainer"]["actor"][k])
    assert load_policy(f"tiny={slim}").name == "tiny"
    with pytest.raises(SystemExit) as exit_:
        main(["--resume", str(slim)])
    assert exit_.value.code == 2 and "slim" in capsys.readouterr().err


def test_bad_overrides_are_named():
    with pytest.raises(ValueError, match="no field 'learnin_rate'"):
        build_config("smoke", ["ppo.learnin_rate=1"], None, None)
    with pytest.raises(ValueError, match="ablation"):
        build_config("smoke", [], "deaf", None)


@pytest.mark.slow
def test_smoke_preset_return_and_forward_velocity_rise(tmp_path):
    """The smoke preset's training entry point, its stages ended by env steps instead of its
    minute: the same 60 iterations of stage 1 on any machine, however slow at the moment (a stage
    of one minute got 24 iterations in a VM stall, too few for the return to rise)."""
    out = tmp_path / "smoke"
    budget = ["--set", "stages.0.max_minutes=30", "--set", "stages.0.max_env_steps=61440",
              "--set", "stages.1.max_minutes=30", "--set", "stages.1.max_env_steps=8192"]
    subprocess.run([sys.executable, "-m", "semloco.rl.train", "--preset", "smoke", "--out", str(out),
                    "--no-progress", "--seed", "0", *budget], check=True, capture_output=True, timeout=900)
    assert (out / "virtual.pt").exists() and (out / "rigid.pt").exists()
    assert list((out / "tb").glob("events.out.tfevents.*"))
    rows = [r for r in csv.DictReader(open(out / "metrics.csv")) if r["stage"] == "virtual"]
    assert {"iteration", "env_steps", "episode_return", "reward/velocity_tracking_exp"} <= rows[0].keys()
    assert len(rows) == 60
    k = max(3, len(rows) // 4)
    mean = lambda rs, key: sum(float(r[key]) for r in rs) / len(rs)  # noqa: E731
    assert mean(rows[-k:], "forward_velocity") > mean(rows[:k], "forward_velocity")
    assert mean(rows[-k:], "reward") > mean(rows[:k], "reward")
    ended = [r for r in rows if r["episode_return"] not in ("", "nan")]
    j = max(2, len(ended) // 4)
    assert mean(ended[-j:], "episode_return") > mean(ended[:j], "episode_return")


def test_two_collector_processes(tmp_path):
    """``--workers 2``: TorchRL's MultiSyncCollector, each process stepping half the envs."""
    over = TINY + ["workers=2"]
    summary = train(build_config("smoke", over, None, 0), tmp_path, overrides=over, progress=False)
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert summary["stages"]["virtual"]["env_steps"] == 128 and len(rows) == 6
    assert int(rows[0]["env_steps"]) == 8 * 4


def test_sigkilled_run_with_an_hours_budget_resumes_as_if_uninterrupted(tmp_path):
    """A run killed with SIGKILL between checkpoints and resumed: the same parameters as an
    uninterrupted run, and one metrics.csv without duplicated or missing iterations."""
    import os
    import signal
    import time

    over = TINY + ["stages.0.max_env_steps=640", "checkpoint_every=4", "hours=1.0"]
    cfg = build_config("smoke", over, None, 3)
    train(cfg, tmp_path / "a", overrides=over, progress=False)
    b = tmp_path / "b"
    b.mkdir()
    cmd = [sys.executable, "-m", "semloco.rl.train", "--preset", "smoke", "--seed", "3", "--out", str(b), "--no-progress"]
    for o in over:
        cmd += ["--set", o]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            rows = (b / "metrics.csv").read_text().count("\n") - 1 if (b / "metrics.csv").exists() else 0
            if rows >= 6 and (b / "latest.pt").exists():  # iterations 5, 6 are past the checkpoint of 4
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    ckpt = load_checkpoint(b / "latest.pt")
    killed_rows = len(list(csv.DictReader(open(b / "metrics.csv"))))
    assert killed_rows > ckpt["total_iterations"]  # rows the checkpoint does not hold
    assert ckpt["elapsed_before_stage_s"] == 0.0 and ckpt["stage_elapsed_s"] > 0
    resumed_cfg = build_config(ckpt["preset"], ckpt["overrides"], ckpt["ablation"], ckpt["seed"])
    train(resumed_cfg, b, resume=ckpt, overrides=ckpt["overrides"], progress=False)
    pa, pb = _params(tmp_path / "a" / "rigid.pt"), _params(b / "rigid.pt")
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    rows = list(csv.DictReader(open(b / "metrics.csv")))
    assert [int(r["iteration"]) for r in rows] == list(range(1, 21)) + [1, 2]
    steps = [int(r["env_steps_total"]) for r in rows]
    assert steps == sorted(set(steps)) and steps[-1] == 640 + 64


def test_hours_budget_is_split_over_the_stages(tmp_path):
    """``hours``: stage 1 gets its share (smoke: max_minutes 1 : 0.25), what it leaves goes to stage 2."""
    over = TINY + ["stages.0.max_env_steps=100000000", "stages.1.max_env_steps=100000000", "hours=0.002",
                   "probe_seconds=0"]
    cfg = build_config("smoke", over, None, 0)
    assert cfg.stage_budget_s(0, 0.0) == pytest.approx(7.2 * 0.8)
    assert cfg.stage_budget_s(1, 3.0) == pytest.approx(7.2 - 3.0)
    summary = train(cfg, tmp_path, overrides=over, progress=False)
    s1, s2 = summary["stages"]["virtual"], summary["stages"]["rigid"]
    it1 = s1["wall_s"] / s1["iterations"]
    assert 5.76 <= s1["wall_s"] <= 5.76 + 3 * it1
    assert s2["budget_s"] == pytest.approx(7.2 - s1["wall_s"], abs=0.1)
    assert s1["wall_s"] + s2["wall_s"] <= 7.2 + 3 * it1


def test_run_eta_counts_every_later_stage():
    from semloco.rl.train import run_eta_s

    cfg = build_config("smoke", ["stages.0.max_env_steps=1000", "stages.1.max_env_steps=500"], None, 0)
    # 100 steps/s: stage 1 has 600 steps (6 s) left, stage 2 needs 5 s (its 15 s budget is longer)
    assert run_eta_s(cfg, [0, 1], 400, 4.0, 0.0, 100.0) == pytest.approx(11.0)
    cfg = build_config("smoke", ["hours=0.01"], None, 0)  # 36 s, split 0.8 : 0.2; steps never bind
    assert run_eta_s(cfg, [0, 1], 0, 10.0, 0.0, 1000.0) == pytest.approx(26.0)


def test_stage_bar_total_follows_the_limit_that_ends_the_stage():
    from semloco.rl.train import stage_steps_expected

    # 100 s left at 1000 steps/s: 100 000 more steps, far below a 2 G step limit
    assert stage_steps_expected(2_000_000_000, 50_000, 20.0, 120.0, 1000.0) == 150_000
    # the step limit comes first
    assert stage_steps_expected(60_000, 50_000, 20.0, 120.0, 1000.0) == 60_000
    # budget spent, or no rate measured yet, or no time limit
    assert stage_steps_expected(60_000, 50_000, 130.0, 120.0, 1000.0) == 50_000
    assert stage_steps_expected(60_000, 0, 0.0, 120.0, None) == 60_000
    assert stage_steps_expected(60_000, 10, 1.0, math.inf, 1000.0) == 60_000
    # whole batches: 100.5 s left at 1000 steps/s is 100 500 steps, i.e. 50 more batches of 2 048
    assert stage_steps_expected(2_000_000_000, 2048, 19.5, 120.0, 1000.0, batch=2048) == 2048 * 51


def test_asynchronous_collector_run_resumes_with_continuous_metrics(tmp_path):
    """``async_collection``: the learner trains while a collector process collects; a stopped and
    resumed run continues its counters and its curves (envs restart in new processes)."""
    over = TINY + ["async_collection=true", "probe_seconds=0", "stages.1.max_env_steps=128"]
    cfg = build_config("smoke", over, "no-virtual-stage", 0)  # one stage: fewer process start-ups
    train(cfg, tmp_path, overrides=over, progress=False, max_iterations=2)
    ckpt = load_checkpoint(tmp_path / "latest.pt")
    assert ckpt["total_iterations"] == 2 and "env" not in ckpt["trainer"]
    summary = train(build_config("smoke", ckpt["overrides"], ckpt["ablation"], 0), tmp_path, resume=ckpt,
                    overrides=ckpt["overrides"], progress=False)
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
    assert [int(r["env_steps_total"]) for r in rows] == [32, 64, 96, 128]
    assert summary["stages"]["rigid"]["env_steps"] == 128
    for r in rows:  # the CleanRL-style diagnostics are there on every row, and the batches' staleness
        for key in ("approx_kl", "clip_fraction", "explained_variance", "steps_per_s", "time/loss",
                    "staleness_kl", "importance_weight", "time/proximal"):
            assert math.isfinite(float(r[key])), key
        assert 0.0 < float(r["importance_weight"]) <= 2.0


def test_cpu_long_preset_splits_its_hours_as_the_cpu_preset_splits_its_minutes():
    cfg = build_config("cpu-long", [], None, None)
    assert cfg.hours == 3.5 and cfg.checkpoint_minutes > 0
    assert cfg.stage_budget_s(0, 0.0) == pytest.approx(3.5 * 3600 / 3)
    assert cfg.stage_budget_s(1, 3.5 * 3600 / 3) == pytest.approx(3.5 * 3600 * 2 / 3)
    assert build_config("cpu-long", ["hours=2"], None, None).hours == 2


def test_collector_processes_leave_the_torch_threads_as_they_were():
    """TorchRL's multi-process collectors change this process's torch threads on start and shutdown."""
    from semloco.rl.ppo import PPOTrainer

    cfg = build_config("smoke", TINY + ["workers=2"], None, 0)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        trainer = PPOTrainer(cfg.stage_task(0), cfg.ppo, cfg.networks, workers=2)
        assert torch.get_num_threads() == 1
        trainer.iteration()
        trainer.close()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
def test_snapshots_are_slim_and_taken_every_so_many_env_steps(tmp_path):
    overrides = TINY + ["snapshot_every_steps=64"]
    cfg = build_config("smoke", overrides, None, 1)
    train(cfg, tmp_path, overrides=overrides, progress=False, max_iterations=4)   # 32 env steps each
    names = sorted(p.name for p in (tmp_path / "snapshots").glob("*.pt"))
    assert names == ["virtual_000000064.pt", "virtual_000000128.pt"]
    snap = load_checkpoint(tmp_path / "snapshots" / names[-1])
    assert snap["slim"] and snap["trainer"]["env_steps"] == 128 and "optimizer" not in snap["trainer"]


def test_the_cpu_avoid_preset_is_the_cpu_preset_with_the_avoidance_signal():
    from semloco.rl.config import preset, validate

    cpu, avoid = preset("cpu"), preset("cpu-avoid")
    validate(avoid)
    assert avoid.preset == "cpu-avoid" and avoid.stages[0].max_env_steps == 4_080_000
    assert not avoid.stages[0].stop_when_converged and avoid.stages[1] == cpu.stages[1]
    assert avoid.task.reward.primary[2].weight == 4.0 and cpu.task.reward.primary[2].weight == 0.0
    assert avoid.task.reward.penalties[12].weight == 0.5
    assert avoid.task.observation.footholds and avoid.networks.foothold_inputs
    assert avoid.stage_task(0).command.ranges == ((0.3, 0.5), (-0.1, 0.1), (-0.3, 0.3))
    assert avoid.stage_task(1).command == cpu.stage_task(1).command
    # E8 trained before the cpu preset took 6 of its 8 minibatch steps and moved the critic to a process
    assert cpu.ppo.minibatch_steps == 6 and cpu.ppo.critic_process
    assert avoid.ppo == replace(cpu.ppo, minibatch_steps=8, critic_process=False)


def _fake_checkpoint(path, fmt, preset_name, overrides, **extra):
    """A checkpoint's config keys, without networks (``extra``: further keys)."""
    from semloco.rl.train import save_checkpoint

    save_checkpoint(path, {"format": fmt, "preset": preset_name, "overrides": overrides, "ablation": None,
                           "seed": 0, "stage": 0, "trainer": {}, **extra})
    return path


@pytest.mark.parametrize("preset_name", ["cpu", "cpu-long"])
def test_a_format_1_checkpoint_of_a_cpu_preset_keeps_the_whole_schedule_it_trained(tmp_path, preset_name):
    from semloco.rl.train import checkpoint_config, read_checkpoint

    ck = read_checkpoint(_fake_checkpoint(tmp_path / "a.pt", 1, preset_name, ["stages.0.max_minutes=3"]))
    cfg = checkpoint_config(ck)
    assert ck["format"] == 3 and ck["overrides"] == ["ppo.critic_process=false", "ppo.minibatch_steps=None",
                                                     "stages.0.max_minutes=3"]
    assert cfg.ppo.minibatch_steps is None and (cfg.ppo.epochs, cfg.ppo.minibatches) == (2, 4)
    assert not cfg.ppo.critic_process
    assert cfg.stages[0].max_minutes == 3
    # a schedule the run set itself comes after the upgrade's and wins
    ck = read_checkpoint(_fake_checkpoint(tmp_path / "b.pt", 1, preset_name, ["ppo.minibatch_steps=5"]))
    assert checkpoint_config(ck).ppo.minibatch_steps == 5
    # a format-2 checkpoint keeps the preset's 6 steps and trained the critic in the learner
    ck = read_checkpoint(_fake_checkpoint(tmp_path / "c.pt", 2, preset_name, []))
    assert ck["overrides"] == ["ppo.critic_process=false"] and checkpoint_config(ck).ppo.minibatch_steps == 6
    assert not checkpoint_config(ck).ppo.critic_process
    # a format-3 checkpoint is read as saved: the preset's critic process
    ck = read_checkpoint(_fake_checkpoint(tmp_path / "e.pt", 3, preset_name, []))
    assert ck["overrides"] == [] and checkpoint_config(ck).ppo.critic_process
    # a run of the old preset with fewer minibatch slots than the new preset's 6 steps still builds
    ck = read_checkpoint(_fake_checkpoint(tmp_path / "d.pt", 1, preset_name, ["ppo.epochs=1"]))
    assert checkpoint_config(ck).ppo.update_steps == 4


def test_resuming_a_format_1_cpu_checkpoint_trains_on_with_its_whole_schedule(tmp_path, monkeypatch):
    import semloco.rl.train as train_mod

    path = _fake_checkpoint(tmp_path / "latest.pt", 1, "cpu", ["stages.0.max_minutes=3"], stage_elapsed_s=10.0,
                            total_iterations=2, steps_before_stage=0, summary={"stages": {}})
    seen = {}
    monkeypatch.setattr(train_mod, "train", lambda cfg, out, **kw: seen.update(cfg=cfg, **kw) or {"stages": {}})
    train_mod.main(["--resume", str(path), "--set", "stages.0.max_minutes=4", "--no-progress", "--logger", "none"])
    assert seen["cfg"].ppo.update_steps == 8 and seen["cfg"].stages[0].max_minutes == 4
    # what the resumed run's checkpoints record: the upgrade's override first, then the run's
    assert seen["overrides"] == ["ppo.critic_process=false", "ppo.minibatch_steps=None", "stages.0.max_minutes=3",
                                 "stages.0.max_minutes=4"]
    assert seen["resume"]["format"] == 3 and not seen["cfg"].ppo.critic_process


def test_a_slim_copy_of_a_format_1_checkpoint_is_format_3_and_upgraded_once(tmp_path):
    from semloco.rl.train import read_checkpoint, slim_checkpoint

    trainer = {"actor": {}, "critic": {}, "policy": {}, "iterations": 1, "env_steps": 64, "optimizer": {}}
    slim = slim_checkpoint(_fake_checkpoint(tmp_path / "a.pt", 1, "cpu", ["seed=1"], trainer=trainer),
                           tmp_path / "slim.pt")
    raw = load_checkpoint(slim)
    assert raw["format"] == 3 and raw["slim"] and "optimizer" not in raw["trainer"]
    assert raw["overrides"] == read_checkpoint(slim)["overrides"] == ["ppo.critic_process=false",
                                                                      "ppo.minibatch_steps=None", "seed=1"]


def test_format_1_checkpoints_of_cpu_avoid_and_smoke_read_with_the_schedule_they_trained(tmp_path):
    from semloco.rl.train import checkpoint_config, read_checkpoint

    # cpu-avoid pins 8 steps now; its format-1 runs took the whole 2 × 4, the same 8 (so only the
    # overrides tell whether the upgrade ran)
    ck = read_checkpoint(_fake_checkpoint(tmp_path / "a.pt", 1, "cpu-avoid", []))
    cfg = checkpoint_config(ck)
    assert ck["overrides"] == ["ppo.minibatch_steps=None"] and cfg.ppo.update_steps == 8
    # smoke never set a step count: nothing is added
    ck = read_checkpoint(_fake_checkpoint(tmp_path / "b.pt", 1, "smoke", ["seed=1"]))
    assert ck["format"] == 3 and ck["overrides"] == ["seed=1"]


def test_a_checkpoint_of_an_unknown_format_is_refused_by_name(tmp_path):
    from semloco.rl.train import CheckpointError, read_checkpoint

    with pytest.raises(CheckpointError, match=r"--resume: .*c\.pt' has checkpoint format 4; this semloco reads format 3"):
        read_checkpoint(_fake_checkpoint(tmp_path / "c.pt", 4, "cpu", []), "--resume")


def test_the_readmes_policies_read_with_the_schedule_they_trained():
    from pathlib import Path

    from semloco.rl.train import checkpoint_config, read_checkpoint

    folder = Path(__file__).resolve().parents[1] / "docs" / "checkpoints"
    # run 3, E8 (trained as the cpu preset with the overrides cpu-avoid now holds), E7
    for name in ("cpu_long_virtual.pt", "stage1_touchdown_footholds_cmd_4M.pt", "stage1_touchdown_footholds_cmd.pt"):
        ck = read_checkpoint(folder / name)
        cfg = checkpoint_config(ck)
        assert "ppo.minibatch_steps=None" in ck["overrides"] and cfg.ppo.update_steps == 8
        assert not cfg.ppo.critic_process  # trained with the critic in the learner
