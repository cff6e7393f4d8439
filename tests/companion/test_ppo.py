"""The batched PPO learner: equal to the per-agent loop, masks honoured, and it learns."""

import numpy as np
import pytest
import torch

from companion.core.policy import ActorCritic
from companion.core.ppo import PPO, Batch, PPOConfig, RolloutBuffer
from companion.offline.ppo_reference import PerAgentLoop


def random_batch(m, b, d, rng, valid=None):
    t = lambda x, dt=torch.float32: torch.as_tensor(x, dtype=dt)  # noqa: E731
    return Batch(
        obs=t(rng.standard_normal((m, b, d))),
        actions=t(rng.integers(0, 27, (m, b)), torch.int64),
        logprobs=t(np.full((m, b), -np.log(27.0))),
        values=t(rng.standard_normal((m, b)) * 0.1),
        advantages=t(rng.standard_normal((m, b))),
        returns=t(rng.standard_normal((m, b))),
        valid=t(np.ones((m, b), bool) if valid is None else valid, torch.bool),
    )


@pytest.mark.parametrize("max_grad_norm", [None, 0.05])
def test_batched_update_equals_per_agent_loop(max_grad_norm):
    # One minibatch per epoch, so the sample order cannot matter: the two must agree.
    rng = np.random.default_rng(0)
    cfg = PPOConfig(minibatch_size=8, epochs=3, max_grad_norm=max_grad_norm)
    batched = ActorCritic(3, 6, 27, (16, 16), (16, 16), seed=1)
    loop = PerAgentLoop.copy_of(batched, cfg)
    valid = np.ones((3, 8), bool)
    valid[1, 5:] = False
    batch = random_batch(3, 8, 6, rng, valid)
    PPO(batched, cfg).update(batch)
    loop.update(batch)
    for i, model in enumerate(loop.models):
        got, want = batched.get_weights(i), model.get_weights(0)
        for name in want:
            np.testing.assert_allclose(got[name], want[name], rtol=1e-4, atol=1e-6, err_msg=name)


def test_agent_without_valid_samples_is_not_moved():
    rng = np.random.default_rng(1)
    policy = ActorCritic(2, 4, 27, (8,), (8,), seed=0)
    before = policy.get_weights(1)
    valid = np.ones((2, 10), bool)
    valid[1] = False
    PPO(policy, PPOConfig()).update(random_batch(2, 10, 4, rng, valid))
    after = policy.get_weights(1)
    for name in before:
        np.testing.assert_array_equal(before[name], after[name])
    assert any(not np.array_equal(policy.get_weights(0)[k], before[k]) for k in before)


def test_agents_learn_independently():
    # Agent 0 is rewarded for action 3, agent 1 for action 7, from the same states.
    torch.manual_seed(0)
    rng = np.random.default_rng(2)
    policy = ActorCritic(2, 4, 27, (32,), (32,), seed=0)
    learner = PPO(policy, PPOConfig(learning_rate=3e-3, max_grad_norm=None))
    gen = torch.Generator().manual_seed(0)
    buf = RolloutBuffer(20, 2, 4)
    for _ in range(40):
        buf.reset()
        for _ in range(20):
            obs = rng.standard_normal((2, 4)).astype(np.float32)
            a, lp, v = policy.act(obs, gen)
            r = np.array([a[0] == 3, a[1] == 7], float)
            buf.add(obs, a, lp, v, r, np.ones(2, bool), np.ones(2, bool))
        learner.update(buf.batch(np.zeros(2), learner.cfg))
    obs = rng.standard_normal((2, 4)).astype(np.float32)
    greedy = policy.act(obs, gen, greedy=True)[0]
    assert list(greedy) == [3, 7]


def test_weights_round_trip_and_shape_errors():
    policy = ActorCritic(2, 16, 27, seed=0)
    assert policy.n_parameters_per_agent() == 279_068  # Table 3: 16-256-256-256 actor and critic
    w = policy.get_weights(0)
    assert w["actor.0.weight"].shape == (256, 16) and w["actor.3.weight"].shape == (27, 256)
    policy.set_weights(1, w)
    for k, v in policy.get_weights(1).items():
        np.testing.assert_array_equal(v, w[k])
    bad = dict(w)
    bad["critic.0.bias"] = np.zeros(3, np.float32)
    with pytest.raises(ValueError, match=r"critic\.0\.bias"):
        policy.set_weights(0, bad)
    with pytest.raises(ValueError, match="missing"):
        policy.set_weights(0, {k: v for k, v in w.items() if k != "actor.0.weight"})


def test_the_clip_norm_of_a_vanishing_gradient_is_zero_not_nan():
    # Inputs nearly alike and output gradients that cancel in pairs: the weight gradient
    # X^T D is ~0 and the Gram sum behind deferred_sq_norms rounds below zero (in about
    # half of such draws); its square root, the clip norm, was NaN, and a whole wind_plume
    # run's critic went NaN with it.
    torch.manual_seed(0)
    policy = ActorCritic(1, 16, 27, (4,), (4,), seed=0)
    net = policy.critic
    net.deferred = []
    rounded_below = 0
    for _ in range(20):
        net.deferred.clear()
        x = torch.randn(1, 1, 16) * 10 + 1e-4 * torch.randn(1, 8, 16)
        half = torch.randn(1, 4, 4)
        dy = torch.cat([half, -half], dim=1) + 1e-7 * torch.randn(1, 8, 4)
        net.deferred.append((0, x, dy))
        gram = torch.bmm(x, x.transpose(1, 2)) * torch.bmm(dy, dy.transpose(1, 2))
        rounded_below += int(gram.sum() + dy.sum(dim=1).square().sum() < 0)
        sq = net.deferred_sq_norms()
        assert sq.item() >= 0.0
        assert torch.isfinite(sq.sqrt()).all()
    assert rounded_below > 0  # the case this guards against did occur


def test_deferred_gradients_equal_autograd_and_norms_are_exact():
    torch.manual_seed(0)
    policy = ActorCritic(3, 6, 27, (16, 8), (16,), seed=2)
    x = torch.randn(3, 5, 6)
    target = torch.randn(3, 5, 27)

    def loss_of(p):
        return ((p.actor(x) - target) ** 2).sum()

    loss_of(policy).backward()  # plain autograd
    plain = [w.grad.clone() for w in policy.actor.parameters()]
    for w in policy.actor.parameters():
        w.grad = None
    policy.actor.deferred = []
    loss_of(policy).backward()
    sq = policy.actor.deferred_sq_norms()
    policy.actor.write_grads()
    for want, w in zip(plain, policy.actor.parameters(), strict=True):
        torch.testing.assert_close(w.grad, want)
    per_model = sum(g.flatten(1).pow(2).sum(dim=1) for g in plain)
    torch.testing.assert_close(sq, per_model)
