"""Mission schema, loader and the bundled mission files.

Exceptions: :class:`MissionError` (a ``ValueError``) for every problem with a mission file.
"""

from missions.loader import (
    MissionError,
    bundled_missions,
    load_mission,
    mission_from_dict,
    parse_overrides,
    parse_value,
)
from missions.schema import NO_SAFETY, Mission

__all__ = [
    "NO_SAFETY",
    "Mission",
    "MissionError",
    "bundled_missions",
    "load_mission",
    "mission_from_dict",
    "parse_overrides",
    "parse_value",
]
