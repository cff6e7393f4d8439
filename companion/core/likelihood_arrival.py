"""The likelihood arrival test (``episode.arrival_likelihood``), for the intermittent plume.

In an intermittent plume the concentration test (``perception.onboard_arrived``) fires in
a small, lopsided volume: its level is the plume's highest mean concentration at 0.9
th_succ from the source, which lies downwind, and the mean falls fast across the wind,
above, below and upwind. With the defaults (docs/plume.md) one reading reaches the level
with probability 0.48 at 2.7 m downwind but 0.004 at 2 m across the wind or below the
source, so most UAVs that come within th_succ are never declared.

This test asks instead where the source is, given what the UAV counted. It keeps the
UAV's last ``WINDOW`` readings: where each was taken and how many hits the sensors
counted in it (a reading of the intermittent model is hits / (hit_rate · sample_time) per
sensor). Once the mean reading reaches ``GATE`` of the arrival level, it evaluates the
Poisson likelihood of those counts for every candidate source on a local grid (``CELL``
metres, ``HALF_WIDTH`` around the UAV horizontally and ``HALF_HEIGHT`` vertically). The
model is the plume's own mean (Vergassola et al. 2007), in the UAV's smoothed wind
estimate, with a flat prior over the grid. The UAV is declared arrived when the posterior
mass within 0.9 th_succ of it reaches the mission's probability.

The flat local prior makes it a test of "the source is here rather than a few metres
away". A source far outside the grid puts its mass on the grid's edge, not near the UAV.

With ``episode.arrival_likelihood_readings: swarm`` the test weighs every UAV's last
``WINDOW`` readings, not only the UAV's own: offline those of the flight's other rows, in
flight those its peers sent (GAS_READ, :meth:`LikelihoodArrival.hear`, kept per peer as
the offline flight keeps each row). The gate stays on the UAV's own reading.

With ``episode.likelihood_approach`` the same posterior steers the last metres (every
policy alike, before the safety rules): a UAV that counted a hit in its last
``APPROACH_RECENT`` readings, where the posterior is sure (standard deviation at most
``APPROACH_SPREAD``), flies the move most nearly toward its mean (:meth:`LikelihoodArrival.
steer`). The planners' beliefs have 2-4 m cells and the policies no finer sense of where the
source is, so UAVs came within th_succ and left, or hovered a metre outside it.

Measured on the intermittent checkpoint (belief state) and 30 unseen maps, greedy:
success rose from 36% to 57% at probability 0.9 (51% at 0.8, 49% at 0.7), the share of
UAVs declared from 38% to 59%, and 92% of the declared were truly within th_succ (91%
with the concentration test alone). A 0.5 m grid over 60 readings, run from a tenth of
the level, did no better (48% at 0.7) at six times the cost.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from scipy.special import logsumexp

from companion.core.actions import DIRECTIONS, STAY
from companion.core.search_policies import SearchInputs, WindTracker
from missions import Mission
from swarm_common.plume import ARRIVAL_RADIUS_FRACTION

__all__ = ["LikelihoodArrival", "likelihood_arrival"]

WINDOW = 30
"""Readings kept per UAV (decisions; 30 s at the default period)."""
GATE = 0.3
"""The test runs once a mean reading reaches this share of the arrival level."""
CELL = 1.0
"""Grid spacing of the candidate sources, metres."""
HALF_WIDTH = 6.0
"""Horizontal half-width of the grid around the UAV, metres."""
HALF_HEIGHT = 4.0
"""Vertical half-height of the grid around the UAV, metres."""
APPROACH_RECENT = 5
"""The approach (``episode.likelihood_approach``) steers a UAV that counted a hit in this
many of its latest readings..."""
APPROACH_SPREAD = 1.5
"""... where the posterior's standard deviation (metres, 3D) is at most this..."""
APPROACH_HOLD = 1.0
"""... toward the posterior's mean, or it stays where that is this close (metres)."""
WIND_TAU_S = 8.0
"""Smoothing of the wind estimate, seconds (as the belief state's)."""
_MIN_DISTANCE = 0.1
"""Metres: the model's 1/d is held finite at the source."""
_UNIT_DIRECTIONS = DIRECTIONS / np.maximum(np.linalg.norm(DIRECTIONS, axis=1), 1e-12)[:, None]
"""The moves' unit directions (stay: zero, never the most nearly toward)."""


