"""The autopilot's own geofence, written by the companion before it takes control (issue 11).

The companion's fence (``companion.onboard.agent``: setpoints clipped ``safety.geofence_margin``
inside the area) holds only while the companion runs. Killed, it leaves the autopilot
flying its last setpoint: ArduCopter for GUID_TIMEOUT (3 s, 6 m at 2 m/s, against a 2 m
margin), and ArduPilot's own fence is off by default. So before arming, the companion
writes the mission's area and altitude band into the autopilot's fence, switches it on
with a breach action, reads it all back and refuses to fly (``LinkError`` naming what
differs) unless the autopilot holds exactly what was written.

What is written (``autopilot_fence``; the area in lat/lon through the mission's origin,
``swarm_common.geodesy.GeodeticFrame``, the conversion ``sim_vehicle`` and the link use):

- both flavours: one inclusion polygon (MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 5001,
  param 1 = its vertex count, MAV_FRAME_GLOBAL) with the mission protocol and
  MAV_MISSION_TYPE_FENCE: a box's 4 corners, or the polygon's vertices;
- ArduPilot: FENCE_TYPE 13 (max altitude 1 | polygon 4 | min altitude 8; no circle),
  FENCE_ALT_MAX / FENCE_ALT_MIN = the altitude band (metres above home, as the companion's
  own fence reads it), FENCE_MARGIN = the mission's margin (at most a quarter of the band,
  as the companion's vertical margin, which also passes ArduPilot's pre-arm check
  ALT_MAX - ALT_MIN > 2 MARGIN), FENCE_ACTION, then FENCE_ENABLE 1;
- PX4: GF_MAX_VER_DIST = the band's top (PX4 has no floor fence) and GF_ACTION.

The breach action (``FenceAction``): ``rtl`` (ArduPilot FENCE_ACTION 1 "RTL or Land", PX4
GF_ACTION 3 Return), ``hold`` (ArduPilot 4 BRAKE, PX4 2 Hold), ``land`` (2 / 5) or
``report`` (0 / 1, a warning only). Defaults: RTL for ArduPilot (its RTL flies home under
the fence's ceiling and lands; measured on the SITL, it also stopped shorter than BRAKE),
Hold for PX4 (PX4's Return would first climb to RTL_RETURN_ALT, 60 m by default, through
the ceiling).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from companion.onboard.link import MAV, Flavour, LinkError, MissionItem, VehicleLink
from missions import Mission
from swarm_common.geodesy import GeodeticFrame

__all__ = [
    "DEFAULT_ACTION",
    "AutopilotFence",
    "FenceAction",
    "autopilot_fence",
    "fence_differences",
    "install_autopilot_fence",
]

FenceAction = Literal["rtl", "hold", "land", "report"]
"""What the autopilot does on a breach (mapped to each flavour's own action number)."""

ACTION_CODES: dict[Flavour, dict[FenceAction, int]] = {
    "ardupilot": {"report": 0, "rtl": 1, "land": 2, "hold": 4},
    "px4": {"report": 1, "hold": 2, "rtl": 3, "land": 5},
}
"""FENCE_ACTION (ArduPilot) and GF_ACTION (PX4) for each ``FenceAction``."""
DEFAULT_ACTION: dict[Flavour, FenceAction] = {"ardupilot": "rtl", "px4": "hold"}

POLYGON_INCLUSION = MAV.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION  # 5001
ARDUPILOT_FENCE_TYPE = 1 | 4 | 8
"""FENCE_TYPE bits: max altitude, polygon, min altitude (no circle around home)."""
LATLON_TOLERANCE_E7 = 1
"""A vertex read back may differ by this much (1e-7 degrees, about 1 cm) from what was sent."""


@dataclass(frozen=True)
class AutopilotFence:
    """What the companion writes into one autopilot's geofence."""

    flavour: Flavour
    vertices: tuple[tuple[float, float], ...]
    """(lat, lon) degrees of the inclusion polygon, in the mission's order."""
    items: tuple[MissionItem, ...]
    """The polygon as fence items for the mission protocol (lat/lon * 1e7)."""
    params: tuple[tuple[str, float], ...]
    """Parameters in the order they are written (the switch that enables it last)."""
    alt_min: float | None
    """The floor, metres above home (None: PX4 has no floor fence)."""
    alt_max: float
    """The ceiling, metres above home."""
    action: FenceAction

    def summary(self) -> dict[str, Any]:
        """The flight log's ``autopilot_fence`` record."""
        return {
            "vertices": [[round(lat, 7), round(lon, 7)] for lat, lon in self.vertices],
            "params": dict(self.params),
            "action": self.action,
        }


def area_vertices_enu(mission: Mission) -> list[tuple[float, float]]:
    """(east, north) of the area's boundary: the polygon's vertices, or the box's corners."""
    area = mission.area
    if area.polygon is not None:
        return [(float(e), float(n)) for e, n in area.polygon]
    (e0, e1), (n0, n1) = area.bounds
    return [(e0, n0), (e1, n0), (e1, n1), (e0, n1)]


def autopilot_fence(
    mission: Mission, flavour: Flavour, action: FenceAction | None = None
) -> AutopilotFence:
    """The fence for ``mission`` on a ``flavour`` autopilot (pure: no link)."""
    if flavour not in ACTION_CODES:
        raise ValueError(f"flavour: expected px4 or ardupilot, got {flavour!r}")
    chosen: FenceAction = DEFAULT_ACTION[flavour] if action is None else action
    if chosen not in ACTION_CODES[flavour]:
        raise ValueError(f"action: expected one of {sorted(ACTION_CODES[flavour])}, got {action!r}")
    origin = mission.area.origin
    frame = GeodeticFrame(origin.lat, origin.lon, origin.alt)
    enu = [(e, n, 0.0) for e, n in area_vertices_enu(mission)]
    lla = frame.to_geodetic(enu)
    vertices = tuple((float(lat), float(lon)) for lat, lon, _ in lla)
    items = tuple(
        MissionItem(
            command=POLYGON_INCLUSION,
            frame=MAV.MAV_FRAME_GLOBAL,
            param1=float(len(vertices)),
            x=round(lat * 1e7),
            y=round(lon * 1e7),
        )
        for lat, lon in vertices
    )
    band = mission.area.altitude
    code = float(ACTION_CODES[flavour][chosen])
    if flavour == "ardupilot":
        margin = min(mission.safety.geofence_margin, 0.25 * (band.max - band.min))
        params: tuple[tuple[str, float], ...] = (
            ("FENCE_TYPE", float(ARDUPILOT_FENCE_TYPE)),
            ("FENCE_ALT_MAX", float(band.max)),
            ("FENCE_ALT_MIN", float(band.min)),
            ("FENCE_MARGIN", float(margin)),
            ("FENCE_ACTION", code),
            ("FENCE_ENABLE", 1.0),
        )
        return AutopilotFence(flavour, vertices, items, params, band.min, band.max, chosen)
    params = (("GF_MAX_VER_DIST", float(band.max)), ("GF_ACTION", code))
    return AutopilotFence(flavour, vertices, items, params, None, band.max, chosen)


def fence_differences(
    fence: AutopilotFence, items_read: Sequence[MissionItem], params_read: Mapping[str, float]
) -> list[str]:
    """Every way the autopilot's fence (as read back) differs from ``fence``; [] if none."""
    out: list[str] = []
    if len(items_read) != len(fence.items):
        out.append(f"{len(fence.items)} fence items written, {len(items_read)} read back")
    for i, (want, got) in enumerate(zip(fence.items, items_read, strict=False)):
        if got.command != want.command:
            out.append(f"fence item {i}: command {want.command} written, {got.command} read")
        if got.param1 != want.param1:
            out.append(f"fence item {i}: vertex count {want.param1:g} written, {got.param1:g} read")
        if abs(got.x - want.x) > LATLON_TOLERANCE_E7 or abs(got.y - want.y) > LATLON_TOLERANCE_E7:
            out.append(
                f"fence vertex {i}: ({want.x * 1e-7:.7f}, {want.y * 1e-7:.7f}) written, "
                f"({got.x * 1e-7:.7f}, {got.y * 1e-7:.7f}) read"
            )
    for name, value in fence.params:
        if name not in params_read:
            out.append(f"{name}: not read back")
        elif abs(params_read[name] - value) > 1e-5 * max(1.0, abs(value)):
            out.append(f"{name}: {value:g} written, {params_read[name]:g} read")
    return out


def install_autopilot_fence(
    link: VehicleLink, mission: Mission, action: FenceAction | None = None
) -> AutopilotFence:
    """Write ``mission``'s fence into the autopilot, switch it on, read it back; returns
    what was written. ``LinkError`` if the autopilot refuses any of it, or if what it
    holds afterwards differs from what was written (every difference named): then the
    companion must not fly."""
    if link.flavour is None:
        raise LinkError("autopilot fence: no autopilot yet (wait_autopilot first)")
    fence = autopilot_fence(mission, link.flavour, action)
    try:
        link.upload_fence(fence.items)
        for name, value in fence.params:
            link.set_param(name, value)
        items_read = link.download_fence()
        params_read = {name: link.read_param(name) for name, _ in fence.params}
    except LinkError as err:
        raise LinkError(f"autopilot fence not installed: {err}") from err
    differences = fence_differences(fence, items_read, params_read)
    if differences:
        raise LinkError(
            "the autopilot's fence differs from the one written, not flying: "
            + "; ".join(differences)
        )
    return fence
