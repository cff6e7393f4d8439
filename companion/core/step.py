"""The one decision step, batch-first: what the offline episode and the live agent both call.

A decision takes raw readings to Algorithm 1's state, the policy's action through the
mission's safety rules to the action flown, and, once the next readings are in, that
action's reward: Algorithm 2 with the collision penalty in place of the move's reward, and,
for the learner, the value of the absorbing arrived state on the step that arrives. The
offline episode (``companion.offline.flight``) calls it with every UAV of the swarm (n of them), the
live agent (``companion.onboard.agent``) with one. Everything here is pure: no sockets, no clocks.

- :func:`perception_config`: the perception settings a mission implies.
- :func:`safe_actions`: the obstacle and separation rules (``safety.*``) for n UAVs, with
  optional neighbours beyond them (the live agent's other swarm members).
- :func:`intended_actions`: a neighbour's move read from its velocity.
- :func:`learner_rewards` and :func:`arrival_value`: the reward the learner is paid.
- :func:`gradient_actions`: the gradient-following baseline.
- :func:`make_policy` and :func:`load_policy`: the networks from a mission or a checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from companion.core.actions import N_ACTIONS, STAY, best_direction
from companion.core.perception import PerceptionConfig, sensed_gradient
from companion.core.policy import ActorCritic
from companion.core.safety import obstacle_filter, separation_filter
from companion.core.weights import CheckpointError, load_checkpoint
from missions import Mission, MissionError, mission_from_dict
from missions.schema import Learning
from swarm_common.sensors import sensor_offsets

__all__ = [
    "arrival_value",
    "gradient_actions",
    "intended_actions",
    "learner_rewards",
    "load_policy",
    "make_policy",
    "paid_arrivals",
    "perception_config",
    "safe_actions",
]


def perception_config(
    mission: Mission, arrival_concentration: float, detection_level: float = 0.0
) -> PerceptionConfig:
    """The perception settings a mission implies, with the arrival test's concentration
    and the detection level (``MapState.detection_level``)."""
    return PerceptionConfig(
        sensor_offsets=sensor_offsets(mission.sensors),
        uav_radius=mission.swarm.uav_radius,
        state=mission.learning.state,
        ranging_range=mission.sensors.ranging_range,
        arrival_concentration=arrival_concentration,
        concentration_arrival=mission.episode.concentration_arrival,
        detection_level=detection_level,
        reward_clip=mission.learning.reward_clip,
        collision_reward=mission.learning.collision_reward,
        arrival_reward=mission.learning.arrival_reward,
        peer_arrival_fraction=mission.episode.peer_arrival_fraction,
        peer_arrival_radius=mission.episode.peer_arrival_radius,
    )


def safe_actions(
    mission: Mission,
    actions: np.ndarray,
    *,
    velocities: np.ndarray,
    nearest_offset: np.ndarray,
    nearest_clearance: np.ndarray,
    positions: np.ndarray,
    active: np.ndarray,
    other_positions: np.ndarray | None = None,
    other_actions: np.ndarray | None = None,
) -> np.ndarray:
    """The actions (n,) flown after the mission's safety rules.

    ``velocities``, ``nearest_offset``, ``positions``: (n, 3) ENU; ``nearest_clearance`` and
    ``active`` (UAVs still in the air and taking part): (n,). ``other_positions`` (m, 3) and
    ``other_actions`` (m,) are swarm members outside this batch (a live UAV's neighbours),
    predicted on their moves as the batch's own UAVs are; their actions are not changed
    (the rule's second pass sees them as they are: they report moves their own rule chose).
    """
    safety, ep = mission.safety, mission.episode
    actions = np.asarray(actions, dtype=np.int64)
    n = actions.shape[0]
    if safety.obstacle_rule:
        actions = obstacle_filter(
            actions,
            velocities,
            nearest_offset,
            nearest_clearance,
            ep.speed,
            ep.decision_period,
            safety.max_accel,
            mission.swarm.uav_radius + safety.obstacle_margin,
        )
    others = np.zeros((0, 3)) if other_positions is None else np.asarray(other_positions)
    if safety.separation_rule and n + others.shape[0] > 1:
        theirs = (
            np.full(others.shape[0], STAY, dtype=np.int64)
            if other_actions is None
            else np.asarray(other_actions, dtype=np.int64)
        )
        actions = separation_filter(
            np.vstack([np.asarray(positions, dtype=np.float64).reshape(n, 3), others]),
            np.concatenate([actions, theirs]),
            ep.speed,
            ep.decision_period,
            safety.min_separation,
            np.concatenate([np.asarray(active, dtype=bool), np.ones(others.shape[0], bool)]),
            # The others' own velocities do not matter: their moves are not changed.
            velocities=np.vstack(
                [np.asarray(velocities, dtype=np.float64).reshape(n, 3), 0 * others]
            ),
            max_accel=safety.max_accel,
            movable=np.arange(n + others.shape[0]) < n,
        )[:n]
    return actions


def intended_actions(velocities: np.ndarray, speed: float) -> np.ndarray:
    """(m,) the move each neighbour is on from its (m, 3) velocity: the action best aligned
    with it, or stay below a quarter of the mission's speed (how the separation rule
    predicts the others, as training knows their actions)."""
    v = np.asarray(velocities, dtype=np.float64).reshape(-1, 3)
    norm = np.linalg.norm(v, axis=1)
    moving = norm >= 0.25 * speed
    actions = np.full(v.shape[0], STAY, dtype=np.int64)
    if moving.any():
        actions[moving] = best_direction(v[moving] / norm[moving, None])
    return actions


def arrival_value(learning: Learning) -> float:
    """What arriving is worth to the learner: the discounted sum of ``arrival_reward`` over
    the holding steps that follow (the value of the absorbing arrived state),
    gamma * r / (1 - gamma).

    An arrived UAV holds and earns arrival_reward on every later step (Algorithm 2, stay at
    the target). Those steps are not the policy's, so the learner ends the trajectory at
    arrival and is paid their discounted sum instead. Paying only one +1 would make a UAV
    that orbits the source, collecting shaping reward, worth more than one that arrives.
    """
    return learning.gamma * learning.arrival_reward / (1.0 - learning.gamma)


def learner_rewards(rewards: np.ndarray, arrived_now: np.ndarray, value: float) -> np.ndarray:
    """(n,) the learner's rewards: Algorithm 2's ``rewards`` (n,), plus ``value``
    (:func:`arrival_value`) on the step each UAV arrives (``arrived_now`` (n,))."""
    return np.asarray(rewards, dtype=np.float64) + value * np.asarray(arrived_now, dtype=bool)


def paid_arrivals(learning: Learning, arrived: np.ndarray, arrived_true: np.ndarray) -> np.ndarray:
    """(n,) the arrivals the offline learner is paid for (``learning.arrival_paid``): every
    declared one, or only those within th_succ of the source (a false declaration then
    ends the search unpaid, as the mission counts it: a failure)."""
    if learning.arrival_paid == "within":
        return np.asarray(arrived, dtype=bool) & np.asarray(arrived_true, dtype=bool)
    return np.asarray(arrived, dtype=bool)


def gradient_actions(gas: np.ndarray, cfg: PerceptionConfig) -> np.ndarray:
    """Baseline (n,): the move best aligned with the sensed gas gradient of (n, k) readings."""
    return best_direction(sensed_gradient(gas, cfg))


def make_policy(mission: Mission, n_models: int, obs_dim: int, seed: int) -> ActorCritic:
    """``n_models`` fresh actor-critics of the mission's network shape."""
    lc = mission.learning
    return ActorCritic(n_models, obs_dim, N_ACTIONS, lc.actor_hidden, lc.critic_hidden, seed)


def load_policy(path: Path, mission: Mission) -> tuple[ActorCritic, Mission]:
    """A checkpoint as one model, and the mission with the checkpoint's state kind, the
    guided state's belief (own for a checkpoint from before it was recorded) and network
    shape (validated like any mission field, so a doctored header is refused)."""
    weights, meta = load_checkpoint(path)
    try:
        obs_dim = int(meta["obs_dim"])
        data = mission.model_dump(mode="json")
        data["learning"].update(
            state=meta.get("state", "paper"),
            guided_belief=meta.get("guided_belief", "own"),
            actor_hidden=json.loads(meta["actor_hidden"]),
            critic_hidden=json.loads(meta["critic_hidden"]),
        )
        mission = mission_from_dict(data, source=f"{path} (checkpoint metadata)")
    except (KeyError, TypeError, ValueError, MissionError) as exc:
        raise CheckpointError(f"{path}: bad checkpoint metadata ({exc})") from None
    policy = make_policy(mission, 1, obs_dim, seed=0)
    try:
        policy.set_weights(0, weights)
    except ValueError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    return policy, mission
