"""PPO pieces: GAE against hand-computed 3-step values, terminal vs time-out bootstrapping,
explained variance, the running normaliser, the loss seeing the policy's normaliser."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from semloco.rl import observation as ob
from semloco.rl.networks import EmpiricalNormalizer
from semloco.rl.ppo import PPOConfig, _unique, explained_variance, make_advantage

GAMMA, LMBDA = 0.9, 0.8


def _batch(values, next_values, rewards, terminated, truncated):
    """One env, 3 steps; the value network returns the observation itself."""
    f = lambda x: torch.tensor(x, dtype=torch.float32).reshape(1, 3, 1)  # noqa: E731
    b = lambda x: torch.tensor(x).reshape(1, 3, 1)  # noqa: E731
    term, trunc = b(terminated), b(truncated)
    return TensorDict({
        "obs": f(values),
        "next": {"obs": f(next_values), "reward": f(rewards), "terminated": term, "truncated": trunc,
                 "done": term | trunc},
    }, batch_size=[1, 3])


def _advantage(data):
    value = TensorDictModule(lambda o: o.clone(), in_keys=["obs"], out_keys=["state_value"])
    make_advantage(value, PPOConfig(gamma=GAMMA, lmbda=LMBDA))(data)
    return data["advantage"].flatten().tolist(), data["value_target"].flatten().tolist()


def test_gae_three_steps_without_episode_end():
    V, Vn, r = [1.0, 2.0, 3.0], [2.0, 3.0, 4.0], [0.5, -1.0, 2.0]
    d = [r[t] + GAMMA * Vn[t] - V[t] for t in range(3)]
    a2 = d[2]
    a1 = d[1] + GAMMA * LMBDA * a2
    a0 = d[0] + GAMMA * LMBDA * a1
    adv, target = _advantage(_batch(V, Vn, r, [False] * 3, [False] * 3))
    assert adv == pytest.approx([a0, a1, a2], rel=1e-6)
    assert target == pytest.approx([a0 + 1, a1 + 2, a2 + 3], rel=1e-6)


def test_termination_does_not_bootstrap_and_cuts_the_trace():
    V, Vn, r = [1.0, 2.0, 5.0], [2.0, 9.0, 6.0], [0.5, -1.0, 2.0]  # episode ends at t = 1
    d0 = r[0] + GAMMA * Vn[0] - V[0]
    d1 = r[1] - V[1]  # terminal: no γ·V(next)
    d2 = r[2] + GAMMA * Vn[2] - V[2]  # a new episode
    adv, _ = _advantage(_batch(V, Vn, r, [False, True, False], [False, False, False]))
    assert adv == pytest.approx([d0 + GAMMA * LMBDA * d1, d1, d2], rel=1e-6)


def test_timeout_bootstraps_from_the_true_next_state_and_cuts_the_trace():
    V, Vn, r = [1.0, 2.0, 5.0], [2.0, 9.0, 6.0], [0.5, -1.0, 2.0]  # time limit at t = 1
    d1 = r[1] + GAMMA * 9.0 - V[1]  # bootstrapped from the final observation's value
    d2 = r[2] + GAMMA * Vn[2] - V[2]
    d0 = r[0] + GAMMA * Vn[0] - V[0]
    adv, _ = _advantage(_batch(V, Vn, r, [False, False, False], [False, True, False]))
    assert adv == pytest.approx([d0 + GAMMA * LMBDA * d1, d1, d2], rel=1e-6)


def test_explained_variance():
    t = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(t, t) == pytest.approx(1.0)
    assert explained_variance(torch.full((4,), 2.5), t) == pytest.approx(0.0)


def test_normalizer_matches_batch_statistics_and_merges_batches():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1000, 3, generator=g) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([2.0, -1.0, 0.0])
    n = EmpiricalNormalizer(3, eps=0.0)
    n.update(x[:300])
    n.update(x[300:])
    assert torch.allclose(n.mean, x.mean(0), atol=1e-5)
    assert torch.allclose(n.var, x.var(0, unbiased=False), rtol=1e-4)
    y = n(x)
    assert torch.allclose(y.mean(0), torch.zeros(3), atol=1e-5)
    assert torch.allclose(n(x[:, 1:], slice(1, 3)), y[:, 1:])


def test_loss_sees_the_normalizer_the_policy_uses():
    """The PPO ratio is exactly 1 on fresh samples, also after the normalisers moved."""
    from torchrl.objectives import ClipPPOLoss

    from semloco.rl import observation as ob
    from semloco.rl.networks import Actor, Critic, NetworkConfig, make_actor, make_critic

    net = NetworkConfig(actor_hidden=(16,), critic_hidden=(16,), estimator_hidden=(8,), map_channels=(2, 2),
                        map_features=4)
    actor, critic = Actor(net), Critic(net)
    policy, value = make_actor(actor), make_critic(critic, actor)
    loss = ClipPPOLoss(policy, value, clip_epsilon=0.2, entropy_coeff=0.0, critic_coeff=1.0, loss_critic_type="l2")
    g = torch.Generator().manual_seed(0)
    n = 64
    td = TensorDict({ob.OBS_COMMAND: torch.randn(n, 3, generator=g), ob.OBS_BEHAVIOUR: torch.randn(n, 13, generator=g),
                     ob.OBS_PROPRIO: torch.randn(n, 54, generator=g) * 3 + 1,
                     ob.OBS_MAPS: torch.rand(n, 2, 30, 24, generator=g),
                     ob.CRITIC_STATE: torch.randn(n, ob.CRITIC_STATE_DIM, generator=g),
                     ob.CRITIC_MAPS: torch.rand(n, 2, 30, 24, generator=g)}, [n])
    obs = actor.observation(td[ob.OBS_COMMAND], td[ob.OBS_BEHAVIOUR], td[ob.OBS_PROPRIO], td[ob.OBS_MAPS])
    actor.normalizer.update(obs[:, :ob.VECTOR_DIM])
    critic.normalizer.update(critic.vector(td[ob.OBS_COMMAND], td[ob.OBS_BEHAVIOUR], td[ob.OBS_PROPRIO],
                                           td[ob.CRITIC_STATE]))
    with torch.no_grad():
        sample = policy(td.clone())
    sample["advantage"] = torch.randn(n, 1, generator=g)
    sample["value_target"] = torch.randn(n, 1, generator=g)
    out = loss(sample)
    assert float(out["mean_ratio"]) == pytest.approx(1.0, abs=1e-6)
    assert float(out["clip_fraction"]) == 0.0


def _tiny_trainer(critic_maps: str = "own", extra: tuple[str, ...] = (), **kw):
    from semloco.rl.ppo import PPOTrainer
    from semloco.rl.train import build_config

    over = ["num_envs=6", "ppo.steps_per_env=8", "ppo.epochs=2", "ppo.minibatches=3", "task.env.episode_length_s=0.1",
            f"networks.critic_map_features={critic_maps}", *extra]
    cfg = build_config("smoke", over, None, 0)
    return PPOTrainer(cfg.stage_task(0), cfg.ppo, cfg.networks, **kw), cfg


@pytest.mark.parametrize("critic_maps", ["own", "actor"])
def test_an_iteration_with_the_foothold_observation_trains_the_weights_that_read_it(critic_maps):
    """``foothold_inputs``: collection, GAE, minibatches and the loss carry ``obs_footholds``; the
    normaliser learns its statistics and the first layer's foothold columns get a gradient step."""
    trainer, _ = _tiny_trainer(critic_maps, ("task.observation.footholds=true", "networks.foothold_inputs=true"))
    try:
        actor = trainer.actor_net
        first = actor.mlp[0].weight
        columns = slice(ob.VECTOR_DIM, actor.vector_dim)  # after O_t's 73 vector entries
        before = first[:, columns].detach().clone()
        m = trainer.iteration()
        assert math.isfinite(m["loss_objective"]) and math.isfinite(m["approx_kl"])
        assert actor.normalizer.count > 0
        assert not torch.allclose(actor.normalizer.mean[columns], torch.zeros(actor.vector_dim - ob.VECTOR_DIM))
        assert not torch.equal(first[:, columns], before)
    finally:
        trainer.close()


