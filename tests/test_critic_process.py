"""``ppo.critic_process``: the critic's update, normaliser and values in a process of its own beside
the next collection, the actor's minibatch steps in two threads of half a minibatch each."""

from __future__ import annotations

import io
import math

import pytest
import torch

from semloco.rl.ppo import _merge_optimizer_states, _split_optimizer_state

ITERATIONS = 3


def _trainer(process: bool, *extra: str, **kw):
    from semloco.rl.ppo import PPOTrainer
    from semloco.rl.train import build_config

    over = ["num_envs=6", "ppo.steps_per_env=8", "ppo.epochs=2", "ppo.minibatches=3", "task.env.episode_length_s=0.1",
            f"ppo.critic_process={str(process).lower()}", *extra]
    cfg = build_config("smoke", over, None, 0)
    torch.manual_seed(0)
    return PPOTrainer(cfg.stage_task(0), cfg.ppo, cfg.networks, **kw)


def _parameters(trainer) -> dict[str, torch.Tensor]:
    out = {f"actor.{k}": v.clone() for k, v in trainer.actor_net.state_dict().items()}
    out.update({f"critic.{k}": v.clone() for k, v in trainer.critic_net.state_dict().items()})
    out["log_std"] = trainer.log_std_param.detach().clone()
    return out


def _run(trainer, iterations: int = ITERATIONS):
    try:
        metrics = [trainer.iteration() for _ in range(iterations)]
        trainer.state_dict()  # waits for the last handed-over critic update
        return metrics, _parameters(trainer)
    finally:
        trainer.close()


def test_the_critic_process_trains_as_the_learners_threads_do_when_no_gradient_is_clipped(one_torch_thread):
    """Without a gradient clip (the one thing the process changes), three iterations move every
    parameter and normaliser statistic as the trainer with the critic in its thread does, to float
    rounding: the same minibatches, learning rates, values and normaliser order. The critic's loss
    is reported one iteration later (its update runs during the next collection)."""
    no_clip = "ppo.max_grad_norm=1e9"
    m_thread, p_thread = _run(_trainer(False, no_clip))
    m_process, p_process = _run(_trainer(True, no_clip))
    assert p_thread.keys() == p_process.keys()
    for name in p_thread:
        assert torch.allclose(p_thread[name], p_process[name], rtol=1e-4, atol=1e-5), name
    assert [m["learning_rate"] for m in m_thread] == pytest.approx([m["learning_rate"] for m in m_process])
    for key in ("loss_objective", "approx_kl", "entropy", "explained_variance"):
        assert [m[key] for m in m_thread] == pytest.approx([m[key] for m in m_process], rel=1e-3, abs=1e-6), key
    assert math.isnan(m_process[0]["loss_critic"])
    assert [m["loss_critic"] for m in m_process[1:]] == pytest.approx([m["loss_critic"] for m in m_thread[:-1]],
                                                                        rel=1e-3)
    assert all(m["critic_grad_norm"] > 0 for m in m_process[1:])


