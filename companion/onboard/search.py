"""On board: the arrival and detection levels, and the search state's memory and wind.

The offline flight keeps :class:`~companion.core.memory.SearchMemory` for the whole swarm
and hands the detections round itself; a live companion keeps one for its own UAV (n = 1)
and hears the others' over the swarm link (``GAS_HIT``, docs/payload.md), shares its own
strongest detection there, and reads the wind from its autopilot (WIND / WIND_COV). Times
in the memory are vehicle seconds since the search started, as in training (so a run at
``--speedup`` 10 remembers as a real one does); a peer's detection age, measured in wall
seconds by the link, is turned into vehicle seconds by the vehicle link's clock.

With the guided state's shared belief (``learning.guided_belief: shared``) the companion
keeps its copy of the swarm's belief: it sends every reading it takes (``GAS_READ``) and
takes in every peer's before its own, as the offline flight's one belief takes in every
UAV's readings before anyone moves. A peer's reading made before this search began (an
earlier episode's, by its age) is left out.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from companion.core.belief import TrackedBelief
from companion.core.infotaxis import GuidedBelief
from companion.core.likelihood_arrival import LikelihoodArrival
from companion.core.memory import SearchMemory, search_features
from companion.core.perception import PerceptionConfig
from companion.core.search_policies import SearchInputs, make_search_policy
from companion.onboard.swarm_link import SwarmLink
from companion.onboard.vehicle_state import Telemetry
from missions import Mission
from swarm_common.payload import READINGS_PER_MESSAGE
from swarm_common.plume import ARRIVAL_RADIUS_FRACTION, Plume, arrival_concentration, make_plume
from swarm_common.sensors import detection_level, noise_std, sensor_offsets

__all__ = ["LiveBaseline", "LiveSearch", "arrival_level", "live_detection_level"]


def arrival_level(mission: Mission) -> float:
    """The on-board arrival test's concentration, from the mission alone.

    ``episode.arrival_concentration`` when it is a number; for ``auto``, the highest
    concentration the mission's plume model gives on a sphere of 0.9 x success_threshold
    around a source, which does not depend on where the source is.
    """
    level = mission.episode.arrival_concentration
    if level != "auto":
        return float(level)
    plume, centre = _first_source_plume(mission)
    radius = ARRIVAL_RADIUS_FRACTION * mission.episode.success_threshold
    return arrival_concentration(plume, centre, radius)


def _first_source_plume(mission: Mission) -> tuple[Plume, np.ndarray]:
    """The mission's plume around its first source, put at (0, 0, its height): levels
    derived from it do not depend on where the source is."""
    src = mission.world.sources[0]
    centre = np.array([0.0, 0.0, src.height])
    return make_plume(mission.world.plume, centre[None, :], np.array([src.strength])), centre


def live_detection_level(mission: Mission, arrival: float) -> float:
    """The detection level from the mission alone (``sensors.detection_threshold``; auto
    from the noise the mission's plume model implies at its first source, as the simulated
    world computes it, and the ``arrival`` level)."""
    src = mission.world.sources[0]
    centre = np.array([[0.0, 0.0, src.height]])
    plume = make_plume(mission.world.plume, centre, np.array([src.strength]))
    offsets = sensor_offsets(mission.sensors)
    return detection_level(
        mission.sensors, noise_std(mission.sensors, plume, centre[0], offsets), arrival
    )


class LiveSearch:
    """One companion's search memory, wind and shared detections."""

    def __init__(
        self,
        cfg: PerceptionConfig,
        swarm: SwarmLink | None,
        vehicle_seconds_since: Callable[[float], float],
        wind_stale_s: float,
        belief: TrackedBelief | None = None,
        likelihood: LikelihoodArrival | None = None,
    ) -> None:
        """``vehicle_seconds_since``: the vehicle link's clock (wall monotonic time ->
        vehicle seconds since it); a wind estimate older than ``wind_stale_s`` vehicle
        seconds reads as unknown. ``belief``: the belief state's source belief (its
        summary follows the 13 memory features). ``likelihood``: the likelihood arrival
        test (``episode.arrival_likelihood``), fed the same readings."""
        self.cfg = cfg
        self.belief = belief
        if belief is not None:
            belief.reset(1)
        self.likelihood = likelihood
        self.likely_arrived = False
        """The likelihood arrival test fired on the latest readings."""
        if likelihood is not None:
            likelihood.reset(1)
        self.swarm = swarm
        self._since = vehicle_seconds_since
        self.wind_stale_s = wind_stale_s
        self.memory = SearchMemory(1, cfg.detection_level)
        self._best_wall = -np.inf
        self.last_wind: np.ndarray | None = None
        self._wind = np.full((1, 3), np.nan)
        """The wind estimate of the latest readings (NaN: unknown or stale)."""
        self.peer_detections_used = 0
        """Decisions whose state carried a peer's detection."""
        self.first_peer_detection_s: float | None = None
        self.first_detection_s: float | None = None
        self.shared_belief = isinstance(belief, GuidedBelief) and belief.shared
        """The guided state's shared belief: readings go out and come in (GAS_READ)."""
        self.pooled_likelihood = likelihood is not None and likelihood.pooled
        """The likelihood test weighs the swarm's readings (GAS_READ) too."""
        self.shares_readings = self.shared_belief or self.pooled_likelihood
        self._readings_lock = threading.Lock()
        self._recent: deque[tuple[int, np.ndarray, float, float]] = deque(
            maxlen=READINGS_PER_MESSAGE
        )
        self._new_search()
        if swarm is not None:
            swarm.share_detections(self.strongest)
            if self.shares_readings:
                swarm.share_readings(self.recent_readings)

    def _new_search(self) -> None:
        """A new epoch of readings (a whole number exact in float32), numbered from 0."""
        with self._readings_lock:
            self._epoch = int(np.random.default_rng().integers(0, 1 << 24))
            self._seq = 0
            self._recent.clear()
        self._search_wall = time.monotonic()
        self.peer_readings_used = 0
        """Peers' readings taken in (the shared belief, the pooled likelihood test) in this
        search."""

    def reset(self) -> None:
        """A new search: nothing remembered."""
        self.memory = SearchMemory(1, self.cfg.detection_level)
        for part in (self.belief, self.likelihood):
            if part is not None:
                part.reset(1)
        self.likely_arrived = False
        self._best_wall = -np.inf
        self.first_detection_s = self.first_peer_detection_s = None
        self.peer_detections_used = 0
        self._new_search()

    def recent_readings(self) -> tuple[int, list[tuple[int, np.ndarray, float, float]]] | None:
        """What this UAV shares for the shared belief: its search epoch and latest readings,
        each (seq, (3,) ENU position, mean level, time.monotonic()), oldest first."""
        with self._readings_lock:
            if not self._recent:
                return None
            return self._epoch, list(self._recent)

    def _hear_peers(self, sensors: int) -> None:
        """The peers' readings of this search into the shared belief and the pooled
        likelihood test (each peer reading of ``sensors`` sensors, as this UAV's)."""
        if self.swarm is None:
            return
        now = time.monotonic()
        heard = [r for r in self.swarm.new_readings(now) if now - r.age_s >= self._search_wall]
        if not heard:
            return
        if self.shared_belief:
            assert isinstance(self.belief, GuidedBelief)
            self.belief.hear(
                np.array([r.position_enu for r in heard]), np.array([r.level for r in heard])
            )
        if self.pooled_likelihood:
            assert self.likelihood is not None
            for r in heard:
                self.likelihood.hear(r.system_id, r.position_enu, r.level, sensors)
        self.peer_readings_used += len(heard)

    def take_in(self, gas: np.ndarray, tel: Telemetry, t_s: float) -> None:
        """Take in the (1, k) readings at ``tel``'s position, ``t_s`` vehicle seconds into
        the search: the memory (what the swarm link shares), the wind and the belief. All a
        companion without a memory state needs (its detections still feed the swarm's
        arrival test); :meth:`features` does it too."""
        pos = np.full((1, 3), np.nan) if tel.pos_enu is None else tel.pos_enu[None, :]
        before = self.memory.best_time[0]
        if tel.pos_enu is not None:
            self.memory.update(gas, pos, t_s, np.ones(1, dtype=bool))
        if self.memory.best_time[0] != before:
            self._best_wall = time.monotonic()
        if self.first_detection_s is None and self.memory.detected[0]:
            self.first_detection_s = t_s
        self._wind = np.full((1, 3), np.nan)
        if tel.wind is not None and self._since(tel.wind_wall) <= self.wind_stale_s:
            self._wind = tel.wind[None, :]
            self.last_wind = tel.wind.copy()
        if self.belief is None and self.likelihood is None:
            return
        known = np.array([tel.pos_enu is not None])
        inputs = SearchInputs(np.asarray(gas, dtype=np.float64), pos, self._wind, t_s, known)
        if self.shares_readings:
            self._hear_peers(gas.shape[1])
            if tel.pos_enu is not None:
                level = float(np.mean(gas))
                with self._readings_lock:
                    self._recent.append((self._seq, pos[0].copy(), level, time.monotonic()))
                    self._seq += 1
        if self.belief is not None:
            self.belief.update(inputs)
        if self.likelihood is not None:
            self.likely_arrived = bool(self.likelihood.update(inputs)[0])

    def features(self, gas: np.ndarray, tel: Telemetry, t_s: float) -> np.ndarray:
        """(1, 13) features (with the belief, (1, 20)) after taking in the (1, k) readings
        at ``tel``'s position, at ``t_s`` vehicle seconds into the search."""
        self.take_in(gas, tel, t_s)
        pos = np.zeros((1, 3)) if tel.pos_enu is None else tel.pos_enu[None, :]
        features = search_features(
            self.memory,
            pos,
            self._wind,
            t_s,
            self.cfg.arrival_concentration,
            self._swarm_best(t_s),
        )
        if self.belief is None:
            return features
        return np.concatenate([features, self.belief.features(pos)], axis=1)

    def _swarm_best(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The strongest of the peers' detections, on this search's clock."""
        none = (np.full((1, 3), np.nan), np.zeros(1), np.full(1, -np.inf))
        if self.swarm is None:
            return none
        heard = self.swarm.detections()
        if not heard:
            return none
        best = max(heard, key=lambda d: d.level)
        age = self._since(time.monotonic() - best.age_s)
        self.peer_detections_used += 1
        if self.first_peer_detection_s is None:
            self.first_peer_detection_s = t_s
        return best.position_enu[None, :].copy(), np.array([best.level]), np.array([t_s - age])

    def peer_arrivals(self) -> np.ndarray:
        """(m, 3) where peers read the arrival level (their shared detections at it): the
        points the swarm's arrival test looks around (``episode.peer_arrival_fraction``)."""
        if self.swarm is None:
            return np.zeros((0, 3))
        level = self.cfg.arrival_concentration
        points = [d.position_enu for d in self.swarm.detections() if d.level >= level]
        return np.array(points, dtype=np.float64).reshape(-1, 3)

    def strongest(self) -> tuple[np.ndarray, float, float] | None:
        """What this UAV shares: its strongest detection ((3,) ENU, level, monotonic time)."""
        if not np.isfinite(self.memory.best_time[0]):
            return None
        return (
            self.memory.best_position[0].copy(),
            float(self.memory.best_level[0]),
            float(self._best_wall),
        )

    def summary(self) -> dict[str, object]:
        """For the flight summary: the last wind used, this UAV's detections and its use
        of the peers' (vehicle seconds into the search), and with the belief state where
        it believes the source is."""
        mem = self.memory
        detected = bool(mem.detected[0])
        belief = None if self.belief is None else self.belief.summary(0)
        return {
            "belief": belief,
            "wind_enu": None if self.last_wind is None else np.round(self.last_wind, 3).tolist(),
            "detected": detected,
            "first_detection_s": self.first_detection_s,
            "strongest_level": float(mem.best_level[0]) if detected else None,
            "peer_detections_used": self.peer_detections_used,
            "first_peer_detection_s": self.first_peer_detection_s,
            "peer_readings_used": self.peer_readings_used if self.shares_readings else None,
        }


class LiveBaseline:
    """A search baseline (cast-and-surge, infotaxis) flying one UAV from its telemetry.

    The same objects ``companion evaluate --policy`` flies, with n = 1: the readings, the
    position, the autopilot's wind estimate (unknown: NaN) and the vehicle seconds since
    the search started. Infotaxis's noise level is the mission's automatic rule's (the
    live companion does not know the simulated map's).
    """

    def __init__(self, name: str, mission: Mission, cfg: PerceptionConfig, seed: int = 0) -> None:
        self.name = name
        self.policy = make_search_policy(name, mission, cfg, seed)
        self._t0_ms: int | None = None

    def reset(self) -> None:
        """A new search."""
        self.policy.reset(1)
        self._t0_ms = None

    def act(self, gas: np.ndarray, tel: Telemetry) -> int:
        """The action for the (1, k) readings at ``tel``."""
        if tel.pos_enu is None:
            raise ValueError("no position yet")
        if self._t0_ms is None:
            self._t0_ms = tel.time_boot_ms
        wind = np.full((1, 3), np.nan) if tel.wind is None else tel.wind[None, :]
        inputs = SearchInputs(
            gas=np.asarray(gas, dtype=np.float64),
            positions=tel.pos_enu[None, :],
            wind=wind,
            t=(tel.time_boot_ms - self._t0_ms) / 1000.0,
            live=np.ones(1, dtype=bool),
        )
        return int(self.policy.act(inputs)[0])
