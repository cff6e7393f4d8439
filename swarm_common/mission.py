"""A MAVLink mission item (mission, fence or rally list) as both sides of the link read it.

The companion uploads and reads back the autopilot's fence with the mission protocol; the
simulated vehicle stores what it is sent. Both keep an item as :class:`MissionItem` and turn
a received MISSION_ITEM_INT (or the float MISSION_ITEM some clients still send) into one
with :func:`mission_item`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["MissionItem", "mission_item"]


@dataclass(frozen=True)
class MissionItem:
    """One item of a mission, fence or rally list as MISSION_ITEM_INT carries it (no seq)."""

    command: int
    """MAV_CMD (5001: an inclusion polygon's vertex)."""
    frame: int
    """MAV_FRAME (0: MAV_FRAME_GLOBAL)."""
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    """Latitude * 1e7 for a global frame."""
    y: int = 0
    """Longitude * 1e7."""
    z: float = 0.0


def mission_item(msg: Any) -> MissionItem:
    """A received pymavlink MISSION_ITEM_INT, or float MISSION_ITEM (lat/lon in degrees), as
    a ``MissionItem`` (lat/lon * 1e7); any object with MISSION_ITEM_INT's fields (MAVSDK's
    ``mission_raw.MissionItem``) reads as a MISSION_ITEM_INT."""
    get_type = getattr(msg, "get_type", None)
    if get_type is not None and get_type() == "MISSION_ITEM":
        x, y = round(msg.x * 1e7), round(msg.y * 1e7)
    else:
        x, y = int(msg.x), int(msg.y)
    return MissionItem(
        command=int(msg.command),
        frame=int(msg.frame),
        param1=float(msg.param1),
        param2=float(msg.param2),
        param3=float(msg.param3),
        param4=float(msg.param4),
        x=x,
        y=y,
        z=float(msg.z),
    )
