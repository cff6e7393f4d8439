"""Infotaxis (Vergassola, Villermaux and Shraiman, Nature 445, 2007), batch-first.

Each UAV keeps a belief over where the source is (:mod:`companion.core.belief`: a grid
over the area, Bayes' rule with the mission's plume model after every reading). Then it
takes the move whose next reading is expected to lower the belief's entropy most, counting
the chance of finding the source at the next position (the infotaxis criterion):

    dS(move) = P_found (-S) + (1 - P_found) (sum_o P(o) S(belief | o, not found) - S)

That criterion alone (``criterion="entropy"``) stalls once the belief is sharp but far:
every move then gains about nothing, and in the isotropic field, where every reading is a
detection, the UAV circles the source at a constant reading (0 % success measured on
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

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.special import xlogy

from companion.core.actions import DIRECTIONS
from companion.core.belief import BeliefSettings, SourceBelief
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

__all__ = ["Infotaxis", "InfotaxisSettings"]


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
    criterion: Literal["entropy", "space-aware"] = "space-aware"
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

    def _steps_left(
        self, joint: np.ndarray, p_outcome: np.ndarray, weighted: np.ndarray, distance: np.ndarray
    ) -> np.ndarray:
        """(M,) the expected steps still to fly after each move, not found: over the
        outcomes, the belief's mean distance to the source plus half its effective number
        of cells, D + 2^(S_bits - 1) - 1/2, in steps (the module's docstring)."""
        arena = self.arena
        q = np.maximum(p_outcome, 1e-300)
        bits = weighted / q / np.log(2.0)  # (M, O): the entropy after each outcome
        mean_distance = np.einsum("mgo,mg->mo", joint, distance) / q
        cells = np.exp2(bits - 1.0) - 0.5
        steps = mean_distance / arena.step_length + cells * self.cell_size / arena.step_length
        result: np.ndarray = (p_outcome * steps).sum(axis=1)
        return result

    def mass_within(self, uav: int, centre: np.ndarray, radius: float) -> float:
        """UAV ``uav``'s belief (the swarm's, shared) of the source within ``radius``
        metres of (2,) or (3,) ``centre``."""
        return self.grid.mass_within(self._row(uav), centre, radius)

    def _row(self, i: int) -> int:
        return 0 if self.shared else i

    def _choose(self, row: int, plume: Plume, here: np.ndarray) -> int:
        """The move (an action index) of least expected entropy after its next reading."""
        arena = self.arena
        moves = self._moves
        ahead = here[None, :] + arena.step_length * DIRECTIONS[moves, :2]  # (M, 2)
        inside = np.all((ahead >= arena.lower) & (ahead <= arena.upper), axis=1)
        inside |= moves == 0  # staying is always possible
        belief = self.belief[row]
        entropy = -float(xlogy(belief, belief).sum())
        offsets = ahead[:, None, :] - self.cells[None, :, :]  # (M, G, 2)
        distance = np.linalg.norm(offsets, axis=2)  # (M, G)
        found = distance <= self.found_radius
        p_found = (found * belief[None, :]).sum(axis=1)  # (M,)
        rest = np.where(found, 0.0, belief[None, :])
        rest /= np.maximum(rest.sum(axis=1, keepdims=True), 1e-300)
        joint = rest[:, :, None] * self.likelihood(plume, offsets)  # (M, G, O)
        p_outcome = joint.sum(axis=1)  # (M, O)
        # S(belief | o) P(o) = P(o) log P(o) - sum_g joint log joint.
        weighted = xlogy(p_outcome, p_outcome) - xlogy(joint, joint).sum(axis=1)  # (M, O)
        if self.settings.criterion == "entropy":
            expected = (1.0 - p_found) * weighted.sum(axis=1) - entropy
        else:
            expected = (1.0 - p_found) * self._steps_left(joint, p_outcome, weighted, distance)
        # Ties (a flat belief) are broken at random, far below any real difference.
        expected = expected + 1e-9 * self._rng.random(moves.size)
        return int(moves[np.argmin(np.where(inside, expected, np.inf))])