@pytest.mark.parametrize("critic_maps", ["own", "actor", "shared"])
def test_one_critic_pass_per_state_gives_torchrl_gae_on_collected_data(critic_maps):
    """The shifted values (next state = the following root state unless the episode ended) equal
    TorchRL's GAE evaluating the critic on every root and next state, time-outs included (a critic
    on the actor's map features: those the policy stored, or recomputed for the next states)."""
    from concurrent.futures import ThreadPoolExecutor

    from torchrl.objectives.value import GAE

    trainer, cfg = _tiny_trainer(critic_maps)
    try:
        data = next(trainer._iterator).copy()
        assert data["next", "truncated"][:, :-1].any()  # 5-step episodes: resets inside the batch
        ref, beside = data.clone(), data.clone()
        trainer.gae(data)
        trainer.gae(beside, ThreadPoolExecutor(1))  # half the envs' critic pass in another thread
        with torch.no_grad():
            GAE(gamma=cfg.ppo.gamma, lmbda=cfg.ppo.lmbda, value_network=trainer.value, average_gae=False)(ref)
        for key in ("state_value", ("next", "state_value"), "advantage", "value_target"):
            assert torch.allclose(data[key], ref[key], atol=1e-6), key
            assert torch.equal(beside[key], data[key]), key
    finally:
        trainer.close()


