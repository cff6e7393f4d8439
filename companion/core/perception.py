"""State (Algorithm 1), reward (Algorithm 2) and the on-board arrival test, batch-first.

Everything here works from raw readings only, with a leading agent axis ``n``: the same code
serves one live UAV (n = 1) and the offline trainer (n = hundreds).

Our reading of the paper, where its pseudo-code is garbled or silent (docs/perception.md):

- The sensed gas gradient is the least-squares slope of the readings over the sensor offsets,
  which is the paper's ``s_right - s_left`` (and front/back, up/down) for a symmetric layout
  and works for any layout.
- Algorithm 2 lines 19-28: reward = <t, a>, the inner product of the unit sensed gradient
  and the unit action direction; a value smaller than ``reward_clip`` in magnitude is pushed
  to ``+reward_clip`` (if >= 0) or ``-reward_clip``. ``stay`` has no direction: away from the
  source it earns ``-reward_clip`` (the literal pseudo-code would pay ``+reward_clip`` for
  hovering anywhere).
- Collision (clearance to the nearest object <= size_uav) earns ``collision_reward`` (-2);
  ``stay`` while arrived earns ``arrival_reward`` (+1).
- The paper's state is scale-invariant, so it cannot tell the source from anywhere else:
  arrival is decided by a test outside the policy (ground truth in training, the on-board
  concentration test in flight), and the extended state adds the proximity of the nearest
  object and a gas-level feature.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from companion.core.actions import DIRECTIONS, STAY
from companion.core.memory import N_BELIEF_FEATURES, N_PLAN_FEATURES, N_SEARCH_FEATURES, level

StateKind = Literal["paper", "extended", "search", "belief", "guided"]


class RawReadings(Protocol):
    """What perception needs from the sensors; sim_vehicle's Readings satisfies it."""

    @property
    def gas(self) -> np.ndarray:
        """(n, k) gas readings, one per sensor."""
        ...

    @property
    def nearest_offset(self) -> np.ndarray:
        """(n, 3) ENU vector to the nearest point of the nearest object."""
        ...

    @property
    def nearest_clearance(self) -> np.ndarray:
        """(n,) distance to the nearest object's surface (inf if none)."""
        ...


@dataclass(frozen=True)
class PerceptionConfig:
    """Everything Algorithms 1 and 2 and the arrival test need to know about the UAV."""

    sensor_offsets: np.ndarray
    """(k, 3) ENU offsets of the gas sensors from the body centre, metres."""
    uav_radius: float = 0.5
    """size_uav: a clearance at or below this is a collision."""
    state: StateKind = "paper"
    ranging_range: float = 15.0
    """Range of the ranging sensor; the proximity feature is 0 beyond it."""
    arrival_concentration: float = 1.0
    """On-board arrival test: mean reading at or above this declares arrival."""
    concentration_arrival: bool = True
    """Whether that test declares arrival (``episode.concentration_arrival``); the level
    still scales the gas features and the swarm's test."""
    detection_level: float = 0.0
    """Mean reading above which the UAV has detected gas (the search state's memory)."""
    reward_clip: float = 0.1
    collision_reward: float = -2.0
    arrival_reward: float = 1.0
    peer_arrival_fraction: float = 0.0
    """The swarm's arrival test (``episode.peer_arrival_fraction``; 0: off)."""
    peer_arrival_radius: float = 4.0
    """Metres from a peer's arrival within which it applies."""
    slope: np.ndarray = field(init=False, repr=False, compare=False)
    """(3, k) least-squares slope operator over the centred offsets (derived)."""

    def __post_init__(self) -> None:
        offsets = np.asarray(self.sensor_offsets, dtype=np.float64)
        if offsets.ndim != 2 or offsets.shape[1] != 3 or offsets.shape[0] < 2:
            raise ValueError(f"sensor_offsets must be (k>=2, 3), got {offsets.shape}")
        centred = offsets - offsets.mean(axis=0)
        if np.linalg.matrix_rank(centred) < 3:
            raise ValueError("sensor_offsets must span 3 dimensions to sense a 3D gradient")
        object.__setattr__(self, "sensor_offsets", offsets)
        # Least-squares slope operator, computed once: g = pinv(P - mean P) @ (s - mean s).
        object.__setattr__(self, "slope", np.linalg.pinv(centred))

    @property
    def n_sensors(self) -> int:
        return int(self.sensor_offsets.shape[0])

    @property
    def state_size(self) -> int:
        """n_sensor + 4 for the paper's state (16 with 12 sensors), + 2 for extended,
        + 2 + 13 for search, + 2 + 13 + 7 for belief and + 2 + 13 + 7 + 3 for guided
        (companion.core.memory)."""
        return self.n_sensors + 4 + {"paper": 0, "extended": 2}.get(self.state, 2) + self.n_memory

    @property
    def n_memory(self) -> int:
        """Memory features after the extended state's: 13 for search, 13 + 7 for belief,
        13 + 7 + 3 for guided (the belief's and the move infotaxis would make on it)."""
        belief = N_SEARCH_FEATURES + N_BELIEF_FEATURES
        sizes = {"search": N_SEARCH_FEATURES, "belief": belief, "guided": belief + N_PLAN_FEATURES}
        return sizes.get(self.state, 0)


