"""The training entry point: a smoke run learns, checkpoints load weights-only, resume is exact."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest
import torch

from semloco.rl.train import build_config, load_checkpoint, train
from semloco.versions import package_versions

TINY = ["num_envs=8", "ppo.steps_per_env=4", "ppo.epochs=1", "ppo.minibatches=2", "checkpoint_every=2",
        "stages.0.max_env_steps=128", "stages.1.max_env_steps=64", "probe_seconds=1.5"]


def _params(path):
    state = load_checkpoint(path)["trainer"]
    return {**{f"actor.{k}": v for k, v in state["actor"].items()},
            **{f"critic.{k}": v for k, v in state["critic"].items()}}


def test_killed_and_resumed_run_matches_an_uninterrupted_one(tmp_path):
    cfg = build_config("smoke", TINY, None, 3)
    train(cfg, tmp_path / "a", overrides=TINY, progress=False)
    train(cfg, tmp_path / "b", overrides=TINY, progress=False, max_iterations=3)  # "killed" mid stage 1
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
    out = tmp_path / "smoke"
    subprocess.run([sys.executable, "-m", "semloco.rl.train", "--preset", "smoke", "--out", str(out),
                    "--no-progress", "--seed", "0"], check=True, capture_output=True, timeout=600)
    assert (out / "virtual.pt").exists() and (out / "rigid.pt").exists()
    assert list((out / "tb").glob("events.out.tfevents.*"))
    rows = [r for r in csv.DictReader(open(out / "metrics.csv")) if r["stage"] == "virtual"]
    assert {"iteration", "env_steps", "episode_return", "reward/velocity_tracking_exp"} <= rows[0].keys()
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


def test_snapshots_are_slim_and_taken_every_so_many_env_steps(tmp_path):
    overrides = TINY + ["snapshot_every_steps=64"]
    cfg = build_config("smoke", overrides, None, 1)
    train(cfg, tmp_path, overrides=overrides, progress=False, max_iterations=4)   # 32 env steps each
    names = sorted(p.name for p in (tmp_path / "snapshots").glob("*.pt"))
    assert names == ["virtual_000000064.pt", "virtual_000000128.pt"]
    snap = load_checkpoint(tmp_path / "snapshots" / names[-1])
    assert snap["slim"] and snap["trainer"]["env_steps"] == 128 and "optimizer" not in snap["trainer"]
