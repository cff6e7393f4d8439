"""Infotaxis (Vergassola, Villermaux and Shraiman, Nature 445, 2007), batch-first.

Each UAV keeps a belief over where the source is (:mod:`companion.core.belief`: a grid
over the area, Bayes' rule with the mission's plume model after every reading). Then it
takes the move whose next reading is expected to lower the belief's entropy most, counting
the chance of finding the source at the next position (the infotaxis criterion):

    dS(move) = P_found (-S) + (1 - P_found) (sum_o P(o) S(belief | o, not found) - S)

That criterion alone (``criterion="entropy"``) stalls once the belief is sharp but far:
every move then gains about nothing, and in the isotropic field, where every reading is a
detection, the UAV circles the source at a constant reading (1 % success measured on
paper_gas_search, docs/baselines.md). The default (``"space-aware"``) takes instead the
move of least expected search time left after the reading, the belief's mean distance to
the source plus half its effective number of cells, D + 2^(S_bits - 1) - 1/2: a heuristic
in the spirit of Loisy and Eloy's space-aware infotaxis (Proc. R. Soc. A 478, 2022). While
the belief is broad, 2^S dominates and the search is infotaxis's; once it is sharp, the
distance leads the UAV in.

The likelihood assumes the source at the UAV's own altitude, which the altitude hold keeps at the
mission's source height above the ground (:class:`~companion.core.search_policies.
AltitudeHold`). With ``shared`` the swarm keeps one belief, updated with every UAV's
reading (each still chooses its own move). The last metres are the shared final approach.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from companion.core.actions import DIRECTIONS, STAY
from companion.core.belief import BeliefSettings, Criterion, SourceBelief, TrackedBelief
from companion.core.memory import N_BELIEF_FEATURES, N_PLAN_FEATURES
from companion.core.search_policies import (
    AltitudeHold,
    SearchArena,
    SearchInputs,
    SourceApproach,
    WindTracker,
    unit_moves,
)
from missions import Mission
from swarm_common.plume import Plume

__all__ = ["GuidedBelief", "Infotaxis", "InfotaxisSettings"]


@dataclass(frozen=True)
class InfotaxisSettings:
    """Infotaxis's belief, approach and criterion (docs/baselines.md)."""

    belief: BeliefSettings = field(default_factory=BeliefSettings)
    """The belief's grid and likelihood (50 cells along the longer side: 2 m cells)."""
    near_fraction: float = 0.2
    """Share of the arrival level from which the final approach takes over."""
    sure_z: float = 2.0
    """A gradient this many noise standard deviations strong is trusted."""
    listen_steps: int = 6
    """Steps a UAV hovers near the source when the gradient there is not sure."""
    wind_tau_s: float = 8.0
    """Smoothing time of the wind estimate, seconds."""
    criterion: Criterion = "space-aware"
    """entropy: Vergassola et al.'s expected entropy; space-aware: the expected search
    time left, D + 2^(S_bits - 1) - 1/2 (the module's docstring)."""


class Infotaxis:
    """Infotaxis for n UAVs (:class:`~companion.core.search_policies.SearchPolicy`)."""

    def __init__(
        self,
        arena: SearchArena,
        mission: Mission,
        *,
        shared: bool = False,
        seed: int = 0,
        settings: InfotaxisSettings | None = None,
    ) -> None:
        self.arena = arena
        self.settings = s = InfotaxisSettings() if settings is None else settings
        self.shared = shared
        self._rng = np.random.default_rng(seed)
        self.grid = SourceBelief(
            arena,
            mission,
            s.belief,
        )
        """The belief and its likelihood (companion.core.belief)."""
        self.cells = self.grid.cells
        """(G, 2) east, north of every candidate source cell, metres."""
        self.cell_size = self.grid.cell_size
        self.found_radius = self.grid.found_radius
        self._plume = self.grid.plume
        self.wind = WindTracker(arena.prior_wind, s.wind_tau_s)
        self.altitude = AltitudeHold(arena.altitude_offset)
        self.approach = SourceApproach(arena, s.near_fraction, s.sure_z, s.listen_steps)
        self._moves = unit_moves()
        self.reset(0)

    def reset(self, n: int) -> None:
        self.grid.reset(1 if self.shared else n)
        self.wind.reset(n)
        self.altitude.reset(n)
        self.approach.reset(n)

    @property
    def belief(self) -> np.ndarray:
        """(n or 1, G) the probability of the source in each cell."""
        return self.grid.probability

    def outcome(self, gas: np.ndarray) -> np.ndarray:
        """(n,) the outcome index of each UAV's readings (0: below the detection level)."""
        return self.grid.outcome(gas)

    def likelihood(self, plume: Plume, offsets: np.ndarray) -> np.ndarray:
        """(..., O) the probability of each outcome at (..., 2) offsets from the sources."""
        return self.grid.likelihood(plume, offsets)

    def act(self, obs: SearchInputs) -> np.ndarray:
        arena = self.arena
        winds = self.wind.update(obs)
        climb = self.altitude.update(obs.positions)
        pos = np.asarray(obs.positions, dtype=np.float64)
        live = np.asarray(obs.live, dtype=bool)
        outcomes = self.outcome(obs.gas)
        plumes = {
            int(i): self._plume.with_wind(self.grid.usable_wind(winds[i]))
            for i in np.flatnonzero(live)
        }
        # Every reading first (a shared belief hears the whole swarm), then every move.
        for i, plume in plumes.items():
            self.grid.update(self._row(i), plume, pos[i, :2], int(outcomes[i]))
        heading = np.zeros((obs.n, 2))
        for i, plume in plumes.items():
            heading[i] = DIRECTIONS[self._choose(self._row(i), plume, pos[i, :2]), :2]
        z = arena.gradient_z(obs.gas)
        # In the plume a sure vertical gradient finds the plume's height, as in cast-surge.
        in_plume = arena.detected(obs.gas)
        sure_z = self.settings.sure_z
        climb = self.altitude.follow_plume(pos, climb, z[:, 2], sure_z, in_plume)
        return self.approach.actions(heading, climb, obs.gas, z, live)

    def mass_within(self, uav: int, centre: np.ndarray, radius: float) -> float:
        """UAV ``uav``'s belief (the swarm's, shared) of the source within ``radius``
        metres of (2,) or (3,) ``centre``."""
        return self.grid.mass_within(self._row(uav), centre, radius)

    def _row(self, i: int) -> int:
        return 0 if self.shared else i

    def _choose(self, row: int, plume: Plume, here: np.ndarray) -> int:
        """The move (an action index) of least expected entropy or search time after its
        next reading (:meth:`~companion.core.belief.SourceBelief.move_values`)."""
        moves = self._moves
        expected = self.grid.move_values(row, plume, here, moves, self.settings.criterion)
        # Ties (a flat belief) are broken at random, far below any real difference.
        expected = expected + 1e-9 * self._rng.random(moves.size)
        return int(moves[np.argmin(expected)])


