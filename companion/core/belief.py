"""A belief over where the source is, from hits and misses: infotaxis's, and the belief state's.

Each of n UAVs (or the whole swarm, ``shared``) keeps the probability of the source in each
cell of a grid over the area (the source's east and north), uniform at the start. After
every reading Bayes' rule multiplies in the likelihood of what was read under each
candidate source, from the mission's own plume model (``swarm_common.plume.make_plume``:
the candidate source, the UAV's smoothed wind estimate as the plume's wind, the mission's
strength) and the sensor's noise.

A reading is one of a few ordered levels (outcomes o): below the detection level, then
levels spaced geometrically up to the arrival level. Their probabilities: for the
time-averaged models (isotropic, gaussian), the mean of the k readings is Gaussian about
the model's concentration c, with the sensor noise's std / sqrt(k) and a model error
``model_error`` * c; for the intermittent model, the k sensors' hits are Poisson with mean
k c hit_rate sample_time. A small share ``outlier`` of every outcome's probability is
spread evenly, so that the unmodelled (terrain under the source, gusts) never rules a cell
out for good. Cells within the arrival radius of a UAV that was not stopped there are
scaled by ``not_found`` (soft: the source may be above or below it).

The source's height is not known to a UAV (the terrain under it is not): the likelihood
assumes the source at the UAV's own altitude.

Two users: :class:`~companion.core.infotaxis.Infotaxis` plans its moves on it
(:meth:`SourceBelief.move_values`), and the ``belief`` state (``learning.state: belief``)
hands a learned policy a summary of each UAV's own belief, :meth:`TrackedBelief.features`
(``N_BELIEF_FEATURES`` values, ENU frame; :func:`tracked_belief` builds it for a mission;
the ``guided`` state's :class:`~companion.core.infotaxis.GuidedBelief` adds its own
infotaxis's move):

====  =========================================================================
 2    offset from the UAV to the belief's mean / ``length_scale`` (norm <= 1)
 1    the belief's spread: sqrt(var_east + var_north) / ``length_scale`` (<= 1)
 1    its entropy / log(cells): 1 while nothing is known, towards 0 when sure
 2    offset to the most probable cell / ``length_scale`` (norm <= 1)
 1    the belief's mass within ``near_radius`` of the UAV
====  =========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.special import ndtr, pdtr, xlogy

from companion.core.actions import DIRECTIONS
from companion.core.memory import N_BELIEF_FEATURES, capped_offset
from companion.core.perception import PerceptionConfig
from companion.core.search_policies import SearchArena, SearchInputs, WindTracker, rule_noise_std
from missions import Mission
from swarm_common.plume import ARRIVAL_RADIUS_FRACTION, Plume, make_plume

__all__ = [
    "BeliefSettings",
    "Criterion",
    "SourceBelief",
    "TrackedBelief",
    "tracked_belief",
]

Criterion = Literal["entropy", "space-aware"]


@dataclass(frozen=True)
class BeliefSettings:
    """The belief's grid and the likelihood's allowances (docs/baselines.md)."""

    cells: int = 50
    """Cells along the area's longer side (50: 2 m cells in a 100 m box)."""
    levels: int = 8
    """Reading levels from the detection level to the arrival level (outcomes: levels + 1)."""
    model_error: float = 0.3
    """Relative standard deviation of the plume model's concentration (time-averaged)."""
    outlier: float = 0.02
    """Share of each outcome's probability spread evenly over all outcomes."""
    not_found: float = 0.5
    """Factor on the cells within the arrival radius of a UAV that was not stopped there."""


PRUNE = 1e-15
"""Infotaxis's expectations (:meth:`SourceBelief.move_values`) skip the cells whose
probability is below this share of the most probable cell's."""


