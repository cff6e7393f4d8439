"""Flight-mode names and numbers, per autopilot flavour (no MAVLink library needed).

``mode_name`` names a HEARTBEAT's ``custom_mode``; ``custom_mode_of`` is its inverse for the
modes the companion uses; ``flight_mode_name`` maps MAVSDK's ``FlightMode`` (PX4's
vocabulary) back to these names for either flavour.
"""

from __future__ import annotations

from typing import Literal

Flavour = Literal["px4", "ardupilot"]

ARDUPILOT_MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
PX4_MODES = {  # (main, sub); custom_mode = main << 16 | sub << 24
    "POSCTL": (3, 0),
    "OFFBOARD": (6, 0),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6),
}

# MAVSDK FlightMode (by name) -> our mode names, per flavour.
_PX4_FROM_MAVSDK = {
    "READY": "AUTO.READY",
    "TAKEOFF": "AUTO.TAKEOFF",
    "HOLD": "AUTO.LOITER",
    "MISSION": "AUTO.MISSION",
    "RETURN_TO_LAUNCH": "AUTO.RTL",
    "LAND": "AUTO.LAND",
    "OFFBOARD": "OFFBOARD",
    "FOLLOW_ME": "AUTO.FOLLOW_TARGET",
    "MANUAL": "MANUAL",
    "ALTCTL": "ALTCTL",
    "POSCTL": "POSCTL",
    "ACRO": "ACRO",
    "STABILIZED": "STABILIZED",
    "RATTITUDE": "RATTITUDE",
}
_ARDUPILOT_FROM_MAVSDK = {
    "OFFBOARD": "GUIDED",
    "HOLD": "LOITER",
    "RETURN_TO_LAUNCH": "RTL",
    "LAND": "LAND",
    "MISSION": "AUTO",
    "TAKEOFF": "GUIDED",
    "FOLLOW_ME": "FOLLOW",
    "MANUAL": "STABILIZE",
    "STABILIZED": "STABILIZE",
    "ALTCTL": "ALT_HOLD",
    "POSCTL": "POSHOLD",
    "ACRO": "ACRO",
}


def mode_name(flavour: Flavour, custom_mode: int) -> str:
    """The mode's name (``GUIDED``, ``OFFBOARD``, ``AUTO.LOITER``) or ``MODE(<n>)``."""
    if flavour == "ardupilot":
        for name, number in ARDUPILOT_MODES.items():
            if number == custom_mode:
                return name
    else:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        for name, (m, s) in PX4_MODES.items():
            if m == main and (s == sub or m != 4):
                return name
    return f"MODE({custom_mode})"


def custom_mode_of(flavour: Flavour, name: str) -> int:
    """The ``custom_mode`` number of a mode name (0 when the name is not one we use)."""
    if flavour == "ardupilot":
        return ARDUPILOT_MODES.get(name, 0)
    main, sub = PX4_MODES.get(name, (0, 0))
    return main << 16 | sub << 24


def flight_mode_name(flavour: Flavour, flight_mode: str) -> str:
    """Our name of the mode MAVSDK calls ``flight_mode`` (a ``FlightMode`` member's name)."""
    table = _PX4_FROM_MAVSDK if flavour == "px4" else _ARDUPILOT_FROM_MAVSDK
    return table.get(flight_mode, flight_mode)