class LikelihoodArrival:
    """Each of n UAVs' recent hits, and the test on them."""

    def __init__(self, mission: Mission, arrival_concentration: float) -> None:
        plume = mission.world.plume
        if plume.model != "intermittent":
            raise ValueError(
                "episode.arrival_likelihood: the test needs world.plume.model intermittent, "
                f"got {plume.model}"
            )
        self.probability = mission.episode.arrival_likelihood
        self.pooled = mission.episode.arrival_likelihood_readings == "swarm"
        """Weigh every UAV's kept readings (``arrival_likelihood_readings: swarm``)."""
        if not self.probability > 0:
            raise ValueError("episode.arrival_likelihood: 0 turns the likelihood test off")
        self.per_hit = plume.hit_rate * plume.sample_time_s
        self.diffusivity = plume.diffusivity
        self.lifetime = plume.lifetime_s
        self.gate = GATE * arrival_concentration
        horizontal = np.arange(-HALF_WIDTH, HALF_WIDTH + 1e-9, CELL)
        vertical = np.arange(-HALF_HEIGHT, HALF_HEIGHT + 1e-9, CELL)
        grid = np.meshgrid(horizontal, horizontal, vertical, indexing="ij")
        self.grid = np.stack(grid, axis=-1).reshape(-1, 3)
        radius = ARRIVAL_RADIUS_FRACTION * mission.episode.success_threshold
        self.near = np.linalg.norm(self.grid, axis=1) <= radius
        self._grid_squared = (self.grid**2).sum(axis=1)
        self._grid_minus_twice = -2.0 * self.grid
        self.wind = WindTracker(np.asarray(plume.wind, dtype=np.float64), WIND_TAU_S)
        self.approach = mission.episode.likelihood_approach
        """Compute :attr:`toward` on every update (``episode.likelihood_approach``)."""
        self.reset(0)

    def reset(self, n: int) -> None:
        """A new episode for n UAVs: nothing counted, nothing heard."""
        self.wind.reset(n)
        self._positions = np.full((n, WINDOW, 3), np.nan)
        self._hits = np.zeros((n, WINDOW))
        self._next = np.zeros(n, dtype=np.int64)
        self.toward = np.full((n, 3), np.nan)
        """(n, 3) after :meth:`update` with the approach on: the offset from each UAV to the
        posterior's mean where it is sure, NaN elsewhere (:meth:`steer`)."""
        self._heard: dict[int, deque[tuple[np.ndarray, float]]] = {}
        """In flight, each peer's last ``WINDOW`` readings: (ENU position, hits)."""

    def hear(self, peer: int, position: np.ndarray, level: float, sensors: int) -> None:
        """In flight, with pooled readings: peer ``peer``'s reading (its mean ``level`` over
        ``sensors`` sensors, at ENU ``position``), kept among that peer's last ``WINDOW``
        as the offline flight keeps every UAV's."""
        if not self.pooled:
            raise ValueError(
                "LikelihoodArrival.hear: peers' readings are weighed only with "
                "episode.arrival_likelihood_readings swarm"
            )
        hits = max(0.0, round(float(level) * sensors * self.per_hit))
        kept = self._heard.setdefault(peer, deque(maxlen=WINDOW))
        kept.append((np.asarray(position, dtype=np.float64), hits))

    def update(self, obs: SearchInputs) -> np.ndarray:
        """Take in the live UAVs' readings; (n,) bool: the test fired for that UAV now.
        Every UAV's reading is kept before any is tested, so pooled, each weighs the
        others' of this step too."""
        winds = self.wind.update(obs)
        gas = np.asarray(obs.gas, dtype=np.float64)
        positions = np.asarray(obs.positions, dtype=np.float64)
        live = np.asarray(obs.live, dtype=bool) & np.isfinite(positions).all(axis=1)
        fired = np.zeros(len(live), dtype=bool)
        for i in np.flatnonzero(live):
            slot = self._next[i] % WINDOW
            self._positions[i, slot] = positions[i]
            self._hits[i, slot] = max(0.0, round(float(gas[i].sum()) * self.per_hit))
            self._next[i] += 1
        self.toward[:] = np.nan
        for i in np.flatnonzero(live):
            log_p = None  # one posterior per UAV and reading, for the test and the approach
            if gas[i].mean() >= self.gate:
                log_p = self.log_posterior(int(i), positions[i], winds[i], gas.shape[1])
                fired[i] = float(np.exp(logsumexp(log_p[self.near]))) >= self.probability
            if self.approach and not fired[i] and self._hit_lately(int(i)):
                if log_p is None:
                    log_p = self.log_posterior(int(i), positions[i], winds[i], gas.shape[1])
                p = np.exp(log_p)
                mean = p @ self.grid
                spread = math.sqrt(float(p @ ((self.grid - mean) ** 2).sum(axis=1)))
                if spread <= APPROACH_SPREAD:
                    self.toward[i] = mean
        return fired

    def _hit_lately(self, row: int) -> bool:
        """UAV ``row`` counted a hit in one of its latest ``APPROACH_RECENT`` readings."""
        taken = min(int(self._next[row]), APPROACH_RECENT)
        slots = (self._next[row] - 1 - np.arange(taken)) % WINDOW
        return bool((self._hits[row, slots] > 0).any())

    def steer(self, actions: np.ndarray) -> np.ndarray:
        """(n,) ``actions`` with the approach's where the posterior is sure (:attr:`toward`):
        the move most nearly toward its mean, or stay within ``APPROACH_HOLD`` of it."""
        out = np.asarray(actions, dtype=np.int64).copy()
        for i in np.flatnonzero(np.isfinite(self.toward[:, 0])):
            offset = self.toward[i]
            distance = float(np.linalg.norm(offset))
            if distance <= APPROACH_HOLD:
                out[i] = STAY
            else:
                out[i] = int(np.argmax(_UNIT_DIRECTIONS @ (offset / distance)))
        return out

    def mass_near(self, row: int, here: np.ndarray, wind: np.ndarray, sensors: int) -> float:
        """The posterior probability that the source lies within 0.9 th_succ of ``here``,
        from UAV ``row``'s kept readings."""
        posterior = self.log_posterior(row, here, wind, sensors)
        return float(np.exp(logsumexp(posterior[self.near])))

    def log_posterior(
        self, row: int, here: np.ndarray, wind: np.ndarray, sensors: int
    ) -> np.ndarray:
        """(C,) the log posterior over the grid's candidate sources (offsets ``grid`` from
        ``here``), from UAV ``row``'s kept readings, a flat prior."""
        taken, hits = self._kept(row)
        # Reading r's offset from candidate c is a_r - g_c (a: from the UAV, g: the grid's
        # offsets): the squared distance |a|^2 - 2 a.g + |g|^2 (off by under 1e-11 m^2, the
        # least distance being 0.1 m) and the downwind part from (R,) and (C,) terms.
        a = taken - here[None, :]
        squared = a @ self._grid_minus_twice.T
        squared += (a * a).sum(axis=1)[:, None]
        squared += self._grid_squared[None, :]
        distance = np.sqrt(np.maximum(squared, _MIN_DISTANCE**2, out=squared), out=squared)
        d, speed = self.diffusivity, float(np.hypot(*wind))
        decay = np.sqrt(d * self.lifetime / (1.0 + speed * speed * self.lifetime / (4.0 * d)))
        # exp(drift / (2 D) - distance / decay) / distance * per_hit * sensors / (4 pi D),
        # the constant and the readings' downwind part folded in before broadcasting.
        scale = math.log(self.per_hit * sensors / (4.0 * math.pi * d))
        reading_part = a[:, :2] @ wind / (2.0 * d) + scale
        grid_part = self.grid[:, :2] @ wind / (2.0 * d)
        exponent = reading_part[:, None] - grid_part[None, :]
        exponent -= distance * (1.0 / decay)
        rate = np.exp(exponent, out=exponent)
        rate /= distance
        np.maximum(rate, 1e-12, out=rate)
        # Most readings count no hit: the log of the rate only where one did.
        counted = hits > 0
        log_like = hits[counted] @ np.log(rate[counted]) - rate.sum(axis=0)
        return log_like - logsumexp(log_like)

    def _kept(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """(m, 3) positions and (m,) hits the test weighs for UAV ``row``: its own kept
        readings, and pooled, every other UAV's and every heard peer's."""
        if not self.pooled:
            positions, hits = self._positions[row], self._hits[row]
        else:
            heard = [reading for kept in self._heard.values() for reading in kept]
            positions = np.concatenate(
                [self._positions.reshape(-1, 3), np.array([p for p, _ in heard]).reshape(-1, 3)]
            )
            hits = np.concatenate([self._hits.reshape(-1), np.array([h for _, h in heard])])
        kept = np.isfinite(positions[:, 0])
        return positions[kept], hits[kept]


def likelihood_arrival(mission: Mission, arrival_concentration: float) -> LikelihoodArrival | None:
    """The mission's likelihood test, or None where it is off (``arrival_likelihood`` 0)."""
    if not mission.episode.arrival_likelihood:
        return None
    return LikelihoodArrival(mission, arrival_concentration)