def poisson_below(edges: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """(N, E) P(X < edge) for X Poisson with (N,) means ``expected``, at (E,) whole-number
    ``edges`` >= 1: scipy's ``pdtr(edges - 1, expected)``, summed from the probability mass
    function's recurrence (under half of pdtr's cost on the edges a belief uses)."""
    edges = np.asarray(edges)
    whole = np.rint(edges).astype(np.int64)
    if edges.size == 0 or whole.min() < 1 or not (edges == whole).all():
        result: np.ndarray = pdtr(edges[None, :] - 1.0, expected[:, None])
        return result
    mu = np.asarray(expected, dtype=np.float64)
    pmf = np.exp(-mu)
    cdf = pmf.copy()
    out = np.empty((mu.size, edges.size))
    k_out = {int(k): j for j, k in enumerate(whole - 1)}
    for k in range(int(whole.max())):
        if k > 0:
            pmf = pmf * mu / k
            cdf = cdf + pmf
        if k in k_out:
            out[:, k_out[k]] = cdf
    return np.minimum(out, 1.0)


class SourceBelief:
    """``rows`` beliefs over the source's cell (one per UAV, or one for a shared swarm)."""

    def __init__(self, arena: SearchArena, mission: Mission, settings: BeliefSettings) -> None:
        self.arena = arena
        self.settings = s = settings
        (e0, e1), (n0, n1) = mission.area.bounds
        size = max(e1 - e0, n1 - n0) / s.cells
        self.cell_size = size
        east = np.arange(e0 + size / 2, e1, size)
        north = np.arange(n0 + size / 2, n1, size)
        grid_e, grid_n = np.meshgrid(east, north, indexing="ij")
        self.cells = np.column_stack([grid_e.ravel(), grid_n.ravel()])
        """(G, 2) east, north of every candidate source cell, metres."""
        self.found_radius = ARRIVAL_RADIUS_FRACTION * mission.episode.success_threshold
        source = mission.world.sources[0]
        self.plume = make_plume(mission.world.plume, np.zeros((1, 3)), [source.strength])
        """The mission's plume around a source at the origin (moved by the offsets)."""
        self._levels = self._level_edges()
        self.probability = np.zeros((0, self.cells.shape[0]))
        """(rows, G) the probability of the source in each cell."""

    def _level_edges(self) -> np.ndarray:
        """The outcomes' lower edges above the first: mean readings (time-averaged models)
        or hit counts of all k sensors together (intermittent model)."""
        arena = self.arena
        edges = np.geomspace(
            arena.detection_level,
            max(arena.arrival_concentration, arena.detection_level * 2),
            self.settings.levels,
        )
        if arena.hit_quantum == 0.0:
            return edges
        hits = np.ceil(edges * arena.cfg.n_sensors / arena.hit_quantum - 1e-9)
        return np.unique(np.maximum(hits, 1.0))

    def reset(self, rows: int) -> None:
        g = self.cells.shape[0]
        self.probability = np.full((rows, g), 1.0 / g)

    def outcome(self, gas: np.ndarray) -> np.ndarray:
        """(n,) the outcome index of each UAV's readings (0: below the detection level)."""
        mean = np.asarray(gas, dtype=np.float64).mean(axis=1)
        if self.arena.hit_quantum == 0.0:
            return np.searchsorted(self._levels, mean, side="right")
        hits = np.rint(np.maximum(mean, 0.0) * self.arena.cfg.n_sensors / self.arena.hit_quantum)
        return np.searchsorted(self._levels, hits, side="right")

    def likelihood(self, plume: Plume, offsets: np.ndarray) -> np.ndarray:
        """(..., O) the probability of each outcome at (..., 2) horizontal offsets of a UAV
        from the candidate sources (the source at the UAV's altitude)."""
        c = self._concentration(plume, offsets)
        below = self._below(c, self._levels)
        probs = np.empty((c.size, below.shape[1] + 1))
        probs[:, 0] = below[:, 0]
        np.subtract(below[:, 1:], below[:, :-1], out=probs[:, 1:-1])
        np.subtract(1.0, below[:, -1], out=probs[:, -1])
        probs = self._allowed(probs)
        return probs.reshape(*offsets.shape[:-1], probs.shape[1])

    def outcome_likelihood(self, plume: Plume, offsets: np.ndarray, outcome: int) -> np.ndarray:
        """(...,) the probability of one ``outcome`` at (..., 2) offsets: the column of
        :meth:`likelihood`, at the cost of two of its levels."""
        c = self._concentration(plume, offsets)
        edges = self._levels[max(outcome - 1, 0) : outcome + 1]
        below = self._below(c, edges)
        lo = below[:, 0] if outcome > 0 else np.zeros(c.size)
        hi = below[:, -1] if outcome < self._levels.size else np.ones(c.size)
        probs = self._allowed((hi - lo)[:, None])[:, 0]
        return probs.reshape(offsets.shape[:-1])

    @staticmethod
    def _concentration(plume: Plume, offsets: np.ndarray) -> np.ndarray:
        flat = offsets.reshape(-1, 2)
        points = np.column_stack([flat, np.zeros(flat.shape[0])])
        return np.asarray(plume.concentration(points), dtype=np.float64)

    def _below(self, c: np.ndarray, edges: np.ndarray) -> np.ndarray:
        """(N, E) the probability of a reading below each edge at concentrations (N,)."""
        s, arena = self.settings, self.arena
        if arena.hit_quantum == 0.0:
            k = arena.cfg.n_sensors
            std = np.sqrt(arena.noise_std**2 / k + (s.model_error * c) ** 2)
            std = np.maximum(std, 1e-12 * max(arena.detection_level, 1e-300))
            result: np.ndarray = ndtr((edges[None, :] - c[:, None]) / std[:, None])
            return result
        expected = c * arena.cfg.n_sensors / arena.hit_quantum
        return poisson_below(edges, expected)

    def _allowed(self, probs: np.ndarray) -> np.ndarray:
        """Outcome probabilities with the ``outlier`` share spread evenly over all O."""
        outlier = self.settings.outlier
        return (1.0 - outlier) * np.clip(probs, 0.0, 1.0) + outlier / (self._levels.size + 1)

    def update(self, row: int, plume: Plume, here: np.ndarray, outcome: int) -> None:
        """Bayes' rule on one belief with one UAV's reading at ``here`` (2,)."""
        belief = self.probability[row]
        belief = belief * self.outcome_likelihood(plume, here[None, :] - self.cells, outcome)
        near = np.linalg.norm(self.cells - here[None, :], axis=1) <= self.found_radius
        belief = np.where(near, belief * self.settings.not_found, belief)
        total = belief.sum()
        self.probability[row] = belief / total if total > 0 else 1.0 / belief.size

    def mass_within(self, row: int, centre: np.ndarray, radius: float) -> float:
        """Belief ``row``'s mass within ``radius`` metres of (2,) or (3,) ``centre``."""
        near = np.linalg.norm(self.cells - np.asarray(centre)[None, :2], axis=1) <= radius
        return float(self.probability[row][near].sum())

    def usable_wind(self, wind: np.ndarray) -> np.ndarray:
        """The wind as the plume's: the mission's where the estimate is too weak to carry
        a Gaussian plume (a tenth of the mission's speed)."""
        prior = self.arena.prior_wind
        return wind if np.hypot(*wind) >= 0.1 * np.hypot(*prior) else prior

    def move_values(
        self,
        row: int,
        plume: Plume,
        here: np.ndarray,
        moves: np.ndarray,
        criterion: Criterion = "space-aware",
    ) -> np.ndarray:
        """(M,) infotaxis's value of each of the action indices ``moves`` from (2,) ``here``
        on belief ``row`` (lower is better; +inf: the move leaves the area), with the
        belief's wind ``plume``: the expected entropy after the move's next reading
        (``entropy``), or the expected search time left (``space-aware``), both counting
        the chance of finding the source there (companion.core.infotaxis)."""
        arena = self.arena
        ahead = here[None, :] + arena.step_length * DIRECTIONS[moves, :2]  # (M, 2)
        inside = np.all((ahead >= arena.lower) & (ahead <= arena.upper), axis=1)
        inside |= moves == 0  # staying is always possible
        belief = self.probability[row]
        # Cells below PRUNE of the most probable one change no value by more than about
        # 1e-12 of itself (far below the 1e-9 tie-break of Infotaxis._choose), so the
        # expectations run over the others only: a sharp belief costs a few of its cells.
        kept = belief > PRUNE * belief.max()
        cells, belief = self.cells[kept], belief[kept]
        offsets = ahead[:, None, :] - cells[None, :, :]  # (M, G', 2)
        distance = np.hypot(offsets[..., 0], offsets[..., 1])  # (M, G')
        found = distance <= self.found_radius
        p_found = (found * belief[None, :]).sum(axis=1)  # (M,)
        rest = np.where(found, 0.0, belief[None, :])
        rest /= np.maximum(rest.sum(axis=1, keepdims=True), 1e-300)
        joint = rest[:, :, None] * self.likelihood(plume, offsets)  # (M, G, O)
        p_outcome = joint.sum(axis=1)  # (M, O)
        # S(belief | o) P(o) = P(o) log P(o) - sum_g joint log joint.
        weighted = xlogy(p_outcome, p_outcome) - xlogy(joint, joint).sum(axis=1)  # (M, O)
        if criterion == "entropy":
            entropy = -float(xlogy(belief, belief).sum())
            expected = (1.0 - p_found) * weighted.sum(axis=1) - entropy
        else:
            expected = (1.0 - p_found) * self._steps_left(joint, p_outcome, weighted, distance)
        return np.where(inside, expected, np.inf)

    def _steps_left(
        self, joint: np.ndarray, p_outcome: np.ndarray, weighted: np.ndarray, distance: np.ndarray
    ) -> np.ndarray:
        """(M,) the expected steps still to fly after each move, not found: over the
        outcomes, the belief's mean distance to the source plus half its effective number
        of cells, D + 2^(S_bits - 1) - 1/2, in steps (companion.core.infotaxis)."""
        step = self.arena.step_length
        q = np.maximum(p_outcome, 1e-300)
        bits = weighted / q / np.log(2.0)  # (M, O): the entropy after each outcome
        mean_distance = np.einsum("mgo,mg->mo", joint, distance) / q
        cells = np.exp2(bits - 1.0) - 0.5
        steps = mean_distance / step + cells * self.cell_size / step
        result: np.ndarray = (p_outcome * steps).sum(axis=1)
        return result


class TrackedBelief:
    """Each of n UAVs' own belief, updated from its own readings and smoothed wind: what
    the ``belief`` state summarizes (:meth:`features`)."""

    def __init__(
        self,
        arena: SearchArena,
        mission: Mission,
        settings: BeliefSettings | None = None,
        *,
        wind_tau_s: float = 8.0,
        length_scale: float = 50.0,
        near_radius: float = 10.0,
        grid: SourceBelief | None = None,
        wind: WindTracker | None = None,
        shared: bool = False,
    ) -> None:
        """``grid`` and ``wind``: a belief and wind estimate kept by someone else (the
        guided state's infotaxis) to summarize, instead of this one's own; ``shared``:
        that belief has one row, the whole swarm's, which every UAV's summary reads."""
        # 4 m cells in a 100 m box: a quarter of infotaxis's cells, a quarter of its cost.
        if grid is None:
            cells = BeliefSettings(cells=25) if settings is None else settings
            grid = SourceBelief(arena, mission, cells)
        self.grid = grid
        self.wind = WindTracker(arena.prior_wind, wind_tau_s) if wind is None else wind
        self.shared = shared
        self.length_scale = length_scale
        self.near_radius = near_radius
        g = self.grid.cells.shape[0]
        self._log_cells = float(np.log(g))

    n_features = N_BELIEF_FEATURES
    """Values :meth:`features` gives per UAV."""

    def reset(self, n: int) -> None:
        self.grid.reset(n)
        self.wind.reset(n)

    def update(self, obs: SearchInputs) -> None:
        """Take in the live UAVs' readings (NaN positions are skipped)."""
        winds = self.wind.update(obs)
        outcomes = self.grid.outcome(obs.gas)
        pos = np.asarray(obs.positions, dtype=np.float64)
        for i in np.flatnonzero(np.asarray(obs.live, dtype=bool) & np.isfinite(pos).all(axis=1)):
            plume = self.grid.plume.with_wind(self.grid.usable_wind(winds[i]))
            self.grid.update(int(i), plume, pos[i, :2], int(outcomes[i]))

    def _rows(self, n: int) -> np.ndarray:
        """(n,) the belief row of each of n UAVs: its own, or the shared one."""
        return np.zeros(n, dtype=np.intp) if self.shared else np.arange(n)

    def _moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every belief row's mean (rows, 2), spread sqrt(var_east + var_north) (rows,),
        entropy over log(cells) (rows,) and most probable cell (rows, 2)."""
        p = self.grid.probability
        cells = self.grid.cells
        mean = p @ cells
        var = p @ (cells**2) - mean**2
        spread = np.sqrt(np.maximum(var.sum(axis=1), 0.0))
        entropy = -xlogy(p, p).sum(axis=1) / self._log_cells
        return mean, spread, entropy, cells[np.argmax(p, axis=1)]

    def summary(self, row: int) -> dict[str, object]:
        """Belief ``row`` for a report: its mean and most probable cell (east, north,
        metres), its spread (m) and its entropy over log(cells)."""
        mean, spread, entropy, mode = self._moments()
        row = 0 if self.shared else row
        return {
            "mean_en": np.round(mean[row], 2).tolist(),
            "mode_en": np.round(mode[row], 2).tolist(),
            "spread_m": round(float(spread[row]), 2),
            "entropy": round(float(entropy[row]), 4),
        }

    def features(self, positions: np.ndarray, live: np.ndarray | None = None) -> np.ndarray:
        """(n, :attr:`n_features`) the summary of each UAV's belief seen from (n, 3)
        ``positions`` (the module's table); ``live`` is for the guided state's planner
        (:class:`~companion.core.infotaxis.GuidedBelief`)."""
        del live
        here = np.nan_to_num(np.asarray(positions, dtype=np.float64)[:, :2])
        rows = self._rows(here.shape[0])
        mean, spread, entropy, mode = (m[rows] for m in self._moments())
        p = self.grid.probability[rows]
        cells = self.grid.cells
        near = np.linalg.norm(cells[None, :, :] - here[:, None, :], axis=2) <= self.near_radius
        return np.column_stack(
            [
                capped_offset(mean, here, self.length_scale),
                np.minimum(spread / self.length_scale, 1.0),
                np.clip(entropy, 0.0, 1.0),
                capped_offset(mode, here, self.length_scale),
                (p * near).sum(axis=1),
            ]
        )


def tracked_belief(mission: Mission, cfg: PerceptionConfig) -> TrackedBelief:
    """The belief (or guided) state's beliefs for ``mission`` with ``cfg``'s arrival and
    detection levels; the noise is the mission's automatic rule's, as a live companion
    knows it."""
    arena = SearchArena.of(mission, cfg, rule_noise_std(cfg))
    if cfg.state == "guided":
        # Imported here: infotaxis builds on this module.
        from companion.core.infotaxis import GuidedBelief

        return GuidedBelief(arena, mission, shared=mission.learning.guided_belief == "shared")
    return TrackedBelief(arena, mission)
