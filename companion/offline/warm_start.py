"""Warm start: the actor-critic imitates a classical search before PPO trains it
(``learning.warm_start``: ``infotaxis``, or ``gradient`` following).

PPO with the paper's small batches takes hundreds of episodes to learn to follow the
``guided`` state's infotaxis heading, and the intermittent plume's rare hits make those
episodes expensive. A warm start first flies ``warm_start_episodes`` offline episodes with
infotaxis itself (own belief, 4 m cells: on the ``guided`` state, the state's own infotaxis),
recording each live UAV's state, infotaxis's action and the learner's discounted return
(the progress reward and the arrival value, as PPO is paid). Then it fits one actor-critic
by supervised learning: the actor to infotaxis's actions (cross-entropy with label
smoothing, so PPO still explores), the critic to the returns. Every UAV's model starts from
the fit; PPO then improves on infotaxis with the reward it optimizes (docs/perception.md).
``gradient`` does the same with gradient following (the move best aligned with the sensed
gradient, as ``companion evaluate --policy gradient``): in the isotropic plume, where that
rule is all but optimal, PPO then starts from it instead of rediscovering it.

The demonstration flights use their own world seed stream, so the warm start changes
nothing else of a run. Training remains offline and simulation only (the returns need the
true distance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from companion.core.belief import BeliefSettings
from companion.core.infotaxis import GuidedBelief, Infotaxis, InfotaxisSettings
from companion.core.policy import ActorCritic
from companion.core.search_policies import SearchArena, SearchInputs
from companion.core.step import (
    arrival_value,
    gradient_actions,
    learner_rewards,
    make_policy,
    paid_arrivals,
)
from companion.offline.flight import Flight
from fedserver import NamedArrays
from missions import Mission
from sim_vehicle import Swarm

__all__ = ["Demonstrations", "demonstrations", "fit", "warm_start"]

_WARM_STREAM = 0x57A2


@dataclass(frozen=True)
class Demonstrations:
    """Infotaxis's flights, one row per live UAV step."""

    obs: np.ndarray
    """(N, d) float32 states."""
    actions: np.ndarray
    """(N,) infotaxis's actions."""
    returns: np.ndarray
    """(N,) discounted returns of the learner's rewards from that step on."""
    success: float
    """Share of UAVs within th_succ at their episode's end."""


def _expert(mission: Mission, flight: Flight, seed: int) -> Infotaxis:
    cfg = flight.cfg
    arena = SearchArena.of(mission, cfg, flight.swarm.map.noise_std)
    cells = BeliefSettings(cells=25)  # the guided state's belief grid
    return Infotaxis(arena, mission, seed=seed, settings=InfotaxisSettings(belief=cells))


