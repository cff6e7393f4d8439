"""The flight modes of each flavour, as data: names, HEARTBEAT custom_mode, behaviour.

ArduCopter's and PX4's mode tables map onto a few ``Behaviour``s (hold, guided, takeoff,
RTL, land) that the autopilot flies (sim_vehicle.guidance) and switches between
(sim_vehicle.state_machine); ``MODE_FOR`` names the mode a command or an event picks.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot_config import Flavour

__all__ = [
    "ARDUCOPTER_MODES",
    "CUSTOM_MODE_ENABLED",
    "MODES",
    "MODE_FOR",
    "PX4_MODES",
    "Behaviour",
    "ModeInfo",
    "px4_custom_mode",
]

CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
"""HEARTBEAT.base_mode bit: custom_mode holds the flavour's mode."""

# PX4 main modes and AUTO sub modes (custom_mode = main << 16 | sub << 24).
PX4_MANUAL, PX4_ALTCTL, PX4_POSCTL, PX4_AUTO, PX4_ACRO, PX4_OFFBOARD, PX4_STABILIZED = range(1, 8)
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION = 1, 2, 3, 4
PX4_AUTO_RTL, PX4_AUTO_LAND = 5, 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode for a main mode and (AUTO only) a sub mode."""
    return main << 16 | sub << 24


class Behaviour(enum.Enum):
    """What the vehicle does in a mode; the flavour's mode tables map onto these."""

    HOLD = "hold"
    """Stay where it is (STABILIZE/LOITER/POSHOLD, MANUAL/POSCTL/AUTO.LOITER)."""
    GUIDED = "guided"
    """Fly the client's setpoints (ArduCopter GUIDED, PX4 OFFBOARD)."""
    TAKEOFF = "takeoff"
    """Climb to the takeoff altitude, then hold (PX4 AUTO.TAKEOFF)."""
    RTL = "rtl"
    """Fly home at the current altitude, then land."""
    LAND = "land"
    """Descend where it is; disarm once landed."""


@dataclass(frozen=True)
class ModeInfo:
    """One flight mode of a flavour: its name, HEARTBEAT custom_mode and behaviour."""

    name: str
    custom_mode: int
    behaviour: Behaviour
    armable: bool = True
    needs_position: bool = False
    """The mode flies on a position estimate (ArduCopter's ``requires_GPS``): arming in it
    waits for one, as do its pre-arm checks."""
    pilot: bool = False
    """The pilot's throttle stick sets the climb rate (ArduCopter LOITER, POSHOLD)."""


ARDUCOPTER_MODES = (
    ModeInfo("STABILIZE", 0, Behaviour.HOLD),
    ModeInfo("GUIDED", 4, Behaviour.GUIDED, needs_position=True),
    ModeInfo("LOITER", 5, Behaviour.HOLD, needs_position=True, pilot=True),
    ModeInfo("RTL", 6, Behaviour.RTL, armable=False, needs_position=True),
    ModeInfo("LAND", 9, Behaviour.LAND, armable=False),
    ModeInfo("POSHOLD", 16, Behaviour.HOLD, needs_position=True, pilot=True),
    # MAVSDK 4.1's offboard.stop() asks an ArduCopter for BRAKE (seen on the wire here).
    ModeInfo("BRAKE", 17, Behaviour.HOLD, armable=False, needs_position=True),
)
PX4_MODES = (
    ModeInfo("MANUAL", px4_custom_mode(PX4_MANUAL), Behaviour.HOLD),
    ModeInfo("POSCTL", px4_custom_mode(PX4_POSCTL), Behaviour.HOLD),
    ModeInfo("OFFBOARD", px4_custom_mode(PX4_OFFBOARD), Behaviour.GUIDED),
    ModeInfo("AUTO.TAKEOFF", px4_custom_mode(PX4_AUTO, PX4_AUTO_TAKEOFF), Behaviour.TAKEOFF),
    ModeInfo("AUTO.LOITER", px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER), Behaviour.HOLD),
    ModeInfo("AUTO.RTL", px4_custom_mode(PX4_AUTO, PX4_AUTO_RTL), Behaviour.RTL, armable=False),
    ModeInfo("AUTO.LAND", px4_custom_mode(PX4_AUTO, PX4_AUTO_LAND), Behaviour.LAND, armable=False),
)
MODES: dict[Flavour, dict[str, ModeInfo]] = {
    "ardupilot": {m.name: m for m in ARDUCOPTER_MODES},
    "px4": {m.name: m for m in PX4_MODES},
}
# The mode each behaviour switches to when a command (takeoff, land, RTL) or an event
# (takeoff done, offboard loss) picks it.
MODE_FOR: dict[Flavour, dict[str, str]] = {
    "ardupilot": {"initial": "STABILIZE", "takeoff": "GUIDED", "hold": "LOITER"}
    | {"land": "LAND", "rtl": "RTL", "guided": "GUIDED"},
    "px4": {"initial": "POSCTL", "takeoff": "AUTO.TAKEOFF", "hold": "AUTO.LOITER"}
    | {"land": "AUTO.LAND", "rtl": "AUTO.RTL", "guided": "OFFBOARD"},
}
