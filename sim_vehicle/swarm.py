"""A batched swarm of point-mass UAVs in one simulated world, stepped in lockstep.

Every array has the agent axis first. The swarm is the only stateful part of the world
model: the map, the flight state and who is still flying.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.distance import cdist

from missions import Mission
from sim_vehicle import dynamics
from sim_vehicle.dynamics import PointMassState
from sim_vehicle.world import MapState, Towers, generate_map, start_positions
from swarm_common.arrays import BoolArray, FloatArray, points_array, row_norms
from swarm_common.plume import Plume
from swarm_common.sensors import GasSensors, sensor_offsets
from swarm_common.wind import WindProcess


@dataclass(frozen=True, eq=False)
class Readings:
    """What the swarm's sensors (and, for simulation only, the ground truth) say.

    n = agents, k = gas sensors. A UAV that crashed during the last step still shows in
    that step's readings (at its crash position, so others see what it hit); from the next
    step on it is no obstacle and its row keeps the values of the step it crashed in.
    """

    positions: FloatArray
    """(n, 3) ENU metres."""
    velocities: FloatArray
    """(n, 3) ENU m/s."""
    gas: FloatArray
    """(n, k) noisy concentration per sensor."""
    sensor_offsets: FloatArray
    """(k, 3) sensor offsets from the body centre, ENU metres."""
    nearest_offset: FloatArray
    """(n, 3) from the UAV centre to the nearest point of the nearest object (another
    active UAV or a tower, horizontal for a tower); zeros when there is no object."""
    nearest_clearance: FloatArray
    """(n,) distance to that object's surface (UAV: centre distance - uav_radius; tower:
    horizontal distance - tower radius); +inf when there is no object."""
    nearest_is_uav: BoolArray
    """(n,) whether the nearest object is a UAV."""
    collided: BoolArray
    """(n,) clearance <= uav_radius at any physics sub-step of the last step."""
    source_offset: FloatArray
    """(n, 3) TRUE vector to the nearest source: simulation-only ground truth."""
    source_distance: FloatArray
    """(n,) TRUE 3D distance to the nearest source: simulation-only ground truth."""
    active: BoolArray
    """(n,) False for UAVs out of the episode after a crash (episode.end_on_collision)."""
    wind: FloatArray
    """(n, 3) ENU m/s: each UAV's estimate of the wind (the true wind plus the estimate's
    noise, ``sensors.wind_noise_std``), what its autopilot reports in WIND / WIND_COV."""

    def __post_init__(self) -> None:
        for value in vars(self).values():
            value.setflags(write=False)


def nearest_objects(
    positions: FloatArray, visible: BoolArray, uav_radius: float, towers: Towers
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Offset to, clearance of and is-UAV flag of the nearest object of each UAV.

    ``positions`` (n, 3) ENU; the objects are the other ``visible`` (n,) UAVs (spheres of
    ``uav_radius``) and the towers. The conventions are those of ``Readings.nearest_offset``,
    ``nearest_clearance`` and ``nearest_is_uav``: zeros, +inf and False without an object.
    """
    n = positions.shape[0]
    clearance = np.full(n, np.inf)
    offset = np.zeros((n, 3))
    is_uav = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(visible)
    if idx.size > 1:
        sub = positions[idx]
        delta = sub[None, :, :] - sub[:, None, :]  # [a, b]: from a to b
        dist = row_norms(delta)
        np.fill_diagonal(dist, np.inf)
        nearest = dist.argmin(axis=1)
        rows = np.arange(idx.size)
        d = dist[rows, nearest]
        clear = d - uav_radius
        clearance[idx] = clear
        offset[idx] = delta[rows, nearest] * (clear / np.maximum(d, 1e-12))[:, None]
        is_uav[idx] = True
    if towers.count:
        delta_t = towers.centres[None, :, :] - positions[:, None, :2]
        dist_t = row_norms(delta_t)
        nearest = dist_t.argmin(axis=1)
        rows = np.arange(n)
        d = dist_t[rows, nearest]
        clear = d - towers.radius
        closer = clear < clearance
        clearance = np.where(closer, clear, clearance)
        toward = delta_t[rows, nearest] * (clear / np.maximum(d, 1e-12))[:, None]
        offset[closer, :2] = toward[closer]
        offset[closer, 2] = 0.0
        is_uav &= ~closer
    return offset, clearance, is_uav


def colliding(
    positions: FloatArray, active: BoolArray, uav_radius: float, towers: Towers
) -> tuple[BoolArray, BoolArray]:
    """Which ``active`` (n,) UAVs at (n, 3) ENU ``positions`` touch a tower, and which touch
    another active UAV: clearance <= ``uav_radius`` (towers: horizontal distance to the axis
    <= tower radius + uav_radius; UAVs: centre distance <= 2 uav_radius)."""
    n = positions.shape[0]
    tower_hit = np.zeros(n, dtype=bool)
    if towers.count:
        dist2 = cdist(positions[:, :2], towers.centres, "sqeuclidean")
        tower_hit = (dist2 <= (towers.radius + uav_radius) ** 2).any(axis=1) & active
    uav_hit = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(active)
    if idx.size > 1:
        sub = positions[idx]
        close = cdist(sub, sub, "sqeuclidean") <= (2.0 * uav_radius) ** 2
        uav_hit[idx] = close.sum(axis=1) > 1  # every UAV is "close" to itself
    return tower_hit, uav_hit


