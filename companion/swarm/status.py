"""The live swarm's status: the one JSON document the ground-station page, the terminal
view and ``GET /api/status`` all show (pydantic models, so the OpenAPI description names
every field).

Positions are metres in the mission's ENU frame (east, north, up from the mission origin);
times are wall seconds unless named ``vehicle``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

UavState = Literal[
    "starting",
    "waiting",
    "searching",
    "arrived",
    "holding",
    "landed",
    "crashed",
    "overridden",
    "lost",
    "restarting",
    "stopped",
]
"""What a UAV is doing: ``starting`` (its companion is coming up), ``waiting`` (for the
autopilot or for the next episode), ``searching``, ``arrived`` (its on-board test declared
the source), ``holding`` (at the source, or on a safety rule), ``landed``, ``crashed``,
``overridden`` (a pilot or the autopilot's failsafe took control), ``lost`` (the link),
``restarting`` (its companion died and is being restarted), ``stopped``."""


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TrackPoint(_Body):
    east: float
    north: float
    up: float
    gas: float | None = Field(default=None, description="Mean gas reading at this point.")


class UavStatus(_Body):
    id: int = Field(description="The vehicle's MAVLink system id (1, 2, ...).")
    state: UavState
    mode: str | None = Field(default=None, description="The autopilot's flight mode by name.")
    position: TrackPoint | None = None
    track: list[TrackPoint] = Field(
        default_factory=list, description="This episode's track, oldest first (thinned)."
    )
    score: float | None = Field(default=None, description="Score of this episode so far.")
    distance_to_source: float | None = Field(
        None, description="Metres to the true source (simulator only)."
    )
    episodes_done: int = 0
    restarts: int = Field(default=0, description="Times its companion process was restarted.")
    model_version: int | None = Field(default=None, description="Global model version it flies.")


class ServerStatus(_Body):
    url: str
    up: bool
    mode: str | None = Field(default=None, description="sync or async")
    version: int | None = Field(default=None, description="Current global model version.")
    round_id: int | None = None
    round_status: str | None = None
    uploaded: list[str] = Field(default_factory=list, description="Open round's uploaders.")
    accepted: int = 0
    duplicates: int = 0
    rejected: int = 0
    restarts: int = Field(default=0, description="Times the server process was restarted.")


class Tower(_Body):
    east: float
    north: float
    radius: float


class MapInfo(_Body):
    east: tuple[float, float] = Field(description="Area bounds, metres east.")
    north: tuple[float, float] = Field(description="Area bounds, metres north.")
    polygon: list[tuple[float, float]] | None = Field(
        None, description="The area's polygon (east, north) when it is not a box."
    )
    fence_margin: float = Field(description="safety.geofence_margin, metres.")
    altitude: tuple[float, float] = Field(description="Altitude band above home, metres.")
    towers: list[Tower] = Field(default_factory=list, description="Simulator only.")
    source: TrackPoint | None = Field(default=None, description="The true source (simulator only).")
    success_threshold: float


class CurvePoint(_Body):
    episode: int
    mean_score: float
    success_rate: float | None = None


class SwarmStatus(_Body):
    mission: str
    episode: int = Field(description="Episode being flown (0-based).")
    episodes: int = Field(description="Episodes asked for.")
    running: bool
    elapsed_s: float
    uavs: list[UavStatus]
    server: ServerStatus | None = None
    map: MapInfo
    curve: list[CurvePoint] = Field(default_factory=list, description="Mean score per episode.")
