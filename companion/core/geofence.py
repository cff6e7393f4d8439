"""The companion's own geofence, as pure functions of a position and a velocity.

The fence is the mission's area (its box, or a polygon's edges) and altitude band (height
above home), less ``safety.geofence_margin``; a thin band keeps at least half of itself.
Every setpoint the live agent streams goes through :meth:`Geofence.limit` with the newest
position: the speed limit, then per axis (and along a polygon's edges) the speed toward a
wall is cut to one that can still stop before it, ``v * latency + v**2 / (2 a) <= room``,
with half the mission's acceleration limit as the braking budget; a vehicle found outside
is flown back in at up to 1 m/s. :meth:`Geofence.excursion` measures how far a position is
outside the area itself (not the margin): what the flight summary reports.

The autopilot's own fence (``companion.onboard.autopilot_fence``) is the backstop for when the
companion is gone; this one keeps the vehicle from ever meeting it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from missions import Mission

__all__ = ["Geofence", "edges", "nearest_edge", "ray_to_edges", "stoppable"]


@dataclass(frozen=True)
class Geofence:
    """One mission's fence; positions are (east, north, height above home) metres."""

    mission: Mission
    latency_s: float
    """Wall time between a setpoint and the next correction (two setpoint periods)."""

    @classmethod
    def from_mission(cls, mission: Mission, setpoint_rate_hz: float) -> Geofence:
        return cls(mission, latency_s=2.0 / setpoint_rate_hz)

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) (3,) of the fence inside the margin: east, north, height above home."""
        (e0, e1), (n0, n1) = self.mission.area.bounds
        m = self.mission.safety.geofence_margin
        band = self.mission.area.altitude
        mv = min(m, 0.25 * (band.max - band.min))  # a thin band keeps most of itself
        return np.array([e0 + m, n0 + m, band.min + mv]), np.array([e1 - m, n1 - m, band.max - mv])

    @property
    def braking(self) -> float:
        """m/s² the fence counts on: half the mission's limit, a margin on the autopilot's."""
        return 0.5 * self.mission.safety.max_accel

    def limit(self, velocity: np.ndarray, position: np.ndarray) -> np.ndarray:
        """The (3,) ENU velocity to fly from ``position`` (3,): capped at
        ``safety.max_speed``, stoppable before every wall, and back in from outside."""
        safety = self.mission.safety
        v = np.array(velocity, dtype=np.float64)
        speed = float(np.linalg.norm(v))
        if speed > safety.max_speed:
            v *= safety.max_speed / speed
        pos = np.asarray(position, dtype=np.float64)
        low, high = self.box
        accel, latency = self.braking, self.latency_s
        for axis in range(3):
            if pos[axis] < low[axis]:
                v[axis] = max(v[axis], min(1.0, low[axis] - pos[axis] + 0.2))
            elif pos[axis] > high[axis]:
                v[axis] = min(v[axis], -min(1.0, pos[axis] - high[axis] + 0.2))
            elif v[axis] > 0:
                room = max(0.0, high[axis] - pos[axis])
                v[axis] = min(v[axis], stoppable(room, accel, latency))
            elif v[axis] < 0:
                room = max(0.0, pos[axis] - low[axis])
                v[axis] = max(v[axis], -stoppable(room, accel, latency))
        if self.mission.area.polygon is not None:
            v[:2] = self._polygon_limit(v[:2], pos[:2])
        return v

    def _polygon_limit(self, v: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """The horizontal velocity inside a polygon area (the box is its bounding box)."""
        area, margin = self.mission.area, self.mission.safety.geofence_margin
        segments = edges(area.polygon)  # type: ignore[arg-type]
        dist, normal = nearest_edge(segments, pos)
        inside = area.contains(float(pos[0]), float(pos[1]))
        inward = normal if inside else -normal
        if not inside or dist < margin:
            # Outside, or in the margin band: only motion away from the nearest edge, and
            # from outside a push back in.
            out = v - min(0.0, float(v @ inward)) * inward
            if not inside:
                out = out + inward * min(1.0, dist + 0.2)
            return out
        speed = float(np.linalg.norm(v))
        if speed == 0.0:
            return v
        room = max(0.0, ray_to_edges(segments, pos, v / speed) - margin)
        return v * min(1.0, stoppable(room, self.braking, self.latency_s) / speed)

    def excursion(self, position_en: np.ndarray, height: float | None = None) -> float:
        """Metres outside the area (its box or polygon, not the margin) at (2,) east, north,
        or above the band's top at ``height`` (None: not flying, the band not checked)."""
        (e0, e1), (n0, n1) = self.mission.area.bounds
        e, n = float(position_en[0]), float(position_en[1])
        out = max(e0 - e, e - e1, n0 - n, n - n1, 0.0)
        area = self.mission.area
        if area.polygon is not None and not area.contains(e, n):
            out = max(out, nearest_edge(edges(area.polygon), np.array([e, n]))[0])
        if height is not None:
            out = max(out, height - area.altitude.max)
        return out


def edges(polygon: tuple[tuple[float, float], ...]) -> np.ndarray:
    """(m, 2, 2) segments of a closed polygon."""
    pts = np.asarray(polygon, dtype=np.float64)
    return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)


def nearest_edge(segments: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
    """Distance from p (2,) to the nearest of (m, 2, 2) segments, and the unit vector from it
    to p (on an edge: the edge's left normal)."""
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    closest = a + t[:, None] * ab
    d = np.linalg.norm(p - closest, axis=1)
    i = int(np.argmin(d))
    away = p - closest[i]
    if d[i] > 1e-9:
        return float(d[i]), away / d[i]
    n = np.array([-ab[i, 1], ab[i, 0]])
    return 0.0, n / np.linalg.norm(n)


def ray_to_edges(segments: np.ndarray, p: np.ndarray, u: np.ndarray) -> float:
    """Distance along the unit direction u (2,) from p to the first segment it meets (inf:
    none)."""
    a, b = segments[:, 0], segments[:, 1]
    e = b - a
    denom = u[0] * e[:, 1] - u[1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = a - p
        s = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / denom  # along the ray
        t = (w[:, 0] * u[1] - w[:, 1] * u[0]) / denom  # along the edge
    hit = (np.abs(denom) > 1e-12) & (s >= 0) & (t >= 0) & (t <= 1)
    return float(s[hit].min()) if hit.any() else math.inf


def stoppable(room: float, accel: float, latency: float) -> float:
    """Largest speed toward a wall ``room`` metres away that can still stop before it:
    the root of v * latency + v**2 / (2 accel) = room."""
    a, b, c = 1.0 / (2.0 * accel), latency, -room
    return float((-b + math.sqrt(b * b - 4 * a * c)) / (2 * a))
