"""One decision step for training and flight: an offline trajectory replayed through the live
agent gives the same states, actions flown and rewards.

The offline episode (``companion.offline.flight.Flight``, the trainer's and the evaluator's) flies a
swarm of four, started 3 m apart, with the safety rules on; every step's readings are
recorded. Then each UAV's readings, with the other UAVs as the neighbours its payload would
report (each on the move it is on), go through the live agent's own methods
(``Agent.observe``, ``Agent.safe_action``, ``Agent.move_reward``): the state, the action
flown after the safety rules, the move's reward and the learner's reward must be the
offline ones (the states and actions to the bit, the rewards to rounding: BLAS may sum a
batch of four in another order than a batch of one)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from telemetryhelpers import FLYING

from companion.core.actions import STAY, velocity_setpoints
from companion.core.step import arrival_value, gradient_actions, learner_rewards, safe_actions
from companion.offline.flight import Flight
from companion.onboard.agent import Agent, FlyOptions, LiveReadings
from companion.onboard.link import MavlinkLink, Telemetry
from missions import load_mission
from sim_vehicle import Swarm

RULES = {"safety.separation_rule": True, "safety.obstacle_rule": True, "swarm.spacing": 3.0}
"""The rules on, and the swarm started close (3 m apart), so that the rules have work."""


@dataclass(frozen=True)
class Recorded:
    """One offline step for the whole swarm: the readings it decided on and what happened."""

    positions: np.ndarray
    velocities: np.ndarray
    gas: np.ndarray
    nearest_offset: np.ndarray
    nearest_clearance: np.ndarray
    obs: np.ndarray
    live: np.ndarray
    crashed: np.ndarray
    wanted: np.ndarray
    intended: np.ndarray
    """Each UAV's move after its own obstacle rule: what the others' separation rule
    predicts it on (offline all decide at once; live, a neighbour reports the move)."""
    flown: np.ndarray
    rewards: np.ndarray
    learner: np.ndarray
    arrived_now: np.ndarray


def fly_offline(seed: int, n: int = 4) -> tuple[list[Recorded], Flight]:
    # The map's arrival level, fixed in the mission for the agent (which has no map).
    probe = Swarm(load_mission("quick", RULES), np.random.default_rng(seed), n)
    probe.reset()
    mission = load_mission(
        "quick", {**RULES, "episode.arrival_concentration": probe.map.arrival_concentration}
    )
    flight = Flight(mission, Swarm(mission, np.random.default_rng(seed), n), arrival="onboard")
    obs = flight.start()
    worth = arrival_value(mission.learning)
    alone = load_mission("quick", {**RULES, "safety.separation_rule": False})
    steps: list[Recorded] = []
    rng = np.random.default_rng(seed)
    over = False
    while not over:
        r = flight.readings
        # Gradient following with some random moves, so that the rules have work to do.
        wanted = gradient_actions(r.gas, flight.cfg)
        wanted = np.where(rng.random(n) < 0.5, rng.integers(0, 27, n), wanted)
        crashed, live = flight.crashed.copy(), flight.live.copy()
        intended = safe_actions(
            alone,
            np.where(live, wanted, STAY),
            velocities=r.velocities,
            nearest_offset=r.nearest_offset,
            nearest_clearance=r.nearest_clearance,
            positions=r.positions,
            active=~crashed,
        )
        out = flight.step(wanted)
        steps.append(
            Recorded(
                positions=r.positions.copy(),
                velocities=r.velocities.copy(),
                gas=r.gas.copy(),
                nearest_offset=r.nearest_offset.copy(),
                nearest_clearance=r.nearest_clearance.copy(),
                obs=obs,
                live=live,
                crashed=crashed,
                wanted=wanted,
                intended=intended,
                flown=out.actions,
                rewards=out.rewards,
                learner=learner_rewards(out.rewards, out.arrived, worth),
                arrived_now=out.arrived,
            )
        )
        obs, over = out.obs, out.episode_over
    return steps, flight


def telemetry(step: Recorded, k: int, speed: float) -> Telemetry:
    """What UAV k's link would report: its position and velocity, the others as neighbours
    (the crashed ones are out), each moving at the velocity of the move it is on."""
    others = [j for j in range(step.positions.shape[0]) if j != k and not step.crashed[j]]
    moves = velocity_setpoints(step.intended[others], speed) if others else np.zeros((0, 3))
    return replace(
        FLYING,
        pos_enu=step.positions[k],
        vel_enu=step.velocities[k],
        gas=step.gas[k],
        nearest_offset=step.nearest_offset[k],
        nearest_clearance=float(step.nearest_clearance[k]),
        neighbours=step.positions[others].reshape(-1, 3),
        neighbour_velocities=moves.reshape(-1, 3),
    )


def readings(step: Recorded, k: int) -> LiveReadings:
    return LiveReadings(
        gas=step.gas[k][None, :],
        nearest_offset=step.nearest_offset[k][None, :],
        nearest_clearance=step.nearest_clearance[k : k + 1],
    )


@pytest.mark.parametrize("seed", [3, 5, 12])
def test_an_offline_trajectory_replayed_through_the_live_agent_gives_the_same_decisions(
    seed: int,
) -> None:
    steps, flight = fly_offline(seed)
    mission = flight.mission
    link = MavlinkLink("udpin:127.0.0.1:0", mission)  # a real link, never connected
    try:
        agent = Agent(link, mission, FlyOptions(decision_period_s=1.0))
        checked = rules_changed = 0
        for t, step in enumerate(steps):
            for k in np.flatnonzero(step.live):
                state, _ = agent.observe(readings(step, k))
                np.testing.assert_array_equal(state[0], step.obs[k])
                tel = telemetry(step, int(k), mission.episode.speed)
                flown = agent.safe_action(int(step.wanted[k]), readings(step, k), tel)
                assert flown == step.flown[k], (t, k)
                rules_changed += int(flown != step.wanted[k])
                if t + 1 < len(steps):  # the move's reward, from the next readings
                    nxt = steps[t + 1]
                    r, _ = agent.move_reward((flown, step.gas[k][None, :]), readings(nxt, k))
                    # Equal to rounding: a (3, k) and a (1, k) matmul may sum in another order.
                    assert r == pytest.approx(step.rewards[k], rel=1e-12, abs=1e-15), (t, k)
                    _, arrived = agent.observe(readings(nxt, k))
                    assert arrived == step.arrived_now[k], (t, k)
                    paid = learner_rewards(
                        np.array([r]), np.array([arrived]), arrival_value(mission.learning)
                    )
                    assert paid[0] == pytest.approx(step.learner[k], rel=1e-12, abs=1e-15)
                checked += 1
    finally:
        link.close()

    assert checked >= 30
    assert rules_changed >= 1, "the safety rules never acted: the replay proved little"


def test_a_move_that_collides_is_paid_the_collision_penalty_in_place_of_its_reward() -> None:
    """As offline (Algorithm 2): the penalty replaces the move's reward, it is not added to
    it (the live learner used to add it, and learned another objective)."""
    mission = load_mission("quick", RULES)
    link = MavlinkLink("udpin:127.0.0.1:0", mission)
    try:
        agent = Agent(link, mission, FlyOptions(decision_period_s=1.0))
        gas = np.linspace(1.0, 2.0, agent.cfg.n_sensors)[None, :]
        touching = LiveReadings(gas, np.array([[0.4, 0.0, 0.0]]), np.array([0.4]))
        clear = LiveReadings(gas, np.array([[5.0, 0.0, 0.0]]), np.array([5.0]))

        hit, collided = agent.move_reward((5, gas), touching)
        fine, not_collided = agent.move_reward((5, gas), clear)
    finally:
        link.close()

    assert collided and not not_collided
    assert hit == mission.learning.collision_reward
    assert fine != hit and abs(fine) <= 1.0


def test_an_arrived_uav_moves_out_of_a_neighbours_landing_column() -> None:
    """LAND comes straight down: an arrived UAV with a neighbour within min_separation
    horizontally, above or below it, moves aside before its end action."""
    mission = load_mission("quick", RULES)
    link = MavlinkLink("udpin:127.0.0.1:0", mission)
    try:
        agent = Agent(link, mission, FlyOptions(decision_period_s=1.0))
        step = Recorded(
            positions=np.array([[10.0, 0.0, 10.0], [10.5, 0.0, 4.0]]),  # one below, 0.5 m east
            velocities=np.zeros((2, 3)),
            gas=np.ones((2, agent.cfg.n_sensors)),
            nearest_offset=np.zeros((2, 3)),
            nearest_clearance=np.full(2, np.inf),
            obs=np.zeros((2, 1)),
            live=np.ones(2, bool),
            crashed=np.zeros(2, bool),
            wanted=np.zeros(2, int),
            intended=np.zeros(2, int),
            flown=np.zeros(2, int),
            rewards=np.zeros(2),
            learner=np.zeros(2),
            arrived_now=np.zeros(2, bool),
        )
        below = agent._clear_column(telemetry(step, 0, mission.episode.speed))
        far = step.positions.copy()
        far[1, 0] = 13.0
        clear = agent._clear_column(telemetry(replace(step, positions=far), 0, 2.0))
    finally:
        link.close()

    assert below[0] < 0 and below[1] == 0 and below[2] == 0  # west, away from it
    assert np.linalg.norm(below) == pytest.approx(0.5 * mission.episode.speed)
    np.testing.assert_array_equal(clear, np.zeros(3))
