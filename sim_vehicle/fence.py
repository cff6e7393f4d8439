"""The simulated autopilot's own geofence: zones, parameters, breaches and the breach action.

A client uploads the fence with the MAVLink mission protocol (``MAV_MISSION_TYPE_FENCE``,
``sim_vehicle.mission_protocol``) and switches it on with parameters; ``Geofence.check``,
called once per physics tick, says what the autopilot does about a breach. It never
touches the autopilot itself: it returns a ``FenceResponse`` (texts, a mode, a disarm) and
``sim_vehicle.autopilot`` carries it out, as it does its other failsafes.

What each flavour does, as read in its source (ArduPilot ``libraries/AC_Fence``,
``ArduCopter/fence.cpp``; PX4 ``src/modules/navigator/geofence*``) and, for ArduCopter,
measured on the SITL in ../shared/sitl (tests/sitl/test_sitl_fence.py):

- **ArduPilot.** ``FENCE_ENABLE`` 1 turns on the fences of ``FENCE_TYPE`` (bits 1 max
  altitude, 2 circle around home of ``FENCE_RADIUS``, 4 the uploaded polygons and circles,
  8 min altitude), altitudes above home (``FENCE_ALT_MAX``, ``FENCE_ALT_MIN``). The floor
  turns itself on once the vehicle is ``FENCE_MARGIN`` above it, and off while landing. A
  new breach in the air is answered by ``FENCE_ACTION`` (0 report only, 1 RTL, 2 LAND,
  3 SmartRTL or RTL, 4 BRAKE, 5 SmartRTL or LAND; no SmartRTL here: 3 is RTL, 5 LAND), or
  LAND when more than 100 m out; on the ground an armed vehicle is disarmed. STATUSTEXT
  ``Polygon fence breached`` (``Max Alt and Polygon fences breached``, ...), then ``Manual
  recovery started`` (new breaches are ignored for 10 s) and ``Fence breach cleared`` once
  back inside, as the SITL says them. Pre-arm: a vehicle outside the fence, an enabled
  fence with none present, or FENCE_ALT_MAX - FENCE_ALT_MIN <= 2 FENCE_MARGIN is refused.
  Not modelled: ArduCopter's fence avoidance (``AVOID_ENABLE``), which on the real vehicle
  also slows GUIDED velocities to stop FENCE_MARGIN inside the fence; FENCE_AUTOENABLE;
  FENCE_OPTIONS; the backup fences 20 m further out.
- **PX4.** The uploaded zones are active whenever there are any; ``GF_MAX_HOR_DIST`` and
  ``GF_MAX_VER_DIST`` (from home, 0 = off) add a cylinder. A breach in the air is answered
  by ``GF_ACTION`` (0 none, 1 warning, 2 Hold, 3 Return, 4 terminate: disarm, 5 Land).
  PX4's texts and its pre-arm refusal are modelled, not checked against a real PX4.

Zones (MAV_CMD_NAV_FENCE_*): 5001 inclusion polygon vertex, 5002 exclusion polygon vertex
(param 1 = the polygon's vertex count, x/y = lat/lon * 1e7), 5003 inclusion circle, 5004
exclusion circle (param 1 = radius m), 5000 return point (stored, unused). A vehicle must
be inside every inclusion zone for ArduPilot (inside one for PX4) and outside every
exclusion zone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pymap3d  # type: ignore[import-untyped]  # ships no type hints
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarm_common.arrays import FloatArray
from swarm_common.mission import MissionItem

__all__ = [
    "ALT_MAX",
    "ALT_MIN",
    "CIRCLE",
    "POLYGON",
    "SET_CONFIRMED_AS_REAL32",
    "FenceResponse",
    "FenceZone",
    "Geofence",
    "fence_names",
    "zones_from_items",
]

MAV = mavlink
Flavour = Literal["px4", "ardupilot"]

# ArduPilot's fence type bits (FENCE_TYPE, AC_Fence.h); PX4's breaches use the same bits.
ALT_MAX = 1
CIRCLE = 2
POLYGON = 4
ALT_MIN = 8
_NAMES = ((ALT_MAX, "Max Alt"), (CIRCLE, "Circle"), (POLYGON, "Polygon"), (ALT_MIN, "Min Alt"))

POLYGON_INCLUSION = MAV.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION  # 5001
POLYGON_EXCLUSION = MAV.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION  # 5002
CIRCLE_INCLUSION = MAV.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION  # 5003
CIRCLE_EXCLUSION = MAV.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION  # 5004
RETURN_POINT = MAV.MAV_CMD_NAV_FENCE_RETURN_POINT  # 5000
_GLOBAL_FRAMES = frozenset(
    {
        MAV.MAV_FRAME_GLOBAL,
        MAV.MAV_FRAME_GLOBAL_INT,
        MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    }
)

SET_CONFIRMED_AS_REAL32 = frozenset({"FENCE_ACTION"})
"""ArduPilot parameters whose PARAM_SET is confirmed by a PARAM_VALUE of type REAL32 though
they read back as INT8 (measured on the SITL here, ArduCopter 4.7.0-dev: FENCE_ACTION is an
enum parameter); MAVSDK's typed set_param_int takes that confirmation for WRONG_TYPE."""
GIVE_UP_DISTANCE = 100.0
"""ArduCopter lands instead of its action when a breach is more than this far out, m."""
MANUAL_RECOVERY_S = 10.0
"""ArduPilot ignores new breaches this long after "Manual recovery started"."""