def test_the_processs_update_is_torchrls_value_loss_clipped_by_the_critics_norm_and_adams_step():
    """The process's step on a minibatch: TorchRL's clipped value loss over the rows the learner
    drew (its ``n·T + t`` order mapped to the process's ``[T, N]`` buffer), summed over passes of
    at most ``MICRO_ROWS`` rows, the gradient clipped by the joint norm with the actor's, then Adam
    at the step's learning rate; then the normaliser over the batch. Against the same by hand on
    one pass, the critic's and a stand-in actor's parameters under one clip."""
    import copy

    from tensordict import TensorDict

    from semloco.rl import observation as ob
    from semloco.rl.critic_process import MICRO_ROWS, VECTOR_KEYS, _Worker
    from semloco.rl.networks import CRITIC_IN_KEYS, Critic, NetworkConfig, make_actor, Actor, make_critic
    from semloco.rl.ppo import SemLocoPPOLoss

    g = torch.Generator().manual_seed(0)
    T, N = 10, 50
    networks = NetworkConfig(critic_hidden=(32, 16), map_channels=(4,), map_features=8)
    shapes = {ob.OBS_COMMAND: (3,), ob.OBS_BEHAVIOUR: (13,), ob.OBS_PROPRIO: (ob.PROPRIO_ENV_DIM,),
              ob.CRITIC_STATE: (ob.CRITIC_STATE_DIM,), ob.CRITIC_MAPS: (2, 30, 24)}
    inputs = [TensorDict({k: torch.randn(T, N, *shapes[k], generator=g) for k in CRITIC_IN_KEYS}, [T, N])]
    values, targets = [torch.randn(T, N, 1, generator=g)], [torch.randn(T, N, 1, generator=g)]
    kwargs = dict(clip_epsilon=0.2, entropy_coeff=0.0, critic_coeff=0.5, loss_critic_type="l2",
                  normalize_advantage=True, clip_value=0.2, estimator_coeff=1.0, functional=False)
    critic = Critic(networks)
    reference = copy.deepcopy(critic)
    worker = _Worker(critic, networks, inputs, values, targets, kwargs, max_grad_norm=1e-2, learning_rate=1e-3)
    rows = torch.randperm(N * T, generator=g)[:420]
    assert rows.shape[0] > MICRO_ROWS  # two passes
    stand_in = torch.nn.Parameter(torch.zeros(3))  # an actor's gradient of norm 0.05
    stand_in.grad = torch.tensor([0.03, 0.04, 0.0])
    loss, norms = worker.train(0, [rows], [3e-3], [0.05], critic_rows=400)

    by_env = lambda x: x.transpose(0, 1).reshape(N * T, *x.shape[2:])  # noqa: E731  the learner's n·T + t rows
    batch = TensorDict({k: by_env(inputs[0][k]) for k in CRITIC_IN_KEYS}, [N * T])[rows[:400]]
    batch["state_value"], batch["value_target"] = by_env(values[0])[rows[:400]], by_env(targets[0])[rows[:400]]
    ref_loss = SemLocoPPOLoss(make_actor(Actor(networks)), make_critic(reference), **kwargs)
    optimizer = torch.optim.Adam(reference.parameters(), lr=3e-3)
    value_loss = ref_loss.loss_critic(batch)[0].mean()
    value_loss.backward()
    critic_norm = torch.nn.utils.get_total_norm([p.grad for p in reference.parameters()])
    ref_norm = torch.nn.utils.clip_grad_norm_(list(reference.parameters()) + [stand_in], 1e-2)
    assert ref_norm > 1e-2 and critic_norm < ref_norm  # the clip binds, by the joint norm
    optimizer.step()
    assert loss == pytest.approx(float(value_loss.detach()), rel=1e-5)
    assert norms == pytest.approx([float(critic_norm)], rel=1e-4)
    for (name, ours), theirs in zip(critic.named_parameters(), reference.parameters()):
        assert torch.allclose(ours, theirs, rtol=1e-4, atol=1e-6), name
    expected = torch.cat([inputs[0][k].transpose(0, 1).reshape(N * T, -1) for k in VECTOR_KEYS], -1)
    assert torch.allclose(critic.normalizer.mean, expected.mean(0), atol=1e-5)
    assert critic.normalizer.count == N * T


def test_a_run_resumed_from_a_checkpoint_continues_as_the_uninterrupted_run(one_torch_thread):
    """A state dict taken after two iterations (the critic's last update finished first) and loaded
    into a fresh trainer gives the uninterrupted run's third iteration to the bit."""
    first = _trainer(True)
    try:
        for _ in range(2):
            first.iteration()
        buffer = io.BytesIO()
        torch.save(first.state_dict(), buffer)
        first.iteration()
        first.state_dict()
        uninterrupted = _parameters(first)
    finally:
        first.close()
    resumed = _trainer(True)
    try:
        buffer.seek(0)
        resumed.load_state_dict(torch.load(buffer, weights_only=False))
        resumed.iteration()
        resumed.state_dict()
        after = _parameters(resumed)
    finally:
        resumed.close()
    for name in uninterrupted:
        assert torch.equal(uninterrupted[name], after[name]), name


def test_checkpoints_move_between_the_process_and_the_thread(one_torch_thread):
    """The optimiser's state is saved as one Adam over the actor's and then the critic's parameters
    in both modes: a process checkpoint loads into a trainer without the process and back, with
    every Adam moment in its place."""
    process = _trainer(True)
    try:
        process.iteration()
        process.iteration()
        saved = process.state_dict()
    finally:
        process.close()
    thread = _trainer(False)
    try:
        thread.load_state_dict(saved)
        again = thread.state_dict()["optimizer"]
    finally:
        thread.close()
    critic_params = list(thread.critic_net.parameters())
    assert len(saved["optimizer"]["state"]) == len(thread._params)
    back = _trainer(True)
    try:
        back.load_state_dict({**saved, "optimizer": again})
        round_trip = back.state_dict()["optimizer"]
    finally:
        back.close()
    for state in (again, round_trip):
        assert state["param_groups"][0]["params"] == saved["optimizer"]["param_groups"][0]["params"]
        for i, moments in saved["optimizer"]["state"].items():
            for key, value in moments.items():
                assert torch.equal(state["state"][i][key], value), (i, key)
    assert len(critic_params) > 0