def _plain_update(extra: tuple[str, ...], critic_maps: str = "own", critic_rows=None, steps=None):
    """One ``_update`` of a tiny trainer and the plain implementation it replaced, on the same batch:
    ClipPPOLoss, a separate estimator pass for its loss, advanced-indexing minibatches, Adam.
    ``critic_rows``: the reference's value loss reads only a minibatch's first ``critic_rows`` rows;
    ``steps``: the reference stops after that many minibatch steps.
    Returns both parameter lists, both learning rates, the trainer's metrics and whether its critic
    had a thread of its own."""
    import copy

    from torchrl.objectives import ClipPPOLoss

    trainer, cfg = _tiny_trainer(critic_maps, extra)
    ppo = cfg.ppo
    try:
        data = next(trainer._iterator).copy()
        data["next", "reward"] = data["next", "reward"] * ppo.reward_scale
        trainer.gae(data)
        flat = data.reshape(-1).select(*trainer._loss_keys, strict=False).clone()
        # the reference's networks: one deepcopy keeps the actor shared between policy and loss
        policy, value, actor = copy.deepcopy((trainer.policy, trainer.value, trainer.actor_net))
        generator = torch.Generator().manual_seed(0)
        generator.set_state(trainer.generator.get_state())
        metrics = trainer._update(flat.clone())
        beside = trainer._critic_beside
    finally:
        trainer.close()
    params = _unique(list(policy.parameters()) + list(value.parameters()))
    opt = torch.optim.Adam(params, lr=ppo.learning_rate)
    loss = ClipPPOLoss(policy, value, clip_epsilon=ppo.clip_epsilon, entropy_coeff=ppo.entropy_coeff,
                       critic_coeff=ppo.critic_coeff, loss_critic_type="l2", normalize_advantage=True,
                       clip_value=ppo.clip_value)
    size = flat.shape[0]
    mb = size // ppo.minibatches
    lr = ppo.learning_rate
    taken = 0
    for _ in range(ppo.epochs):
        perm = torch.randperm(size, generator=generator)
        for k in range(ppo.minibatches):
            if steps is not None and taken == steps:
                break
            taken += 1
            batch = flat[perm[k * mb:(k + 1) * mb]]
            out = loss(batch)
            value_loss = out["loss_critic"] if critic_rows is None else \
                loss.loss_critic(batch[:critic_rows])[0].mean()
            v_hat = actor.estimate_velocity(batch[ob.OBS_PROPRIO])
            est = (v_hat - batch[ob.LIN_VEL_TARGET]).square().sum(-1).mean()
            total = out["loss_objective"] + value_loss + out["loss_entropy"] + ppo.estimator_coeff * est
            kl = float(out["kl_approx"])
            opt.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, ppo.max_grad_norm)
            opt.step()
            lr = max(ppo.lr_bounds[0], lr / 1.5) if kl > 2 * ppo.desired_kl else \
                min(ppo.lr_bounds[1], lr * 1.5) if kl < 0.5 * ppo.desired_kl else lr
            for g in opt.param_groups:
                g["lr"] = lr
    return trainer._params, params, trainer.learning_rate, lr, metrics, beside


@pytest.mark.parametrize("critic_maps", ["own", "actor", "shared"])
def test_update_equals_the_plain_ppo_step_it_replaced(critic_maps):
    """One ``_update`` (one estimator pass, index_select minibatches, fused Adam, sub-pixel conv
    gradients, a non-functional loss) moves the parameters as the plain implementation does."""
    ours, plain, lr, plain_lr, metrics, _ = _plain_update((), critic_maps)
    assert lr == pytest.approx(plain_lr)
    for a, b in zip(ours, plain):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6), (a - b).abs().max()
    for key in ("approx_kl", "clip_fraction", "explained_variance", "estimator_mse", "grad_norm", "entropy"):
        assert math.isfinite(metrics[key]), key