# ArduCopter's FENCE_ACTION -> the mode it switches to (no SmartRTL here: its fallback).
_ARDUPILOT_ACTION_MODE = {1: "RTL", 2: "LAND", 3: "RTL", 4: "BRAKE", 5: "LAND"}
# PX4's GF_ACTION -> mode (1 is a warning only, 4 flight termination).
_PX4_ACTION_MODE = {2: "AUTO.LOITER", 3: "AUTO.RTL", 5: "AUTO.LAND"}
_PX4_ACTION_NAME = {2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"}


@dataclass(frozen=True)
class FenceZone:
    """One inclusion or exclusion zone in the vehicle's ENU frame (the mission's origin)."""

    inclusion: bool
    vertices_en: FloatArray | None = None
    """(m, 2) east, north of a polygon's vertices; None for a circle."""
    centre_en: FloatArray | None = None
    """(2,) a circle's centre; None for a polygon."""
    radius: float = 0.0

    def outside_by(self, en: FloatArray) -> float:
        """Signed distance from the zone's boundary, m: > 0 outside, < 0 inside."""
        if self.vertices_en is None:
            assert self.centre_en is not None
            return float(np.hypot(*(en - self.centre_en))) - self.radius
        distance = _distance_to_edges(self.vertices_en, en)
        return -distance if _inside(self.vertices_en, en) else distance

    def breached_at(self, en: FloatArray) -> tuple[bool, float]:
        """(breached, how far out of the allowed side, m) at east/north ``en``."""
        out = self.outside_by(en)
        return (out > 0, out) if self.inclusion else (out < 0, -out)


@dataclass(frozen=True)
class FenceResponse:
    """What the autopilot does after one fence check."""

    texts: tuple[tuple[int, str], ...] = ()
    """(MAV_SEVERITY, text) STATUSTEXTs to send."""
    mode: str | None = None
    """The flavour's mode to switch to (the breach action), or None."""
    disarm: bool = False
    """Stop the motors (ArduPilot on the ground, PX4's flight termination)."""


def fence_names(bits: int) -> str:
    """ArduPilot's list of fences: ``Polygon fence``, ``Max Alt and Polygon fences``."""
    names = [name for bit, name in _NAMES if bits & bit]
    if not names:
        return ""
    text = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
    return f"{text} fence" + ("s" if len(names) > 1 else "")


def zones_from_items(
    items: Sequence[MissionItem], origin: tuple[float, float, float]
) -> tuple[int, list[FenceZone]]:
    """Check an uploaded fence and turn it into zones: (MAV_MISSION_RESULT, zones).

    Polygon vertices come in runs of param 1 (the vertex count, at least 3) with one
    command; a result other than ACCEPTED leaves the stored fence as it was.
    """
    zones: list[FenceZone] = []
    i = 0
    while i < len(items):
        item = items[i]
        if item.command not in (
            POLYGON_INCLUSION,
            POLYGON_EXCLUSION,
            CIRCLE_INCLUSION,
            CIRCLE_EXCLUSION,
            RETURN_POINT,
        ):
            return MAV.MAV_MISSION_UNSUPPORTED, []
        if item.frame not in _GLOBAL_FRAMES:
            return MAV.MAV_MISSION_UNSUPPORTED_FRAME, []
        if not abs(item.x) <= 900_000_000:
            return MAV.MAV_MISSION_INVALID_PARAM5_X, []
        if not abs(item.y) <= 1_800_000_000:
            return MAV.MAV_MISSION_INVALID_PARAM6_Y, []
        if item.command == RETURN_POINT:
            i += 1
            continue
        if item.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
            if not (math.isfinite(item.param1) and item.param1 > 0):
                return MAV.MAV_MISSION_INVALID_PARAM1, []
            centre = _to_en(origin, [item])[0]
            zones.append(
                FenceZone(item.command == CIRCLE_INCLUSION, centre_en=centre, radius=item.param1)
            )
            i += 1
            continue
        count = round(item.param1) if math.isfinite(item.param1) else 0
        run = items[i : i + count]
        if count < 3 or len(run) < count:
            return MAV.MAV_MISSION_INVALID_PARAM1, []
        for vertex in run:
            if vertex.command != item.command or vertex.param1 != item.param1:
                return MAV.MAV_MISSION_INVALID_PARAM1, []
            if vertex.frame not in _GLOBAL_FRAMES:
                return MAV.MAV_MISSION_UNSUPPORTED_FRAME, []
        zones.append(FenceZone(item.command == POLYGON_INCLUSION, vertices_en=_to_en(origin, run)))
        i += count
    return MAV.MAV_MISSION_ACCEPTED, zones


@dataclass
class Geofence:
    """One vehicle's fence: the uploaded zones and the breach state between checks."""

    flavour: Flavour
    origin: tuple[float, float, float]
    """The mission's geodetic origin that ENU (0, 0, 0) stands for."""
    zones: list[FenceZone] = field(default_factory=list)
    breaches: int = 0
    """Fences breached now (ALT_MAX | CIRCLE | POLYGON | ALT_MIN bits)."""
    breach_count: int = 0
    floor_enabled: bool = False
    """ArduPilot's min-altitude fence has turned itself on (above FENCE_ALT_MIN + margin)."""
    _recovery_until: float = field(default=-math.inf, init=False, repr=False)

    def load(self, items: Sequence[MissionItem]) -> int:
        """Take a new uploaded fence; returns the MAV_MISSION_RESULT for its MISSION_ACK."""
        result, zones = zones_from_items(items, self.origin)
        if result == MAV.MAV_MISSION_ACCEPTED:
            self.zones = zones
        return int(result)

    # -- what is switched on ----------------------------------------------------------

    def enabled_fences(self, param: Callable[[str], float]) -> int:
        """Fence bits that are on and present (an uploaded zone for POLYGON)."""
        if self.flavour == "ardupilot":
            if not param("FENCE_ENABLE"):
                return 0
            present = ALT_MAX | CIRCLE | ALT_MIN | (POLYGON if self.zones else 0)
            bits = int(param("FENCE_TYPE")) & present
            return bits if self.floor_enabled else bits & ~ALT_MIN
        bits = POLYGON if self.zones else 0
        bits |= CIRCLE if param("GF_MAX_HOR_DIST") > 0 else 0
        return bits | (ALT_MAX if param("GF_MAX_VER_DIST") > 0 else 0)

    def prearm_failure(
        self, param: Callable[[str], float], pos_enu: FloatArray, home_enu: FloatArray
    ) -> str | None:
        """Why this fence refuses to arm (the autopilot's STATUSTEXT), or None."""
        if self.flavour == "px4":
            if self._breached(param, pos_enu, home_enu, self.enabled_fences(param))[0]:
                return "Preflight Fail: Vehicle outside geofence"
            return None
        if not param("FENCE_ENABLE"):
            return None
        configured = int(param("FENCE_TYPE"))
        present = configured & (ALT_MAX | CIRCLE | ALT_MIN | (POLYGON if self.zones else 0))
        if not present:
            return "PreArm: Fences enabled, but none selected"
        breached = self._breached(param, pos_enu, home_enu, present & ~ALT_MIN)[0]
        if breached:
            return f"PreArm: Vehicle breaching {fence_names(breached)}"
        if param("FENCE_ALT_MAX") - param("FENCE_ALT_MIN") <= 2.0 * param("FENCE_MARGIN"):
            return "PreArm: FENCE_MARGIN too big"
        return None

    # -- the check, once per tick -----------------------------------------------------

    def check(
        self,
        now: float,
        param: Callable[[str], float],
        pos_enu: FloatArray,
        home_enu: FloatArray,
        *,
        armed: bool,
        on_ground: bool,
        landing: bool,
    ) -> FenceResponse:
        """One fence check at vehicle time ``now``; what the autopilot must do now."""
        texts: list[tuple[int, str]] = []
        height = float(pos_enu[2] - home_enu[2])
        if self.flavour == "ardupilot":
            self._floor(param, height, landing or on_ground or not armed, texts)
        enabled = self.enabled_fences(param)
        breached, distance = self._breached(param, pos_enu, home_enu, enabled)
        new = breached & ~self.breaches
        was = self.breaches
        self.breaches = breached
        if was and not breached and enabled and self.flavour == "ardupilot":
            texts.append((MAV.MAV_SEVERITY_INFO, "Fence breach cleared"))
        if not new:
            return FenceResponse(tuple(texts))
        self.breach_count += 1
        if not armed or now < self._recovery_until:
            return FenceResponse(tuple(texts))
        if self.flavour == "ardupilot":
            return self._ardupilot_action(now, param, new, distance, on_ground, texts)
        return self._px4_action(param, new, on_ground, texts)

    def _floor(
        self,
        param: Callable[[str], float],
        height: float,
        landing: bool,
        texts: list[tuple[int, str]],
    ) -> None:
        """ArduPilot's min-altitude fence: on once above it by the margin, off to land."""
        configured = param("FENCE_ENABLE") and int(param("FENCE_TYPE")) & ALT_MIN
        if not configured or landing:
            self.floor_enabled = False
            return
        if not self.floor_enabled and height >= param("FENCE_ALT_MIN") + param("FENCE_MARGIN"):
            self.floor_enabled = True
            texts.append((MAV.MAV_SEVERITY_NOTICE, "Min Alt fence enabled (auto enable)"))

    def _breached(
        self, param: Callable[[str], float], pos_enu: FloatArray, home_enu: FloatArray, bits: int
    ) -> tuple[int, float]:
        """(breached fence bits, the largest distance beyond a breached fence, m)."""
        if not bits:
            return 0, 0.0
        height = float(pos_enu[2] - home_enu[2])
        ardupilot = self.flavour == "ardupilot"
        out: list[tuple[int, float]] = []
        if bits & ALT_MAX:
            alt_max = param("FENCE_ALT_MAX" if ardupilot else "GF_MAX_VER_DIST")
            out.append((ALT_MAX, height - alt_max))
        if bits & ALT_MIN:  # ArduPilot only
            out.append((ALT_MIN, param("FENCE_ALT_MIN") - height))
        if bits & CIRCLE:
            radius = param("FENCE_RADIUS" if ardupilot else "GF_MAX_HOR_DIST")
            out.append((CIRCLE, float(np.hypot(*(pos_enu[:2] - home_enu[:2]))) - radius))
        if bits & POLYGON:
            out.append((POLYGON, self._zone_breach(pos_enu[:2])))
        # At or beyond an altitude or circle limit is a breach (AC_Fence: >=); a polygon's
        # edge is still inside.
        breached = [(bit, d) for bit, d in out if d > 0 or (d == 0 and bit != POLYGON)]
        mask = 0
        for bit, _ in breached:
            mask |= bit
        return mask, max((d for _, d in breached), default=0.0)

    def _zone_breach(self, en: FloatArray) -> float:
        """How far outside the allowed zones (> 0), or 0 when inside them."""
        inclusions = [z for z in self.zones if z.inclusion]
        exclusions = [z for z in self.zones if not z.inclusion]
        worst = 0.0
        if inclusions:
            outs = [z.breached_at(en) for z in inclusions]
            if self.flavour == "ardupilot":  # inside every one (FENCE_OPTIONS bit 1 unset)
                worst = max([d for b, d in outs if b], default=0.0)
            elif all(b for b, _ in outs):  # PX4: inside any one
                worst = min(d for _, d in outs)
        for zone in exclusions:
            hit, depth = zone.breached_at(en)
            if hit:
                worst = max(worst, depth if depth > 0 else 1e-6)
        return worst

    # -- the breach actions -----------------------------------------------------------

    def _ardupilot_action(
        self,
        now: float,
        param: Callable[[str], float],
        new: int,
        distance: float,
        on_ground: bool,
        texts: list[tuple[int, str]],
    ) -> FenceResponse:
        texts.append((MAV.MAV_SEVERITY_NOTICE, f"{fence_names(new)} breached"))
        action = int(param("FENCE_ACTION"))
        if action == 0:
            return FenceResponse(tuple(texts))
        if on_ground:
            return FenceResponse(tuple(texts), disarm=True)
        mode = "LAND" if distance > GIVE_UP_DISTANCE else _ARDUPILOT_ACTION_MODE.get(action, "RTL")
        # Seen on the SITL after its breach-time mode change; breaches are then ignored
        # for 10 s (AC_Fence::manual_recovery_start).
        texts.append((MAV.MAV_SEVERITY_INFO, "Manual recovery started"))
        self._recovery_until = now + MANUAL_RECOVERY_S
        return FenceResponse(tuple(texts), mode=mode)

    def _px4_action(
        self,
        param: Callable[[str], float],
        new: int,
        on_ground: bool,
        texts: list[tuple[int, str]],
    ) -> FenceResponse:
        action = int(param("GF_ACTION"))
        if action == 0 or on_ground:
            return FenceResponse(tuple(texts))
        what = "max altitude" if new == ALT_MAX else "max distance" if new == CIRCLE else "fence"
        texts.append((MAV.MAV_SEVERITY_CRITICAL, f"Geofence violation: {what}"))
        if action == 1:
            return FenceResponse(tuple(texts))
        texts.append(
            (MAV.MAV_SEVERITY_CRITICAL, f"Failsafe: geofence, {_PX4_ACTION_NAME.get(action)}")
        )
        if action == 4:
            return FenceResponse(tuple(texts), disarm=True)
        return FenceResponse(tuple(texts), mode=_PX4_ACTION_MODE.get(action, "AUTO.LOITER"))


def _to_en(origin: tuple[float, float, float], items: Sequence[MissionItem]) -> FloatArray:
    """(m, 2) east, north of the items' lat/lon around ``origin``."""
    lat0, lon0, alt0 = origin
    lat = np.array([it.x for it in items], dtype=np.float64) * 1e-7
    lon = np.array([it.y for it in items], dtype=np.float64) * 1e-7
    e, n, _ = pymap3d.geodetic2enu(lat, lon, np.full(lat.shape, alt0), lat0, lon0, alt0)
    return np.column_stack([np.atleast_1d(e), np.atleast_1d(n)]).astype(np.float64)


def _inside(vertices: FloatArray, p: FloatArray) -> bool:
    """Even-odd rule: ``p`` (2,) inside the polygon (m, 2)."""
    inside = False
    x, y = float(p[0]), float(p[1])
    for (xa, ya), (xb, yb) in zip(vertices, np.roll(vertices, -1, axis=0), strict=True):
        if (ya > y) != (yb > y) and x < xa + (y - ya) * (xb - xa) / (yb - ya):
            inside = not inside
    return inside


def _distance_to_edges(vertices: FloatArray, p: FloatArray) -> float:
    """Distance from ``p`` (2,) to the nearest edge of the closed polygon (m, 2)."""
    a = vertices
    ab = np.roll(vertices, -1, axis=0) - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    return float(np.min(np.linalg.norm(p - (a + t[:, None] * ab), axis=1)))
