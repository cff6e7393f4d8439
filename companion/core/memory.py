"""The search state's memory: where gas was detected, by this UAV and by the swarm.

Batch-first like the rest of ``companion.core``: one live UAV is n = 1, the offline flight
holds the whole swarm. A UAV *detects* gas when the mean of its k readings reaches the
map's detection level (``sensors.detection_threshold``). Each UAV remembers

- its last detection (where, when), so that a UAV that loses the plume knows where it was
  and how long ago;
- its strongest reading so far and where it was taken: what it shares with the swarm.

The swarm's shared detections are the other UAVs' strongest detections (in flight they come
over MAVLink as GAS_HIT, ``swarm_common.payload``); the state takes the strongest of them,
so the first UAV that finds the plume pulls the rest towards it.

Features (:func:`search_features`, 13 values, ENU frame: the body has no yaw here):

====  =========================================================================
 3    wind: unit direction the air moves to (east, north) and speed / 5 m/s (<= 1)
 3    own last detection: offset from the UAV / ``length_scale``, norm held <= 1
 1    time since it: seconds / ``time_scale`` (<= 1); 1 when there was none
 1    own strongest reading so far: log gas level (0 at 1/1000 of arrival, 1 at it)
 3    the swarm's strongest shared detection: offset / ``length_scale`` (norm <= 1)
 1    its age: seconds / ``time_scale`` (<= 1); 1 when there is none
 1    its level, as the own strongest
====  =========================================================================
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "N_BELIEF_FEATURES",
    "N_PLAN_FEATURES",
    "N_SEARCH_FEATURES",
    "WIND_SCALE",
    "SearchMemory",
    "capped_offset",
    "level",
    "search_features",
]

N_SEARCH_FEATURES = 13
N_BELIEF_FEATURES = 7
"""The belief state's summary of the source belief (companion.core.belief), after these."""
N_PLAN_FEATURES = 3
"""The guided state's move of infotaxis on that belief (a unit ENU direction; zero: stay),
after the summary (companion.core.infotaxis.GuidedBelief)."""
WIND_SCALE = 5.0
"""m/s; the wind speed feature is speed / WIND_SCALE, held at 1."""
_GAS_LEVEL_DECADES = 3.0


def level(values: np.ndarray, arrival: float) -> np.ndarray:
    """Log level of mean readings: 0 at 1/1000 of the arrival level or below, 1 at it
    (the extended state's gas level, and the search state's remembered levels)."""
    mean = np.maximum(np.asarray(values, dtype=np.float64), 1e-300)
    return np.clip(1.0 + np.log10(mean / arrival) / _GAS_LEVEL_DECADES, 0.0, 1.0)


class SearchMemory:
    """What n UAVs remember of their own detections over one episode."""

    def __init__(self, n: int, detection_level: float) -> None:
        self.n = n
        self.detection_level = detection_level
        self.last_position = np.full((n, 3), np.nan)
        self.last_time = np.full(n, -np.inf)
        self.best_level = np.zeros(n)
        self.best_position = np.full((n, 3), np.nan)
        self.best_time = np.full(n, -np.inf)

    def update(self, gas: np.ndarray, positions: np.ndarray, t: float, live: np.ndarray) -> None:
        """Take in the (n, k) readings at (n, 3) positions at time t of the ``live`` UAVs."""
        mean = np.asarray(gas, dtype=np.float64).mean(axis=1)
        pos = np.asarray(positions, dtype=np.float64)
        hit = live & (mean >= self.detection_level)
        self.last_position[hit] = pos[hit]
        self.last_time[hit] = t
        better = hit & (mean > self.best_level)
        self.best_level[better] = mean[better]
        self.best_position[better] = pos[better]
        self.best_time[better] = t

    @property
    def detected(self) -> np.ndarray:
        """(n,) UAVs that have detected gas this episode."""
        return np.isfinite(self.last_time)

    def swarm_best(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each UAV, the strongest detection of the *other* UAVs: positions (n, 3)
        (NaN where none), levels (n,) (0) and times (n,) (-inf)."""
        score = np.where(np.isfinite(self.best_time), self.best_level, -1.0)
        order = np.argsort(-score, kind="stable")
        # The strongest of the others: the best one, or for the best UAV itself the second.
        pick = np.full(self.n, order[0])
        if self.n > 1:
            pick[order[0]] = order[1]
        valid = (score[pick] >= 0) & (pick != np.arange(self.n))
        pos = np.where(valid[:, None], self.best_position[pick], np.nan)
        levels = np.where(valid, self.best_level[pick], 0.0)
        when = np.where(valid, self.best_time[pick], -np.inf)
        return pos, levels, when


def capped_offset(target: np.ndarray, positions: np.ndarray, length_scale: float) -> np.ndarray:
    """(n, d) offset to each target / length_scale with the norm held at 1; 0 where NaN."""
    delta = (np.asarray(target, dtype=np.float64) - positions) / length_scale
    norm = np.linalg.norm(delta, axis=1, keepdims=True)
    scaled = np.where(norm > 1.0, delta / np.maximum(norm, 1e-12), delta)
    return np.nan_to_num(scaled, nan=0.0)


def _age(times: np.ndarray, t: float, time_scale: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        age = (t - np.asarray(times, dtype=np.float64)) / time_scale
    return np.clip(np.nan_to_num(age, nan=1.0, posinf=1.0), 0.0, 1.0)


def search_features(
    memory: SearchMemory,
    positions: np.ndarray,
    wind: np.ndarray,
    t: float,
    arrival: float,
    swarm: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    *,
    length_scale: float = 50.0,
    time_scale: float = 60.0,
) -> np.ndarray:
    """(n, N_SEARCH_FEATURES) features of n UAVs at (n, 3) ``positions`` with (n, 3) ENU
    ``wind`` estimates (NaN rows: unknown, read as still air) at time t; ``swarm``: each
    UAV's strongest detection of the others (positions (n, 3), levels (n,), times (n,)),
    default :meth:`SearchMemory.swarm_best`."""
    pos = np.asarray(positions, dtype=np.float64)
    w = np.nan_to_num(np.asarray(wind, dtype=np.float64)[:, :2], nan=0.0)
    speed = np.linalg.norm(w, axis=1, keepdims=True)
    unit = np.divide(w, speed, out=np.zeros_like(w), where=speed > 1e-6)
    wind_part = np.concatenate([unit, np.minimum(speed / WIND_SCALE, 1.0)], axis=1)
    own_level = np.where(memory.best_level > 0, level(memory.best_level, arrival), 0.0)
    s_pos, s_level, s_time = memory.swarm_best() if swarm is None else swarm
    swarm_level = np.where(np.asarray(s_level) > 0, level(s_level, arrival), 0.0)
    return np.concatenate(
        [
            wind_part,
            capped_offset(memory.last_position, pos, length_scale),
            _age(memory.last_time, t, time_scale)[:, None],
            own_level[:, None],
            capped_offset(s_pos, pos, length_scale),
            _age(s_time, t, time_scale)[:, None],
            swarm_level[:, None],
        ],
        axis=1,
    )