class GuidedBelief(TrackedBelief):
    """The ``guided`` state's belief: each UAV's own infotaxis (4 m cells, the belief
    state's grid), whose belief the summary describes, and the move it would make now.

    :meth:`features` ends with that move as a unit ENU direction (zero: stay, and for UAVs
    not live), heading, climb and final approach included: the policy sees what infotaxis
    would do and learns when to do otherwise (docs/perception.md).

    ``shared`` (``learning.guided_belief: shared``): one belief for the whole swarm,
    updated with every UAV's readings; a live companion keeps its copy of it, its own
    readings through :meth:`update` and its peers' through :meth:`hear`.
    """

    n_features = N_BELIEF_FEATURES + N_PLAN_FEATURES

    def __init__(
        self, arena: SearchArena, mission: Mission, *, seed: int = 0, shared: bool = False
    ) -> None:
        settings = InfotaxisSettings(belief=BeliefSettings(cells=25))
        self.expert = Infotaxis(arena, mission, seed=seed, settings=settings, shared=shared)
        super().__init__(
            arena, mission, grid=self.expert.grid, wind=self.expert.wind, shared=shared
        )
        self.moves = np.zeros(0, dtype=np.int64)
        """(n,) the action infotaxis takes on the latest readings (stay: not live)."""

    def reset(self, n: int) -> None:
        self.expert.reset(n)
        self.moves = np.full(n, STAY, dtype=np.int64)

    def update(self, obs: SearchInputs) -> None:
        """Infotaxis takes in the live UAVs' readings and chooses (NaN positions: not)."""
        live = np.asarray(obs.live, dtype=bool) & np.isfinite(obs.positions).all(axis=1)
        actions = self.expert.act(replace(obs, live=live))
        self.moves = np.where(live, actions, STAY).astype(np.int64)

    def hear(self, positions: np.ndarray, levels: np.ndarray) -> None:
        """Take other UAVs' readings into the shared belief: their mean readings ``levels``
        (m,) at (m, 2 or 3) ENU ``positions``, under this UAV's own wind estimate (a reading
        travels without its UAV's). Bayes' rule commutes, so the order they come in does
        not matter. Only for a ``shared`` belief."""
        if not self.shared:
            raise ValueError("hear: the guided belief is not shared (learning.guided_belief)")
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, np.shape(positions)[-1])
        levels = np.asarray(levels, dtype=np.float64).reshape(-1)
        if pos.shape[0] != levels.size:
            raise ValueError(f"hear: {pos.shape[0]} positions but {levels.size} readings")
        grid = self.grid
        wind = self.wind.wind[0] if self.wind.wind.shape[0] else grid.arena.prior_wind
        plume = grid.plume.with_wind(grid.usable_wind(wind))
        k = grid.arena.cfg.n_sensors
        outcomes = grid.outcome(np.repeat(levels[:, None], k, axis=1))
        for here, outcome in zip(pos, outcomes, strict=True):
            if np.isfinite(here[:2]).all():
                grid.update(0, plume, here[:2], int(outcome))

    def summary(self, row: int) -> dict[str, object]:
        """The belief's summary, and the move infotaxis would make now (a unit ENU
        direction; zero: stay)."""
        return {**super().summary(row), "infotaxis_move": DIRECTIONS[self.moves[row]].tolist()}

    def features(self, positions: np.ndarray, live: np.ndarray | None = None) -> np.ndarray:
        """(n, :attr:`n_features`) the belief's summary and infotaxis's move (zero where
        not ``live``)."""
        move = DIRECTIONS[self.moves].astype(np.float64)
        if live is not None:
            move[~np.asarray(live, dtype=bool)] = 0.0
        return np.column_stack([super().features(positions), move])
