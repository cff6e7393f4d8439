"""GAE against hand-computed values (after SB3's tests/test_gae.py)."""

import numpy as np
import pytest

from companion.core.ppo import compute_gae


def hand_gae(rewards, values, dones, last_value, gamma, lam, trunc=None):
    """Plain-Python GAE for one agent, written from the definition."""
    T = len(rewards)
    r = list(rewards)
    if trunc is not None:
        r = [r[t] + gamma * trunc[t] for t in range(T)]
    adv = [0.0] * T
    for t in range(T):
        total, discount = 0.0, 1.0
        for k in range(t, T):
            next_v = 0.0 if dones[k] else (values[k + 1] if k + 1 < T else last_value)
            delta = r[k] + gamma * next_v - values[k]
            total += discount * delta
            if dones[k]:
                break
            discount *= gamma * lam
        adv[t] = total
    return np.array(adv)


@pytest.mark.parametrize("gamma", [0.99, 0.5])
@pytest.mark.parametrize("lam", [0.95, 0.0, 1.0])
@pytest.mark.parametrize(
    "dones", [[0, 0, 0, 0, 0], [0, 1, 0, 0, 0], [1, 0, 0, 1, 0], [0, 0, 0, 0, 1]]
)
def test_gae_matches_definition(gamma, lam, dones):
    rewards = np.array([1.0, -0.5, 0.2, 2.0, 0.1])
    values = np.array([0.3, 0.1, -0.2, 0.5, 0.4])
    last = 0.7
    adv, ret = compute_gae(
        rewards[:, None],
        values[:, None],
        np.array(dones, bool)[:, None],
        np.array([last]),
        gamma,
        lam,
    )
    expected = hand_gae(rewards, values, dones, last, gamma, lam)
    np.testing.assert_allclose(adv[:, 0], expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ret[:, 0], expected + values, rtol=1e-12, atol=1e-12)


def test_advantages_do_not_leak_across_an_episode_end():
    # A huge reward right after an episode end must not change the earlier episode's advantages.
    rewards = np.array([[0.0], [0.0], [100.0]])
    values = np.zeros((3, 1))
    dones = np.array([[0], [1], [0]], bool)
    adv, _ = compute_gae(rewards, values, dones, np.zeros(1), 0.99, 0.95)
    assert adv[0, 0] == 0.0 and adv[1, 0] == 0.0
    assert adv[2, 0] == 100.0


def test_time_limit_cut_off_bootstraps_from_the_next_state_value():
    rewards = np.array([[1.0], [1.0]])
    values = np.array([[0.5], [0.5]])
    dones = np.array([[0], [1]], bool)  # cut by the time limit after step 1
    trunc = np.array([[0.0], [10.0]])  # V(s_cut) = 10
    adv, _ = compute_gae(rewards, values, dones, np.zeros(1), 0.9, 1.0, trunc)
    expected = hand_gae([1.0, 1.0], [0.5, 0.5], [0, 1], 0.0, 0.9, 1.0, trunc=[0.0, 10.0])
    np.testing.assert_allclose(adv[:, 0], expected)
    # Without the bootstrap the last advantage would be 1 - 0.5 = 0.5; with it, 1 + 9 - 0.5.
    assert adv[1, 0] == pytest.approx(9.5)


def test_agents_are_independent_columns():
    rng = np.random.default_rng(0)
    rewards, values = rng.standard_normal((6, 3)), rng.standard_normal((6, 3))
    dones = rng.random((6, 3)) < 0.3
    last = rng.standard_normal(3)
    adv, _ = compute_gae(rewards, values, dones, last, 0.99, 0.95)
    for i in range(3):
        np.testing.assert_allclose(
            adv[:, i], hand_gae(rewards[:, i], values[:, i], dones[:, i], last[i], 0.99, 0.95)
        )