def demonstrations(
    mission: Mission, episodes: int, seed: int, expert: str = "infotaxis"
) -> Demonstrations:
    """Fly ``episodes`` episodes with the ``expert`` (``infotaxis`` or ``gradient``) on
    ``mission`` (new maps every episode, the training arrival test) and record them."""
    if expert not in ("infotaxis", "gradient"):
        raise ValueError(f"warm start: unknown expert {expert!r}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, _WARM_STREAM]))
    world = mission.world.model_copy(update={"map_change_period": 1})
    mission = mission.model_copy(update={"world": world})
    swarm = Swarm(mission, rng)
    flight = Flight(mission, swarm, arrival=mission.learning.train_arrival)
    gamma = mission.learning.gamma
    worth = arrival_value(mission.learning)
    obs_rows: list[np.ndarray] = []
    act_rows: list[np.ndarray] = []
    ret_rows: list[np.ndarray] = []
    successes = []
    for _ in range(episodes):
        obs = flight.start()
        # The guided state's own infotaxis already chose; other states fly one beside.
        guided = flight.belief if isinstance(flight.belief, GuidedBelief) else None
        searcher = None
        if expert == "infotaxis" and guided is None:
            searcher = _expert(mission, flight, int(rng.integers(2**31)))
            searcher.reset(flight.n)
        trajectory: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        over = False
        while not over:
            r = flight.readings
            if expert == "gradient":
                actions = gradient_actions(r.gas, flight.cfg)
            elif searcher is None:
                assert guided is not None
                actions = guided.moves.copy()
            else:
                inputs = SearchInputs(r.gas, r.positions, r.wind, flight.time_s, flight.live)
                actions = searcher.act(inputs)
            out = flight.step(actions)
            paid = paid_arrivals(mission.learning, out.arrived, out.arrived_true)
            rewards = learner_rewards(out.rewards, paid, worth)
            trajectory.append((obs, out.actions, rewards, out.learnable))
            obs, over = out.obs, out.episode_over
        successes.append(flight.success())
        ret = np.zeros(flight.n)
        returns = []
        for _, _, rewards, _ in reversed(trajectory):
            ret = rewards + gamma * ret
            returns.append(ret.copy())
        returns.reverse()
        for (o, a, _, valid), g in zip(trajectory, returns, strict=True):
            obs_rows.append(o[valid])
            act_rows.append(a[valid])
            ret_rows.append(g[valid])
    return Demonstrations(
        obs=np.concatenate(obs_rows).astype(np.float32),
        actions=np.concatenate(act_rows).astype(np.int64),
        returns=np.concatenate(ret_rows).astype(np.float32),
        success=float(np.concatenate(successes).mean()),
    )


def fit(
    policy: ActorCritic,
    demos: Demonstrations,
    *,
    epochs: int,
    seed: int,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    label_smoothing: float = 0.1,
) -> dict[str, float]:
    """Fit agent 0 of ``policy`` to ``demos`` (actor: cross-entropy, critic: squared error);
    returns the final accuracy of the actor's argmax and the critic's RMS error."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.as_tensor(demos.obs).unsqueeze(0)
    actions = torch.as_tensor(demos.actions)
    returns = torch.as_tensor(demos.returns)
    with torch.no_grad():
        # The critic starts at the returns' mean: its output layer's steps of the learning
        # rate alone take hundreds of updates to reach returns of ~100 (an arrival's worth).
        policy.critic.biases[-1][0].fill_(float(returns.mean()))
    params = [*policy.actor.parameters(), *policy.critic.parameters()]
    opt = torch.optim.Adam(params, lr=learning_rate)
    n = demos.actions.size
    for _ in range(epochs):
        order = torch.randperm(n, generator=gen)
        for start in range(0, n, batch_size):
            idx = order[start : start + batch_size]
            logits, values = policy.logits_and_values(obs[:, idx])
            loss = F.cross_entropy(logits[0], actions[idx], label_smoothing=label_smoothing)
            loss = loss + 0.5 * F.mse_loss(values[0], returns[idx]) / max(float(returns.var()), 1.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        logits, values = policy.logits_and_values(obs)
        accuracy = float((logits[0].argmax(-1) == actions).float().mean())
        rms = float(torch.sqrt(F.mse_loss(values[0], returns)))
    return {"accuracy": accuracy, "value_rms": rms}


def warm_start(mission: Mission, obs_dim: int, seed: int) -> tuple[NamedArrays, dict[str, float]]:
    """The warm-started weights for ``mission`` (``learning.warm_start_*``) and what the
    fit reached (demonstrations' success, samples, accuracy, value error)."""
    lc = mission.learning
    demos = demonstrations(mission, lc.warm_start_episodes, seed, lc.warm_start)
    if demos.obs.shape[1] != obs_dim:
        raise ValueError(f"warm start: states of {demos.obs.shape[1]} values, expected {obs_dim}")
    policy = make_policy(mission, 1, obs_dim, seed)
    with torch.enable_grad():
        report = fit(policy, demos, epochs=lc.warm_start_epochs, seed=seed)
    report.update(demo_success=demos.success, samples=float(demos.actions.size))
    return policy.get_weights(0), report
