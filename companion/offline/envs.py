"""The gas search as a PettingZoo parallel environment and a single-agent Gymnasium one.

For training with other libraries (Stable-Baselines3, RLlib, CleanRL, ...) on our world and
perception. Both views step one :class:`~companion.offline.flight.Flight`, so state, reward,
arrival, the safety filter and the simulator are exactly the offline trainer's.

- :class:`GasSearchParallelEnv`: the swarm, agents ``uav_0`` .. ``uav_{n-1}``. A UAV that
  arrives or crashes is terminated and leaves ``agents``; at the time limit every UAV still
  searching is truncated.
- :class:`GasSearchEnv`: one UAV alone in the mission's world (a swarm of one), also
  registered with Gymnasium as :data:`ENV_ID`: ``gymnasium.make("companion.offline.envs:"
  + ENV_ID, mission="quick")`` imports this module and builds it.

Rewards are Algorithm 2's. An arrived UAV holds and would earn ``arrival_reward`` on every
later step, but those steps are not the policy's, so its trajectory ends at arrival;
``arrival_bonus="absorbing"`` (the default, as in :mod:`companion.offline.train`) pays their
discounted sum ``gamma * arrival_reward / (1 - gamma)`` on the arrival step, and ``"paper"``
pays Algorithm 2 alone, which makes orbiting the source worth more than arriving.

Observations are float32 in [-1, 1] (the paper's state, n_sensors + 4 values), the extended
state's last two values in [0, 1]. Infos carry the simulation-only ground truth
``source_distance`` and ``arrived``; step infos also ``collided`` and ``action_flown`` (the
action after the separation rule). ``flight`` exposes the underlying Flight (readings,
perception config) for baselines and diagnostics.

This is the only module that imports gymnasium and pettingzoo (the ``envs`` extra).
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium
import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from pettingzoo import ParallelEnv

from companion.core.actions import N_ACTIONS, STAY
from companion.core.step import (
    arrival_value,
    learner_rewards,
    paid_arrivals,
    perception_config,
)
from companion.offline.flight import ArrivalTest, Flight
from missions import Mission, load_mission
from sim_vehicle import Swarm

ArrivalBonus = Literal["absorbing", "paper"]
Observation = npt.NDArray[np.float32]

ENV_ID = "frl_swarm/GasSearch-v0"
"""Gymnasium id of :class:`GasSearchEnv`; keyword arguments of ``make`` go to it."""

_ARRIVAL_TESTS = ("truth", "onboard")
_ARRIVAL_BONUSES = ("absorbing", "paper")
# The extended state's proximity and gas-level features lie in [0, 1] (perception.py).
_EXTENDED_FEATURES = 2
# Redraws of the start before the single-agent view gives up on a UAV that starts arrived.
_MAX_START_DRAWS = 100


def _observation_space(mission: Mission) -> spaces.Box[np.float32]:
    # state_size does not depend on the arrival concentration; any placeholder will do.
    cfg = perception_config(mission, arrival_concentration=1.0)
    low = np.full(cfg.state_size, -1.0, dtype=np.float32)
    if cfg.state != "paper":
        first = cfg.n_sensors + 4
        low[first : first + _EXTENDED_FEATURES] = 0.0
    return spaces.Box(low=low, high=np.ones_like(low), dtype=np.float32)


class GasSearchParallelEnv(ParallelEnv):
    """The swarm's gas search, every UAV an agent, under the PettingZoo Parallel API."""

    metadata: dict[str, Any] = {"name": "gas_search_v0", "render_modes": []}  # noqa: RUF012 (the APIs name it)
    render_mode: str | None = None

    def __init__(
        self,
        mission: Mission | str = "paper_gas_search",
        n_agents: int | None = None,
        arrival: ArrivalTest = "truth",
        *,
        arrival_bonus: ArrivalBonus = "absorbing",
        gamma: float | None = None,
    ) -> None:
        """``mission``: a Mission or a bundled name / path; ``n_agents``: default the
        mission's swarm size; ``arrival``: ground truth (training) or the on-board test;
        ``gamma``: discount of the absorbing arrival value, default the mission's."""
        self.mission = mission if isinstance(mission, Mission) else load_mission(mission)
        if arrival not in _ARRIVAL_TESTS:
            raise ValueError(f"arrival: expected one of {_ARRIVAL_TESTS}, got {arrival!r}")
        if arrival_bonus not in _ARRIVAL_BONUSES:
            raise ValueError(
                f"arrival_bonus: expected one of {_ARRIVAL_BONUSES}, got {arrival_bonus!r}"
            )
        n = self.mission.swarm.n_uavs if n_agents is None else n_agents
        if n < 1:
            raise ValueError(f"n_agents: need at least one UAV, got {n}")
        gamma = self.mission.learning.gamma if gamma is None else gamma
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma: expected a discount in [0, 1), got {gamma}")
        self.arrival: ArrivalTest = arrival
        self.arrival_bonus: ArrivalBonus = arrival_bonus
        self.gamma = gamma
        self.possible_agents: list[str] = [f"uav_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        # One space object per agent, the same on every call (seeding one seeds that agent).
        self.observation_spaces = {
            a: _observation_space(self.mission) for a in self.possible_agents
        }
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        learning = self.mission.learning.model_copy(update={"gamma": gamma})
        self._arrival_value = arrival_value(learning) if arrival_bonus == "absorbing" else 0.0
        self._flight: Flight | None = None

    def observation_space(self, agent: str) -> spaces.Box[np.float32]:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete[np.int64]:
        return self.action_spaces[agent]

    @property
    def flight(self) -> Flight:
        """The episode being flown (readings, perception config, score)."""
        if self._flight is None:
            raise RuntimeError("GasSearchParallelEnv: call reset() first")
        return self._flight

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Observation], dict[str, dict[str, Any]]]:
        """Start an episode; a seed starts a fresh world from ``default_rng(seed)``.

        Without a seed the next episode of the current world follows (its map changes on
        the mission's schedule), so seeding once makes every later episode reproducible.
        ``options`` are accepted and unused. A UAV that starts arrived is not an agent.
        """
        if seed is not None or self._flight is None:
            swarm = Swarm(self.mission, np.random.default_rng(seed), n_agents=self.max_num_agents)
            self._flight = Flight(self.mission, swarm, arrival=self.arrival)
        flight = self._flight
        obs = flight.start()
        distance = flight.readings.source_distance
        self.agents = [a for a in self.possible_agents if flight.live[self._index[a]]]
        observations = {a: obs[self._index[a]].copy() for a in self.agents}
        infos = {
            a: {"source_distance": float(distance[self._index[a]]), "arrived": False}
            for a in self.agents
        }
        return observations, infos

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, Observation],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Fly one decision period; ``actions`` maps every agent in ``agents`` to 0..26.

        Actions for agents that are done are ignored. The returned dicts hold the agents
        that acted; the done ones leave ``agents``.
        """
        flight = self.flight
        if not self.agents:
            raise RuntimeError("GasSearchParallelEnv.step: the episode is over; call reset()")
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise ValueError(f"actions: unknown agents {unknown}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: no action for live agents {missing}")
        policy_actions = np.full(flight.n, STAY, dtype=np.int64)
        for agent in self.agents:
            action = int(actions[agent])
            if not 0 <= action < N_ACTIONS:
                raise ValueError(f"actions: {agent}: expected 0..{N_ACTIONS - 1}, got {action}")
            policy_actions[self._index[agent]] = action
        out = flight.step(policy_actions)
        # Out of the search now: arrived or crashed. With episode.end_on_collision off a
        # collision is only a penalty and the UAV flies on, unlike the trainer's trajectory
        # cut (an agent removed from a PettingZoo episode cannot come back).
        done = out.live & ~flight.live
        paid = paid_arrivals(self.mission.learning, out.arrived, out.arrived_true)
        rewards = learner_rewards(out.rewards, paid, self._arrival_value)
        distance = flight.readings.source_distance
        collided = flight.readings.collided
        observations: dict[str, Observation] = {}
        reward_of: dict[str, float] = {}
        terminations: dict[str, bool] = {}
        truncations: dict[str, bool] = {}
        infos: dict[str, dict[str, Any]] = {}
        for agent in self.agents:
            i = self._index[agent]
            observations[agent] = out.obs[i].copy()
            reward_of[agent] = float(rewards[i])
            terminations[agent] = bool(done[i])
            truncations[agent] = out.episode_over and not done[i]
            infos[agent] = {
                "source_distance": float(distance[i]),
                "arrived": bool(out.arrived[i]),
                "collided": bool(collided[i]),
                "action_flown": int(out.actions[i]),
            }
        self.agents = [a for a in self.agents if not (terminations[a] or truncations[a])]
        return observations, reward_of, terminations, truncations, infos

    def render(self) -> None:
        """No rendering (``render_modes`` is empty)."""
        return None

    def close(self) -> None:
        """Nothing to release."""


class GasSearchEnv(gymnasium.Env[Observation, np.int64]):
    """One UAV searching alone in the mission's world, under the Gymnasium API."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (the APIs name it)

    def __init__(
        self,
        mission: Mission | str = "paper_gas_search",
        arrival: ArrivalTest = "truth",
        *,
        arrival_bonus: ArrivalBonus = "absorbing",
        gamma: float | None = None,
    ) -> None:
        """The arguments are :class:`GasSearchParallelEnv`'s, with a swarm of one."""
        self.swarm_env = GasSearchParallelEnv(
            mission, n_agents=1, arrival=arrival, arrival_bonus=arrival_bonus, gamma=gamma
        )
        self._agent = self.swarm_env.possible_agents[0]
        self.mission = self.swarm_env.mission
        self.observation_space = self.swarm_env.observation_space(self._agent)
        self.action_space = self.swarm_env.action_space(self._agent)

    @property
    def flight(self) -> Flight:
        """The episode being flown (readings, perception config, score)."""
        return self.swarm_env.flight

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        """Start an episode (seeding as :meth:`GasSearchParallelEnv.reset`).

        A UAV that starts arrived has nothing to do; the start is drawn again.
        """
        super().reset(seed=seed)
        obs, infos = self.swarm_env.reset(seed=seed, options=options)
        for _ in range(_MAX_START_DRAWS):
            if self._agent in obs:
                return obs[self._agent], infos[self._agent]
            obs, infos = self.swarm_env.reset(options=options)
        raise RuntimeError(
            f"GasSearchEnv.reset: the UAV started arrived {_MAX_START_DRAWS} times; is "
            f"swarm.min_source_distance below episode.success_threshold?"
        )

    def step(
        self, action: int | np.integer[Any]
    ) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        obs, rewards, terminations, truncations, infos = self.swarm_env.step({self._agent: action})
        a = self._agent
        return obs[a], rewards[a], terminations[a], truncations[a], infos[a]


if ENV_ID not in gymnasium.registry:
    # The env truncates at episode.max_steps itself: no TimeLimit wrapper.
    gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:GasSearchEnv")