def out_of_reach(
    positions: FloatArray, active: BoolArray, uav_radius: float, towers: Towers, reach: float
) -> bool:
    """True when no ``active`` UAV can touch a tower or another active UAV (the test of
    :func:`colliding`) while each moves at most ``reach`` metres from (n, 3) ``positions``.

    Only horizontal distances: flight within a decision period moves a UAV at most its
    greatest speed times the period horizontally (the walls only cut a move short), but
    the terrain can lift it without bound. A pair needs to close 2 ``reach``; 1 mm of margin
    covers the rounding of the distances."""
    margin = 1e-3
    idx = np.flatnonzero(active)
    en = positions[idx, :2]
    if towers.count and idx.size:
        dist2 = cdist(en, towers.centres, "sqeuclidean")
        if dist2.min() <= (towers.radius + uav_radius + reach + margin) ** 2:
            return False
    if idx.size > 1:
        dist2 = cdist(en, en, "sqeuclidean")
        np.fill_diagonal(dist2, np.inf)
        if dist2.min() <= (2.0 * uav_radius + 2.0 * reach + margin) ** 2:
            return False
    return True


class Swarm:
    """n point-mass UAVs with gas sensors in a world whose map changes now and then."""

    def __init__(
        self, mission: Mission, rng: np.random.Generator, n_agents: int | None = None
    ) -> None:
        n = mission.swarm.n_uavs if n_agents is None else n_agents
        if n < 1:
            raise ValueError(f"n_agents: need at least one UAV, got {n}")
        self.mission = mission
        self.n_agents = n
        # Separate streams: the maps and starts of a seed do not depend on the noise level
        # or the number of steps flown.
        self._map_rng, self._start_rng, self._noise_rng = rng.spawn(3)
        # Spawned from the noise stream (which it does not advance), so the maps, starts
        # and gas noise of a seed are what they were before the wind varied.
        self._wind_rng = self._noise_rng.spawn(1)[0]
        self.wind = WindProcess(mission.world.plume, self._wind_rng)
        """The true wind; it moves on by one decision period per step."""
        self._offsets = sensor_offsets(mission.sensors)
        self._map = generate_map(mission, self._map_rng)
        self._sensors = GasSensors(self._offsets, self._map.noise_std)
        self._resets = 0
        episode = mission.episode
        self._substeps = max(1, round(episode.decision_period * episode.physics_rate))
        self._dt = episode.decision_period / self._substeps
        (e0, e1), (n0, n1) = mission.area.bounds
        self._lower = np.tile([e0, n0, 0.0], (n, 1))
        self._upper = np.tile([e1, n1, 0.0], (n, 1))
        self._state: PointMassState | None = None
        self._active = np.ones(n, dtype=bool)
        self._readings: Readings | None = None

    @property
    def map(self) -> MapState:
        """The current map (the first one exists before the first reset)."""
        return self._map

    @property
    def sensors(self) -> GasSensors:
        """The gas sensors of every UAV, with this map's noise level."""
        return self._sensors

    @property
    def plume(self) -> Plume:
        """The map's plume under the wind of now."""
        if not self.wind.varies:
            return self._map.plume
        return self._map.plume.with_wind(self.wind.vector)

    def concentration(self, points: npt.ArrayLike) -> FloatArray:
        """True (mean) concentration at (m, 3) ENU points under the wind of now: (m,)."""
        return self.plume.concentration(points)

    def reset(
        self, positions: npt.ArrayLike | None = None, map_state: MapState | None = None
    ) -> Readings:
        """Start an episode: a new map every map_change_period resets, new starts, all active.

        ``map_state`` replaces the current map from now on (the schedule of map changes
        goes on counting resets); ``positions`` (n, 3) ENU replaces the drawn start
        positions as given. Both are for scenarios, evaluation and tests.
        """
        if map_state is not None:
            self._use_map(map_state)
        elif self._resets > 0 and self._resets % self.mission.world.map_change_period == 0:
            self._use_map(generate_map(self.mission, self._map_rng))
        self._resets += 1
        self.wind.reset()
        if positions is None:
            starts = start_positions(self.mission, self._map, self.n_agents, self._start_rng)
        else:
            starts = points_array(positions, 3, "positions").copy()
            if starts.shape[0] != self.n_agents or not np.all(np.isfinite(starts)):
                raise ValueError(
                    f"positions: expected {self.n_agents} finite rows of (east, north, up) "
                    f"metres, got shape {starts.shape}"
                )
        self._state = PointMassState(starts, np.zeros_like(starts))
        self._active = np.ones(self.n_agents, dtype=bool)
        self._readings = None
        self._readings = self._read(self._state, np.zeros(self.n_agents, dtype=bool), self._active)
        return self._readings

    def draw_map(self, seed: int | None = None) -> MapState:
        """A new map for ``reset(map_state=...)``: the next of this swarm's map stream, or
        the map that ``seed`` draws (the same seed, the same map)."""
        rng = self._map_rng if seed is None else np.random.default_rng(seed)
        return generate_map(self.mission, rng)

    def _use_map(self, map_state: MapState) -> None:
        self._map = map_state
        self._sensors = GasSensors(self._offsets, map_state.noise_std)

    def readings(self) -> Readings:
        """Readings of the current state: what the last reset or step returned."""
        if self._readings is None:
            raise RuntimeError("Swarm.readings: call reset() first")
        return self._readings

    def step(self, vel_setpoints: npt.ArrayLike) -> Readings:
        """Fly (n, 3) ENU velocity setpoints for one decision period; crashed UAVs stay put."""
        state = self._state
        if state is None:
            raise RuntimeError("Swarm.step: call reset() first")
        setpoints = points_array(vel_setpoints, 3, "vel_setpoints")
        if setpoints.shape[0] != self.n_agents or not np.all(np.isfinite(setpoints)):
            raise ValueError(
                f"vel_setpoints: expected {self.n_agents} finite rows of (east, north, up) "
                f"m/s, got shape {setpoints.shape}"
            )
        safety = self.mission.safety
        stop_crashed = self.mission.episode.end_on_collision
        visible = self._active.copy()
        active = self._active.copy()
        collided = np.zeros(self.n_agents, dtype=bool)
        # Each sub-step moves the velocity along the segment towards the setpoint (or cuts
        # it), so no speed in this period exceeds the faster of now's and the setpoint's.
        speed = max(float(row_norms(state.velocities).max()), float(row_norms(setpoints).max()))
        reach = min(speed, safety.max_speed) * self.mission.episode.decision_period
        check = not out_of_reach(state.positions, active, self.mission.swarm.uav_radius,
                                 self._map.towers, reach)  # fmt: skip
        for _ in range(self._substeps):
            moved = dynamics.step(state, setpoints, self._dt, safety.max_accel, safety.max_speed)
            moved = self._constrain(moved)
            if not active.all():
                moved = PointMassState(
                    np.where(active[:, None], moved.positions, state.positions),
                    np.where(active[:, None], moved.velocities, 0.0),
                )
            state = moved
            if not check:
                continue
            hit = self._colliding(state.positions, active)
            if hit.any():
                collided |= hit
                if stop_crashed:
                    active &= ~hit
                    state = PointMassState(
                        state.positions, np.where(hit[:, None], 0.0, state.velocities)
                    )
        self._state = state
        self._active = active
        self.wind.advance(self.mission.episode.decision_period)
        self._readings = self._read(state, collided, visible)
        return self._readings

    def _constrain(self, state: PointMassState) -> PointMassState:
        """Area walls (the bounding box, also for a polygon area) and the altitude band."""
        band = self.mission.area.altitude
        en = np.clip(state.positions[:, :2], self._lower[0, :2], self._upper[0, :2])
        ground = self._map.terrain.height(en)
        # The buffers only carry this sub-step's bounds into clip_to_bounds.
        self._lower[:, 2] = ground + band.min
        self._upper[:, 2] = ground + band.max
        return dynamics.clip_to_bounds(state, self._lower, self._upper)

    def _colliding(self, positions: FloatArray, active: BoolArray) -> BoolArray:
        """(n,) active UAVs whose clearance to a tower or another active UAV is <= uav_radius."""
        tower_hit, uav_hit = colliding(
            positions, active, self.mission.swarm.uav_radius, self._map.towers
        )
        result: BoolArray = tower_hit | uav_hit
        return result

    def _read(self, state: PointMassState, collided: BoolArray, visible: BoolArray) -> Readings:
        """Readings of the current state; rows of UAVs out before the last step are kept."""
        positions = state.positions
        gas = self._sensors.read(self.plume, positions, self._noise_rng)
        nearest_offset, nearest_clearance, nearest_is_uav = nearest_objects(
            positions, visible, self.mission.swarm.uav_radius, self._map.towers
        )
        to_sources = self._map.sources[None, :, :] - positions[:, None, :]
        distances = row_norms(to_sources)
        which = distances.argmin(axis=1)
        rows = np.arange(self.n_agents)
        fresh = {
            "positions": positions,
            "velocities": state.velocities,
            "gas": gas,
            "nearest_offset": nearest_offset,
            "nearest_clearance": nearest_clearance,
            "nearest_is_uav": nearest_is_uav,
            "collided": collided,
            "source_offset": to_sources[rows, which],
            "source_distance": distances[rows, which],
            "wind": self.wind.estimate(
                self.n_agents, self.mission.sensors.wind_noise_std, self._wind_rng
            ),
        }
        previous = self._readings
        if previous is not None and not visible.all():
            out = ~visible
            for name, value in fresh.items():
                kept = value.copy()
                kept[out] = getattr(previous, name)[out]
                fresh[name] = kept
        return Readings(sensor_offsets=self._offsets, active=self._active.copy(), **fresh)