def test_merging_and_splitting_the_optimiser_state_are_inverse():
    a = torch.nn.Linear(2, 3)
    c = torch.nn.Linear(3, 1)
    oa, oc = torch.optim.Adam(a.parameters()), torch.optim.Adam(c.parameters())
    for m, o in ((a, oa), (c, oc)):
        m(torch.ones(4, m.in_features)).sum().backward()
        o.step()
    merged = _merge_optimizer_states(oa.state_dict(), oc.state_dict())
    assert merged["param_groups"][0]["params"] == [0, 1, 2, 3]
    back_a, back_c = _split_optimizer_state(merged, 2)
    for back, original in ((back_a, oa.state_dict()), (back_c, oc.state_dict())):
        assert back["param_groups"] == original["param_groups"]
        for i, moments in original["state"].items():
            assert all(torch.equal(back["state"][i][k], v) for k, v in moments.items())
    with pytest.raises(ValueError, match="cannot hold"):
        _split_optimizer_state(merged, 4)


@pytest.mark.parametrize("extra, kw, threads", [
    (("networks.critic_map_features=actor",), {}, 1),
    (("networks.critic_map_features=shared",), {}, 1),
    ((), {"workers": 2}, 1),
    ((), {}, 2),
])
def test_the_critic_trains_in_the_learner_where_the_process_cannot_take_it(extra, kw, threads, one_torch_thread):
    """A critic on the actor's map features, collector processes, several torch threads: no critic
    process (and the critic's parameters stay with the learner's optimiser)."""
    torch.set_num_threads(threads)  # the fixture restores the count
    trainer = _trainer(True, *extra, **kw)
    try:
        assert trainer._critic_process is None and not trainer._in_process
        assert len(trainer._params) == len({id(p) for p in [*trainer.policy.parameters(), *trainer.value.parameters()]})
    finally:
        trainer.close()


def test_closing_the_trainer_ends_the_process_and_the_process_reports_its_errors(one_torch_thread):
    trainer = _trainer(True)
    process = trainer._critic_process
    try:
        process._send("no such message")
        with pytest.raises(RuntimeError, match="unknown message"):
            process._expect("values")
    finally:
        trainer.close()
    assert not process._process.is_alive()


def test_the_collectors_policy_records_each_step_once_and_acts_as_the_policy(one_torch_thread):
    from semloco.rl.critic_process import RecordingPolicy

    trainer = _trainer(True)
    try:
        policy = trainer.collector.policy
        assert isinstance(policy, RecordingPolicy)
        trainer.iteration()
        process = trainer._critic_process
        assert process._t == trainer.ppo.steps_per_env and not process._armed
        td = trainer.collector._carrier.clone()
        torch.manual_seed(3)
        ours = policy(td.clone())
        torch.manual_seed(3)
        inner = policy.policy(td.clone())
        assert torch.equal(ours["action"], inner["action"])
        assert process._t == trainer.ppo.steps_per_env  # not armed: nothing recorded
        process.begin_batch()
        with pytest.raises(RuntimeError, match="0 of 8 steps"):
            process.values()
    finally:
        trainer.close()


def test_an_interrupted_batch_stops_the_trainer_clearly_and_closes_at_once(one_torch_thread):
    import time

    trainer = _trainer(True)
    process = trainer._critic_process
    try:
        process.begin_batch()
        for _ in range(3):  # three of eight steps, then the iteration "fails"
            process.record(trainer.collector._carrier)
        with pytest.raises(RuntimeError, match="did not end"):
            process.begin_batch()
        with pytest.raises(RuntimeError, match="middle of a batch"):
            trainer.state_dict()
    finally:
        start = time.monotonic()
        trainer.close()
    assert time.monotonic() - start < 8 and not process._process.is_alive()


def test_the_actors_clip_joins_its_norm_with_the_critics_of_the_same_step_one_update_earlier(one_torch_thread):
    from semloco.rl.critic_process import CriticTrainStats

    trainer = _trainer(True, "ppo.max_grad_norm=1.0")
    try:
        for p in trainer._params:
            p.grad = torch.full_like(p, 0.5)
        a = float(torch.nn.utils.get_total_norm([p.grad for p in trainer._params]))
        before = [p.grad.clone() for p in trainer._params]
        trainer._critic_process.last_stats = CriticTrainStats(float("nan"), (3.0, 40.0))
        norms: list[float] = []
        joint = trainer._clip_actor_jointly(1, norms)
        assert norms == pytest.approx([a]) and float(joint) == pytest.approx(math.hypot(a, 40.0), rel=1e-6)
        scale = 1.0 / (math.hypot(a, 40.0) + 1e-6)
        for p, g in zip(trainer._params, before):
            assert torch.allclose(p.grad, g * scale, rtol=1e-5)
        trainer._critic_process.last_stats = None  # the first update: the actor's own norm alone
        for p in trainer._params:
            p.grad = torch.full_like(p, 0.5)
        assert float(trainer._clip_actor_jointly(0, [])) == pytest.approx(a, rel=1e-6)
    finally:
        trainer.close()
