"""A virtual gas sensor, for a SITL or a flight controller without a gas sensor.

``--gas virtual`` samples the mission's plume model (the same ``swarm_common`` code the
simulator uses) at the position the autopilot reports, at every sensor offset, with the
mission's sensor noise. The leak must be where the mission says: every
``world.sources[]`` needs a fixed ``position``. A real site's terrain is unknown here, so a
source's ``height`` counts from the mission origin's altitude, the same datum as the ENU
positions the companion flies in.
"""

from __future__ import annotations

import numpy as np

from missions import Mission
from swarm_common.plume import make_plume
from swarm_common.sensors import GasSensors, noise_std, sensor_offsets

__all__ = ["VirtualGas"]


class VirtualGas:
    """Readings of the mission's body sensors at a reported position."""

    def __init__(self, mission: Mission, rng: np.random.Generator) -> None:
        missing = [i for i, s in enumerate(mission.world.sources) if s.position is None]
        if missing:
            raise ValueError(
                f"world.sources[{missing[0]}].position: the virtual gas sensor needs every "
                "source at a fixed (east, north) position"
            )
        sources = np.array(
            [[s.position[0], s.position[1], s.height] for s in mission.world.sources if s.position]
        )
        strengths = np.array([s.strength for s in mission.world.sources])
        self.plume = make_plume(mission.world.plume, sources, strengths)
        offsets = sensor_offsets(mission.sensors)
        self.sensors = GasSensors(
            offsets, noise_std(mission.sensors, self.plume, sources[0], offsets)
        )
        self.sources = sources
        self._rng = rng

    def read(self, pos_enu: np.ndarray) -> np.ndarray:
        """(k,) noisy readings of a body at (3,) ENU."""
        return self.sensors.read(
            self.plume, np.asarray(pos_enu, dtype=np.float64)[None, :], self._rng
        )[0]
