"""A flying vehicle's telemetry for tests that drive the live agent's own methods without a
vehicle (``Agent.observe``, ``Agent.safe_action``): fill in what a test needs with
``dataclasses.replace``."""

from __future__ import annotations

import numpy as np

from companion.onboard.link import Telemetry

FLYING = Telemetry(
    received_wall=0.0,
    time_boot_ms=0,
    pos_enu=None,
    vel_enu=np.zeros(3),
    relative_alt=None,
    home_set=True,
    home_amsl=None,
    armed=True,
    custom_mode=4,
    mode="GUIDED",
    landed_state=2,
    battery_remaining=None,
    heartbeat_wall=0.0,
    gas=None,
    gas_time_usec=None,
    nearest_offset=np.zeros(3),
    nearest_clearance=20.0,
    neighbours=np.zeros((0, 3)),
    neighbour_velocities=np.zeros((0, 3)),
)
"""Armed, in GUIDED (ArduPilot's 4), in the air, nothing near: no position, readings or
wind yet."""