def gas_state(gas: np.ndarray) -> np.ndarray:
    """Algorithm 1 lines 2-13: readings minus their mean, divided by the largest |deviation|.

    gas: (n, k) -> (n, k) in [-1, 1]; all-equal readings give zeros (no direction sensed).
    """
    gas = np.asarray(gas, dtype=np.float64)
    deviation = gas - gas.mean(axis=1, keepdims=True)
    s_max = np.abs(deviation).max(axis=1, keepdims=True)
    return np.divide(deviation, s_max, out=np.zeros_like(deviation), where=s_max > 0)


def object_state(clearance: np.ndarray, offset: np.ndarray, uav_radius: float) -> np.ndarray:
    """Algorithm 1 lines 15-22: collision flag (-1 collided, 1 clear) and unit vector (n, 4)."""
    clearance = np.asarray(clearance, dtype=np.float64)
    offset = np.asarray(offset, dtype=np.float64)
    flag = np.where(clearance <= uav_radius, -1.0, 1.0)
    norm = np.linalg.norm(offset, axis=1, keepdims=True)
    unit = np.divide(offset, norm, out=np.zeros_like(offset), where=norm > 0)
    return np.concatenate([flag[:, None], unit], axis=1)


def build_state(
    readings: RawReadings, cfg: PerceptionConfig, search: np.ndarray | None = None
) -> np.ndarray:
    """The policy's input (n, cfg.state_size) as float32; the search and belief states
    append ``search``, the (n, cfg.n_memory) features of companion.core.memory's
    search_features (and companion.core.belief's belief_features after them)."""
    parts = [
        gas_state(readings.gas),
        object_state(readings.nearest_clearance, readings.nearest_offset, cfg.uav_radius),
    ]
    if cfg.state != "paper":
        clearance = np.asarray(readings.nearest_clearance, dtype=np.float64)
        proximity = np.clip(1.0 - clearance / cfg.ranging_range, 0.0, 1.0)
        parts.append(proximity[:, None])
        parts.append(gas_level(readings.gas, cfg.arrival_concentration)[:, None])
    if cfg.n_memory:
        if search is None or np.shape(search) != (parts[0].shape[0], cfg.n_memory):
            got = None if search is None else np.shape(search)
            raise ValueError(
                f"build_state: the {cfg.state} state needs (n, {cfg.n_memory}) memory "
                f"features, got {got}"
            )
        parts.append(np.asarray(search, dtype=np.float64))
    return np.concatenate(parts, axis=1).astype(np.float32)


def gas_level(gas: np.ndarray, arrival_concentration: float) -> np.ndarray:
    """Mean reading on a log scale: 0 at 1/1000 of the arrival level or less, 1 at it."""
    return level(np.asarray(gas, dtype=np.float64).mean(axis=1), arrival_concentration)


def sensed_gradient(gas: np.ndarray, cfg: PerceptionConfig) -> np.ndarray:
    """Unit vector (n, 3) of the sensed gas gradient (zero where readings are all equal)."""
    gas = np.asarray(gas, dtype=np.float64)
    grad = (gas - gas.mean(axis=1, keepdims=True)) @ cfg.slope.T
    norm = np.linalg.norm(grad, axis=1, keepdims=True)
    return np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 0)


