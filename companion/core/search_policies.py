"""Classical plume-search baselines beside gradient following: what they share.

Two search strategies from the odour-tracking literature, batch-first (a leading agent axis
``n``: one live UAV or a whole simulated swarm) and stateful across an episode:

- ``cast-surge`` (:mod:`companion.core.cast_surge`): the moth's behaviour (Kennedy and
  Marsh 1974; Balkovsky and Shraiman 2002) as robots fly it (Li, Farrell and Cardé 2001;
  Lochmatter 2010): surge upwind while gas is detected, cast crosswind in widening legs
  once the plume is lost, a crosswind zigzag drifting downwind before the first detection.
- ``infotaxis`` (:mod:`companion.core.infotaxis`): Vergassola, Villermaux and Shraiman
  (Nature 445, 2007): a belief over the source's position, updated by Bayes' rule with the
  mission's plume model, and the move that most lowers its expected entropy (by default
  its expected search time, entropy and distance together: the module says why).

Both read only what a UAV has on board (:class:`SearchInputs`: its gas readings, position,
wind estimate and clock) and what the mission file declares (area, plume model, source
strength and height above ground, sensor noise). The simulator's truth is never read; the
arrival test that stops a UAV is the caller's. This module holds the interface, the
factory :func:`make_search_policy` and the parts both strategies fly with: the smoothed
wind, the altitude hold, the walls and the final approach (docs/baselines.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from companion.core.actions import DIRECTIONS, STAY, best_direction
from companion.core.perception import PerceptionConfig
from missions import Mission
from swarm_common.sensors import DETECTION_ARRIVAL_FRACTION, DETECTION_NOISE_SIGMAS

__all__ = [
    "SEARCH_POLICIES",
    "AltitudeHold",
    "SearchArena",
    "SearchInputs",
    "SearchPolicy",
    "SourceApproach",
    "WindTracker",
    "make_search_policy",
    "rule_noise_std",
    "steer",
]

SearchName = Literal["cast-surge", "infotaxis"]
SEARCH_POLICIES: tuple[SearchName, ...] = ("cast-surge", "infotaxis")
"""The names :func:`make_search_policy` knows."""


@dataclass(frozen=True)
class SearchInputs:
    """What a search policy reads at one decision, for n UAVs."""

    gas: np.ndarray
    """(n, k) gas readings, one per sensor."""
    positions: np.ndarray
    """(n, 3) ENU metres in the mission frame."""
    wind: np.ndarray
    """(n, 3) ENU m/s wind estimate; a NaN row is unknown (the mission's wind is used)."""
    t: float
    """Seconds since the episode started."""
    live: np.ndarray
    """(n,) bool: under the policy's control (not holding at the source, not crashed)."""

    def __post_init__(self) -> None:
        n = np.shape(self.positions)[0] if np.ndim(self.positions) == 2 else -1
        shapes = {
            "gas": (np.ndim(self.gas) == 2 and np.shape(self.gas)[0] == n),
            "positions": np.shape(self.positions) == (n, 3),
            "wind": np.shape(self.wind) == (n, 3),
            "live": np.shape(self.live) == (n,),
        }
        for name, ok in shapes.items():
            if not ok:
                raise ValueError(
                    f"SearchInputs.{name}: shape {np.shape(getattr(self, name))} does not fit "
                    f"positions {np.shape(self.positions)} (gas (n, k), positions and wind "
                    "(n, 3), live (n,))"
                )

    @property
    def n(self) -> int:
        return int(self.positions.shape[0])


class SearchPolicy(Protocol):
    """A stateful search strategy: reset at each episode, then one action per decision."""

    def reset(self, n: int) -> None:
        """A new episode for n UAVs: forget everything learned in the last one."""
        ...

    def act(self, obs: SearchInputs) -> np.ndarray:
        """(n,) int64 actions 0..26 (``companion.core.actions``); stay for UAVs not live."""
        ...


@dataclass(frozen=True)
class SearchArena:
    """What a search policy knows of the mission: the area, the plume, the gas levels."""

    lower: np.ndarray
    """(2,) (east, north) of the area's lower corner, less the geofence margin, metres."""
    upper: np.ndarray
    """(2,) (east, north) of the upper corner, less the margin."""
    prior_wind: np.ndarray
    """(2,) the mission's mean wind (east, north), m/s: used while a UAV has no estimate."""
    advected: bool
    """The plume is carried by the wind (gaussian, intermittent), not isotropic."""
    altitude_offset: float
    """The source's height above the ground less the start altitude above the ground, m."""
    step_length: float
    """Metres one move covers in a decision period (speed x period)."""
    decision_period: float
    """Seconds per decision."""
    detection_level: float
    """Mean reading at or above which a UAV has detected gas."""
    arrival_concentration: float
    """Mean reading at which the caller's on-board arrival test stops a UAV."""
    cfg: PerceptionConfig
    """The perception settings (sensor layout for the sensed gradient)."""
    noise_std: float
    """Standard deviation of one reading's Gaussian noise, concentration units."""
    hit_quantum: float
    """What one hit adds to a reading, 1 / (hit_rate sample_time), intermittent model;
    0 for the time-averaged models (their readings carry no shot noise)."""

    @classmethod
    def of(cls, mission: Mission, cfg: PerceptionConfig, noise_std: float) -> SearchArena:
        (e0, e1), (n0, n1) = mission.area.bounds
        margin = mission.safety.geofence_margin
        ep, plume = mission.episode, mission.world.plume
        return cls(
            lower=np.array([e0 + margin, n0 + margin]),
            upper=np.array([e1 - margin, n1 - margin]),
            prior_wind=np.asarray(plume.wind, dtype=np.float64),
            advected=plume.model != "isotropic",
            altitude_offset=mission.world.sources[0].height - mission.swarm.start_altitude,
            step_length=ep.speed * ep.decision_period,
            decision_period=ep.decision_period,
            detection_level=cfg.detection_level,
            arrival_concentration=cfg.arrival_concentration,
            cfg=cfg,
            noise_std=noise_std,
            hit_quantum=(
                1.0 / (plume.hit_rate * plume.sample_time_s)
                if plume.model == "intermittent"
                else 0.0
            ),
        )

    def reading_variance(self, mean: np.ndarray) -> np.ndarray:
        """(n,) variance of one sensor's reading about a mean concentration (n,): the
        Gaussian noise, plus the Poisson shot noise of the hits (intermittent model)."""
        return self.noise_std**2 + self.hit_quantum * np.maximum(mean, 0.0)

    def gradient_z(self, gas: np.ndarray) -> np.ndarray:
        """(n, 3) the sensed gas gradient of (n, k) readings in units of its own noise's
        standard deviation (per component): how sure each UAV is of each slope."""
        gas = np.asarray(gas, dtype=np.float64)
        raw = (gas - gas.mean(axis=1, keepdims=True)) @ self.cfg.slope.T
        gain = np.sum(self.cfg.slope**2, axis=1)  # (3,): variance of a slope per unit
        std = np.sqrt(self.reading_variance(gas.mean(axis=1))[:, None] * gain[None, :])
        return np.divide(raw, std, out=np.zeros_like(raw), where=std > 0)

    def detected(self, gas: np.ndarray) -> np.ndarray:
        """(n,) mean reading over the k sensors at or above the detection level."""
        return np.asarray(gas, dtype=np.float64).mean(axis=1) >= self.detection_level

    def keep_inside(
        self, positions: np.ndarray, direction: np.ndarray, bounce: bool, lookahead: float = 2.0
    ) -> np.ndarray:
        """(n, 2) horizontal directions that do not carry (n, 3) positions out of the area
        within ``lookahead`` moves: each component heading out through a wall is reversed
        (``bounce``: turn back) or zeroed (slide along the wall)."""
        ahead = positions[:, :2] + lookahead * self.step_length * direction
        out = ((ahead > self.upper) & (direction > 0)) | ((ahead < self.lower) & (direction < 0))
        return np.where(out, -direction if bounce else 0.0, direction)


class WindTracker:
    """Each UAV's wind estimate smoothed over ``tau_s`` (an exponential moving average):
    the autopilot's estimate is noisy (``sensors.wind_noise_std``), the wind slow."""

    def __init__(self, prior: np.ndarray, tau_s: float) -> None:
        self.prior = np.asarray(prior, dtype=np.float64)
        self.tau_s = tau_s
        self.wind = np.zeros((0, 2))
        self._seen = np.zeros(0, dtype=bool)
        self._t = 0.0

    def reset(self, n: int) -> None:
        self.wind = np.tile(self.prior, (n, 1))
        self._seen = np.zeros(n, dtype=bool)
        self._t = 0.0

    def update(self, obs: SearchInputs) -> np.ndarray:
        """(n, 2) the smoothed wind (east, north), m/s, after this decision's estimates."""
        estimate = np.asarray(obs.wind, dtype=np.float64)[:, :2]
        known = np.all(np.isfinite(estimate), axis=1)
        weight = 1.0 - math.exp(-max(obs.t - self._t, 0.0) / self.tau_s)
        # The first estimate a UAV gets replaces the prior outright.
        weight_n = np.where(self._seen, weight, 1.0)[:, None]
        blended = self.wind + weight_n * (np.where(known[:, None], estimate, 0.0) - self.wind)
        self.wind = np.where(known[:, None], blended, self.wind)
        self._seen |= known
        self._t = obs.t
        return self.wind

    def frame(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) unit downwind and (n, 2) unit crosswind (downwind turned 90° left)."""
        speed = np.linalg.norm(self.wind, axis=1, keepdims=True)
        fallback = self.prior if np.hypot(*self.prior) > 0 else np.array([1.0, 0.0])
        down = np.where(speed > 1e-6, self.wind / np.maximum(speed, 1e-12), fallback)
        down = down / np.linalg.norm(down, axis=1, keepdims=True)
        return down, np.column_stack([-down[:, 1], down[:, 0]])


class AltitudeHold:
    """Fly at the height the mission gives the source above the ground.

    A UAV knows no terrain, so its best guess of the source's altitude is where it started
    (``swarm.start_altitude`` above its ground) shifted by the source's height above the
    ground less that start altitude (``world.sources[0].height``): the target is set from
    its first position and held, within ``tolerance`` metres.
    """

    def __init__(self, offset: float, tolerance: float = 0.75) -> None:
        self.offset = offset
        self.tolerance = tolerance
        self.target = np.zeros(0)

    def reset(self, n: int) -> None:
        self.target = np.full(n, np.nan)

    def update(self, positions: np.ndarray) -> np.ndarray:
        """(n,) the climb (+) or descent (-) wanted, in [-1, 1], after setting new targets."""
        z = np.asarray(positions, dtype=np.float64)[:, 2]
        self.target = np.where(np.isnan(self.target), z + self.offset, self.target)
        error = self.target - z
        return np.where(np.abs(error) > self.tolerance, np.clip(error / 2.0, -1.0, 1.0), 0.0)

    def follow_plume(
        self,
        positions: np.ndarray,
        climb: np.ndarray,
        z_up: np.ndarray,
        sure_z: float,
        in_plume: np.ndarray,
    ) -> np.ndarray:
        """(n,) climbs: where a UAV is ``in_plume`` (n,) and the vertical gradient is sure
        (``z_up`` (n,), in noise standard deviations, at least ``sure_z``) it climbs or
        descends along it and holds the height it reaches; elsewhere ``climb`` (n,)."""
        sure = (np.abs(z_up) >= sure_z) & np.asarray(in_plume, dtype=bool)
        self.target = np.where(sure, np.asarray(positions)[:, 2], self.target)
        return np.where(sure, np.sign(z_up), climb)


def steer(horizontal: np.ndarray, climb: np.ndarray) -> np.ndarray:
    """(n,) actions for (n, 2) horizontal directions and (n,) climbs in [-1, 1]: the move
    best aligned with both (a climb of 0.5 or more against a unit heading takes the
    diagonal); stay where both are zero."""
    h = np.asarray(horizontal, dtype=np.float64)
    norm = np.linalg.norm(h, axis=1, keepdims=True)
    unit = np.divide(h, norm, out=np.zeros_like(h), where=norm > 1e-9)
    wanted = np.column_stack([unit, climb])
    actions = best_direction(wanted)
    return np.where(np.linalg.norm(wanted, axis=1) > 1e-9, actions, STAY).astype(np.int64)


class SourceApproach:
    """The last metres: near the source (mean reading at least ``near_fraction`` of the
    arrival level) a UAV follows the sensed 3D gradient where it is sure (``sure_z`` noise
    standard deviations), and otherwise hovers for up to ``listen_steps`` decisions.

    The wind alone cannot say where along the plume the source is, and the altitude guess
    of :class:`AltitudeHold` can be metres off, while this close the Gaussian plume's
    gradient is strong; robotic moth-inspired tracers likewise end with a separate source
    declaration phase (Li, Farrell, Pang and Arrieta 2006). Hits do not give a sure
    gradient: there the UAV hovers, and the readings it gets there may be the ones the
    caller's arrival test needs.
    """

    def __init__(
        self, arena: SearchArena, near_fraction: float, sure_z: float, listen_steps: int
    ) -> None:
        self.arena = arena
        self.near_fraction = near_fraction
        self.sure_z = sure_z
        self.listen_steps = listen_steps
        self.listened = np.zeros(0, dtype=np.int64)

    def reset(self, n: int) -> None:
        self.listened = np.zeros(n, dtype=np.int64)

    def actions(
        self,
        heading: np.ndarray,
        climb: np.ndarray,
        gas: np.ndarray,
        z: np.ndarray,
        live: np.ndarray,
    ) -> np.ndarray:
        """(n,) the actions: ``heading`` (n, 2) and ``climb`` (n,) away from the source,
        the gradient or a hover near it (gradient in noise units ``z`` (n, 3)); stay for
        UAVs not ``live``."""
        mean = np.asarray(gas, dtype=np.float64).mean(axis=1)
        near = mean >= self.near_fraction * self.arena.arrival_concentration
        sure = np.linalg.norm(z, axis=1) >= self.sure_z
        listen = near & ~sure & (self.listened < self.listen_steps)
        self.listened = np.where(listen, self.listened + 1, np.where(near, self.listened, 0))
        actions = np.where(near & sure, best_direction(z), steer(heading, climb))
        actions = np.where(listen, STAY, actions)
        return np.where(live, actions, STAY).astype(np.int64)


def unit_moves(horizontal_only: bool = True) -> np.ndarray:
    """Indices of the moves a planner considers: stay and the 8 horizontal moves, or all."""
    if not horizontal_only:
        return np.arange(DIRECTIONS.shape[0])
    return np.flatnonzero(DIRECTIONS[:, 2] == 0.0)


def rule_noise_std(cfg: PerceptionConfig) -> float:
    """One reading's noise standard deviation as the mission's automatic detection rule
    implies it (the detection level is 3 standard deviations of the mean of the k
    readings): what a live companion knows of its sensor's noise."""
    return cfg.detection_level / 3.0 * math.sqrt(cfg.n_sensors)


def noise_floor(cfg: PerceptionConfig) -> float:
    """The least noise standard deviation the baselines assume for one reading: a third of
    the auto detection level's floor (1/1000 of the arrival level), so 1/3000 of the
    arrival level, below every bundled mission's noise at variance 0.1."""
    return DETECTION_ARRIVAL_FRACTION * cfg.arrival_concentration / DETECTION_NOISE_SIGMAS


def make_search_policy(
    name: str,
    mission: Mission,
    cfg: PerceptionConfig,
    seed: int = 0,
    *,
    noise_std: float | None = None,
    shared: bool = False,
) -> SearchPolicy:
    """The search baseline ``name`` (one of :data:`SEARCH_POLICIES`) for ``mission``.

    ``cfg`` carries the map's arrival and detection levels. ``noise_std`` is the standard
    deviation of one gas reading's noise (the simulated map's ``noise_std``; infotaxis's
    likelihood needs it); None takes the detection level as 3 standard deviations of the
    mean of the k readings, the mission's automatic rule. ``shared``: infotaxis keeps one
    belief for the whole swarm, updated with every UAV's readings (cast-surge ignores it).
    """
    if noise_std is None:
        noise_std = rule_noise_std(cfg)
    # The strategies' tests are scaled by the noise; without any (noise 0) every change is
    # significant and infotaxis's likelihood has no width: so never below the floor
    # (docs/baselines.md).
    noise_std = max(noise_std, noise_floor(cfg))
    arena = SearchArena.of(mission, cfg, noise_std)
    # Imported here, not at the top: both strategies build on this module's parts.
    if name == "cast-surge":
        from companion.core.cast_surge import CastSurge

        return CastSurge(arena)
    if name == "infotaxis":
        from companion.core.infotaxis import Infotaxis

        return Infotaxis(arena, mission, shared=shared, seed=seed)
    raise ValueError(f"search policy: unknown name {name!r}; expected one of {SEARCH_POLICIES}")
