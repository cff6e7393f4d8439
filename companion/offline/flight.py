"""One simulated swarm flight, step by step: perception, arrival, safety, the simulator.

Shared by the offline trainer and the evaluator so that both fly exactly the same way. The
policy is outside: :meth:`Flight.step` takes the policy's actions for every UAV.

Arrival decides when a UAV stops searching and holds: ``truth`` uses the simulator's true
distance to the source (training, as the paper's reward does), ``onboard`` the on-board
concentration test that a live flight can use (evaluation "as flown"), with the swarm's
arrival test beside it (``episode.peer_arrival_fraction``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from companion.core.actions import STAY, velocity_setpoints
from companion.core.belief import TrackedBelief, tracked_belief
from companion.core.likelihood_arrival import likelihood_arrival
from companion.core.memory import SearchMemory, search_features
from companion.core.perception import (
    PerceptionConfig,
    build_state,
    onboard_arrived,
    peer_arrived,
    progress_reward,
    reward,
)
from companion.core.search_policies import SearchInputs
from companion.core.step import perception_config, safe_actions
from missions import Mission
from sim_vehicle import Readings, Swarm

ArrivalTest = Literal["truth", "onboard"]


@dataclass(frozen=True)
class StepOutcome:
    """What one decision step did; arrays are (n,)."""

    actions: np.ndarray
    """Actions flown (after arrival holds and the safety filter)."""
    live: np.ndarray
    """The policy was in control at the start of the step (not holding, not crashed)."""
    rewards: np.ndarray
    """Algorithm 2 rewards (the paper's score sums them)."""
    arrived: np.ndarray
    """The UAV was declared arrived on this step (it holds from now on)."""
    arrived_true: np.ndarray
    """Declared arrived on this step and within th_succ of the source (simulation only)."""
    learnable: np.ndarray
    """The policy was in control (not holding, not crashed) and its action was flown."""
    terminated: np.ndarray
    """The UAV's search ended on this step (arrived or crashed)."""
    obs: np.ndarray
    """(n, d) state after the step."""
    episode_over: bool


class Flight:
    """A swarm episode driven by an external policy."""

    def __init__(
        self,
        mission: Mission,
        swarm: Swarm,
        arrival: ArrivalTest = "truth",
    ) -> None:
        self.mission = mission
        self.swarm = swarm
        self.arrival = arrival
        self.n = swarm.n_agents
        self.t = 0
        self.readings: Readings
        self.cfg: PerceptionConfig

    def start(self) -> np.ndarray:
        """Begin an episode; returns the first state (n, d)."""
        self.readings = self.swarm.reset()
        m = self.swarm.map
        self.cfg = perception_config(self.mission, m.arrival_concentration, m.detection_level)
        self.t = 0
        n = self.n
        self.declared = np.zeros(n, dtype=bool)
        self.crashed = np.zeros(n, dtype=bool)
        self.collisions = np.zeros(n, dtype=np.int64)
        self.reached_step = np.full(n, -1, dtype=np.int64)
        self.declared_true = np.zeros(n, dtype=bool)
        self.score = np.zeros(n, dtype=np.float64)
        self.memory = SearchMemory(n, self.cfg.detection_level)
        self.belief: TrackedBelief | None = None
        if self.cfg.state in ("belief", "guided"):
            self.belief = tracked_belief(self.mission, self.cfg)
            self.belief.reset(n)
        self.likelihood = likelihood_arrival(self.mission, self.cfg.arrival_concentration)
        if self.likelihood is not None:
            self.likelihood.reset(n)
        self._note_reached()
        self._declare()
        return self._state()

    @property
    def time_s(self) -> float:
        """Seconds since the episode started."""
        return self.t * self.mission.episode.decision_period

    def _state(self) -> np.ndarray:
        """The state after the latest readings; the memory takes them in first."""
        r = self.readings
        self.memory.update(r.gas, r.positions, self.time_s, ~self.crashed)
        if not self.cfg.n_memory:
            return build_state(r, self.cfg)
        features = search_features(
            self.memory, r.positions, r.wind, self.time_s, self.cfg.arrival_concentration
        )
        if self.belief is not None:
            self.belief.update(SearchInputs(r.gas, r.positions, r.wind, self.time_s, self.live))
            features = np.concatenate(
                [features, self.belief.features(r.positions, self.live)], axis=1
            )
        return build_state(r, self.cfg, features)

    @property
    def live(self) -> np.ndarray:
        """(n,) UAVs under the policy's control."""
        return ~self.declared & ~self.crashed

    def step(self, policy_actions: np.ndarray) -> StepOutcome:
        """Fly one decision period with the policy's actions for every UAV."""
        ep = self.mission.episode
        live = self.live
        wanted = np.where(live, np.asarray(policy_actions, dtype=np.int64), STAY)
        if self.likelihood is not None and self.likelihood.approach:
            wanted = self.likelihood.steer(wanted)  # the last metres (likelihood_approach)
        actions = safe_actions(
            self.mission,
            wanted,
            velocities=self.readings.velocities,
            nearest_offset=self.readings.nearest_offset,
            nearest_clearance=self.readings.nearest_clearance,
            positions=self.readings.positions,
            active=~self.crashed,
        )
        learnable = live & (actions == np.asarray(policy_actions))
        before = self.readings
        self.readings = self.swarm.step(velocity_setpoints(actions, ep.speed))
        self.t += 1
        collided = self.readings.collided & ~self.crashed
        if self.mission.learning.reward == "progress":
            at_target = self.declared
            if self.mission.learning.arrival_paid == "within":
                # Paid by the truth: a stay within th_succ is a stay at the target.
                at_target = at_target | self._within()
            rewards = progress_reward(
                before.source_distance,
                self.readings.source_distance,
                collided,
                at_target,
                actions,
                ep.speed * ep.decision_period,
                self.cfg,
            )
        else:
            rewards = reward(actions, before.gas, collided, self.declared, self.cfg)
        rewards = np.where(self.crashed, 0.0, rewards)
        self.collisions += collided
        was_declared = self.declared.copy()
        if ep.end_on_collision:
            self.crashed |= collided
        self._note_reached()
        self._declare()
        arrived_now = self.declared & ~was_declared & ~self.crashed
        self.score += rewards
        terminated = live & (arrived_now | collided)
        over = self.t >= ep.max_steps or not bool(self.live.any())
        if over and self.t < ep.max_steps:
            # The paper's episodes have a fixed length; ours end once no UAV is searching.
            # The score counts the holding steps that remain, each paid as stay-at-target.
            holding = self.declared & ~self.crashed
            remaining = ep.max_steps - self.t
            self.score += np.where(holding, self.cfg.arrival_reward * remaining, 0.0)
        return StepOutcome(
            actions=actions,
            live=live,
            rewards=rewards,
            arrived=arrived_now,
            arrived_true=arrived_now & self.declared_true,
            learnable=learnable,
            terminated=terminated,
            obs=self._state(),
            episode_over=over,
        )

    def _within(self) -> np.ndarray:
        return self.readings.source_distance <= self.mission.episode.success_threshold

    def _note_reached(self) -> None:
        newly = (self.reached_step < 0) & self._within() & ~self.crashed
        self.reached_step[newly] = self.t

    def _declare(self) -> None:
        likely = np.zeros(self.n, dtype=bool)
        if self.likelihood is not None and (self.arrival == "onboard" or self.likelihood.approach):
            # Also under the truth's arrival with the approach on: it steers from the test.
            r = self.readings
            inputs = SearchInputs(r.gas, r.positions, r.wind, self.time_s, self.live)
            likely = self.likelihood.update(inputs)
        if self.arrival == "truth":
            test = self._within()
        else:
            test = onboard_arrived(self.readings.gas, self.cfg) | self._peer_arrived() | likely
        newly = test & ~self.declared & ~self.crashed
        self.declared |= newly
        self.declared_true[newly] = self._within()[newly]

    def _peer_arrived(self) -> np.ndarray:
        """The swarm's arrival test, with the points each UAV shares (its strongest
        detection, as GAS_HIT carries it in flight) where they reach the arrival level."""
        mem = self.memory
        at_level = np.isfinite(mem.best_time) & (mem.best_level >= self.cfg.arrival_concentration)
        owners = np.flatnonzero(at_level)
        return peer_arrived(
            self.readings.gas, self.readings.positions, mem.best_position[owners], self.cfg, owners
        )

    def success(self) -> np.ndarray:
        """(n,) UAVs within the success threshold of the source now and not crashed."""
        return self._within() & ~self.crashed