@pytest.mark.parametrize("beside", [True, False])
def test_a_critic_fraction_trains_the_value_on_the_first_rows_of_each_minibatch(beside, one_torch_thread):
    """``ppo.critic_fraction=0.4``: the value loss of each 16-row minibatch reads its first
    round(0.4 × 16) = 6 rows, the policy loss all 16, in the critic's thread or in the actor's."""
    extra = ("ppo.critic_fraction=0.4", f"ppo.critic_beside_actor={beside}")
    ours, plain, lr, plain_lr, _, in_own_thread = _plain_update(extra, critic_rows=6)
    assert in_own_thread is beside
    assert lr == pytest.approx(plain_lr)
    for a, b in zip(ours, plain):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6), (a - b).abs().max()
    # the same reference with the whole minibatch in the value loss moves the critic elsewhere
    _, whole, *_ = _plain_update(extra)
    assert not all(torch.allclose(a, b, rtol=1e-5, atol=1e-6) for a, b in zip(ours, whole))


def test_a_critic_fraction_puts_the_critics_rows_and_only_those_through_its_network(one_torch_thread):
    """The critic's network sees 6 rows per minibatch step (16 × 0.4), the first of each minibatch."""
    trainer, _ = _tiny_trainer("own", ("ppo.critic_fraction=0.4",))
    try:
        flat = _update_batch(trainer).select(*trainer._loss_keys, strict=False)
        generator = torch.Generator()
        generator.set_state(trainer.generator.get_state())
        seen = []
        hook = trainer.critic_net.register_forward_hook(lambda m, args, out: seen.append(args[3].clone()))
        trainer._update(flat)
        hook.remove()
        ppo, size = trainer.ppo, flat.shape[0]
        mb = size // ppo.minibatches
        expected = []
        for _ in range(ppo.epochs):
            perm = torch.randperm(size, generator=generator)
            expected += [flat[ob.CRITIC_STATE][perm[k * mb:k * mb + 6]] for k in range(ppo.minibatches)]
        assert mb == 16 and len(seen) == len(expected)
        for a, b in zip(seen, expected):
            assert torch.equal(a, b)
    finally:
        trainer.close()


@pytest.mark.parametrize("steps", [1, 4])
def test_minibatch_steps_end_the_last_epoch_early(steps, one_torch_thread):
    """``ppo.minibatch_steps``: 2 epochs × 3 minibatches cut to 4 steps (1 1/3 passes) or 1 step
    move the parameters as the plain loop stopped after as many steps, and not as the full 6."""
    extra = (f"ppo.minibatch_steps={steps}",)
    ours, plain, lr, plain_lr, *_ = _plain_update(extra, steps=steps)
    assert lr == pytest.approx(plain_lr)
    for a, b in zip(ours, plain):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6), (a - b).abs().max()
    _, full, *_ = _plain_update(extra)
    assert not all(torch.allclose(a, b, rtol=1e-5, atol=1e-6) for a, b in zip(ours, full))


@pytest.mark.parametrize("steps", [0, -1, 7])
def test_minibatch_steps_outside_one_to_the_full_schedule_are_refused(steps):
    with pytest.raises(ValueError, match="minibatch_steps"):
        PPOConfig(epochs=2, minibatches=3, minibatch_steps=steps)


def test_the_update_steps_and_their_schedule_in_words():
    assert PPOConfig(epochs=2, minibatches=3).update_steps == 6
    assert PPOConfig(epochs=2, minibatches=3).schedule() == "2 epochs × 3 minibatches"
    cut = PPOConfig(epochs=2, minibatches=3, minibatch_steps=4)
    assert cut.update_steps == 4 and cut.schedule() == "4 steps of 2 epochs × 3 minibatches"
    assert PPOConfig(epochs=2, minibatches=3, minibatch_steps=6).schedule() == "2 epochs × 3 minibatches"


@pytest.mark.parametrize("fraction", [0.0, -0.5, 1.5, float("nan")])
def test_a_critic_fraction_outside_zero_to_one_is_refused(fraction):
    with pytest.raises(ValueError, match="critic_fraction"):
        PPOConfig(critic_fraction=fraction)