def reward(
    actions: np.ndarray,
    gas: np.ndarray,
    collided: np.ndarray,
    arrived: np.ndarray,
    cfg: PerceptionConfig,
) -> np.ndarray:
    """Algorithm 2 for a batch: (n,) rewards of actions (n,) taken on readings gas (n, k).

    ``arrived`` is the arrival decision in force (ground truth in training, the on-board
    test in flight); ``collided`` is the collision after the move.
    """
    actions = np.asarray(actions, dtype=np.int64)
    inner = np.einsum("nj,nj->n", sensed_gradient(gas, cfg), DIRECTIONS[actions])
    pushed = np.where(inner >= 0, cfg.reward_clip, -cfg.reward_clip)
    shaped = np.where(np.abs(inner) < cfg.reward_clip, pushed, inner)
    stay = actions == STAY
    shaped = np.where(stay, -cfg.reward_clip, shaped)
    out = np.where(stay & np.asarray(arrived, dtype=bool), cfg.arrival_reward, shaped)
    return np.where(np.asarray(collided, dtype=bool), cfg.collision_reward, out)


def progress_reward(
    distance_before: np.ndarray,
    distance_after: np.ndarray,
    collided: np.ndarray,
    arrived: np.ndarray,
    actions: np.ndarray,
    step_length: float,
    cfg: PerceptionConfig,
) -> np.ndarray:
    """``learning.reward: progress`` for a batch (n,): the true distance gained towards the
    source over the move's length (speed x decision period, so about [-1, 1]), with
    Algorithm 2's collision penalty and its ``arrival_reward`` for staying once arrived;
    ``stay`` elsewhere earns ``-reward_clip``, as in our reading of Algorithm 2 (hovering
    away from the source is never free).

    Needs the true distance, so only simulation can pay it; the policy still sees only
    on-board readings. Unlike Algorithm 2 it says something outside the plume too (every
    move towards the source pays), and its best policy is the shortest way to the source,
    which gradient following is not in a wind-carried plume.
    """
    gain = (np.asarray(distance_before) - np.asarray(distance_after)) / step_length
    stay = np.asarray(actions, dtype=np.int64) == STAY
    gain = np.where(stay, -cfg.reward_clip, gain)
    out = np.where(stay & np.asarray(arrived, dtype=bool), cfg.arrival_reward, gain)
    return np.where(np.asarray(collided, dtype=bool), cfg.collision_reward, out)


def onboard_arrived(gas: np.ndarray, cfg: PerceptionConfig) -> np.ndarray:
    """On-board arrival test from the readings alone: mean reading >= arrival level (n,);
    never, where the mission turns it off (``episode.concentration_arrival``)."""
    mean = np.asarray(gas, dtype=np.float64).mean(axis=1)
    return (mean >= cfg.arrival_concentration) & cfg.concentration_arrival


def peer_arrived(
    gas: np.ndarray,
    positions: np.ndarray,
    peer_points: np.ndarray,
    cfg: PerceptionConfig,
    owners: np.ndarray | None = None,
) -> np.ndarray:
    """The swarm's arrival test (n,): a mean reading of at least ``peer_arrival_fraction``
    of the arrival level within ``peer_arrival_radius`` of a point where a peer declared
    arrival. ``positions`` (n, 3); ``peer_points`` (m, 3) where peers read the arrival
    level; ``owners`` (m,): the UAV index of each point, never its own (default: all are
    other UAVs')."""
    n = np.asarray(gas).shape[0]
    points = np.asarray(peer_points, dtype=np.float64).reshape(-1, 3)
    if cfg.peer_arrival_fraction <= 0.0 or points.shape[0] == 0:
        return np.zeros(n, dtype=bool)
    pos = np.asarray(positions, dtype=np.float64).reshape(n, 3)
    near = np.linalg.norm(pos[:, None, :] - points[None, :, :], axis=2) <= cfg.peer_arrival_radius
    if owners is not None:
        near &= np.asarray(owners)[None, :] != np.arange(n)[:, None]
    mean = np.asarray(gas, dtype=np.float64).mean(axis=1)
    strong = mean >= cfg.peer_arrival_fraction * cfg.arrival_concentration
    result: np.ndarray = near.any(axis=1) & strong
    return result
