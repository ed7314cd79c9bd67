"""Export: TorchScript and ONNX files give the checkpoint's actions; the deployment JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semloco import robot
from semloco.benchmark.policies import load_actor
from semloco.rl import observation as ob
from semloco.rl.export import (
    INPUT_NAMES,
    DeployablePolicy,
    example_inputs,
    export_policy,
    main,
)
from semloco.rl.networks import ACTOR_IN_KEYS, make_actor

TINY = ["num_envs=8", "ppo.steps_per_env=4", "stages.0.max_env_steps=64", "stages.1.max_env_steps=32", "nthread=1"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A real (tiny) two-stage training run's final checkpoint, shared with other test files."""
    from semloco.rl.train import build_config, train

    out = tmp_path_factory.getbasetemp() / "tiny_training_run"
    path = out / "rigid.pt"
    if not path.exists():
        train(build_config("smoke", TINY, None, 0), out, overrides=TINY, progress=False)
    return path


@pytest.fixture(scope="module")
def exported(checkpoint, tmp_path_factory):
    return export_policy(checkpoint, tmp_path_factory.mktemp("export"))


def _observations(checkpoint, n=6):
    """Observation parts from the evaluation env the checkpoint runs in, after a few steps."""
    from semloco.benchmark.policies import load_policy
    from semloco.benchmark.protocol import Protocol, make_eval_env

    policy = load_policy(str(checkpoint))
    env = make_eval_env(policy, Protocol(), 25.0, n, nthread=1)
    td = env.reset()
    for _ in range(3):
        td = env.step(policy.module(td))["next"]
    env.close()
    return tuple(td[k] for k in ACTOR_IN_KEYS)


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
def test_exported_files_give_the_checkpoints_actions(checkpoint, exported):
    import onnxruntime

    actor, _, ck = load_actor(checkpoint)
    assert actor.normalizer.count > 0 and not torch.allclose(actor.normalizer.mean, torch.zeros(ob.VECTOR_DIM))
    # The TorchRL policy of the checkpoint in deterministic mode is the reference.
    policy = make_actor(actor)
    policy.load_state_dict(ck["trainer"]["policy"])
    scripted = torch.jit.load(str(exported["torchscript"]))
    session = onnxruntime.InferenceSession(str(exported["onnx"]))
    env_obs = _observations(checkpoint)
    for inputs in (env_obs, example_inputs(5), example_inputs(1)):
        from tensordict import TensorDict

        td = TensorDict(dict(zip(ACTOR_IN_KEYS, inputs)), batch_size=[inputs[0].shape[0]])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            reference = policy(td)["action"]
        with torch.no_grad():
            torch.testing.assert_close(scripted(*inputs), reference, atol=1e-5, rtol=0)
        onnx_action = session.run(["action"], {n: x.numpy() for n, x in zip(INPUT_NAMES, inputs)})[0]
        torch.testing.assert_close(torch.from_numpy(onnx_action), reference, atol=1e-5, rtol=0)
    assert reference.abs().max() > 0


def test_deployable_policy_equals_the_actor_mean():
    from semloco.rl.config import preset
    from semloco.rl.networks import Actor

    actor = Actor(preset("smoke").networks)
    actor.normalizer.update(torch.randn(64, ob.VECTOR_DIM) * 3 + 1)
    inputs = example_inputs(4)
    with torch.no_grad():
        torch.testing.assert_close(DeployablePolicy(actor)(*inputs), actor(*inputs)[0], atol=1e-6, rtol=0)


def test_deployment_json(exported):
    meta = json.loads(exported["json"].read_text())
    assert meta["format"] == "semloco-policy" and meta["files"] == {"torchscript": "policy.pt", "onnx": "policy.onnx"}
    assert [i["name"] for i in meta["inputs"]] == list(INPUT_NAMES)
    assert [i["shape"] for i in meta["inputs"]] == [[-1, 3], [-1, 13], [-1, 54], [-1, 2, 30, 24]]
    assert sum(p["size"] for p in meta["inputs"][2]["parts"]) == ob.PROPRIO_ENV_DIM
    assert meta["outputs"][0]["shape"] == [-1, 12]
    assert meta["observation"]["layout"] == json.loads(json.dumps(ob.layout_description()))
    assert meta["observation"]["scales"]["command_scale"] == [2.0, 2.0, 0.25]
    r = meta["robot"]
    assert r["joint_names"] == list(robot.JOINT_NAMES) and r["default_joint_pos"] == list(robot.DEFAULT_JOINT_POS)
    assert (r["action_scale"], r["kp"], r["kd"], r["policy_dt"]) == (0.25, 20.0, 0.5, pytest.approx(0.02))
    assert meta["maps"]["shape"] == [30, 24] and meta["gait"]["frequency"] > 0


def test_cli(checkpoint, tmp_path, capsys):
    main(["--checkpoint", str(checkpoint), "--out", str(tmp_path / "cli")])
    assert {p.name for p in (tmp_path / "cli").iterdir()} == {"policy.pt", "policy.onnx", "policy.json"}
    assert "onnx" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x")])


def test_evaluating_a_checkpoint(checkpoint, tmp_path):
    """``--checkpoint PATH`` (alias of ``--policy``) evaluates a trained policy."""
    from semloco.rl.evaluate import main as evaluate_main

    out = tmp_path / "eval"
    evaluate_main(["--checkpoint", f"tiny={checkpoint}", "--policy", "stand", "--densities", "10", "--trials", "2",
                   "--time-limit", "0.2", "--out", str(out), "--num-envs", "2", "--nthread", "1", "--no-progress"])
    results = json.loads((out / "results.json").read_text())
    assert list(results) == ["tiny", "stand"]
    assert results["tiny"]["10"]["trials"] == 2


def test_an_actor_with_foothold_inputs_exports_with_a_fifth_input():
    from semloco.rl.export import example_inputs, input_names
    from semloco.rl.networks import Actor, NetworkConfig

    actor = Actor(NetworkConfig(actor_hidden=(16,), estimator_hidden=(8,), map_channels=(2, 2), map_features=4,
                                foothold_inputs=True)).eval()
    inputs = example_inputs(3, footholds=True)
    assert input_names(actor)[-1] == ob.OBS_FOOTHOLDS and len(inputs) == 5
    model = torch.jit.script(DeployablePolicy(actor))
    torch.testing.assert_close(model(*inputs), actor(*inputs)[0], atol=1e-5, rtol=1e-5)


def test_an_actor_with_the_linear_map_encoder_exports_the_same_actions():
    from semloco.rl.networks import Actor, LinearMapEncoder, NetworkConfig

    actor = Actor(NetworkConfig(actor_hidden=(16,), estimator_hidden=(8,), map_features=4, map_encoder="linear")).eval()
    assert isinstance(actor.encoder, LinearMapEncoder)
    actor.normalizer.update(torch.randn(64, ob.VECTOR_DIM) * 3 + 1)
    inputs = example_inputs(3)
    model = torch.jit.script(DeployablePolicy(actor))
    torch.testing.assert_close(model(*inputs), actor(*inputs)[0], atol=1e-5, rtol=1e-5)