@pytest.mark.parametrize("critic_maps", ["actor", "shared"])
def test_a_critic_fraction_needs_a_critic_with_its_own_encoder(critic_maps):
    with pytest.raises(ValueError, match="critic_fraction.*own map encoder"):
        _tiny_trainer(critic_maps, ("ppo.critic_fraction=0.5",))


def test_the_critic_beside_the_actor_gives_the_sequential_update(one_torch_thread):
    """``ppo.critic_beside_actor``: the critic's loss and backward pass in a second thread move the
    parameters to the bit as one backward pass of the summed loss does, and log the same losses
    (critic_coeff 0.5: the thread's critic loss must carry it)."""
    over = ("ppo.critic_coeff=0.5",)
    seq, _ = _tiny_trainer("own", over + ("ppo.critic_beside_actor=false",))
    par, _ = _tiny_trainer("own", over)
    try:
        assert seq._actor_loss is None and par._actor_loss is not None
        par.policy.load_state_dict(seq.policy.state_dict())
        par.value.load_state_dict(seq.value.state_dict())
        data = next(seq._iterator).copy()
        seq.gae(data)
        flat = data.reshape(-1).select(*seq._loss_keys, strict=False)
        par.generator.set_state(seq.generator.get_state())
        critic_passes = []
        hook = par.critic_net.register_forward_hook(lambda *_: critic_passes.append(1))
        m_seq, m_par = seq._update(flat.clone()), par._update(flat.clone())
        hook.remove()
        assert len(critic_passes) == par.ppo.epochs * par.ppo.minibatches  # one per step, none in the actor's loss
        for a, b in zip(seq._params, par._params):
            assert torch.equal(a, b), (a - b).abs().max()
        assert seq.learning_rate == par.learning_rate
        for key in ("loss_objective", "loss_critic", "loss_entropy", "approx_kl", "grad_norm"):
            assert m_par[key] == m_seq[key], key
    finally:
        seq.close()
        par.close()


@pytest.fixture
def beside_trainer(one_torch_thread):
    """A tiny trainer with the critic's loss in its own thread (``ppo.critic_beside_actor``)."""
    trainer, _ = _tiny_trainer("own")
    assert trainer._actor_loss is not None
    yield trainer
    trainer.close()


def _update_batch(trainer):
    """A collected batch of ``trainer`` with its advantages, flat, as ``_update`` takes it."""
    data = next(trainer._iterator).copy()
    trainer._advantage(data)
    return data.reshape(-1)


def _slow_critic(trainer, monkeypatch, seconds: float) -> None:
    """The critic's step of ``trainer`` sleeps ``seconds`` first."""
    import time

    critic_step = trainer._critic_step

    def slow_critic_step(batch):
        time.sleep(seconds)
        return critic_step(batch)

    monkeypatch.setattr(trainer, "_critic_step", slow_critic_step)


