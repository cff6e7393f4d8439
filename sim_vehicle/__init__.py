"""The simulated world: point-mass UAVs searching for a gas leak (paper Sections 4.4, 5).

Pure numpy and scipy; it knows nothing of MAVLink or learning. Frames: local ENU metres
around the mission's geodetic origin, z up in metres above the origin's altitude (terrain
heights in the same frame); the body frame is ENU (no yaw is modelled).

- ``terrain``: ground height, a sum of 2D Gaussian hills (Fig. 3).
- ``plume``: gas concentration, isotropic (the paper's) or a wind-carried Gaussian plume.
- ``sensors``: gas-sensor layouts on the body (Fig. 4) and their Gaussian noise (Sec. 5.3).
- ``world``: towers, the map of a stretch of episodes, and start positions (Sec. 4.4.1).
- ``dynamics``: batched point masses tracking velocity setpoints under limits.
- ``swarm``: n UAVs stepped together, with collisions and crashed UAVs taken out.

Every random draw takes a ``numpy.random.Generator`` passed in. Errors in a mission that
the world cannot realise (towers or UAVs that do not fit, still air for a Gaussian plume)
are ``ValueError`` with the mission field named.
"""

from sim_vehicle.dynamics import PointMassState
from sim_vehicle.plume import (
    GaussianPlume,
    IsotropicPlume,
    Plume,
    arrival_concentration,
    make_plume,
)
from sim_vehicle.sensors import GasSensors, body_spread, noise_std, sensor_offsets
from sim_vehicle.swarm import Readings, Swarm
from sim_vehicle.terrain import Terrain
from sim_vehicle.world import MapState, Towers, generate_map, start_positions

__all__ = [
    "GasSensors",
    "GaussianPlume",
    "IsotropicPlume",
    "MapState",
    "Plume",
    "PointMassState",
    "Readings",
    "Swarm",
    "Terrain",
    "Towers",
    "arrival_concentration",
    "body_spread",
    "generate_map",
    "make_plume",
    "noise_std",
    "sensor_offsets",
    "start_positions",
]