def test_an_error_in_the_actors_half_waits_for_the_critics(beside_trainer, monkeypatch):
    """No gradient may land after the update has raised: the critic's step is awaited first."""
    flat = _update_batch(beside_trainer)
    _slow_critic(beside_trainer, monkeypatch, 0.3)  # still running when the actor's half fails
    monkeypatch.setattr(beside_trainer, "_actor_loss", lambda batch: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        beside_trainer._update(flat)
    assert all(p.grad is not None for p in beside_trainer.critic_net.parameters())  # finished before the raise


def test_an_error_in_both_halves_raises_the_actors_and_names_the_critics(beside_trainer, monkeypatch):
    """The actor's error propagates; the critic's, which would otherwise be lost, is in its notes."""
    flat = _update_batch(beside_trainer)

    def failing_critic_step(batch):
        raise ValueError("critic failed")

    monkeypatch.setattr(beside_trainer, "_critic_step", failing_critic_step)
    monkeypatch.setattr(beside_trainer, "_actor_loss", lambda batch: 1 / 0)
    with pytest.raises(ZeroDivisionError) as raised:
        beside_trainer._update(flat)
    assert any("critic failed" in note for note in raised.value.__notes__)


def test_the_wait_for_the_critics_thread_is_timed_as_a_part_of_its_own(beside_trainer, monkeypatch):
    """``time/critic_wait``: the update's parts account for a critic that finishes after the actor."""
    from semloco.rl.ppo import Stopwatch

    flat = _update_batch(beside_trainer)
    _slow_critic(beside_trainer, monkeypatch, 0.1)
    watch = Stopwatch()
    beside_trainer._update(flat, watch)
    steps = beside_trainer.ppo.epochs * beside_trainer.ppo.minibatches
    assert watch.seconds["critic_wait"] >= 0.5 * 0.1 * steps
    assert watch.seconds["backward"] < 0.05 * steps  # the actor's backward, without the sleep


@pytest.mark.parametrize("extra", [("networks.critic_map_features=actor",), ("networks.critic_map_features=shared",),
                                   ("ppo.critic_beside_actor=false",)])
def test_the_critic_stays_in_the_actors_thread_unless_it_has_a_core_and_an_encoder_of_its_own(extra, one_torch_thread):
    """A critic on the actor's map features reads (and, shared, trains) the actor pass's features."""
    trainer, _ = _tiny_trainer("own", extra)
    try:
        assert trainer._actor_loss is None
    finally:
        trainer.close()


def test_the_critic_stays_in_the_actors_thread_with_several_torch_threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        trainer, _ = _tiny_trainer("own")
        assert trainer._actor_loss is None  # two teams of op threads would share the cores
        trainer.close()
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("critic_maps", ["actor", "shared"])
def test_a_critic_on_the_actors_map_features_trains(critic_maps, one_torch_thread):
    trainer, _ = _tiny_trainer(critic_maps)
    try:
        assert math.isfinite(trainer.iteration()["loss_critic"])
    finally:
        trainer.close()


def test_asynchronous_collection_updates_in_one_thread(one_torch_thread):
    """The collector process keeps the other core busy during the update: no critic thread."""
    trainer, _ = _tiny_trainer("own", workers=1, async_collection=True)
    try:
        assert trainer._actor_loss is None
    finally:
        trainer.close()


@pytest.mark.parametrize("every_minibatch", [False, True])
def test_asynchronous_weights_reach_the_collector_once_per_update_or_every_minibatch(every_minibatch,
                                                                                     one_torch_thread):
    trainer, cfg = _tiny_trainer("own", (f"ppo.weights_every_minibatch={every_minibatch}",),
                                 workers=1, async_collection=True)
    try:
        pushes = []
        push = trainer.collector.update_policy_weights_
        trainer.collector.update_policy_weights_ = lambda *a, **k: pushes.append(1) or push(*a, **k)
        trainer.iteration()
        steps = cfg.ppo.epochs * cfg.ppo.minibatches
        assert len(pushes) == (steps + 1 if every_minibatch else 1)  # + the push at the iteration's end
    finally:
        trainer.close()


def test_trajectory_episodes_join_batches_by_trajectory_id():
    """The asynchronous collector's batches: an episode's return and length summed across batches
    by its trajectory id, whichever process a batch came from."""
    from semloco.rl.ppo import TrajectoryEpisodes

    tr = TrajectoryEpisodes()
    b = lambda x: torch.tensor(x, dtype=torch.bool)  # noqa: E731
    # batch 1 (process A: trajectories 0, 1), 3 steps; trajectory 0 ends (falls) at step 1, 7 follows
    tr.update(torch.tensor([[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]]), b([[0, 1, 0], [0, 0, 0]]), b([[0, 1, 0], [0, 0, 0]]),
              torch.tensor([[0, 0, 7], [1, 1, 1]]))
    # batch 2 (process B: trajectory 2) in between
    tr.update(torch.tensor([[5.0, 5.0]]), b([[0, 1]]), b([[0, 0]]), torch.tensor([[2, 2]]))
    # batch 3 (process A again): trajectory 1 times out at its second step
    tr.update(torch.tensor([[4.0, 4.0], [2.0, 2.0]]), b([[0, 0], [0, 1]]), b([[0, 0], [0, 0]]),
              torch.tensor([[7, 7], [1, 1]]))
    out = tr.pop()
    assert out["episodes"] == 3
    assert out["episode_return"] == pytest.approx((3.0 + 10.0 + 7.0) / 3)
    assert out["episode_length"] == pytest.approx((2 + 2 + 5) / 3)
    assert out["fall_rate"] == pytest.approx(1 / 3)
    assert tr.running == {7: (11.0, 3.0)}


def test_a_stale_batch_is_reweighted_to_the_proximal_policy():
    """Asynchronous collection: the log-probabilities the loss divides by become the learner's
    (the proximal policy's), and each advantage is weighted by π_prox / π_behav, clipped at
    ``max_importance_weight``; a batch the current policy collected is left as it was."""
    trainer, cfg = _tiny_trainer()
    try:
        data = next(trainer._iterator).copy()
        data["next", "reward"] = data["next", "reward"] * cfg.ppo.reward_scale
        trainer.gae(data)
    finally:
        trainer.close()
    key = trainer.loss.tensor_keys.sample_log_prob
    flat = data.reshape(-1).select(*trainer._loss_keys, strict=False).clone()
    fresh = flat.clone()
    metrics = trainer._reweight_to_proximal(fresh, chunk=5)  # chunks need not divide the batch
    torch.testing.assert_close(fresh[key], flat[key], rtol=0, atol=1e-5)  # the acting policy is the learner's
    torch.testing.assert_close(fresh["advantage"], flat["advantage"], rtol=1e-5, atol=1e-6)
    assert metrics["staleness_kl"] == pytest.approx(0.0, abs=1e-5)

    size = flat.shape[0]
    shift = torch.where(torch.arange(size) % 2 == 0, math.log(1.5), math.log(4.0))  # π_prox / π_behav
    stale = flat.clone()
    stale[key] = flat[key] - shift
    metrics = trainer._reweight_to_proximal(stale, chunk=size)
    torch.testing.assert_close(stale[key], flat[key], rtol=0, atol=1e-5)
    weight = torch.where(torch.arange(size) % 2 == 0, 1.5, cfg.ppo.max_importance_weight)[:, None]
    torch.testing.assert_close(stale["advantage"], flat["advantage"] * weight, rtol=1e-4, atol=1e-6)
    assert metrics["importance_weight_clipped"] == pytest.approx(0.5, abs=1 / size)
    assert metrics["importance_weight"] == pytest.approx(float(weight.mean()), rel=1e-5)
    assert metrics["staleness_kl"] == pytest.approx(-float(shift.mean()), rel=1e-4)

    # The learner moved on (its std grew by e^0.3): the proximal log-probabilities are the learner's,
    # computed here from the stored means, and the caller's tensors are not written into.
    with torch.no_grad():
        trainer.log_std_param.add_(0.3)
    moved = flat.clone()
    advantage_before = moved["advantage"]
    expected = torch.distributions.Normal(flat["loc"], flat["scale"] * math.exp(0.3)).log_prob(flat["action"]).sum(-1)
    metrics = trainer._reweight_to_proximal(moved, chunk=7)
    torch.testing.assert_close(moved[key], expected, rtol=1e-5, atol=1e-4)
    weight = (expected - flat[key]).exp().clamp(max=cfg.ppo.max_importance_weight)
    assert not torch.allclose(weight, torch.ones_like(weight), atol=1e-3)
    torch.testing.assert_close(moved["advantage"], flat["advantage"] * weight[:, None], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(advantage_before, flat["advantage"], rtol=0, atol=0)
    assert metrics["importance_weight"] == pytest.approx(float(weight.mean()), rel=1e-5)
    with pytest.raises(ValueError, match="max_importance_weight"):
        PPOConfig(max_importance_weight=0.5)


def test_worker_tasks_give_each_process_its_envs_and_seeds_the_sensor_noise_included():
    from semloco.envs import EnvConfig
    from semloco.perception.noise import SensorConfig
    from semloco.rl.ppo import worker_tasks
    from semloco.rl.task import TaskConfig

    task = TaskConfig(env=EnvConfig(num_envs=8, seed=3), sensor=SensorConfig(seed=5), seed=7)
    parts = worker_tasks(task, 2)
    assert [p.env.num_envs for p in parts] == [4, 4]
    assert [p.seed for p in parts] == [7, 1007]
    assert [p.env.seed for p in parts] == [3, 1003]
    assert [p.sensor.seed for p in parts] == [5, 1005]  # else every process draws the same map noise


@pytest.mark.parametrize("critic_maps", ["own", "actor", "shared"])
def test_the_collector_stores_what_the_learner_reads_as_torchrl_collects_it(critic_maps, monkeypatch):
    """The in-process collector keeps the learner's keys, each equal to the bit to what TorchRL's
    own collector gathers in a trainer of the same config, and drops the rest: the next step's
    policy maps (unless the critic reads them), the root copy of the reward terms, the policy's
    intermediate outputs (v̂; the map features, unless the critic reads them)."""
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    from semloco.rl import ppo

    def plain_collector(self):
        self.env = ppo.make_env(self.task)
        return Collector(self.env, self.policy, frames_per_batch=self.frames_per_batch, total_frames=-1,
                         exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False)

    torch.manual_seed(5)
    ours, _ = _tiny_trainer(critic_maps)
    monkeypatch.setattr(ppo.PPOTrainer, "_make_collector", plain_collector)
    torch.manual_seed(5)
    plain, _ = _tiny_trainer(critic_maps)
    try:
        torch.manual_seed(6)
        data = next(ours._iterator)
        torch.manual_seed(6)
        ref = next(plain._iterator)
        stored = set(data.keys(True, True))
        assert stored < set(ref.keys(True, True))
        for key in stored:
            assert torch.equal(data[key], ref[key]), key
        reads_maps = critic_maps != "own"
        assert (("next", ob.OBS_MAPS) in stored) == reads_maps
        assert ("map_features" in stored) == reads_maps
        for key in (("reward_terms", "primary"), "loc_raw", "lin_vel_estimate"):
            assert key not in stored
        assert (ob.CRITIC_MAPS in stored) == (("next", ob.CRITIC_MAPS) in stored) == (not reads_maps)
        for key in (ob.OBS_MAPS, "action", "action_log_prob", "loc", "scale", ("next", "reward_terms", "primary"),
                    ("next", "truncated")):
            assert key in stored, key
    finally:
        ours.close()
        plain.close()


def test_the_storing_collector_refuses_keys_a_step_lacks_compact_obs_and_no_buffers():
    from semloco.rl.ppo import StoringCollector

    trainer, _ = _tiny_trainer()
    try:
        with pytest.raises(KeyError, match="no_such_key"):
            StoringCollector(trainer.env, trainer.policy, stored_keys=["action", ("next", "no_such_key")],
                             frames_per_batch=trainer.frames_per_batch, total_frames=-1,
                             auto_register_policy_transforms=False)
        with pytest.raises(ValueError, match="compact_obs"):
            StoringCollector(trainer.env, trainer.policy, stored_keys=["action"], compact_obs=True,
                             frames_per_batch=trainer.frames_per_batch, total_frames=-1,
                             auto_register_policy_transforms=False)
        with pytest.raises(ValueError, match="use_buffers"):
            StoringCollector(trainer.env, trainer.policy, stored_keys=["action"], use_buffers=False,
                             frames_per_batch=trainer.frames_per_batch, total_frames=-1,
                             auto_register_policy_transforms=False)
    finally:
        trainer.close()


def test_the_normalisers_learn_the_batch_the_same_with_the_critics_thread_or_without(one_torch_thread):
    """``_update_normalizers`` on fresh statistics: the actor's mean is the batch's mean of O_t's
    vector part (v̂ from the estimator), the critic's that of its inputs; with the critic's thread
    (half of v̂ estimated there) the statistics are the same to the bit."""
    beside, _ = _tiny_trainer("own")
    alone, _ = _tiny_trainer("own", ("ppo.critic_beside_actor=false",))
    try:
        assert beside._critic_beside and not alone._critic_beside
        alone.actor_net.load_state_dict(beside.actor_net.state_dict())
        data = next(beside._iterator).copy()
        proprio = data[ob.OBS_PROPRIO].reshape(-1, ob.PROPRIO_ENV_DIM)
        with torch.no_grad():
            v_hat = alone.actor_net.estimate_velocity(proprio)  # with the statistics before the update
        for trainer in (beside, alone):
            for n in (trainer.actor_net.normalizer, trainer.critic_net.normalizer):
                n.count.zero_()
            trainer._update_normalizers(data)
        a, c = beside.actor_net, beside.critic_net
        parts = [data[k].reshape(-1, data[k].shape[-1]) for k in (ob.OBS_COMMAND, ob.OBS_BEHAVIOUR)]
        assert torch.allclose(a.normalizer.mean, torch.cat(parts + [v_hat, proprio], -1).mean(0), atol=1e-5)
        critic_state = data[ob.CRITIC_STATE].reshape(-1, ob.CRITIC_STATE_DIM)
        assert torch.allclose(c.normalizer.mean, torch.cat(parts + [proprio, critic_state], -1).mean(0), atol=1e-5)
        assert int(a.normalizer.count) == int(c.normalizer.count) == data.numel()
        for mine, theirs in ((a.normalizer, alone.actor_net.normalizer), (c.normalizer, alone.critic_net.normalizer)):
            for name in ("mean", "var", "count"):
                assert torch.equal(getattr(mine, name), getattr(theirs, name)), name
    finally:
        beside.close()
        alone.close()
